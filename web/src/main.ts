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
import { button, clear, field, h } from "./ui";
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

  constructor(readonly station: StationChoice) {
    this.api = new Api({ base: apiBase(station), token: loadToken(localStorage, station) });
  }

  get signedIn(): boolean {
    return !!this.api.token;
  }

  signIn(token: string) {
    saveToken(localStorage, this.station, token);
    this.api.token = token;
    this.startEvents();
  }

  signOut() {
    saveToken(localStorage, this.station, null);
    this.api.token = null;
    this.stream?.close();
    this.stream = null;
    navigate("/login");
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
          void this.api.devices().catch((e) => e instanceof ApiError && e.status === 401 && this.signOut());
        }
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

export function navigate(path: string) {
  const target = `#${path}`;
  if (location.hash === target) void route();
  else location.hash = target;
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

async function route() {
  const mine = ++routing;
  const path = decodeURIComponent(location.hash.replace(/^#/, "")) || "/";
  const main = document.getElementById("main")!;
  cleanup?.();
  cleanup = null;
  app.shortcuts.clearPage();
  clear(main);
  (document.getElementById("signout-button") as HTMLButtonElement).hidden = !app.signedIn;
  if (path === "/login" || !app.signedIn) {
    renderNav(null);
    loginPage(main, path === "/login" ? null : path);
    return;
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
    } catch (e) {
      if (e instanceof ApiError && e.status === 401) return app.signOut();
      main.append(h("div", { class: "error-box", role: "alert" }, h("strong", {}, "This page could not load"), h("p", {}, String((e as Error).message ?? e))));
    }
    return;
  }
  renderNav(null);
  main.append(h("h1", {}, "Not found"), h("p", {}, "No page here. "), h("a", { href: "#/" }, "Go to the console"));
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
  const form = h("form", { class: "card login", "aria-labelledby": "login-title" },
    h("h1", { id: "login-title" }, "Sign in to the station"),
    app.station.sameOrigin ? null : h("p", { class: "hint", "data-testid": "station-origin" }, "Station: ", h("code", {}, app.station.origin)),
    field("API token", token),
    h("p", { id: "token-hint", class: "hint" }, "An operator, viewer or admin token: ask the station's admin, or run ", h("code", {}, "station token create --role operator"), " on the station."),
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
    navigate(then && then !== "/login" ? then : "/");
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
  window.addEventListener("hashchange", () => void route());
  window.addEventListener("unhandledrejection", (e) => {
    if ((e.reason as Error)?.name === "AbortError") e.preventDefault();
  });
  void app.loadCaps().then(() => {
    if (app.signedIn) app.startEvents();
    void route();
  });
}

boot();
