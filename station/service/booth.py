"""The booth's devices, owned by the daemon: one capture (or calibration) at a time.

The camera and turntable come from their specs in the settings (:mod:`station.rig`):
``camera = "virtual"`` renders a virtual subject that the daemon builds once under
``DATA_DIR/virtual_subject`` (seed and garments from the settings; the scan of layer K shows it
wearing its first K garments), ``virtual:SUBJECT_DIR`` another one, ``oakd[:ID]`` the OAK-D;
``turntable = "simulated"`` runs the GRBL firmware on a pseudo-terminal, else it is the serial
port.  The turntable stays connected between captures and is reconnected after an error; the
camera is opened for each capture.

A capture is a scan (``capturing``) and a ``capture`` job (``running``, owned by this daemon):

1. the rotation is recorded into a staging folder (:func:`station.capture.capture_rotation`, with
   the active axis calibration recorded in it), progress going to the job and to
   ``capture.progress`` events;
2. it is stored as a ``rotation`` artifact, the scan becomes ``processing`` and the stages are
   planned (:func:`station.service.jobs.plan_session`) and sent to the workers;
3. on any failure (stall, alarm, cable pulled, camera lost, an operator's abort) the scan and the
   job fail with the reason and nothing is stored.

If the daemon dies mid-capture, :func:`recover` (run at the next start) fails the scan and its
job with the reason and removes the partial files.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa

from station.service import events
from station.service.db import Database, utcnow
from station.service.jobs import (
    artifact_dict,
    artifact_ref,
    fail_scan,
    job_dict,
    plan_session,
    record_artifact,
    scan_dict,
)
from station.service.models import Calibration, Job, Scan, SubjectSession
from station.service.settings import ServiceSettings
from station.service.storage import ArtifactStore

log = logging.getLogger("layerscan.booth")


class BoothBusy(RuntimeError):
    """Another capture or calibration is running (HTTP 409)."""


class BoothUnavailable(RuntimeError):
    """This process has no devices, or they cannot be used (HTTP 503)."""


class CaptureRefused(ValueError):
    """The capture request cannot be served as asked (HTTP 409/422; the message says why)."""

    def __init__(self, message: str, status: int = 409):
        super().__init__(message)
        self.status = status


def recover(db: Database, store: ArtifactStore, daemon_id: str) -> list[int]:
    """After a restart: fail the captures (and calibrations) the previous daemon left running.

    Returns the ids of the scans failed.  Only the daemon holding the data directory's lock calls
    this, so every running capture job found is stale.
    """
    failed = []
    with db.write() as s:
        for job in s.scalars(
            sa.select(Job).where(Job.kind.in_(("capture", "calibrate")), Job.state.in_(("queued", "running")))
        ):
            owner = job.lease_owner or "an earlier daemon"
            when = job.updated_at.isoformat(timespec="seconds") if job.updated_at else "?"
            reason = f"interrupted: the station daemon ({owner}) stopped during the {job.kind} (last update {when}); nothing was stored, {'capture the layer again' if job.kind == 'capture' else 'run the calibration again'}"
            job.state, job.error, job.finished_at, job.lease_owner, job.lease_expires_at = (
                "failed",
                reason,
                utcnow(),
                None,
                None,
            )
            job.message = "failed (interrupted)"
            events.publish(s, "job.failed", job_dict(job), job.session_id if job.kind == "capture" else None)
            if job.scan_id is not None:
                fail_scan(s, job.scan_id, reason)
                failed.append(job.scan_id)
        for scan in s.scalars(sa.select(Scan).where(Scan.state == "capturing")):
            fail_scan(s, scan.id, "interrupted: the station daemon stopped during the capture; capture the layer again")
            failed.append(scan.id)
    store.clean_staging(prefix="capture-")
    store.clean_staging(prefix="calibrate-")
    return failed


def _layers_of_subject(subject_dir: Path) -> int:
    m = json.loads((subject_dir / "manifest.json").read_text())
    return len(m["scans"]) - 1


class Booth:
    """The devices and the one capture that may run on them."""

    def __init__(self, settings: ServiceSettings, db: Database, store: ArtifactStore, enqueue, owner: str):
        self.s = settings
        self.db = db
        self.store = store
        self.enqueue = enqueue
        self.owner = owner
        self._busy = threading.Lock()
        self._current: dict[str, Any] | None = None
        self._tt_stack: contextlib.ExitStack | None = None
        self._tt = None
        self._sim = None
        self._tt_lock = threading.Lock()
        self._last_error: str | None = None
        self._abort: str | None = None
        self._subject_ready = threading.Event()
        self._subject_error: str | None = None
        self._threads: list[threading.Thread] = []
        self._closed = False
        # The running capture's staging folder and camera model, for the live previews.
        self._preview: dict[str, Any] | None = None
        self._preview_mesh: tuple[str, bytes] | None = None
        self._preview_lock = threading.Lock()
        # The live fusion still finishing a Scan after its capture ended: {"session_id", "scan_id", "live", "staging"}.
        self._finishing: dict[str, Any] | None = None

    # --- devices ------------------------------------------------------------------------------

    @property
    def virtual(self) -> bool:
        return self.s.camera == "virtual" or self.s.camera.startswith("virtual:")

    @property
    def subject_dir(self) -> Path | None:
        if self.s.camera == "virtual":
            return self.s.virtual_subject_dir
        if self.s.camera.startswith("virtual:"):
            return Path(self.s.camera.split(":", 1)[1])
        return None

    def prepare(self) -> None:
        """Build the virtual subject in the background if it is missing (a few seconds)."""
        if not self.s.devices:
            return
        d = self.subject_dir
        if d is None or (d / "manifest.json").exists():
            if d is not None or not self.virtual:
                self._subject_ready.set()
            return
        if self.s.camera != "virtual":
            self._subject_error = f"{d} is not a virtual subject (make one with `station synth {d}`)"
            self._subject_ready.set()
            return

        # Imported here, not in the thread: a first import of open3d in two threads at once (this
        # one and a request validating a garment plan) fails ("dictionary changed size during iteration").
        from pipeline.synth.subject import make_subject, write_subject

        def build() -> None:
            try:
                names = [x.strip() for x in self.s.virtual_subject_layers.split(",") if x.strip()]
                log.info(
                    "building the virtual subject (seed %s, %s) in %s", self.s.virtual_subject_seed, names or "naked", d
                )
                write_subject(make_subject(self.s.virtual_subject_seed, names), d, preview=False)
            except Exception as e:
                self._subject_error = f"could not build the virtual subject: {e}"
                log.exception("virtual subject")
            finally:
                self._subject_ready.set()

        # Not joined at close: write_subject renames a finished folder into place, or leaves nothing.
        threading.Thread(target=build, name="virtual-subject", daemon=True).start()

    def _turntable(self):
        """(driver, simulator or None), connected and unlocked; reconnects after an error."""
        from station.rig import open_turntable

        with self._tt_lock:
            if self._tt is not None and not self._tt.connected:
                self._drop_turntable()
            if self._tt is None:
                stack = contextlib.ExitStack()
                try:
                    self._tt, self._sim = stack.enter_context(open_turntable(self.s.turntable, self.s.time_scale))
                except BaseException:
                    stack.close()
                    raise
                self._tt_stack = stack
            else:
                self._tt.unlock()
            return self._tt, self._sim

    def _drop_turntable(self) -> None:
        stack, self._tt_stack, self._tt, self._sim = self._tt_stack, None, None, None
        if stack is not None:
            try:
                stack.close()
            except Exception:
                log.exception("closing the turntable")

    def status(self) -> dict[str, Any]:
        tt = self._tt
        cur = dict(self._current) if self._current else None
        return {
            "owns_devices": self.s.devices,
            "busy": cur is not None,
            "current": cur,
            "camera": {"spec": self.s.camera, "virtual": self.virtual, "subject_dir": str(self.subject_dir) if self.subject_dir else None,
                       "subject_ready": self._subject_ready.is_set() and self._subject_error is None, "subject_error": self._subject_error,
                       "layers_available": self._layers_available(), "subject_garments": self.subject_garments()},
            "turntable": {"spec": self.s.turntable, "connected": bool(tt and tt.connected), "state": tt.state if tt else None,
                          "angle_deg": tt.angle_deg if tt else None, "firmware": getattr(getattr(tt, "build_info", None), "version", None) if tt else None},
            "time_scale": self.s.time_scale, "fps": self.s.fps, "capture_seconds": self.s.capture_seconds,
            "last_error": self._last_error,
        }  # fmt: skip

    def subject_garments(self) -> list[str] | None:
        """The garments the virtual subject wears, innermost first (layer K wears the first K), or
        None when the booth has no virtual subject (a real camera, another process's devices) or it
        is not built yet."""
        d = self.subject_dir
        if not self.s.devices or d is None or not (d / "manifest.json").exists():
            return None
        try:
            return [str(g["type"]) for g in json.loads((d / "manifest.json").read_text())["garments"]]
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def plan_refusal(self, garments: list[str]) -> str | None:
        """Why this booth cannot scan a session planned with ``garments`` (innermost first), or
        None: the virtual subject wears fewer garments, or others, than the plan asks (its scan of
        layer K shows its own first K garments, whatever the plan says)."""
        worn = self.subject_garments()
        if worn is None:
            return None
        for k, g in enumerate(garments, start=1):
            if k > len(worn):
                return (f"layer {k} ({g}): the virtual subject cannot wear it, it wears {len(worn)} garment(s) ({', '.join(worn) or 'none'}, innermost first): "
                        f"plan at most those")  # fmt: skip
            if g != worn[k - 1]:
                return f"layer {k} ({g}): the virtual subject wears a {worn[k - 1]} as layer {k}; plan {', '.join(worn[:k])} (innermost first) or a prefix of it"
        return None

    def _layers_available(self) -> int | None:
        d = self.subject_dir
        if d is None or not (d / "manifest.json").exists():
            return None
        try:
            return _layers_of_subject(d)
        except (OSError, ValueError, KeyError):
            return None

    # --- captures -----------------------------------------------------------------------------

    def start_capture(
        self, session_id: int, layer: int, garment: str | None, seconds: float | None, actor: str
    ) -> tuple[dict, dict]:
        """Create the scan and its capture job and start turning; returns (scan, job) as dicts.

        Raises:
            BoothUnavailable, BoothBusy, CaptureRefused, LookupError (no such session).
        """
        if not self.s.devices or self._closed:
            raise BoothUnavailable("this station process does not own the booth devices")
        if layer < 0:
            raise CaptureRefused("layer must be >= 0 (0 = naked)", 422)
        seconds = float(seconds or self.s.capture_seconds)
        if not 1.0 <= seconds <= 600.0:
            raise CaptureRefused("seconds must be between 1 and 600", 422)
        if self.virtual and self._subject_ready.is_set() and self._subject_error:
            raise BoothUnavailable(self._subject_error)
        avail = self._layers_available()
        if avail is not None and layer > avail:
            raise CaptureRefused(
                f"the virtual subject wears {avail} garment(s): layers 0..{avail} can be captured", 422
            )
        if not self._busy.acquire(blocking=False):
            cur = self._current or {}
            raise BoothBusy(
                f"a {cur.get('kind', 'capture')} is running (job {cur.get('job_id')}, {100 * cur.get('fraction', 0):.0f}%); wait for it or abort it"
            )
        try:
            with self.db.write() as db:
                sess = db.get(SubjectSession, session_id)
                if sess is None:
                    raise LookupError(f"no session {session_id}")
                if sess.state != "open":
                    raise CaptureRefused(f"session {session_id} is {sess.state}: reopen it to capture")
                top = db.scalar(
                    sa.select(sa.func.max(Scan.layer)).where(Scan.session_id == session_id, Scan.state != "failed")
                )
                highest = -1 if top is None else top
                if layer > highest + 1:
                    raise CaptureRefused(
                        f"capture layer {highest + 1} first: layers are scanned in order (0 = naked, then one more garment each time)"
                    )
                if garment is None and 1 <= layer <= len(sess.garments):
                    garment = sess.garments[layer - 1]
                version = (
                    db.scalar(
                        sa.select(sa.func.max(Scan.version)).where(Scan.session_id == session_id, Scan.layer == layer)
                    )
                    or 0
                ) + 1
                scan = Scan(session_id=session_id, layer=layer, version=version, garment=garment, source="capture", state="capturing",
                            capture={"camera": self.s.camera, "turntable": self.s.turntable, "seconds": seconds, "time_scale": self.s.time_scale, "fps": self.s.fps, "by": actor})  # fmt: skip
                db.add(scan)
                db.flush()
                job = Job(kind="capture", session_id=session_id, scan_id=scan.id, layer=layer, state="running", inputs={},
                          inputs_key=hashlib.sha256(f"capture:{scan.id}".encode()).hexdigest(), params={"seconds": seconds},
                          attempts=1, max_attempts=1, lease_owner=self.owner, started_at=utcnow(), message="starting the turntable")  # fmt: skip
                db.add(job)
                db.flush()
                events.publish(db, "scan.capturing", scan_dict(scan), session_id)
                events.publish(db, "job.running", job_dict(job), session_id)
                out = (scan_dict(scan), job_dict(job))
                self._current = {"kind": "capture", "scan_id": scan.id, "job_id": job.id, "session_id": session_id, "layer": layer,
                                 "started_at": utcnow().isoformat(), **capture_progress({"phase": "starting"})}  # fmt: skip
        except BaseException:
            self._current = None
            self._busy.release()
            raise
        self._abort = None
        t = threading.Thread(
            target=self._capture, args=(out[0], out[1], seconds), name=f"capture-{out[0]['id']}", daemon=True
        )
        t.start()
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        return out

    def _camera_spec(self, layer: int) -> str:
        if self.virtual:
            return f"virtual:{self.subject_dir}:{layer}"
        return self.s.camera

    def _active_calibration(self) -> dict | None:
        with self.db.read() as db:
            cal = db.scalar(
                sa.select(Calibration).where(Calibration.active.is_(True)).order_by(Calibration.id.desc()).limit(1)
            )
            return None if cal is None else dict(cal.doc)

    def _progress_writer(self, job_id: int, session_id: int | None, scan_id: int | None, event_type: str):
        """The capture's progress callback: one record (:func:`capture_progress`) goes to the
        booth's status (``current``), the job row (progress, message) and the event, so the
        console's dial, bar, busy line and job row all show the same figures; the job row also
        gets the estimate of the time left from the pace of that fraction (station.service.estimate)."""
        from station.service.estimate import Pace, end_at

        last = {"t": 0.0}
        pace = Pace()

        def write(p: dict) -> None:
            rec = capture_progress(p)
            cur = self._current
            if cur is not None:
                cur.update(rec)
            end = end_at(pace.update(rec["fraction"]), utcnow())
            now = time.monotonic()
            if now - last["t"] < 0.5 and p.get("phase") != "written":
                return
            last["t"] = now
            try:
                with self.db.write() as db:
                    db.execute(
                        sa.update(Job)
                        .where(Job.id == job_id)
                        .values(progress=rec["fraction"], message=rec["message"], expected_end_at=end)
                    )
                    events.publish(db, event_type, {"job_id": job_id, "scan_id": scan_id, **rec}, session_id)
            except Exception:
                log.exception("recording capture progress")

        return write

    def _wait_subject(self) -> None:
        if self.virtual and not self._subject_ready.wait(timeout=300):
            raise BoothUnavailable("the virtual subject is still being built")
        if self._subject_error:
            raise BoothUnavailable(self._subject_error)

    def _capture(self, scan: dict, job: dict, seconds: float) -> None:
        from drivers.camera.base import CameraError
        from drivers.turntable import TurntableError
        from station.capture import CaptureError, CaptureSettings, capture_rotation
        from station.rig import open_camera

        scan_id, job_id, session_id, layer = scan["id"], job["id"], scan["session_id"], scan["layer"]
        staging = None
        live = None
        fuse_job = None
        try:
            self._wait_subject()
            tt, sim = self._turntable()
            cam = open_camera(self._camera_spec(layer), tt, sim, time_scale=self.s.time_scale, fps=self.s.fps)
            staging = self.store.staging(f"capture-scan{scan_id}")
            axis = self._active_calibration()
            pose = _camera_pose(cam, axis)
            live = self._start_live_fusion(staging, cam, pose)
            self._preview = {
                "staging": staging,
                "intrinsics": cam.intrinsics,
                "camera_to_turntable": pose,
                "live": live,
            }
            if live is not None and self._current is not None:
                self._current["live_fusion_pid"] = live.pid
            meta = {"camera": self._camera_spec(layer) if not self.virtual else f"virtual (layer {layer})", "turntable_port": self.s.turntable,
                    "session_id": session_id, "layer": layer, "garment": scan["garment"], "scan_id": scan_id}  # fmt: skip
            with cam:
                manifest = capture_rotation(cam, tt, staging / "rotation", CaptureSettings(seconds=seconds, time_scale=self.s.time_scale),
                                            progress=self._progress_writer(job_id, session_id, scan_id, "capture.progress"), axis=axis, metadata=meta,
                                            on_frame=None if live is None else live.on_frame, stop=lambda: self._abort)  # fmt: skip
            stored = self.store.ingest(staging / "rotation", "rotation")
            with self.db.write() as db:
                j = db.get(Job, job_id)
                sc = db.get(Scan, scan_id)
                art, _ = record_artifact(db, session_id=session_id, scan_id=scan_id, layer=layer, kind="rotation", stored=stored, inputs_key=j.inputs_key,
                                         meta={"stats": manifest["stats"], "warnings": manifest["warnings"], "source": "capture"}, job_id=job_id)  # fmt: skip
                j.state, j.progress, j.finished_at, j.artifact_id, j.lease_owner = (
                    "succeeded",
                    1.0,
                    utcnow(),
                    art.id,
                    None,
                )
                j.expected_end_at = None
                kept, read = manifest["stats"]["frames"], int((self._current or {}).get("frames", 0))
                # The console counted every frame received; say which of them the rotation keeps.
                outside = f" (of {read} received: the rest fell outside the turn)" if read > kept else ""
                j.message = f"{kept} frames over {manifest['stats']['angle_span_deg']:.1f} deg{outside}"
                events.publish(db, "job.succeeded", job_dict(j), session_id)
                sc.state = "processing"
                sc.capture = {**sc.capture, "stats": manifest["stats"], "warnings": manifest["warnings"]}
                events.publish(db, "scan.processing", scan_dict(sc), session_id)
                follow = plan_session(db, self.s, session_id)
                if live is not None:
                    fuse_job = self._take_fuse_job(db, follow, scan_id)
                    rotation = artifact_ref(art)
            self._last_error = None
            for jid in follow:
                if jid != fuse_job:
                    self.enqueue(jid)
        except Exception as e:
            expected = (CaptureError, CameraError, TurntableError, BoothUnavailable, OSError, ValueError)
            reason = self._abort or (str(e) if isinstance(e, expected) else f"{type(e).__name__}: {e}")
            if not isinstance(e, expected):
                log.exception("capture of scan %s", scan_id)
            else:
                log.warning("capture of scan %s failed: %s", scan_id, reason)
            self._last_error = reason
            if isinstance(e, TurntableError):
                with self._tt_lock:
                    self._drop_turntable()
            self._fail(job_id, reason, session_id, scan_id)
        finally:
            self._preview, self._preview_mesh = None, None
            self._current = None
            self._busy.release()
        # The devices are free again; the Scan of the rotation just stored is a few seconds away.
        try:
            if live is not None and fuse_job is None:
                live.close()
            if fuse_job is not None:
                self._finishing = {"session_id": session_id, "scan_id": scan_id, "live": live, "staging": staging}
                if self._closed:
                    live.abandon("the daemon is stopping")
                self._finish_live_fusion(live, manifest, staging, fuse_job, rotation, session_id, scan_id)
        finally:
            self._finishing = None
            if staging is not None:
                shutil.rmtree(staging, ignore_errors=True)

    def discard_session(self, session_id: int, wait: float = 15.0) -> bool:
        """The session is being deleted: abandon a live fusion still finishing one of its Scans
        (its process is killed, its spool of the subject's frames removed) and wait up to
        ``wait`` seconds for that; True if nothing of the session is left in the booth."""
        cur = self._finishing
        if cur is None or cur.get("session_id") != session_id:
            return True
        cur["live"].abandon(f"session {session_id} was deleted")
        deadline = time.monotonic() + wait
        while self._finishing is cur and time.monotonic() < deadline:
            time.sleep(0.05)
        staging = cur.get("staging")
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        return self._finishing is not cur

    # --- live fusion (station.live_fusion): the fuse job done beside the capture ------------------

    def _start_live_fusion(self, staging: Path, cam, pose):
        """A :class:`station.live_fusion.LiveFusion` for this capture, or None (off in the
        settings, no camera pose, or it could not start: the fuse job then runs on a worker)."""
        if not self.s.fusion_live or pose is None:
            return None
        import dataclasses

        from pipeline.fusion import FusionSettings
        from station.live_fusion import LiveFusion
        from station.service.stages import fuse_params

        try:
            K = cam.intrinsics
            return LiveFusion(
                staging / "live-spool",
                K.matrix,
                K.width,
                K.height,
                pose,
                dataclasses.replace(FusionSettings(), **fuse_params(self.s)),
            )
        except Exception:
            log.exception("live fusion could not start; the fuse job will run after the capture")
            return None

    def _take_fuse_job(self, db, planned: list[int], scan_id: int) -> int | None:
        """Claim the scan's planned fuse job for the booth (it is done from the live fusion, not
        sent to a worker); its lease is renewed while the Scan is finished, so if this daemon dies
        meanwhile the reaper hands the job to a worker, which fuses the stored Rotation."""
        from station.service.jobs import claim

        for jid in planned:
            j = db.get(Job, jid)
            if j is not None and j.kind == "fuse" and j.scan_id == scan_id:
                return jid if claim(db, jid, self.owner, self.s.job_lease_seconds) is not None else None
        return None

    def _finish_live_fusion(
        self, live, manifest: dict, staging: Path, job_id: int, rotation: dict, session_id: int, scan_id: int
    ) -> None:
        """Write the Scan from the live fusion and record it as the fuse job's artifact; on any
        failure hand the job to a worker instead (it fuses the stored Rotation from disk)."""
        from pipeline.progress import part
        from station.live_fusion import LiveFusionError
        from station.service.jobs import JobProgress, Lease, discard_stored, renew, succeed
        from station.service.stages import FUSE, StageAborted, fuse_summary

        t0 = time.monotonic()
        msg = f"fused {live.frames_sent} frames during the turn; finishing the mesh"
        # While the lease holds, no worker takes the job.
        lease = Lease(self.db, job_id, self.owner, self.s.job_lease_seconds, 0.9, msg)
        try:
            with self.db.write() as db:
                renew(db, job_id, self.owner, self.s.job_lease_seconds, 0.9, msg)
                events.publish(
                    db,
                    "job.progress",
                    {"job_id": job_id, "kind": "fuse", "scan_id": scan_id, "progress": 0.9, "message": msg},
                    session_id,
                )
            lease.start()
            # The turn fused 90 % of the job: the frames still waiting and the mesh are the rest.
            report = part(JobProgress(self.db, lease, "fuse", scan_id, session_id), 0.9, 0.99)

            def on_progress(fraction: float, message: str) -> None:
                try:
                    report(fraction, f"finishing the mesh: {message}")  # the step, under what the job is doing
                except StageAborted:  # cancelled meanwhile: the Scan is not kept (checked below)
                    pass

            out = staging / "scan"
            try:
                meta, faces = live.finish(manifest, out / "scan.ply", {"rotation": rotation},
                                          timeout=self.s.fusion_live_deadline, progress=on_progress)  # fmt: skip
            finally:
                lease.stop()
            stored = self.store.ingest(out, FUSE.produces)
            with self.db.write() as db:
                job = db.get(Job, job_id)
                if job is None or job.state != "running" or job.lease_owner != self.owner:
                    log.info(
                        "the fuse job %s was cancelled or taken over while the live fusion finished; its Scan is not kept",
                        job_id,
                    )
                    discard_stored(db, self.store, stored)
                    return
                art, created = record_artifact(db, session_id=session_id, scan_id=scan_id, layer=job.layer, kind=FUSE.produces, stored=stored,
                                               inputs_key=job.inputs_key, meta=fuse_summary(meta, faces), job_id=job_id)  # fmt: skip
                succeed(db, job, art, reused=not created)
                job.message += f" (fused live; ready {time.monotonic() - t0:.1f} s after the turn)"
                if created and FUSE.announce:
                    events.publish(db, FUSE.announce, artifact_dict(art), session_id)
                follow = plan_session(db, self.s, session_id)
            for jid in follow:
                self.enqueue(jid)
        except Exception as e:
            if not isinstance(e, (LiveFusionError, ValueError, OSError)):
                log.exception("live fusion of scan %s", scan_id)
            else:
                log.warning("live fusion of scan %s failed (%s); a worker fuses the rotation instead", scan_id, e)
            live.close()
            with self.db.write() as db:
                job = db.get(Job, job_id)
                if job is None or job.state != "running" or job.lease_owner != self.owner:
                    return
                job.state, job.lease_owner, job.lease_expires_at, job.enqueued_at = "queued", None, None, utcnow()
                job.attempts = max(job.attempts - 1, 0)  # the live attempt does not count against the worker's
                job.message = f"live fusion failed ({e}); waiting for a worker"
                events.publish(db, "job.requeued", job_dict(job), session_id)
            self.enqueue(job_id)

    def _fail(self, job_id: int, reason: str, session_id: int | None, scan_id: int | None) -> None:
        try:
            with self.db.write() as db:
                j = db.get(Job, job_id)
                j.state, j.error, j.finished_at, j.lease_owner, j.message = "failed", reason, utcnow(), None, "failed"
                j.expected_end_at = None
                events.publish(db, "job.failed", job_dict(j), session_id)
                fail_scan(db, scan_id, reason)
                events.publish(db, "device.error", {"device": "booth", "message": reason}, session_id)
        except Exception:
            log.exception("recording the failure of job %s", job_id)

    def abort(self, actor: str) -> dict:
        """Stop the platter now (the controller's soft reset); the running capture fails with the reason."""
        cur = self._current
        if cur is None:
            raise CaptureRefused("nothing is running")
        self._abort = f"aborted by {actor}"
        tt = self._tt
        if tt is not None and tt.connected:
            tt.stop()
        return cur

    # --- live previews of the running capture ---------------------------------------------------

    def _latest_depth(self) -> tuple[str, Any] | None:
        """(name, (H, W) uint16 mm) of the newest complete depth frame of the running capture."""
        import cv2

        pv = self._preview
        if pv is None:
            return None
        try:
            names = sorted(pv["staging"].glob(".rotation.partial.*/depth/*.png"), key=lambda f: f.name)
        except OSError:
            return None
        for f in reversed(names[-3:]):  # the newest may still be being written
            try:
                depth = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            except cv2.error:
                depth = None
            if depth is not None and depth.dtype.name == "uint16" and depth.ndim == 2:
                return f.name, depth
        return None

    def preview_depth(self) -> bytes | None:
        """The newest depth frame of the running capture as an 8-bit PNG (near bright, none black), or None."""
        import cv2
        import numpy as np

        got = self._latest_depth()
        if got is None:
            return None
        _, depth = got
        valid = depth > 0
        img = np.zeros(depth.shape, np.uint8)
        if valid.any():
            lo, hi = np.percentile(depth[valid], [1, 99])
            img[valid] = np.clip(
                255 - (depth[valid].astype(np.float64) - lo) / max(hi - lo, 1.0) * 205, 50, 255
            ).astype(np.uint8)
        ok, buf = cv2.imencode(".png", img)
        return bytes(buf) if ok else None

    def preview_mesh(self) -> tuple[str, bytes] | None:
        """(tag, binary PLY): the running capture's growing partial surface in the subject's frame,
        or None.  With live fusion it is the surface fused so far (coarse); before its first
        preview, or without live fusion, a union of depth-frame surfaces: one kept every 30
        degrees of the turn, and the newest frame's."""
        import numpy as np
        import trimesh

        pv = self._preview
        live = None if pv is None else pv.get("live")
        fused = None if live is None else live.preview()
        if fused is not None and len(fused[2]):
            n, V, F = fused
            with self._preview_lock:
                cached = self._preview_mesh
                if cached is None or cached[0] != f"fused-{n}":
                    cached = (f"fused-{n}", bytes(trimesh.Trimesh(V, F, process=False).export(file_type="ply")))
                    self._preview_mesh = cached
                return cached
        got = self._latest_depth()
        if pv is None or got is None or pv.get("camera_to_turntable") is None:
            return None
        name, depth = got
        with self._preview_lock:
            cached = self._preview_mesh
            if cached is not None and cached[0] == name:
                return cached
            # The newest frame read was exposed at the turn's covered angle (station.capture.Coverage).
            angle = float((self._current or {}).get("angle_deg", 0.0))
            kept = pv.setdefault("pieces", [])
            if all(abs(((angle - a) + 180.0) % 360.0 - 180.0) >= 30.0 for a, _ in kept):
                piece = _frame_surface(depth, pv["intrinsics"], pv["camera_to_turntable"], angle, step=8)
                if piece is not None:
                    kept.append((angle, piece))
            current = _frame_surface(depth, pv["intrinsics"], pv["camera_to_turntable"], angle, step=4)
            parts = [p for _, p in kept] + ([current] if current is not None else [])
            if not parts:
                return None
            V, F, n = [], [], 0
            for v, f in parts:
                V.append(v)
                F.append(f + n)
                n += len(v)
            data = trimesh.Trimesh(np.concatenate(V), np.concatenate(F), process=False).export(file_type="ply")
            out = (f"{name}-{len(kept)}", bytes(data))
            self._preview_mesh = out
            return out

    # --- calibration --------------------------------------------------------------------------

    def start_calibration(self, actor: str) -> dict:
        """Run the axis calibration on the devices (the board stands on the platter); returns the job."""
        if not self.s.devices or self._closed:
            raise BoothUnavailable("this station process does not own the booth devices")
        if not self._busy.acquire(blocking=False):
            cur = self._current or {}
            raise BoothBusy(
                f"a {cur.get('kind', 'capture')} is running (job {cur.get('job_id')}); wait for it or abort it"
            )
        try:
            with self.db.write() as db:
                job = Job(kind="calibrate", session_id=None, layer=0, state="running", inputs={}, inputs_key=hashlib.sha256(f"calibrate:{time.time()}".encode()).hexdigest(),
                          params={}, attempts=1, max_attempts=1, lease_owner=self.owner, started_at=utcnow(), message="turning the board")  # fmt: skip
                db.add(job)
                db.flush()
                out = job_dict(job)
            self._current = {
                "kind": "calibrate",
                "job_id": out["id"],
                "started_at": utcnow().isoformat(),
                "fraction": 0.0,
            }
        except BaseException:
            self._current = None
            self._busy.release()
            raise
        self._abort = None
        t = threading.Thread(target=self._calibrate, args=(out["id"], actor), name="calibrate", daemon=True)
        t.start()
        self._threads.append(t)
        return out

    def _calibrate(self, job_id: int, actor: str) -> None:
        from drivers.camera.base import CameraError
        from drivers.turntable import TurntableError
        from pipeline.formats.calibration import calibration_document
        from station.calibrate import CalibrationError, calibrate_axis
        from station.rig import open_camera

        from station.service.estimate import Pace, end_at

        pace = Pace()
        try:
            tt, sim = self._turntable()
            spec = self.s.calibration_camera or ("virtual:board" if self.virtual else self.s.camera)
            with open_camera(spec, tt, sim, time_scale=self.s.time_scale, fps=self.s.fps) as cam:

                def say(fraction: float, line: str) -> None:
                    end = end_at(pace.update(fraction), utcnow())
                    cur = self._current
                    if cur is not None:
                        cur["fraction"] = fraction
                    with self.db.write() as db:
                        db.execute(
                            sa.update(Job)
                            .where(Job.id == job_id)
                            .values(progress=fraction, message=line, expected_end_at=end)
                        )

                cal = calibrate_axis(cam, tt, progress=say)
            doc = calibration_document(
                cal, utcnow().isoformat(timespec="seconds"), {"camera": spec, "turntable_port": self.s.turntable}
            )
            with self.db.write() as db:
                row = activate_calibration(db, doc, "run", actor)
                j = db.get(Job, job_id)
                j.state, j.progress, j.finished_at, j.lease_owner = "succeeded", 1.0, utcnow(), None
                j.expected_end_at = None
                j.message = f"calibration {row.id}: {cal.views} views, residual {cal.residual_mm:.2f} mm"
                j.params = {"calibration_id": row.id}
                events.publish(db, "job.succeeded", job_dict(j), None)
        except Exception as e:
            reason = self._abort or str(e)
            if not isinstance(e, (CalibrationError, CameraError, TurntableError, OSError, ValueError)):
                log.exception("calibration")
            if isinstance(e, TurntableError):
                with self._tt_lock:
                    self._drop_turntable()
            self._fail(job_id, reason, None, None)
        finally:
            self._current = None
            self._busy.release()

    def close(self, timeout: float = 6.0) -> None:
        """Stop what runs (the capture fails, a live fusion still finishing is abandoned: its job
        goes to a worker) and let go of the devices, within about ``timeout`` seconds."""
        self._closed = True
        if self._current is not None:
            try:
                self.abort("the daemon shutting down")
            except Exception:
                pass
        fin = self._finishing
        if fin is not None:
            fin["live"].abandon("the daemon is stopping")
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(timeout=max(0.1, deadline - time.monotonic()))
        with self._tt_lock:
            self._drop_turntable()


def capture_progress(p: dict) -> dict[str, Any]:
    """The capture's progress as the booth reports it everywhere, from one report of
    :func:`station.capture.capture_rotation` (``angle_deg`` is the turn the frames read cover,
    ``platter_deg`` where the platter is): {"phase", "angle_deg", "platter_deg", "degrees",
    "fraction", "frames", "message"}, angles rounded to 0.01 degree."""
    degrees = float(p.get("degrees", 360.0))
    covered, platter = float(p.get("angle_deg", 0.0)), float(p.get("platter_deg", p.get("angle_deg", 0.0)))
    frames, phase = int(p.get("frames", 0)), str(p.get("phase", "turning"))
    if phase == "starting":
        message = "starting the turntable"
    elif phase == "written":
        message = f"rotation written: {int(p.get('frames_kept', frames))} frames over {degrees:.0f} deg"
    elif phase == "turning":
        message = f"turning: {covered:.0f} of {degrees:.0f} deg covered, {frames} frames"
    else:  # the platter stopped; the camera still delivers the frames it took during the turn
        message = f"platter stopped at {platter:.0f} deg; reading its frames: {covered:.0f} of {degrees:.0f} deg covered, {frames} frames"
    return {
        "phase": phase,
        "angle_deg": round(covered, 2),
        "platter_deg": round(platter, 2),
        "degrees": degrees,
        "fraction": round(min(1.0, max(0.0, float(p.get("fraction", 0.0)))), 4),
        "frames": frames,
        "message": message,
    }


def _frame_surface(depth, K, camera_to_turntable, angle_deg: float, step: int):
    """(V, 3) vertices and (F, 3) faces of one depth frame's surface in the subject's frame (the
    platter turned back by ``angle_deg``), inside the capture cylinder; None if nothing is in it."""
    import numpy as np

    from pipeline.formats.rotation import platter_rotation

    T = np.asarray(camera_to_turntable, dtype=np.float64)
    z = depth[::step, ::step].astype(np.float64) / 1000.0
    v, u = np.mgrid[0 : depth.shape[0] : step, 0 : depth.shape[1] : step].astype(np.float64)
    pc = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=-1)
    # subject = R_y(theta)^T (T_tc p_camera), as the fusion's extrinsic E(theta) = T_tc^-1 R_y(theta) has it
    ps = (pc @ T[:3, :3].T + T[:3, 3]) @ platter_rotation(angle_deg)
    r = np.hypot(ps[..., 0], ps[..., 2])
    keep = (z > 0) & (r < 0.6) & (ps[..., 1] > 0.01) & (ps[..., 1] < 2.4)
    idx = -np.ones(z.shape, np.int64)
    idx[keep] = np.arange(int(keep.sum()))
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    zs = np.stack([z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]])
    cell = (
        (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0) & (zs.max(axis=0) - zs.min(axis=0) < 0.03)
    )  # no faces across depth edges
    faces = np.concatenate([np.stack([a[cell], c[cell], b[cell]], 1), np.stack([b[cell], c[cell], d[cell]], 1)])
    if not len(faces):
        return None
    return ps[keep], faces


def _camera_pose(cam, axis: dict | None):
    """(4, 4) T_turntable_camera for the live preview, as the fuse stage will read the Rotation:
    the camera's own pose where it knows it (the virtual camera), else the axis calibration's
    (:mod:`pipeline.formats.rotation` states the direction); None when neither is there."""
    from pipeline.formats.calibration import calibration_from_document

    ext = getattr(cam, "extrinsics", None)
    if ext is not None:
        return np.asarray(ext, dtype=np.float64)
    if axis is None:
        return None
    try:
        return calibration_from_document(axis).camera_to_turntable()
    except ValueError:
        log.warning("the active axis calibration is unusable; no live preview", exc_info=True)
        return None


def calibration_dict(c: Calibration) -> dict[str, Any]:
    return {
        "id": c.id,
        "created_at": c.created_at.isoformat(),
        "source": c.source,
        "residual_mm": c.residual_mm,
        "views": c.views,
        "active": c.active,
        "created_by": c.created_by,
        "doc": c.doc,
    }


def activate_calibration(db, doc: dict, source: str, actor: str) -> Calibration:
    """Validate a calibration document, store it and make it the active one."""
    from pipeline.formats.calibration import calibration_from_document

    cal = calibration_from_document(doc)  # ValueError says what is wrong
    db.execute(sa.update(Calibration).where(Calibration.active.is_(True)).values(active=False))
    row = Calibration(
        source=source, residual_mm=float(cal.residual_mm), views=int(cal.views), doc=doc, active=True, created_by=actor
    )
    db.add(row)
    db.flush()
    events.publish(db, "calibration.created", calibration_dict(row), None)
    return row
