import { describe, expect, it } from "vitest";
import { allowedStations, apiBase, chooseStation, forgetStation, loadToken, originOf, saveToken, tokenKey, KEY_LEGACY_TOKEN } from "../src/station";

class MemStore {
  m = new Map<string, string>();
  getItem(k: string) {
    return this.m.has(k) ? this.m.get(k)! : null;
  }
  setItem(k: string, v: string) {
    this.m.set(k, v);
  }
  removeItem(k: string) {
    this.m.delete(k);
  }
}

const PAGE = "http://booth.local:8470";
const TOKEN = "lsk_AAAAAAAA_" + "b".repeat(32);

describe("the station a page talks to (?station=URL)", () => {
  it("a crafted link to another origin is not used unless the operator confirms it, and never gets the page's token", () => {
    const store = new MemStore();
    saveToken(store, chooseStation(null, PAGE, store, () => true), TOKEN); // signed in on the booth's own station
    const asked: string[] = [];
    const c = chooseStation("https://evil.example/x?y", PAGE, store, (o) => (asked.push(o), false));
    expect(asked).toEqual(["https://evil.example"]);
    expect(c).toEqual({ origin: PAGE, sameOrigin: true, refused: expect.stringMatching(/not confirmed/) });
    expect(apiBase(c)).toBe("/api/v1");
    expect(loadToken(store, c)).toBe(TOKEN);
    expect(allowedStations(store)).toEqual([]);
    // On the next load without the parameter: still the page's own station.
    expect(chooseStation(null, PAGE, store, () => true).origin).toBe(PAGE);
  });

  it("a confirmed station is remembered, and its token is its own (the page's token is not sent to it)", () => {
    const store = new MemStore();
    saveToken(store, chooseStation(null, PAGE, store, () => true), TOKEN);
    const c = chooseStation("http://10.0.0.9:8470/", PAGE, store, () => true);
    expect(c).toEqual({ origin: "http://10.0.0.9:8470", sameOrigin: false, refused: null });
    expect(apiBase(c)).toBe("http://10.0.0.9:8470/api/v1");
    expect(loadToken(store, c)).toBeNull();
    saveToken(store, c, "lsk_BBBBBBBB_" + "c".repeat(32));
    let asked = 0;
    const again = chooseStation(null, PAGE, store, () => (asked++, true));
    expect(again.origin).toBe("http://10.0.0.9:8470");
    expect(asked).toBe(0);
    expect(loadToken(store, again)).toBe("lsk_BBBBBBBB_" + "c".repeat(32));
    forgetStation(store, "http://10.0.0.9:8470");
    expect(chooseStation(null, PAGE, store, () => true).origin).toBe(PAGE);
    expect(store.getItem(tokenKey("http://10.0.0.9:8470"))).toBeNull();
  });

  it("the page's own origin, a relative URL and junk never ask; javascript:, data: and credentials are refused", () => {
    const store = new MemStore();
    const never = () => {
      throw new Error("asked");
    };
    expect(chooseStation(PAGE + "/", PAGE, store, never).sameOrigin).toBe(true);
    expect(chooseStation("/elsewhere", PAGE, store, never).sameOrigin).toBe(true);
    for (const bad of ["javascript:alert(1)", "data:text/html,x", "ftp://h/", "http://user:pw@evil.example/"]) {
      const c = chooseStation(bad, PAGE, store, never);
      expect(c.sameOrigin).toBe(true);
      expect(c.refused).toMatch(/not an http\(s\) station URL/);
    }
    expect(originOf("//evil.example/x", PAGE)).toBe("http://evil.example");
  });

  it("the old unscoped token counts for the page's own station only", () => {
    const store = new MemStore();
    store.setItem(KEY_LEGACY_TOKEN, TOKEN);
    const other = chooseStation("https://other.example", PAGE, store, () => true);
    expect(loadToken(store, other)).toBeNull();
    const own = chooseStation(PAGE, PAGE, store, () => true);
    expect(loadToken(store, own)).toBe(TOKEN);
    expect(store.getItem(KEY_LEGACY_TOKEN)).toBeNull();
    expect(store.getItem(tokenKey(PAGE))).toBe(TOKEN);
  });
});
