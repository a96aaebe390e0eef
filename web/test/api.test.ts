import { describe, expect, it } from "vitest";
import { Api, ApiError, Capabilities, errorDetail, SseParser } from "../src/api";

function fakeFetch(status: number, body: string | object, headers: Record<string, string> = {}) {
  const calls: { url: string; init: RequestInit }[] = [];
  const f = (async (url: string, init: RequestInit) => {
    calls.push({ url, init });
    const text = typeof body === "string" ? body : JSON.stringify(body);
    return new Response(status === 204 ? null : text, { status, headers: { "Content-Type": "application/json", ...headers } });
  }) as unknown as typeof fetch;
  return { f, calls };
}

describe("Api", () => {
  it("sends the token and the JSON body, builds the query", async () => {
    const { f, calls } = fakeFetch(201, { id: 3, name: "x" });
    const api = new Api({ base: "http://st:1/api/v1/", token: "lsk_AAAAAAAA_" + "b".repeat(32), fetch: f });
    const s = await api.createSession({ name: "x", garments: ["tshirt"] });
    expect(s.id).toBe(3);
    expect(calls[0].url).toBe("http://st:1/api/v1/sessions");
    expect((calls[0].init.headers as Record<string, string>).Authorization).toMatch(/^Bearer lsk_/);
    expect(JSON.parse(calls[0].init.body as string)).toEqual({ name: "x", garments: ["tshirt"] });
    await api.jobs({ session_id: 2, state: undefined, limit: 5 });
    expect(calls[1].url).toBe("http://st:1/api/v1/jobs?session_id=2&limit=5");
  });

  it("turns an error answer into an ApiError with the station's detail", async () => {
    const api = new Api({ base: "/api/v1", fetch: fakeFetch(409, { detail: "a capture is running (job 4, 30%); wait for it or abort it" }).f });
    const e = await api.startCapture(1, { layer: 0 }).catch((x) => x);
    expect(e).toBeInstanceOf(ApiError);
    expect(e.status).toBe(409);
    expect(e.detail).toMatch(/wait for it or abort it/);
    expect(e.message).toBe("POST /sessions/1/captures: 409 a capture is running (job 4, 30%); wait for it or abort it");
  });

  it("formats FastAPI's validation errors", async () => {
    const body = { detail: [{ loc: ["body", "garments", 0], msg: "Value error, unknown garment 'hat'", type: "value_error" }, { loc: ["body", "name"], msg: "Field required" }] };
    const api = new Api({ base: "/api/v1", fetch: fakeFetch(422, body).f });
    const e = (await api.createSession({ name: "" }).catch((x) => x)) as ApiError;
    expect(e.detail).toBe("garments.0: Value error, unknown garment 'hat'; name: Field required");
  });

  it("says when the station cannot be reached, or answers something else than JSON", async () => {
    const down = (async () => {
      throw new TypeError("Failed to fetch");
    }) as unknown as typeof fetch;
    const e = (await new Api({ base: "/api/v1", fetch: down }).devices().catch((x) => x)) as ApiError;
    expect(e.status).toBe(0);
    expect(e.detail).toMatch(/cannot reach the station at \/api\/v1 \(Failed to fetch\)/);
    const html = (await new Api({ base: "/api/v1", fetch: fakeFetch(200, "<html>").f }).devices().catch((x) => x)) as ApiError;
    expect(html.detail).toMatch(/not JSON/);
    const bad = (await new Api({ base: "/api/v1", fetch: fakeFetch(502, "Bad Gateway").f }).devices().catch((x) => x)) as ApiError;
    expect(bad.status).toBe(502);
    expect(bad.detail).toBe("Bad Gateway");
  });

  it("passes an abort through unchanged", async () => {
    const aborting = (async () => {
      throw new DOMException("aborted", "AbortError");
    }) as unknown as typeof fetch;
    const e = await new Api({ base: "/api/v1", fetch: aborting }).devices().catch((x) => x);
    expect(e.name).toBe("AbortError");
  });

  it("pages through a list", async () => {
    let n = 0;
    const api = new Api({ base: "/api/v1", fetch: fakeFetch(200, {}).f });
    const all = await api.all(async (cursor) => {
      n++;
      return cursor === null ? { items: [3, 2], next_cursor: 2 } : { items: [1], next_cursor: null };
    });
    expect(all).toEqual([3, 2, 1]);
    expect(n).toBe(2);
  });

  it("errorDetail falls back to the text or the status", () => {
    expect(errorDetail({ detail: { a: 1 } }, "x")).toBe('{"a":1}');
    expect(errorDetail(null, "Not Found")).toBe("Not Found");
  });
});

describe("Capabilities", () => {
  it("matches route templates whatever the parameters are called", () => {
    const caps = new Capabilities({ paths: { "/api/v1/sessions/{session_id}": { get: {}, patch: {} }, "/api/v1/devices": { get: {} } } });
    expect(caps.has("GET", "/sessions/{id}")).toBe(true);
    expect(caps.has("DELETE", "/sessions/{session_id}")).toBe(false);
    expect(caps.missing("GET /devices", "DELETE /sessions/{session_id}", "GET /me")).toEqual(["DELETE /sessions/{session_id}", "GET /me"]);
  });
});

describe("SseParser", () => {
  it("assembles messages across chunks and skips comments", () => {
    const p = new SseParser();
    expect(p.feed("retry: 2000\n\n: keep-alive\n\nid: 7\nevent: job.running\nda")).toEqual([]);
    const out = p.feed('ta: {"id":7}\n\nid: 8\r\ndata: a\r\ndata: b\r\n\r\n');
    expect(out).toEqual([
      { id: "7", event: "job.running", data: '{"id":7}' },
      { id: "8", event: "message", data: "a\nb" },
    ]);
    expect(p.lastId).toBe("8");
  });
});
