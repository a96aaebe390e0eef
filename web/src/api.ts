/**
 * The station's REST API and live events, typed: the only way the front end talks to the station.
 *
 * Conventions of the station (see `station/service/api/__init__.py`):
 * - everything is under `/api/v1`; `Authorization: Bearer lsk_...` on every route but `/health`;
 * - errors answer `{"detail": "what went wrong and what to do"}` (422: a list of field errors);
 * - lists answer `{"items": [...], "next_cursor": N | null}`, newest first;
 * - long operations answer 202 with the job to follow;
 * - live events are server-sent events at `/events` (`id:`, `event: TYPE`, `data: {json}`).
 *
 * Routes that the station may not offer yet (segmentation review, residual and clearance maps,
 * live previews, deleting a session) are looked up in the station's OpenAPI document first
 * ({@link Capabilities}); the pages say which route is missing instead of calling it.
 */

// --- payloads ---------------------------------------------------------------------------------------

export interface Page<T> {
  items: T[];
  next_cursor: number | null;
}

export interface Session {
  id: number;
  name: string;
  subject_ref: string | null;
  notes: string;
  garments: string[];
  state: "open" | "closed" | string;
  created_at: string;
  updated_at: string;
  layers?: LayerSummary[] | null;
  /** The DressedCharacter of the layers as they are (`GET /sessions/{id}` only): null until every
   * layer is approved, and while the newest one is out of date (see `character_status`). */
  character?: Artifact | null;
  /** The newest DressedCharacter and whether it is current (`GET /sessions/{id}` only). */
  character_status?: CharacterStatus | null;
}

export interface CharacterStatus {
  state: "none" | "current" | "stale" | "building";
  artifact: Artifact | null;
  /** Why it is stale, and what makes it current again. */
  reason: string | null;
  /** The dress job of the current layers, if there is one (queued or running while it is made). */
  job?: Job | null;
}

export interface SessionCreate {
  name: string;
  subject_ref?: string | null;
  notes?: string;
  garments?: string[];
}

export type SessionUpdate = Partial<Pick<Session, "name" | "subject_ref" | "notes" | "garments">> & { state?: "open" | "closed" };

export interface Scan {
  id: number;
  session_id: number;
  layer: number;
  version: number;
  garment: string | null;
  source: string;
  state: "capturing" | "processing" | "ready" | "in_review" | "approved" | "failed" | string;
  /** The last processing step done: captured, fused, then fitted (layer 0) or extracted. */
  step?: "captured" | "fused" | "fitted" | "extracted" | string | null;
  failure_reason: string | null;
  capture: Record<string, unknown>;
  created_at: string | null;
  updated_at: string | null;
}

export interface Artifact {
  id: number;
  session_id: number;
  scan_id: number | null;
  layer: number;
  kind: string;
  version: number;
  content_hash: string;
  inputs_key: string;
  size_bytes: number;
  file_count: number;
  meta: Record<string, any>;
  job_id: number | null;
  created_at: string | null;
  files?: { path: string; size?: number; size_bytes?: number }[];
  missing?: boolean;
}

export interface LayerSummary {
  layer: number;
  garment: string | null;
  state: string;
  scan: Scan;
  versions: number[];
  artifacts: Record<string, Artifact>;
}

export interface Job {
  id: number;
  kind: string;
  session_id: number | null;
  scan_id: number | null;
  layer: number;
  state: "queued" | "running" | "succeeded" | "failed" | "cancelled" | string;
  progress: number;
  /** While it runs: seconds it should still take, from the pace of its own progress (null until known), as of the answer. */
  seconds_left?: number | null;
  expected_end_at?: string | null;
  message: string | null;
  error: string | null;
  attempts: number;
  max_attempts: number;
  artifact_id: number | null;
  reused?: boolean;
  worker?: string | null;
  params?: Record<string, any>;
  created_at: string | null;
  started_at: string | null;
  finished_at: string | null;
}

export interface Devices {
  owns_devices: boolean;
  busy: boolean;
  current: null | {
    kind: "capture" | "calibrate" | string;
    job_id: number;
    scan_id?: number;
    session_id?: number;
    layer?: number;
    fraction: number;
    angle_deg?: number;
    frames?: number;
    phase?: string;
    started_at: string;
  };
  camera: {
    spec: string;
    virtual: boolean;
    subject_dir: string | null;
    subject_ready: boolean;
    subject_error: string | null;
    layers_available: number | null;
  };
  turntable: {
    spec: string;
    connected: boolean;
    state: string | null;
    angle_deg: number | null;
    firmware: string | null;
  };
  time_scale: number;
  fps: number;
  capture_seconds: number;
  last_error: string | null;
  /** The board angles a calibration run takes, degrees from where it stands. */
  calibration_angles_deg?: number[];
  /** Proposed: faults with their fixes, as `station devices` prints them. */
  faults?: { device: string; message: string; fix: string }[];
}

export interface Calibration {
  id: number;
  created_at: string;
  source: string;
  residual_mm: number;
  views: number;
  active: boolean;
  created_by: string;
  doc: {
    kind: string;
    direction: number[];
    centre_m: number[];
    residual_mm: number;
    views: number;
    angles_deg: number[];
    created?: string;
    [k: string]: unknown;
  };
}

export interface StationEvent {
  id: number;
  type: string;
  at: string;
  session_id: number | null;
  data: any;
}

export interface AuditEntry {
  id: number;
  at: string;
  token_id: number | null;
  actor: string;
  action: string;
  target: string;
  status: number;
  client: string;
  detail: Record<string, unknown>;
}

export interface Health {
  status: "ok" | "degraded" | string;
  checks: Record<string, unknown>;
  devices: boolean;
}

/**
 * Segmentation review of one garment layer (route
 * `GET /sessions/{session_id}/layers/{layer}/segmentation`): the scan's quad remesh and the
 * automatic labels.  Vertices may come nested (`[[x, y, z], ...]`) or flat (`[x, y, z, ...]`);
 * quads likewise (a triangle repeats its last index: `[a, b, c, c]`).
 */
export interface Segmentation {
  session_id: number;
  layer: number;
  garment: string | null;
  version: number;
  state: "in_review" | "approved" | "extracting" | string;
  vertices: number[][] | number[];
  quads: number[][] | number[];
  /** (V,) 1 = the new garment, 0 = not (skin or a lower layer). */
  labels: number[];
  /** Hem loops as vertex indices into `vertices` (optional; computed from the labels when absent). */
  hem?: number[][];
  garment_artifact_id?: number | null;
  scan_artifact_id?: number | null;
  approved_version?: number | null;
  versions?: number[];
  /** For a reviewer's correction: what the re-extraction kept of the painting, and why not the rest. */
  correction?: CorrectionOutcome | null;
}

/** What a re-extraction kept of a painting, counted in paint vertices against the version painted on. */
export interface CorrectionOutcome {
  base_version: number | null;
  added: number;
  added_kept: number;
  removed: number;
  removed_kept: number;
  changed_unpainted: number;
  reverted: { kind: "addition" | "removal"; vertices: number; kept: number; reason: string }[];
  min_piece_cm2: number;
}

export interface SegmentationSubmit {
  base_version: number;
  labels: number[];
}

/** A per-vertex scalar on a mesh (the fit residual and the layer clearance). */
export interface ScalarMesh {
  vertices: number[][] | number[];
  faces: number[][] | number[];
  values: number[];
  unit: string;
  summary?: Record<string, number>;
  [k: string]: unknown;
}

/** A motion clip on offer for the animation (`GET /sessions/{id}/clips`). */
export interface Clip {
  /** What `POST .../animations` names: the library file name, or `upload:<artifact id>`. */
  id: string;
  name: string;
  source: "library" | "upload" | string;
  artifact_id: number | null;
  frames: number | null;
  fps: number | null;
  /** Time of the last frame, seconds. */
  duration_s: number | null;
  joints: number | null;
  warnings: string[];
  /** Why the clip cannot be used; null when it can. */
  error: string | null;
}

export type AnimationMode = "lbs" | "physics" | "blend";

export interface AnimationCreate {
  clip: string;
  modes?: AnimationMode[];
  seconds?: number | null;
  weights?: "smooth" | "paper";
}

export interface AnimationStarted {
  job: Job;
  clip: Clip;
  character: Artifact;
  params: { modes: AnimationMode[]; seconds: number; weights: string; fps: number; clip_name: string };
}

// --- errors -----------------------------------------------------------------------------------------

/** An answer other than 2xx, or no answer: `status` 0 means the station could not be reached. */
export class ApiError extends Error {
  constructor(
    readonly method: string,
    readonly path: string,
    readonly status: number,
    readonly detail: string,
    readonly body: unknown = null,
  ) {
    super(status ? `${method} ${path}: ${status} ${detail}` : `${method} ${path}: ${detail}`);
    this.name = "ApiError";
  }
}

/** The `detail` of an error body, as one sentence (FastAPI's 422 lists become "field: message; ..."). */
export function errorDetail(body: unknown, fallback: string): string {
  if (body && typeof body === "object" && "detail" in body) {
    const d = (body as { detail: unknown }).detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) {
      return d
        .map((e: any) => {
          const loc = Array.isArray(e?.loc) ? e.loc.filter((x: unknown) => x !== "body" && x !== "query" && x !== "path").join(".") : "";
          const msg = typeof e?.msg === "string" ? e.msg : JSON.stringify(e);
          return loc ? `${loc}: ${msg}` : msg;
        })
        .join("; ");
    }
    if (d != null) return JSON.stringify(d);
  }
  if (typeof body === "string" && body.trim()) return body.trim().slice(0, 300);
  return fallback;
}

// --- capabilities (the station's OpenAPI document) ----------------------------------------------------

/** Which routes the station offers, from its OpenAPI document; templates match whatever the path
 * parameters are called (`/sessions/{id}` matches `/sessions/{session_id}`). */
export class Capabilities {
  private readonly routes = new Set<string>();
  /** The roles a token may have (the `role` of `GET /me` in the document), [] when it does not say. */
  readonly roles: string[];

  constructor(openapi: { paths?: Record<string, Record<string, unknown>>; components?: any }, prefix = "/api/v1") {
    const role = openapi.components?.schemas?.MeOut?.properties?.role;
    this.roles = Array.isArray(role?.enum) ? role.enum.filter((r: unknown): r is string => typeof r === "string") : [];
    for (const [path, ops] of Object.entries(openapi.paths ?? {})) {
      const rel = path.startsWith(prefix) ? path.slice(prefix.length) : path;
      for (const method of Object.keys(ops)) this.routes.add(`${method.toUpperCase()} ${Capabilities.shape(rel)}`);
    }
  }

  static shape(path: string): string {
    return path.replace(/\{[^}]*\}/g, "{}").replace(/\/+$/, "");
  }

  has(method: string, template: string): boolean {
    return this.routes.has(`${method.toUpperCase()} ${Capabilities.shape(template)}`);
  }

  /** The routes of `needed` (e.g. `"GET /sessions/{session_id}"`) that are missing. */
  missing(...needed: string[]): string[] {
    return needed.filter((r) => {
      const [m, p] = r.split(" ", 2);
      return !this.has(m, p);
    });
  }

  get size(): number {
    return this.routes.size;
  }
}

/** The routes that each part of the front end needs beyond the core ones. */
export const ROUTES = {
  segmentation: "GET /sessions/{session_id}/layers/{layer}/segmentation",
  submitSegmentation: "POST /sessions/{session_id}/layers/{layer}/segmentation",
  approveSegmentation: "POST /sessions/{session_id}/layers/{layer}/segmentation/approve",
  reopenSegmentation: "POST /sessions/{session_id}/layers/{layer}/segmentation/reopen",
  fitResidual: "GET /sessions/{session_id}/layers/{layer}/fit/residual",
  clearance: "GET /sessions/{session_id}/layers/{layer}/clearance",
  depthPreview: "GET /devices/preview/depth",
  meshPreview: "GET /devices/preview/mesh",
  deleteSession: "DELETE /sessions/{session_id}",
  me: "GET /me",
  clips: "GET /sessions/{session_id}/clips",
  uploadClip: "POST /sessions/{session_id}/clips",
  startAnimation: "POST /sessions/{session_id}/animations",
  animations: "GET /sessions/{session_id}/animations",
} as const;

// --- the client -------------------------------------------------------------------------------------

export interface ApiOptions {
  /** The API root, e.g. `/api/v1` (same origin) or `http://127.0.0.1:8470/api/v1`. */
  base: string;
  token?: string | null;
  fetch?: typeof fetch;
  /** Told after every request whether the station answered (any status) or not (no answer at all). */
  onReach?: (answered: boolean) => void;
}

type Query = Record<string, string | number | boolean | null | undefined>;

interface RequestOptions {
  query?: Query;
  body?: unknown;
  /** A raw request body (an uploaded file), sent as it is with `contentType`. */
  data?: Blob | ArrayBuffer;
  contentType?: string;
  signal?: AbortSignal;
  /** Return the raw Response (files). */
  raw?: boolean;
}

export class Api {
  readonly base: string;
  token: string | null;
  private readonly doFetch: typeof fetch;
  private caps: Promise<Capabilities> | null = null;
  private readonly onReach: (answered: boolean) => void;

  constructor(opts: ApiOptions) {
    this.base = opts.base.replace(/\/+$/, "");
    this.token = opts.token ?? null;
    this.onReach = opts.onReach ?? (() => undefined);
    // Bound, so that `window.fetch` is not called with another `this`.
    const f = opts.fetch ?? globalThis.fetch;
    this.doFetch = (input, init) => f(input, init);
  }

  url(path: string, query?: Query): string {
    const q = new URLSearchParams();
    for (const [k, v] of Object.entries(query ?? {})) if (v !== undefined && v !== null && v !== "") q.set(k, String(v));
    const s = q.toString();
    return `${this.base}${path}${s ? `?${s}` : ""}`;
  }

  async request<T>(method: string, path: string, opts: RequestOptions = {}): Promise<T> {
    const headers: Record<string, string> = { Accept: "application/json" };
    if (this.token) headers.Authorization = `Bearer ${this.token}`;
    let body: BodyInit | undefined;
    if (opts.data !== undefined) {
      headers["Content-Type"] = opts.contentType ?? "application/octet-stream";
      body = opts.data;
    } else if (opts.body !== undefined) {
      headers["Content-Type"] = "application/json";
      body = JSON.stringify(opts.body);
    }
    let res: Response;
    try {
      res = await this.doFetch(this.url(path, opts.query), { method, headers, body, signal: opts.signal, credentials: "omit" });
    } catch (e) {
      if ((e as Error)?.name === "AbortError") throw e;
      this.onReach(false);
      throw new ApiError(method, path, 0, `cannot reach the station at ${this.base} (${(e as Error)?.message ?? e})`);
    }
    this.onReach(true);
    if (!res.ok) {
      const text = await res.text().catch(() => "");
      let parsed: unknown = text;
      try {
        parsed = text ? JSON.parse(text) : null;
      } catch {
        /* not JSON: keep the text */
      }
      throw new ApiError(method, path, res.status, errorDetail(parsed, res.statusText || `HTTP ${res.status}`), parsed);
    }
    if (opts.raw) return res as unknown as T;
    if (res.status === 204) return undefined as T;
    const text = await res.text();
    if (!text) return undefined as T;
    try {
      return JSON.parse(text) as T;
    } catch {
      throw new ApiError(method, path, res.status, "the station answered with something that is not JSON", text.slice(0, 300));
    }
  }

  get<T>(path: string, query?: Query, signal?: AbortSignal): Promise<T> {
    return this.request<T>("GET", path, { query, signal });
  }

  post<T>(path: string, body?: unknown, query?: Query): Promise<T> {
    return this.request<T>("POST", path, { body: body ?? {}, query });
  }

  /** The station's OpenAPI document (no token needed), fetched once. */
  capabilities(): Promise<Capabilities> {
    if (!this.caps) {
      this.caps = this.request<any>("GET", "/openapi.json").then((doc) => new Capabilities(doc));
      this.caps.catch(() => (this.caps = null));
    }
    return this.caps;
  }

  // system
  health(): Promise<Health> {
    return this.request<Health>("GET", "/health");
  }
  devices(): Promise<Devices> {
    return this.get("/devices");
  }
  abort(): Promise<{ aborted: Devices["current"] }> {
    return this.post("/devices/abort");
  }
  me(): Promise<{ token_id: number; name: string; role: string; permissions: string[] }> {
    return this.get("/me");
  }

  // sessions and scans
  sessions(query: { state?: string; limit?: number; cursor?: number | null } = {}): Promise<Page<Session>> {
    return this.get("/sessions", query);
  }
  session(id: number): Promise<Session> {
    return this.get(`/sessions/${id}`);
  }
  createSession(body: SessionCreate): Promise<Session> {
    return this.post("/sessions", body);
  }
  updateSession(id: number, body: SessionUpdate): Promise<Session> {
    return this.request("PATCH", `/sessions/${id}`, { body });
  }
  deleteSession(id: number): Promise<unknown> {
    return this.request("DELETE", `/sessions/${id}`);
  }
  startCapture(sessionId: number, body: { layer: number; garment?: string | null; seconds?: number | null }): Promise<{ scan: Scan; job: Job }> {
    return this.post(`/sessions/${sessionId}/captures`, body);
  }
  scan(id: number): Promise<Scan & { jobs: Job[]; artifacts: Record<string, Artifact> }> {
    return this.get(`/scans/${id}`);
  }
  reprocess(scanId: number): Promise<{ scan: Scan; jobs: Job[] }> {
    return this.post(`/scans/${scanId}/reprocess`);
  }

  // jobs
  jobs(query: { state?: string; kind?: string; session_id?: number; scan_id?: number; limit?: number; cursor?: number | null } = {}): Promise<Page<Job>> {
    return this.get("/jobs", query);
  }
  job(id: number): Promise<Job> {
    return this.get(`/jobs/${id}`);
  }
  cancelJob(id: number): Promise<Job> {
    return this.post(`/jobs/${id}/cancel`);
  }
  retryJob(id: number): Promise<Job> {
    return this.post(`/jobs/${id}/retry`);
  }

  // artifacts
  artifact(id: number): Promise<Artifact> {
    return this.get(`/artifacts/${id}`);
  }
  artifacts(query: { session_id?: number; layer?: number; kind?: string; scan_id?: number; limit?: number } = {}): Promise<Page<Artifact>> {
    return this.get("/artifacts", query);
  }
  fileUrl(artifactId: number, name: string): string {
    return this.url(`/artifacts/${artifactId}/files/${name.split("/").map(encodeURIComponent).join("/")}`);
  }
  async file(artifactId: number, name: string, signal?: AbortSignal): Promise<ArrayBuffer> {
    const path = `/artifacts/${artifactId}/files/${name.split("/").map(encodeURIComponent).join("/")}`;
    const res = await this.request<Response>("GET", path, { raw: true, signal });
    return res.arrayBuffer();
  }
  async json<T>(artifactId: number, name: string): Promise<T> {
    const buf = await this.file(artifactId, name);
    return JSON.parse(new TextDecoder().decode(buf)) as T;
  }

  // calibration
  calibrations(query: { limit?: number; cursor?: number | null } = {}): Promise<Page<Calibration>> {
    return this.get("/calibrations", query);
  }
  runCalibration(): Promise<{ job: Job }> {
    return this.post("/calibrations/run");
  }

  // logs
  audit(query: { actor?: string; limit?: number; cursor?: number | null } = {}): Promise<Page<AuditEntry>> {
    return this.get("/audit", query);
  }
  eventLog(query: { session_id?: number; type?: string; limit?: number; cursor?: number | null } = {}): Promise<Page<StationEvent>> {
    return this.get("/events/log", query);
  }

  // segmentation review
  segmentation(sessionId: number, layer: number): Promise<Segmentation> {
    return this.get(`/sessions/${sessionId}/layers/${layer}/segmentation`);
  }
  submitSegmentation(sessionId: number, layer: number, body: SegmentationSubmit): Promise<{ job: Job; version?: number }> {
    return this.post(`/sessions/${sessionId}/layers/${layer}/segmentation`, body);
  }
  approveSegmentation(sessionId: number, layer: number, version: number): Promise<Segmentation | Record<string, unknown>> {
    return this.post(`/sessions/${sessionId}/layers/${layer}/segmentation/approve`, { version });
  }
  /** Withdraw an approval: the approved version is in review again (no re-scan). */
  reopenSegmentation(sessionId: number, layer: number, version: number, reason = ""): Promise<{ scan: Scan; version: number; layers_above: number[]; character_kept: boolean }> {
    return this.post(`/sessions/${sessionId}/layers/${layer}/segmentation/reopen`, { version, reason });
  }

  // plots
  fitResidual(sessionId: number): Promise<ScalarMesh> {
    return this.get(`/sessions/${sessionId}/layers/0/fit/residual`);
  }
  clearance(sessionId: number, layer: number): Promise<ScalarMesh> {
    return this.get(`/sessions/${sessionId}/layers/${layer}/clearance`);
  }

  // animation
  clips(sessionId: number): Promise<Page<Clip>> {
    return this.get(`/sessions/${sessionId}/clips`);
  }
  /** Upload a BVH file as a clip of the session (refused with the parser's message, 422). */
  uploadClip(sessionId: number, name: string, data: Blob | ArrayBuffer): Promise<Clip> {
    return this.request("POST", `/sessions/${sessionId}/clips`, { data, query: { name } });
  }
  startAnimation(sessionId: number, body: AnimationCreate): Promise<AnimationStarted> {
    return this.post(`/sessions/${sessionId}/animations`, body);
  }
  animations(sessionId: number, query: { limit?: number; cursor?: number | null } = {}): Promise<Page<Artifact>> {
    return this.get(`/sessions/${sessionId}/animations`, query);
  }

  // live previews
  /** The newest depth frame of the running capture; null while there is none (204). */
  async depthPreview(signal?: AbortSignal): Promise<Blob | null> {
    const res = await this.request<Response>("GET", "/devices/preview/depth", { raw: true, signal });
    return res.status === 204 ? null : res.blob();
  }
  /** The running capture's growing surface; null while there is none (204). */
  async meshPreview(signal?: AbortSignal): Promise<{ data: ArrayBuffer; etag: string | null } | null> {
    const res = await this.request<Response>("GET", "/devices/preview/mesh", { raw: true, signal });
    return res.status === 204 ? null : { data: await res.arrayBuffer(), etag: res.headers.get("ETag") };
  }

  /** Follow the live events; see {@link EventStream}. */
  events(onEvent: (e: StationEvent) => void, opts: { sessionId?: number; types?: string[]; onState?: (s: StreamState) => void } = {}): EventStream {
    return new EventStream(this, onEvent, opts);
  }

  /** Every page of a list, up to `max` items. */
  async all<T>(fetchPage: (cursor: number | null) => Promise<Page<T>>, max = 1000): Promise<T[]> {
    const out: T[] = [];
    let cursor: number | null = null;
    do {
      const p: Page<T> = await fetchPage(cursor);
      out.push(...p.items);
      cursor = p.next_cursor;
    } while (cursor !== null && out.length < max);
    return out;
  }

  /** Resolve when the job reaches a final state (following it by polling). */
  async waitJob(id: number, opts: { timeoutMs?: number; intervalMs?: number; onProgress?: (j: Job) => void } = {}): Promise<Job> {
    const deadline = Date.now() + (opts.timeoutMs ?? 600_000);
    for (;;) {
      const j = await this.job(id);
      opts.onProgress?.(j);
      if (["succeeded", "failed", "cancelled"].includes(j.state)) return j;
      if (Date.now() > deadline) throw new ApiError("GET", `/jobs/${id}`, 0, `job ${id} did not finish in time (still ${j.state})`);
      await new Promise((r) => setTimeout(r, opts.intervalMs ?? 500));
    }
  }
}

// --- server-sent events over fetch -------------------------------------------------------------------

export interface SseMessage {
  id: string | null;
  event: string;
  data: string;
}

/**
 * An incremental parser of the `text/event-stream` format: feed it chunks of text, get whole
 * messages.  Comments (`: keep-alive`) and `retry:` lines are skipped.
 */
export class SseParser {
  private buf = "";
  private id: string | null = null;
  private event = "";
  private data: string[] = [];
  lastId: string | null = null;

  feed(chunk: string): SseMessage[] {
    this.buf += chunk;
    const out: SseMessage[] = [];
    for (;;) {
      const nl = this.buf.search(/\r\n|\r|\n/);
      if (nl < 0) break;
      const line = this.buf.slice(0, nl);
      this.buf = this.buf.slice(nl + (this.buf.startsWith("\r\n", nl) ? 2 : 1));
      if (line === "") {
        if (this.data.length) {
          out.push({ id: this.id, event: this.event || "message", data: this.data.join("\n") });
          if (this.id !== null) this.lastId = this.id;
        }
        this.id = null;
        this.event = "";
        this.data = [];
        continue;
      }
      if (line.startsWith(":")) continue;
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      let value = colon < 0 ? "" : line.slice(colon + 1);
      if (value.startsWith(" ")) value = value.slice(1);
      if (field === "data") this.data.push(value);
      else if (field === "event") this.event = value;
      else if (field === "id") this.id = value;
    }
    return out;
  }
}

export type StreamState = "connecting" | "live" | "reconnecting" | "closed";

/**
 * The station's event stream (`GET /events`), read with `fetch` so the token goes in the
 * Authorization header (not in a URL); reconnects with `after=` the last event seen.
 */
export class EventStream {
  private ctrl = new AbortController();
  private lastId: number | null = null;
  private closed = false;
  state: StreamState = "connecting";

  constructor(
    private readonly api: Api,
    private readonly onEvent: (e: StationEvent) => void,
    private readonly opts: { sessionId?: number; types?: string[]; onState?: (s: StreamState) => void },
  ) {
    void this.run();
  }

  private setState(s: StreamState) {
    this.state = s;
    this.opts.onState?.(s);
  }

  private async run() {
    let delay = 500;
    while (!this.closed) {
      try {
        const query: Query = { session_id: this.opts.sessionId, types: this.opts.types?.join(","), after: this.lastId ?? undefined };
        const res = await this.api.request<Response>("GET", "/events", { query, raw: true, signal: this.ctrl.signal });
        this.setState("live");
        delay = 500;
        const reader = res.body!.pipeThrough(new TextDecoderStream()).getReader();
        const parser = new SseParser();
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          for (const m of parser.feed(value)) {
            let ev: StationEvent;
            try {
              ev = JSON.parse(m.data);
            } catch {
              continue;
            }
            if (typeof ev.id === "number") this.lastId = ev.id;
            try {
              this.onEvent(ev);
            } catch (e) {
              console.warn("event handler failed", e);
            }
          }
        }
      } catch (e) {
        if (this.closed || (e as Error)?.name === "AbortError") break;
        if (e instanceof ApiError && (e.status === 401 || e.status === 403)) {
          this.setState("closed");
          return;
        }
      }
      if (this.closed) break;
      this.setState("reconnecting");
      await new Promise((r) => setTimeout(r, delay));
      delay = Math.min(delay * 2, 10_000);
    }
    this.setState("closed");
  }

  close() {
    this.closed = true;
    this.ctrl.abort();
  }
}
