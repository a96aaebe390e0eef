/**
 * Which station this page talks to, and where its token is kept.
 *
 * The station is this page's own origin unless `?station=URL` names another one.  A token is
 * never sent to an origin the operator did not choose: a station of another origin is used only
 * once the operator has confirmed it (it is then on the allowlist kept in this browser,
 * `layerscan.stations`), and each token is stored under the origin it was entered for
 * (`layerscan.token@ORIGIN`), so a token typed in for one station is never sent to another.  A
 * crafted link with `?station=https://elsewhere` therefore only asks; declined, the page stays
 * on its own station.
 */

export const KEY_ALLOWED = "layerscan.stations";
export const KEY_CURRENT = "layerscan.station";
/** The token key of the page's own origin before tokens were kept per origin. */
export const KEY_LEGACY_TOKEN = "layerscan.token";

export interface KeyValueStore {
  getItem(key: string): string | null;
  setItem(key: string, value: string): void;
  removeItem(key: string): void;
}

/** The origin (`scheme://host[:port]`) of an http(s) URL, or null for anything else. */
export function originOf(url: string, base?: string): string | null {
  let u: URL;
  try {
    u = base ? new URL(url, base) : new URL(url);
  } catch {
    return null;
  }
  if (u.protocol !== "http:" && u.protocol !== "https:") return null;
  if (u.username || u.password) return null; // credentials in a station URL: refused, not sent along
  return u.origin;
}

export function allowedStations(store: KeyValueStore): string[] {
  try {
    const v = JSON.parse(store.getItem(KEY_ALLOWED) ?? "[]");
    return Array.isArray(v) ? v.filter((x): x is string => typeof x === "string" && originOf(x) === x) : [];
  } catch {
    return [];
  }
}

export function allowStation(store: KeyValueStore, origin: string): void {
  const list = allowedStations(store);
  if (!list.includes(origin)) store.setItem(KEY_ALLOWED, JSON.stringify([...list, origin]));
}

export function forgetStation(store: KeyValueStore, origin: string): void {
  store.setItem(KEY_ALLOWED, JSON.stringify(allowedStations(store).filter((o) => o !== origin)));
  store.removeItem(tokenKey(origin));
  if (store.getItem(KEY_CURRENT) === origin) store.removeItem(KEY_CURRENT);
}

export interface StationChoice {
  /** The station's origin (the page's own when it is the page's). */
  origin: string;
  /** True when it is the page's own origin (the API is then `/api/v1`). */
  sameOrigin: boolean;
  /** Why a requested station was not used (null when it was, or none was requested). */
  refused: string | null;
}

/**
 * The station to use: `requested` (the `?station=` value, or null) if it is the page's origin or
 * an allowed one, or once `confirm` says yes (it is then allowed from now on); else the last
 * station chosen, if still allowed; else the page's own.
 */
export function chooseStation(requested: string | null, pageOrigin: string, store: KeyValueStore, confirm: (origin: string) => boolean): StationChoice {
  const own = (refused: string | null = null): StationChoice => ({ origin: pageOrigin, sameOrigin: true, refused });
  if (requested !== null && requested !== "") {
    const origin = originOf(requested, pageOrigin);
    if (origin === null) return own(`not an http(s) station URL without credentials: ${requested.slice(0, 200)}`);
    if (origin === pageOrigin) {
      store.removeItem(KEY_CURRENT);
      return own();
    }
    if (!allowedStations(store).includes(origin)) {
      if (!confirm(origin)) return own(`the station ${origin} was not confirmed; using this page's own station`);
      allowStation(store, origin);
    }
    store.setItem(KEY_CURRENT, origin);
    return { origin, sameOrigin: false, refused: null };
  }
  const last = store.getItem(KEY_CURRENT);
  if (last && last !== pageOrigin && allowedStations(store).includes(last)) return { origin: last, sameOrigin: false, refused: null };
  return own();
}

/** Where the token for the station at `origin` is kept. */
export function tokenKey(origin: string): string {
  return `layerscan.token@${origin}`;
}

/** The token entered for this station (the old unscoped key counts for the page's own origin only). */
export function loadToken(store: KeyValueStore, choice: StationChoice): string | null {
  const t = store.getItem(tokenKey(choice.origin));
  if (t) return t;
  if (choice.sameOrigin) {
    const legacy = store.getItem(KEY_LEGACY_TOKEN);
    if (legacy) {
      store.setItem(tokenKey(choice.origin), legacy);
      store.removeItem(KEY_LEGACY_TOKEN);
      return legacy;
    }
  }
  return null;
}

export function saveToken(store: KeyValueStore, choice: StationChoice, token: string | null): void {
  if (token) store.setItem(tokenKey(choice.origin), token);
  else store.removeItem(tokenKey(choice.origin));
  if (choice.sameOrigin) store.removeItem(KEY_LEGACY_TOKEN);
}

/** The API's base URL for the choice. */
export function apiBase(choice: StationChoice): string {
  return choice.sameOrigin ? "/api/v1" : `${choice.origin}/api/v1`;
}
