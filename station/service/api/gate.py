"""The API's gate: what every request passes before any route sees it (pure ASGI).

In order, before a byte of the body is read:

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
4. the audit: the answer's status is recorded when it starts (:class:`station.service.audit.AuditLog`,
   batched and aggregated off the request path), so a stream (``/events``) is recorded when it
   opens, and a request that ends without an answer is recorded too.
"""

from __future__ import annotations

import json
import re

from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from station.service.auth import AuthError

PREFIX = "/api/v1"
PUBLIC = frozenset({f"{PREFIX}/health", f"{PREFIX}/openapi.json", f"{PREFIX}/docs", f"{PREFIX}/docs/oauth2-redirect"})
QUERY_TOKEN = frozenset({f"{PREFIX}/events"})  # EventSource cannot send headers
_UPLOAD = re.compile(r"^/api/v1/sessions/[^/]+/rotations/?$")
_CLIP = re.compile(r"^/api/v1/sessions/[^/]+/clips/?$")
_WITH_BODY = frozenset({"POST", "PUT", "PATCH", "DELETE"})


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
            caller = state.get("caller")
            audit.record(token_id=caller.token_id if caller else None, actor=caller.actor if caller else "anonymous", action=method, target=path,
                         status=code, client=scope.get("client"), query=raw_query.decode("latin-1"))  # fmt: skip

        async def send_recorded(message):
            if message["type"] == "http.response.start":
                record(message["status"])
            await send(message)

        if "\x00" in path or b"%00" in raw_query:
            return await _answer(send_recorded, 400, "NUL bytes are not accepted in a URL")

        if path.startswith(PREFIX + "/") and path not in PUBLIC:
            headers = dict(scope.get("headers") or [])
            auth = headers.get(b"authorization")
            token = None
            if auth is not None:
                scheme, _, value = auth.decode("latin-1").partition(" ")
                if scheme.lower() != "bearer":
                    return await _answer(send_recorded, 401, "use Authorization: Bearer <token>", [(b"www-authenticate", b'Bearer realm="layerscan"')])
                token = value.strip()
            elif path in QUERY_TOKEN:
                token = _query_token(raw_query)
            tokens = self.station.tokens
            try:
                if token and not tokens.fresh(token):
                    tid, name, role = await run_in_threadpool(tokens.authenticate, token)
                else:
                    tid, name, role = tokens.authenticate(token)
            except AuthError as e:
                return await _answer(send_recorded, 401, str(e), [(b"www-authenticate", b'Bearer realm="layerscan"')])
            state["caller"] = Caller(tid, name, role)
            if audit is not None and tokens.touch_due(tid):
                audit.touch(tid)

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
                    return await _answer(send_recorded, 413, f"the {what} is {n} bytes; this station accepts at most {limit} ({setting})")
            receive = _counted(receive, limit, setting)

        try:
            await self.app(scope, receive, send_recorded)
        except BaseException:
            record(500)
            raise
        record(499)  # ended without an answer: the client went away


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
