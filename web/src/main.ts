/**
 * The front end's shell: sign-in with an API token, the pages (hash routes), the one live event
 * stream the pages share, the keyboard shortcuts.
 *
 * Routes: `#/` console, `#/session/ID` console with a session open, `#/review/SESSION/LAYER`,
 * `#/plots/SESSION`, `#/animation/SESSION`, `#/calibration`, `#/browse/TAB`, `#/login`.
 *
 * The station is this page's origin (the station serves the built files); `?station=URL` points
 * the page at another one (it must allow this origin in its `cors_origins` setting), but only
 * once the operator confirms it, and tokens are kept per station (`./station.ts`): a crafted link
 * never hands a token to another host.
 */

import "./style.css";
import { Api, ApiError, type Capabilities, type EventStream, type StationEvent, type StreamState } from "./api";
import { Shortcuts, label } from "./shortcuts";
import { applyRole, button, clear, confirmDialog, errorBox, field, h, ROLE_TEXT, type Me } from "./ui";
import { consolePage } from "./pages/console";
import { reviewPage } from "./pages/review";
import { plotsPage } from "./pages/plots";
import { calibrationPage } from "./pages/calibration";
import { browsePage } from "./pages/browse";
import { animationPage } from "./pages/animation";
import { apiBase, chooseStation, loadToken, saveToken, type StationChoice } from "./station";

export type Cleanup = () => void;
export type PageFn = (app: App, root: HTMLElement, params: string[]) => Cleanup | void | Promise<Cleanup | void>;

/** What every page gets. */
export class App {
  api: Api;
  readonly shortcuts = new Shortcuts();
  caps: Capabilities | null = null;
  private listeners = new Set<(e: StationEvent) => void>();
  private stream: EventStream | null = null;
  streamState: StreamState = "closed";
  /** For the tests and for people curious in the console: counters of what arrived. */
  readonly stats = { events: 0, progressEvents: 0, lastProgress: null as null | Record<string, unknown>, byType: {} as Record<string, number> };
  /** Hooks the pages register (the 3D views' frame-rate bench, ...), exposed as `window.layerscan`. */
  readonly hooks: Record<string, (...a: any[]) => unknown> = {};
  /** Whose token this is (`GET /me`): the pages show and enable only what the role may do. */
  me: Me | null = null;
  /** Why the login page is shown (a refused or expired token), and the page to go back to. */
  loginReason: string | null = null;
  loginNext: string | null = null;
  /** The station's answers: null while it answers, else when the first unanswered request went out. */
  unreachableSince: Date | null = null;
  lastAnswer: Date | null = null;
  /** The page's "leaving loses work" check: a message to ask with, or null to leave freely. */
  leaveGuard: (() => string | null) | null = null;

  constructor(readonly station: StationChoice) {
    this.api = new Api({ base: apiBase(station), token: loadToken(localStorage, station), onReach: (ok) => this.reached(ok) });
  }

  /** May this token do `permission` (read, review, operate, webhooks, admin)?  Unknown (no answer yet): yes, the station refuses. */
  can(permission: string): boolean {
    return !this.me || this.me.permissions.includes(permission);
  }

  async loadMe(): Promise<Me | null> {
    this.me = await this.api.me();
    renderWho();
    return this.me;
  }

  /** Every request's outcome: an answer (any status) or none (status 0). */
  private reached(ok: boolean) {
    if (ok) {
      this.lastAnswer = new Date();
      if (this.unreachableSince) {
        this.unreachableSince = null;
        renderOutage();
        // Back: pages that could not load try again by themselves.
        if (document.querySelector("#main [data-testid=load-failed]")) void route();
      }
    } else if (!this.unreachableSince) {
      this.unreachableSince = new Date();
      renderOutage();
    }
  }

  get signedIn(): boolean {
    return !!this.api.token;
  }

  signIn(token: string) {
    saveToken(localStorage, this.station, token);
    this.api.token = token;
    this.startEvents();
  }

  /** Forget the token and show the login page; `reason` says why there (a refused token), and
   * the page asked for is opened again after signing in. */
  signOut(reason: string | null = null) {
    saveToken(localStorage, this.station, null);
    this.api.token = null;
    this.me = null;
    this.stream?.close();
    this.stream = null;
    this.loginReason = reason;
    // Signed out twice over (the event stream and the page both meet the refused token): the page asked for stays.
    const here = currentPath();
    if (here !== "/login") this.loginNext = reason ? here : null;
    renderWho();
    navigate("/login", true);
  }

  /** Live events for as long as the page wants them; returns the unsubscribe function. */
  on(fn: (e: StationEvent) => void): Cleanup {
    this.listeners.add(fn);
    return () => this.listeners.delete(fn);
  }

  startEvents() {
    this.stream?.close();
    this.stream = this.api.events((e) => {
      this.stats.events++;
      this.stats.byType[e.type] = (this.stats.byType[e.type] ?? 0) + 1;
      if (e.type === "capture.progress") {
        this.stats.progressEvents++;
        this.stats.lastProgress = e.data;
      }
      for (const l of this.listeners) l(e);
    }, {
      onState: (s) => {
        this.streamState = s;
        const el = document.getElementById("station-state");
        if (el) {
          el.textContent = { connecting: "connecting…", live: "● live", reconnecting: "reconnecting…", closed: "offline" }[s];
          el.dataset.state = s;
        }
        if (s === "closed" && this.api.token) {
          // 401 on the stream: the token went bad.
          void this.api.devices().catch((e) => e instanceof ApiError && e.status === 401 && this.signOut(refusedText(e)));
        }
        if (s === "reconnecting") void this.api.health().catch(() => undefined); // notices an outage on pages that poll nothing
      },
    });
  }

  async loadCaps(): Promise<Capabilities | null> {
    try {
      this.caps = await this.api.capabilities();
    } catch {
      this.caps = null;
    }
    return this.caps;
  }
}

/** Go to `path` (a hash route); unsaved work on the page is asked about first unless `force`. */
export function navigate(path: string, force = false) {
  const target = `#${path}`;
  if (location.hash === target) void route();
  else {
    skipGuard = force;
    location.hash = target;
  }
}

function currentPath(): string {
  return decodeURIComponent(location.hash.replace(/^#/, "")) || "/";
}

/** The login page's text for a token the station refused. */
function refusedText(e: ApiError): string {
  return `The station refused the saved token (${e.detail}): it may have expired or been revoked. Sign in with a valid token.`;
}

const PAGES: { pattern: RegExp; page: PageFn; nav: string }[] = [
  { pattern: /^\/?$/, page: consolePage, nav: "console" },
  { pattern: /^\/session\/(\d+)$/, page: consolePage, nav: "console" },
  { pattern: /^\/review(?:\/(\d+)(?:\/(\d+))?)?$/, page: reviewPage, nav: "review" },
  { pattern: /^\/plots(?:\/(\d+))?$/, page: plotsPage, nav: "plots" },
  { pattern: /^\/animation(?:\/(\d+))?$/, page: animationPage, nav: "animation" },
  { pattern: /^\/calibration$/, page: calibrationPage, nav: "calibration" },
  { pattern: /^\/browse(?:\/(\w+))?$/, page: browsePage, nav: "browse" },
];

const NAV = [
  { id: "console", text: "Console", href: "/", keys: "Alt+1" },
  { id: "review", text: "Review", href: "/review", keys: "Alt+2" },
  { id: "plots", text: "Plots", href: "/plots", keys: "Alt+3" },
  { id: "calibration", text: "Calibration", href: "/calibration", keys: "Alt+4" },
  { id: "browse", text: "Sessions & audit", href: "/browse", keys: "Alt+5" },
  { id: "animation", text: "Animation", href: "/animation", keys: "Alt+6" },
];

let app: App;
let cleanup: Cleanup | null = null;
let routing = 0;
/** The route shown now (to go back to when the user stays on a page with unsaved work). */
let shownHash = "";
let skipGuard = false;

/** On a hash change: ask first when the page would lose work, else show the new route. */
async function onHashChange() {
  const msg = !skipGuard && app.leaveGuard ? app.leaveGuard() : null;
  skipGuard = false;
  if (msg && location.hash !== shownHash) {
    const target = location.hash;
    // Back on the page while asking, so that nothing else moves under the dialog.
    history.replaceState(null, "", shownHash || "#/");
    const leave = await confirmDialog("Leave without submitting?", msg, { confirm: "Leave and discard", danger: true });
    if (!leave) return;
    skipGuard = true;
    location.hash = target;
    return;
  }
  void route();
}

async function route() {
  const mine = ++routing;
  const path = currentPath();
  const main = document.getElementById("main")!;
  cleanup?.();
  cleanup = null;
  app.leaveGuard = null;
  shownHash = location.hash;
  app.shortcuts.clearPage();
  clear(main);
  (document.getElementById("signout-button") as HTMLButtonElement).hidden = !app.signedIn;
  if (path === "/login" || !app.signedIn) {
    renderNav(null);
    loginPage(main, path === "/login" ? app.loginNext : path);
    return;
  }
  if (!app.me) {
    try {
      await app.loadMe();
    } catch (e) {
      if (e instanceof ApiError && e.status === 401) return app.signOut(refusedText(e));
      // Unreachable: the page says so below; the role is asked again once it answers.
    }
    if (mine !== routing) return;
  }
  for (const p of PAGES) {
    const m = path.match(p.pattern);
    if (!m) continue;
    renderNav(p.nav);
    main.dataset.page = p.nav;
    try {
      const c = await p.page(app, main, m.slice(1).filter((x) => x !== undefined));
      if (mine !== routing) c?.();
      else cleanup = c ?? null;
      applyRole(main, app.me);
    } catch (e) {
      if (e instanceof ApiError && e.status === 401) return app.signOut(refusedText(e));
      loadFailed(main, e);
    }
    return;
  }
  renderNav(null);
  main.append(h("h1", {}, "Not found"), h("p", {}, "No page here. "), h("a", { href: "#/" }, "Go to the console"));
}

/** A page that could not load: why, what to do, and (station unreachable) a retry that really
 * happens: every few seconds until the station answers, then the page loads by itself. */
function loadFailed(main: HTMLElement, e: unknown) {
  const box = h("div", { "data-testid": "load-failed" }, h("h1", {}, "This page could not load"), errorBox(e));
  main.append(box);
  if (!(e instanceof ApiError && e.status === 0)) return;
  const mine = routing;
  const status = h("p", { role: "status", class: "muted", "data-testid": "retry-status" });
  box.append(status, h("div", { class: "row" }, button("Retry now", () => void route(), { testid: "load-retry" })));
  let delay = 1500;
  const tick = async () => {
    if (mine !== routing) return;
    status.textContent = `Trying again every ${Math.round(delay / 1000)} s; last try ${new Date().toLocaleTimeString()}.`;
    try {
      await app.api.health();
    } catch {
      /* still away */
    }
    // An answer re-routes (App.reached); no answer: again, a little later.
    if (mine === routing && app.unreachableSince) {
      delay = Math.min(delay * 1.5, 5000);
      window.setTimeout(() => void tick(), delay);
    }
  };
  window.setTimeout(() => void tick(), delay);
}

/** The banner while the station does not answer, and the Devices panel's dots greyed: the states
 * shown are as of the last answer, not now. */
let outageTimer = 0;
function renderOutage() {
  const since = app.unreachableSince;
  document.body.dataset.station = since ? "unreachable" : "answering";
  let banner = document.getElementById("outage");
  window.clearInterval(outageTimer);
  if (!since) {
    banner?.remove();
    document.querySelectorAll("[data-testid=devices] .outage-note").forEach((n) => n.remove());
    return;
  }
  if (!banner) {
    banner = h("div", { id: "outage", class: "outage", role: "alert", "data-testid": "outage" });
    document.getElementById("main")!.before(banner);
  }
  const paint = () => {
    const last = app.lastAnswer ? app.lastAnswer.toLocaleTimeString() : "this page was opened";
    const secs = Math.round((Date.now() - since.getTime()) / 1000);
    banner!.textContent = `The station does not answer (no answer since ${last}, ${secs} s). What is shown is as of then. Check that the station runs ("station serve" on the booth PC, which is on and on the network); this page keeps asking and picks up by itself when it answers.`;
    for (const panel of document.querySelectorAll<HTMLElement>("[data-testid=devices]")) {
      let note = panel.querySelector<HTMLElement>(".outage-note");
      if (!note) {
        note = h("p", { class: "outage-note", "data-testid": "devices-unknown" });
        panel.prepend(note);
      }
      note.textContent = `Unknown: no answer from the station since ${last}.`;
    }
  };
  paint();
  outageTimer = window.setInterval(paint, 1000);
}

/** Who is signed in, in the top bar. */
function renderWho() {
  let el = document.getElementById("whoami");
  if (!el) {
    el = h("span", { id: "whoami", class: "whoami", "data-testid": "whoami" });
    document.getElementById("signout-button")!.before(el);
  }
  el.textContent = app.me ? `${app.me.name} · ${app.me.role}` : "";
  el.title = app.me ? `Signed in as ${app.me.name}, role ${app.me.role}: ${ROLE_TEXT[app.me.role] ?? ""}` : "";
  el.hidden = !app.me;
  document.body.dataset.role = app.me?.role ?? "";
}

function renderNav(active: string | null) {
  const nav = document.getElementById("nav")!;
  clear(nav);
  if (!app.signedIn) return;
  const ul = h("ul", {});
  for (const n of NAV) {
    const a = h("a", { href: `#${n.href}`, "aria-keyshortcuts": n.keys, "aria-current": n.id === active ? "page" : null }, n.text, " ", h("kbd", { "aria-hidden": "true" }, label(n.keys)));
    ul.append(h("li", {}, a));
  }
  nav.append(ul);
}

function loginPage(main: HTMLElement, then: string | null) {
  main.dataset.page = "login";
  const token = h("input", { type: "password", id: "token", name: "token", autocomplete: "current-password", required: true, placeholder: "lsk_…", "aria-describedby": "token-hint", spellcheck: "false" });
  const status = h("p", { role: "status", class: "muted" });
  const err = h("div", { "aria-live": "assertive" });
  if (app.loginReason) err.append(h("p", { class: "error-box", role: "alert", "data-testid": "login-reason" }, app.loginReason));
  if (then && then !== "/" && then !== "/login") err.append(h("p", { class: "hint", "data-testid": "login-next" }, "After signing in: ", h("code", {}, `#${then}`), "."));
  const form = h("form", { class: "card login", "aria-labelledby": "login-title" },
    h("h1", { id: "login-title" }, "Sign in to the station"),
    app.station.sameOrigin ? null : h("p", { class: "hint", "data-testid": "station-origin" }, "Station: ", h("code", {}, app.station.origin)),
    field("API token", token),
    h("p", { id: "token-hint", class: "hint", "data-testid": "roles-hint" }, "A token of one of the station's roles: ",
      ...roles().flatMap((r, i) => [i ? "; " : "", h("strong", {}, r), ROLE_TEXT[r] ? ` (${ROLE_TEXT[r]})` : ""]),
      ". Ask the station's admin for one, or run ", h("code", {}, `station token create --role ${roles().includes("operator") ? "operator" : roles()[0]}`), " on the station."),
    h("div", { class: "row" }, button("Sign in", () => undefined, { type: "submit", cls: "primary", testid: "sign-in" })),
    status, err,
  );
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    clear(err);
    const t = token.value.trim();
    if (!/^lsk_[A-Za-z0-9]{8}_[A-Za-z0-9]{32}$/.test(t)) {
      err.append(h("p", { class: "error-box", role: "alert" }, "A token reads lsk_ then 8 letters or digits, _ and 32 letters or digits."));
      return;
    }
    status.textContent = "checking the token…";
    const probe = new Api({ base: app.api.base, token: t });
    try {
      await probe.devices();
    } catch (ex) {
      status.textContent = "";
      const msg = ex instanceof ApiError && ex.status === 401 ? `The station refused this token: ${ex.detail}.` : `Could not sign in: ${(ex as Error).message}`;
      err.append(h("p", { class: "error-box", role: "alert" }, msg));
      return;
    }
    app.signIn(t);
    app.loginReason = app.loginNext = null;
    try {
      await app.loadMe();
    } catch {
      /* asked again by the next page */
    }
    navigate(then && then !== "/login" ? then : "/", true);
  });
  main.append(form);
  void app.api.health().then(
    (hl) => status.append(`Station ${hl.status}${hl.devices ? ", with devices" : ""}.`),
    () => status.append("The station does not answer yet."),
  );
  token.focus();
}

function helpDialog() {
  const dlg = document.getElementById("help") as HTMLDialogElement;
  const body = dlg.querySelector("tbody")!;
  clear(body);
  for (const s of app.shortcuts.list()) body.append(h("tr", {}, h("td", {}, h("kbd", {}, label(s.keys))), h("td", {}, s.description), h("td", {}, s.scope)));
  dlg.showModal();
}

/** The station's roles, from its OpenAPI document (the `role` of `GET /me`), else the ones this page knows. */
function roles(): string[] {
  return app.caps?.roles.length ? app.caps.roles : Object.keys(ROLE_TEXT);
}

function boot() {
  const params = new URLSearchParams(location.search);
  const choice = chooseStation(params.get("station"), location.origin, localStorage, (origin) =>
    window.confirm(`This link points the console at another station, ${origin}.\n\nUse it? Its own token will be asked for; tokens entered for other stations are never sent to it.`),
  );
  if (choice.refused) console.warn(choice.refused);
  app = new App(choice);
  (window as any).layerscan = { app, hooks: app.hooks, stats: app.stats };
  document.getElementById("help-button")!.addEventListener("click", helpDialog);
  document.getElementById("help-close")!.addEventListener("click", () => (document.getElementById("help") as HTMLDialogElement).close());
  document.getElementById("signout-button")!.addEventListener("click", () => app.signOut());
  app.shortcuts.addGlobal({ keys: "?", description: "Show the keyboard shortcuts", run: helpDialog });
  for (const n of NAV) app.shortcuts.addGlobal({ keys: n.keys, description: `Go to ${n.text}`, run: () => navigate(n.href) });
  window.addEventListener("hashchange", () => void onHashChange());
  window.addEventListener("beforeunload", (e) => {
    if (app.leaveGuard?.()) e.preventDefault();
  });
  window.addEventListener("unhandledrejection", (e) => {
    if ((e.reason as Error)?.name === "AbortError") e.preventDefault();
  });
  void app.loadCaps().then(() => {
    if (app.signedIn) app.startEvents();
    void route();
  });
}

boot();
