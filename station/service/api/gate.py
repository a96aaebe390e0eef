"""The API's gate: what every request passes before any route sees it (pure ASGI).

In order, before a byte of the body is read:

0. the Host header (:class:`HostCheck`): a station listening on loopback answers only requests
   that name it by a loopback name or address, or by one of ``allowed_hosts`` (421 otherwise,
   400 without a Host header), so a web page whose own name an attacker made resolve to
   127.0.0.1 (DNS rebinding) cannot read the API or the console from the operator's browser;
1. the URL: a NUL byte (``%00``) in the path or query is refused (400);
2. the token: every route under ``/api/v1`` but the public ones (health, the OpenAPI document
   and its docs page) needs ``Authorization: Bearer lsk_...`` (the event stream also takes
   ``?access_token=``); a missing, malformed, unknown, expired or revoked one is answered 401
   here, from :class:`station.service.auth.TokenCache` (no database read per request), and the
   caller is handed to the routes (``request.state.caller``) for their role checks;
3. the body's size: a declared ``Content-Length`` over the route's limit is answered 413 at once
   (``max_upload_bytes`` for rotations, ``max_clip_bytes`` for clips, ``max_body_bytes`` for
   everything else), and a body sent without one is counted as it streams and cut off at the
   limit;
4. the polling reads (``GET /devices``, ``GET /sessions``: what every open console asks for
   again and again) are answered from a short-lived cache of their exact bytes
   (:class:`ReadCache`): per path, query and role, for at most ``read_cache_seconds`` (a quarter
   of a second for the booth's status; while one request makes an expired answer again the
   others get the previous one, at most twice that old), and dropped by any request that
   changes something here, before its answer is sent, so a client never reads its own write
   stale;
5. the audit: the answer's status is recorded when it starts (:class:`station.service.audit.AuditLog`,
   batched and aggregated off the request path), so a stream (``/events``) is recorded when it
   opens, and a request that ends without an answer is recorded too; successful reads of the
   station's own state (``_STATUS_READS``: devices, jobs, ...) are not.
"""

from __future__ import annotations

import json
import re
import time

from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from station.service.auth import AuthError

PREFIX = "/api/v1"
PUBLIC = frozenset({f"{PREFIX}/health", f"{PREFIX}/openapi.json", f"{PREFIX}/docs", f"{PREFIX}/docs/oauth2-redirect", f"{PREFIX}/docs/swagger-ui-bundle.js",
                    f"{PREFIX}/docs/swagger-ui.css", f"{PREFIX}/docs/favicon.png"})  # fmt: skip
QUERY_TOKEN = frozenset({f"{PREFIX}/events"})  # EventSource cannot send headers
_UPLOAD = re.compile(r"^/api/v1/sessions/[^/]+/rotations/?$")
_CLIP = re.compile(r"^/api/v1/sessions/[^/]+/clips/?$")
_WITH_BODY = frozenset({"POST", "PUT", "PATCH", "DELETE"})


# Reads of the station's own state (devices, workers, jobs, calibrations, tokens, webhooks, the
# audit log itself) are not audited when they succeed: they hold no subject's data, and the
# consoles poll them.  Everything else is: every change, every refusal, and every read of a
# subject's data -- sessions and their lists, scans, artifacts and files, previews of the
# camera, events.
_STATUS_READS = re.compile(
    r"^/api/v1/(devices|system|me|jobs(/\d+)?|calibrations(/current)?|audit|tokens|webhooks(/\d+/deliveries)?|openapi\.json|docs(/[\w.-]+)?)/?$"
)

# Reads served from the cache, and their longest life (seconds; the setting caps them).
CACHED_READS = {f"{PREFIX}/devices": 0.25, f"{PREFIX}/sessions": 1.0}
_READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
# On every answer: no MIME sniffing of downloads, no framing of the console (click-jacking), no
# referrer carrying a URL with a token in it to another site.
SECURITY_HEADERS = ((b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"), (b"content-security-policy", b"frame-ancestors 'none'"),
                    (b"referrer-policy", b"no-referrer"))  # fmt: skip


class ReadCache:
    """Whole 200 answers of :data:`CACHED_READS`, by (path, query, role).  ``generation`` moves on
    with every request that may change something (when it starts and again when its answer
    starts), and an entry is only good for the generation it was made in: what this process
    writes is never read stale.  What changes without a request here (the booth's angle during
    a capture, another replica's writes) is at most the entry's age old."""

    def __init__(self, max_entries: int = 256):
        self.max_entries = max_entries
        self.generation = 0
        self._items: dict[tuple, tuple[float, int, list, bytes]] = {}

    def bump(self) -> None:
        self.generation += 1

    def get(self, key: tuple, ttl: float, stale_ok: bool = False):
        """(headers, body) of a good entry: made in this generation, at most ``ttl`` seconds ago
        (or, ``stale_ok``, at most twice that: while its refresh is being made)."""
        got = self._items.get(key)
        if got is None:
            return None
        t, gen, headers, body = got
        age = time.monotonic() - t
        if gen != self.generation or age > 2 * ttl:
            self._items.pop(key, None)
            return None
        if age > ttl and not stale_ok:
            return None
        return headers, body

    def put(self, key: tuple, gen: int, headers: list, body: bytes) -> None:
        if gen != self.generation:
            return  # something was written while it was made
        if len(self._items) >= self.max_entries:
            self._items.clear()
        self._items[key] = (time.monotonic(), gen, headers, body)


def host_name(value: str) -> str:
    """The host of a Host header (``Name:8470``, ``[::1]:8470``), lower case, without the port
    or a trailing dot."""
    v = value.strip().lower()
    if v.startswith("["):
        v = v[1:].partition("]")[0]
    elif v.count(":") == 1:
        v = v.partition(":")[0]
    return v.rstrip(".")


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address (127.0.0.0/8, ::1, ::ffff:127.x.x.x); ``host`` without a port."""
    import ipaddress

    h = host.lower().rstrip(".").strip("[]")
    if h == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(h)
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


class HostCheck:
    """Which Host headers a station answers (the ``allowed_hosts`` setting): loopback names and
    addresses always; the listed names (``*.example.org``: its subdomains; ``*``: any) too.  With
    an empty list the check applies only when the station listens on a loopback address: there
    no other name can be meant, and a browser that sends one was pointed at the station by a name
    it does not own.  A station listening elsewhere with no list answers any name (its names are
    not known)."""

    def __init__(self, listen_host: str, allowed: list[str] | tuple[str, ...] = ()):
        self.allowed = frozenset(a for a in allowed if not a.startswith("*."))
        self.suffixes = tuple(a[1:] for a in allowed if a.startswith("*."))  # ".example.org"
        self.enforced = "*" not in self.allowed and (bool(allowed) or is_loopback(listen_host))
        self._seen: dict[bytes, str | None] = {}

    def refusal(self, header: bytes | None) -> tuple[int, str] | None:
        """None when a request with this Host header is answered, else (status, reason)."""
        if not self.enforced:
            return None
        if header is None:
            return 400, "a Host header is needed"
        got = self._seen.get(header, False)
        if got is False:
            name = host_name(header.decode("latin-1"))
            ok = is_loopback(name) or name in self.allowed or (bool(self.suffixes) and name.endswith(self.suffixes))
            # The name is not echoed back, as a 422 echoes no input.
            got = (
                None
                if ok
                else "this station does not answer to the name in the Host header: only to loopback names and addresses and to the allowed_hosts setting"
            )
            if len(self._seen) >= 1024:
                self._seen.clear()  # many made-up names: forget them rather than grow
            self._seen[header] = got
        return None if got is None else (421, got)


def _query_token(raw: bytes) -> str | None:
    from urllib.parse import unquote_plus

    for part in raw.split(b"&"):
        k, _, v = part.partition(b"=")
        if k == b"access_token":
            return unquote_plus(v.decode("latin-1"))
    return None


async def _answer(send, status: int, detail: str, headers: list[tuple[bytes, bytes]] = ()) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *headers]})  # fmt: skip
    await send({"type": "http.response.body", "body": body})


class Gate:
    """See the module docstring.  ``station`` gives ``settings``, ``tokens`` (a TokenCache) and
    ``audit`` (an AuditLog), read at request time."""

    def __init__(self, app, station):
        self.app = app
        self.station = station
        self.cache = ReadCache()
        self.hosts = HostCheck(station.settings.host, station.settings.allowed_hosts)
        self._flights: dict[tuple, tuple] = {}  # key -> (generation, future of (headers, body) or None)

    def _limit(self, path: str) -> tuple[int, str]:
        s = self.station.settings
        if _UPLOAD.match(path):
            return s.max_upload_bytes, "max_upload_bytes"
        if _CLIP.match(path):
            return s.max_clip_bytes, "max_clip_bytes"
        return s.max_body_bytes, "max_body_bytes"

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        from station.service.api.deps import Caller

        path, method = scope.get("path", ""), scope.get("method", "")
        raw_query = scope.get("query_string", b"") or b""
        state = scope.setdefault("state", {})
        audit = getattr(self.station, "audit", None)
        done = [False]

        def record(code: int) -> None:
            if done[0]:
                return
            done[0] = True
            if audit is None or not path.startswith(PREFIX + "/") or path == f"{PREFIX}/health":
                return  # the front end's files and the health probe are not audited
            if method in _READ_METHODS and code < 400 and _STATUS_READS.match(path):
                return  # the station's own state, polled by every console: not a subject's data
            caller = state.get("caller")
            audit.record(token_id=caller.token_id if caller else None, actor=caller.actor if caller else "anonymous", action=method, target=path,
                         status=code, client=scope.get("client"), query=raw_query.decode("latin-1"))  # fmt: skip

        async def send_recorded(message):
            if message["type"] == "http.response.start":
                record(message["status"])
                message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
            await send(message)

        refused = self.hosts.refusal(next((v for k, v in scope.get("headers") or () if k == b"host"), None))
        if refused is not None:
            return await _answer(send_recorded, *refused)
        if "\x00" in path or b"%00" in raw_query:
            return await _answer(send_recorded, 400, "NUL bytes are not accepted in a URL")

        if path.startswith(PREFIX + "/") and path not in PUBLIC:
            headers = dict(scope.get("headers") or [])
            auth = headers.get(b"authorization")
            token = None
            if auth is not None:
                scheme, _, value = auth.decode("latin-1").partition(" ")
                if scheme.lower() != "bearer":
                    return await _answer(
                        send_recorded,
                        401,
                        "use Authorization: Bearer <token>",
                        [(b"www-authenticate", b'Bearer realm="layerscan"')],
                    )
                token = value.strip()
            elif path in QUERY_TOKEN:
                token = _query_token(raw_query)
            tokens = self.station.tokens
            try:
                if token and not tokens.fresh(token):
                    tid, name, role = await run_in_threadpool(tokens.authenticate, token, True)
                else:
                    tid, name, role = tokens.authenticate(token)
            except AuthError as e:
                return await _answer(send_recorded, 401, str(e), [(b"www-authenticate", b'Bearer realm="layerscan"')])
            state["caller"] = Caller(tid, name, role)
            if audit is not None and tokens.touch_due(tid):
                audit.touch(tid)
            if method == "GET" and path in CACHED_READS:
                return await self._cached(scope, receive, send_recorded, (path, raw_query, role), record)

        if method not in _READ_METHODS:
            self.cache.bump()  # before the write, and again before its answer goes out
            inner_send = send_recorded

            async def send_recorded(message):
                if message["type"] == "http.response.start":
                    self.cache.bump()
                await inner_send(message)

        if method in _WITH_BODY:
            limit, setting = self._limit(path)
            declared = dict(scope.get("headers") or []).get(b"content-length")
            if declared is not None:
                try:
                    n = int(declared)
                    if n < 0:
                        raise ValueError
                except ValueError:
                    return await _answer(send_recorded, 400, "invalid Content-Length")
                if n > limit:
                    what = "upload" if setting != "max_body_bytes" else "request body"
                    return await _answer(
                        send_recorded, 413, f"the {what} is {n} bytes; this station accepts at most {limit} ({setting})"
                    )
            receive = _counted(receive, limit, setting)

        try:
            await self.app(scope, receive, send_recorded)
        except BaseException:
            record(500)
            raise
        record(499)  # ended without an answer: the client went away

    async def _cached(self, scope, receive, send, key: tuple, record) -> None:
        import asyncio

        ttl = min(CACHED_READS[key[0]], self.station.settings.read_cache_seconds)
        gen = self.cache.generation
        if ttl > 0:
            flight = self._flights.get(key)
            # While one request makes an expired entry again, the others keep getting the entry
            # they would have got a moment ago (same generation: nothing was written since).
            hit = self.cache.get(key, ttl, stale_ok=flight is not None and flight[0] == gen)
            if hit is None and flight is not None and flight[0] == gen:
                # The same answer is being made (same generation: no write since): wait for it
                # rather than make it again -- an expired entry under load is one miss, not fifty.
                try:
                    hit = await asyncio.wait_for(asyncio.shield(flight[1]), 10.0)
                except Exception:
                    hit = None
            if hit is not None:
                headers, body = hit
                await send({"type": "http.response.start", "status": 200, "headers": headers})
                await send({"type": "http.response.body", "body": body})
                return
        future = asyncio.get_running_loop().create_future()
        mine = ttl > 0 and key not in self._flights
        if mine:
            self._flights[key] = (gen, future)
        start: dict = {}
        parts: list[bytes] = []

        async def keep(message):
            if message["type"] == "http.response.start":
                start.update(message)
            elif message["type"] == "http.response.body":
                parts.append(message.get("body", b""))
                if not message.get("more_body") and start.get("status") == 200 and ttl > 0:
                    body = b"".join(parts)
                    if len(body) <= 1 << 20:
                        headers = list(start.get("headers", []))
                        self.cache.put(key, gen, headers, body)
                        if not future.done():
                            future.set_result((headers, body))
            await send(message)

        try:
            await self.app(scope, receive, keep)
        except BaseException:
            record(500)
            raise
        finally:
            if mine and self._flights.get(key, (None, None))[1] is future:
                del self._flights[key]
            if not future.done():
                future.set_result(None)  # not cacheable (an error): the waiters make their own
        record(499)


def _counted(receive, limit: int, setting: str):
    seen = [0]

    async def wrapped():
        message = await receive()
        if message["type"] == "http.request":
            seen[0] += len(message.get("body", b""))
            if seen[0] > limit:
                raise HTTPException(413, f"the request body exceeds {limit} bytes ({setting})")
        return message

    return wrapped
