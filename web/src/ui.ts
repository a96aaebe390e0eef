/** Small DOM helpers shared by the pages: element building, notices, dialogs, formatting. */

import { ApiError } from "./api";
import { adviceFor, type Advice } from "./advice";
import { label } from "./shortcuts";

type Child = Node | string | number | null | undefined | false;
type Attrs = Record<string, string | number | boolean | null | undefined | ((e: any) => void)>;

/** `h("button", {class: "primary", onclick: ...}, "Scan")`. Attributes named on* become listeners. */
export function h<K extends keyof HTMLElementTagNameMap>(tag: K, attrs: Attrs = {}, ...children: (Child | Child[])[]): HTMLElementTagNameMap[K] {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v as EventListener);
    else if (k === "text") el.textContent = String(v);
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, String(v));
  }
  append(el, ...children);
  return el;
}

export function append(el: Node, ...children: (Child | Child[])[]): void {
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.appendChild(typeof c === "string" || typeof c === "number" ? document.createTextNode(String(c)) : c);
  }
}

export function svg(tag: string, attrs: Record<string, string | number> = {}, ...children: SVGElement[]): SVGElement {
  const el = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  for (const c of children) el.appendChild(c);
  return el;
}

/** A button with its shortcut shown (`aria-keyshortcuts` and a <kbd> hint). */
export function button(text: string, onclick: (e: MouseEvent) => void, opts: { keys?: string; cls?: string; title?: string; testid?: string; disabled?: boolean; type?: string } = {}): HTMLButtonElement {
  const b = h("button", {
    type: opts.type ?? "button",
    class: opts.cls,
    title: opts.title,
    "data-testid": opts.testid,
    "aria-keyshortcuts": opts.keys,
    disabled: opts.disabled,
    onclick,
  }, text);
  if (opts.keys) b.append(" ", h("kbd", { "aria-hidden": "true" }, label(opts.keys)));
  return b;
}

/** A labelled field: `<label>Text <input ...></label>`. */
export function field(text: string, control: HTMLElement, hint?: string): HTMLLabelElement {
  return h("label", { class: "field" }, h("span", { class: "field-label" }, text), control, hint ? h("small", { class: "hint" }, hint) : null);
}

export function clear(el: Element): void {
  while (el.firstChild) el.removeChild(el.firstChild);
}

export function fmtTime(iso: string | null | undefined): string {
  if (!iso) return "";
  const d = new Date(iso.endsWith("Z") || /[+-]\d\d:\d\d$/.test(iso) ? iso : `${iso}Z`);
  if (Number.isNaN(d.getTime())) return iso;
  return d.toLocaleString(undefined, { year: "numeric", month: "2-digit", day: "2-digit", hour: "2-digit", minute: "2-digit", second: "2-digit" });
}

export function fmtAge(iso: string | null | undefined): string {
  if (!iso) return "";
  const d = new Date(iso.endsWith("Z") || /[+-]\d\d:\d\d$/.test(iso) ? iso : `${iso}Z`);
  const s = (Date.now() - d.getTime()) / 1000;
  if (!Number.isFinite(s)) return "";
  if (s < 90) return `${Math.max(0, Math.round(s))} s ago`;
  if (s < 5400) return `${Math.round(s / 60)} min ago`;
  if (s < 172800) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} days ago`;
}

export function fmtBytes(n: number): string {
  if (n < 1024) return `${n} B`;
  if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KiB`;
  if (n < 1024 ** 3) return `${(n / 1024 ** 2).toFixed(1)} MiB`;
  return `${(n / 1024 ** 3).toFixed(2)} GiB`;
}

/** An error box: what went wrong, and what to do next (with an action button when there is one). */
export function errorBox(err: unknown, opts: { context?: "job" | "capture" | "request"; actions?: Partial<Record<NonNullable<Advice["action"]>, () => void>>; onDismiss?: () => void } = {}): HTMLElement {
  const status = err instanceof ApiError ? err.status : undefined;
  const message = err instanceof ApiError ? err.detail : err instanceof Error ? err.message : String(err);
  const a = status === 0
    ? { title: "Station unreachable", next: "Check that the station runs (\"station serve\" on the booth PC, which is on, its network cable in) and that this page points at it. The banner at the top says when it answers again; then do this again.", action: "none" as const }
    : adviceFor(message, status, opts.context);
  const act = a.action && opts.actions?.[a.action];
  const names: Record<string, string> = { "retry-job": "Retry the job", rescan: "Scan the layer again", "sign-in": "Sign in", abort: "Abort", calibrate: "Open calibration" };
  const box = h("div", { class: "error-box", role: "alert", "data-testid": "error" },
    h("strong", {}, a.title),
    h("p", { class: "error-message" }, message),
    h("p", { class: "error-next" }, h("span", { class: "next-label" }, "What to do: "), a.next),
  );
  const row = h("div", { class: "row" });
  if (act) row.append(button(names[a.action!] ?? a.action!, () => act(), { cls: "primary" }));
  if (opts.onDismiss) row.append(button("Dismiss", () => { box.remove(); opts.onDismiss?.(); }));
  if (row.childNodes.length) box.append(row);
  return box;
}

export function notice(text: string, cls = "notice"): HTMLElement {
  return h("p", { class: cls, role: "status" }, text);
}

/** A notice that names the routes a part of the page needs and the station does not offer. */
export function missingNotice(what: string, routes: string[]): HTMLElement {
  return h("div", { class: "notice missing", role: "note", "data-testid": "missing-routes" },
    h("strong", {}, `${what}: not offered by this station yet.`),
    h("p", {}, "It needs ", ...routes.flatMap((r, i) => [i ? ", " : "", h("code", {}, `${r.split(" ")[0]} /api/v1${r.split(" ")[1]}`)]), "."),
  );
}

/** A modal confirmation; resolves true when confirmed.  `typeToConfirm`: the text to type first. */
export function confirmDialog(title: string, body: string, opts: { confirm?: string; typeToConfirm?: string; danger?: boolean } = {}): Promise<boolean> {
  return new Promise((resolve) => {
    const input = opts.typeToConfirm ? h("input", { type: "text", autocomplete: "off", "aria-describedby": "confirm-body", "data-testid": "confirm-input" }) : null;
    const ok = button(opts.confirm ?? "Confirm", () => finish(true), { cls: opts.danger ? "danger" : "primary", testid: "confirm-ok" });
    const cancel = button("Cancel", () => finish(false), { testid: "confirm-cancel" });
    if (input) {
      ok.disabled = true;
      input.addEventListener("input", () => (ok.disabled = input.value.trim() !== opts.typeToConfirm));
    }
    const dlg = h("dialog", { "aria-labelledby": "confirm-title", class: "confirm" },
      h("h2", { id: "confirm-title" }, title),
      h("p", { id: "confirm-body" }, body),
      input ? field(`Type “${opts.typeToConfirm}” to confirm`, input) : null,
      h("div", { class: "row end" }, cancel, ok),
    );
    const finish = (v: boolean) => {
      dlg.close();
      dlg.remove();
      resolve(v);
    };
    dlg.addEventListener("cancel", (e) => {
      e.preventDefault();
      finish(false);
    });
    document.body.append(dlg);
    dlg.showModal();
    (input ?? cancel).focus();
  });
}

/** A transient message in the live region at the top. */
export function toast(text: string, kind: "info" | "ok" | "error" = "info"): void {
  const region = document.getElementById("toasts");
  if (!region) return;
  const t = h("div", { class: `toast ${kind}` }, text);
  region.append(t);
  setTimeout(() => t.remove(), 5000);
}

// --- roles ------------------------------------------------------------------------------------------

/** Whose token this is (`GET /me`). */
export interface Me {
  token_id: number;
  name: string;
  role: string;
  permissions: string[];
}

/** What each role may do (station/service/auth.py), for the login hint and the top bar. */
export const ROLE_TEXT: Record<string, string> = {
  asset: "reads sessions and results, for asset systems",
  reviewer: "reads, and reviews garment segmentation",
  operator: "runs the booth: sessions, scans, calibration, jobs, and reviews",
  admin: "everything, with tokens and the audit log",
};

/** The controls that need more than reading, by the permission (`GET /me`'s permissions) they need. */
export const NEEDS: { selector: string; permission: string; text?: RegExp }[] = [
  // The console's session controls without a test id: matched by their text.
  { selector: "[data-testid=session] button", text: /^(Close session|Reopen session|Add to plan|Remove from plan|Reprocess)$/, permission: "operate" },
  { selector: "[data-testid=create-session], [data-testid=scan-next], [data-testid^=rescan-], [data-testid=abort], [data-testid=run-calibration]", permission: "operate" },
  { selector: "[data-testid^=delete-], [data-testid^=retry-], [data-testid=jobs] button, [data-testid=animate], [data-testid=upload-clip]", permission: "operate" },
  { selector: "[data-testid^=tool-], [data-testid=submit], [data-testid=approve], [data-testid=reopen]", permission: "review" },
];

const LOCK_NOTE = "role-lock-note";
let roleObserver: MutationObserver | null = null;

/**
 * Disable, in `root` and whatever later appears there, each control the signed-in role may not
 * use, saying why (a title and one note per page): the role is known before the click, not from
 * the 403 after it.  The pages keep enabling their controls as their state changes; this keeps
 * the role's limit on top.
 */
export function applyRole(root: HTMLElement, me: Me | null): void {
  roleObserver?.disconnect();
  roleObserver = null;
  if (!me) return;
  const denied = NEEDS.filter((n) => !me.permissions.includes(n.permission));
  if (!denied.length) return;
  const needs = (p: string) => (p === "operate" ? "an operator or admin token" : p === "review" ? "a reviewer, operator or admin token" : `a token allowed to ${p}`);
  const why = (p: string) => `Your token's role (${me.role}) may not do this: it needs ${needs(p)}.`;
  const apply = () => {
    let locked = 0;
    for (const n of denied) {
      for (const el of root.querySelectorAll<HTMLButtonElement | HTMLInputElement>(n.selector)) {
        if (n.text && !n.text.test((el.textContent ?? "").trim())) continue;
        locked++;
        if (!el.disabled) el.disabled = true;
        if (el.dataset.roleLocked !== n.permission) {
          el.dataset.roleLocked = n.permission;
          el.title = why(n.permission);
        }
      }
    }
    if (locked && !root.querySelector(`.${LOCK_NOTE}`)) {
      const p = denied.map((n) => n.permission).includes("operate") ? "operate" : "review";
      root.prepend(h("p", { class: `notice ${LOCK_NOTE}`, role: "note", "data-testid": "role-note" },
        `Signed in as ${me.name} (${me.role}): the controls that need ${needs(p)} are disabled; ask the station's admin for one if you need them.`));
    }
  };
  apply();
  roleObserver = new MutationObserver(apply);
  roleObserver.observe(root, { subtree: true, childList: true, attributes: true, attributeFilter: ["disabled"] });
}
