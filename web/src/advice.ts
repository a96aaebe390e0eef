/**
 * What the operator should do next, for a fault the station reports.
 *
 * The station's messages say what went wrong (and often what to do); this adds the next step at
 * the booth for the faults people meet: a motor alarm, a stalled or disconnected turntable, a
 * lost camera, a failed job, a busy booth, a missing or refused token.
 */

export interface Advice {
  /** A short title: "Motor alarm", "Camera lost", ... */
  title: string;
  /** The next step, one or two sentences. */
  next: string;
  /** Which action the UI should offer. */
  action?: "retry-job" | "rescan" | "sign-in" | "abort" | "calibrate" | "none";
}

const RULES: { test: RegExp; advice: Advice }[] = [
  {
    test: /ALARM:?\s*\d|alarm|limit switch|hard limit|soft limit/i,
    advice: {
      title: "Motor alarm",
      next: "Make sure nothing blocks the platter and the subject has stepped off if needed, then scan the layer again: the station unlocks and homes the turntable before it turns.",
      action: "rescan",
    },
  },
  {
    test: /stall|did not reach|did not get there|position (is )?lost/i,
    advice: {
      title: "The platter stalled",
      next: "Check that the platter turns freely and the subject stands in the middle; then scan the layer again.",
      action: "rescan",
    },
  },
  {
    test: /cable|disconnect|no (such )?(serial )?port|serial|not connected|turntable.*(lost|gone|away)|reconnect/i,
    advice: {
      title: "Turntable connection lost",
      next: "Check the turntable's USB cable and power; the station reconnects by itself. Then scan the layer again.",
      action: "rescan",
    },
  },
  {
    test: /udev|permission denied|access denied|insufficient permissions/i,
    advice: {
      title: "No access to the device",
      next: "Install the udev rule that `station devices` prints, unplug and replug the camera, then try again.",
      action: "none",
    },
  },
  {
    test: /camera|oak-?d|depthai|no frames|frame(s)? (dropped|lost)/i,
    advice: {
      title: "Camera lost",
      next: "Check the camera's USB cable (a USB 3 port, no hub), wait for the devices panel to show it again, then scan the layer again.",
      action: "rescan",
    },
  },
  {
    test: /aborted by/i,
    advice: { title: "Capture aborted", next: "Nothing was stored. When the subject is ready, scan the layer again.", action: "rescan" },
  },
  {
    test: /interrupted/i,
    advice: { title: "Capture interrupted", next: "The station restarted during the capture and stored nothing: scan the layer again.", action: "rescan" },
  },
  {
    // A plan (or a layer) beyond what the booth's virtual subject wears: not a wait, a change of plan.
    test: /cannot wear|virtual subject wears/i,
    advice: { title: "Not wearable on this booth", next: "Plan the garments the virtual subject wears, innermost first, or fewer of them (the plan's error names them).", action: "none" },
  },
  {
    test: /virtual subject/i,
    advice: { title: "Virtual subject not ready", next: "The station is still building its virtual subject; wait a few seconds and try again.", action: "none" },
  },
  {
    test: /is running \(job|busy|wait for it or abort/i,
    advice: { title: "The booth is busy", next: "Wait for the running capture or calibration to finish, or abort it.", action: "abort" },
  },
  {
    test: /calibrat/i,
    advice: { title: "Calibration", next: "Open the calibration page and run the turntable-axis calibration with the board on the platter.", action: "calibrate" },
  },
  {
    test: /layers? come in order|capture layer \d+ first|add layer \d+ first/i,
    advice: { title: "Layers come in order", next: "Scan the lower layer first: naked, then one more garment each time.", action: "none" },
  },
];

/** Advice for an error message from the station, given the HTTP status (0 = unreachable) and what failed. */
export function adviceFor(message: string, status?: number, context?: "job" | "capture" | "request"): Advice {
  if (status === 0) return { title: "Station unreachable", next: "Check that the station runs (`station serve`) and that this page points at it; the page retries by itself.", action: "none" };
  if (status === 401) return { title: "Sign in again", next: "The token is missing, expired or revoked: sign in with a valid token.", action: "sign-in" };
  if (status === 403) return { title: "Not allowed", next: "This needs a token with a higher role; ask an admin for one (`station token create --role ...`).", action: "sign-in" };
  for (const r of RULES) if (r.test.test(message)) return r.advice;
  if (status === 503) return { title: "Station not ready", next: "The station cannot use its devices, database or queue right now; check the devices panel and try again.", action: "none" };
  if (status === 409) return { title: "Not now", next: "The station's state does not allow this yet; see the message, then try again.", action: "none" };
  if (status === 422) return { title: "Check the form", next: "Correct the fields named in the message and send again.", action: "none" };
  if (context === "job") return { title: "A job failed", next: "Retry the job; if it fails again, scan the layer again (the captured rotation is kept).", action: "retry-job" };
  if (context === "capture") return { title: "Capture failed", next: "Nothing was stored; scan the layer again.", action: "rescan" };
  return { title: "Something went wrong", next: "See the message; try again, and if it persists check the station's log.", action: "none" };
}
