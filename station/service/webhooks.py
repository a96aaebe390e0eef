"""Webhooks: events POSTed to subscribed URLs, signed, retried, recorded.

Each active webhook follows the ``events`` table from its ``last_event_id``; every event whose type
starts with one of its ``event_types`` (all when empty) becomes a delivery row, POSTed as JSON
(the event: id, type, at, session_id, data) with the headers::

    X-Layerscan-Event:      the event type
    X-Layerscan-Delivery:   the delivery id (the same on every retry: receivers deduplicate on it)
    X-Layerscan-Signature:  sha256=HMAC-SHA256(secret, raw body), hex

The secret is stored sealed (:class:`SecretBox`: encrypted and authenticated with the station's
key, a 0600 file beside the database, ``secret_key_file``), so the database alone -- a dump, a
backup, the PostgreSQL server, a leaked ``station.db`` -- gives no one the key to sign events as
the station; the API shows it only in the answer to its registration.

A 2xx answer delivers it; anything else (or no answer within ``webhook_timeout``) is retried after
2, 4, 8 ... seconds (at most 10 minutes apart) until ``webhook_max_attempts``, then marked
``failed``.  What the API shows of a failed attempt is the same whatever went wrong (a refused
connection, a time-out, an HTTP error: see :data:`NOT_DELIVERED`), so deliveries cannot scan
ports; the daemon's log has the reason.  Each webhook has its own queue (a sender thread), so a
receiver that never answers delays no other.  The dispatcher runs in the daemon; deliveries
survive restarts because their state is in the database.

Targets (:class:`TargetPolicy`): public addresses only, unless the ``webhook_allow`` setting names
the host or network: loopback, private, link-local (cloud metadata at 169.254.169.254), shared,
reserved and multicast addresses, however spelt (``0x7f000001``, ``2130706433``, ``127.1``,
``[::ffff:127.0.0.1]``), and local or metadata names (``localhost``, ``metadata.google.internal``,
``*.internal``, ``*.local``) are refused at registration and again before each delivery (after
resolving the name).  Only admins register webhooks; the API shows their URLs with any password
and query values masked.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import sqlalchemy as sa

from station.service.db import Database, utcnow
from station.service.events import as_dict
from station.service.models import Event, Webhook, WebhookDelivery
from station.service.settings import ServiceSettings

log = logging.getLogger("layerscan.webhooks")


class SecretUnreadable(ValueError):
    """A sealed secret that the station's key does not open (another key, or altered)."""


class SecretBox:
    """Webhook secrets sealed with the station's key (32 random bytes, hex, in ``key_file``,
    0600, made at first use).

    ``seal(s) = "v1:" + base64url(nonce | c | tag)`` with a fresh 16-byte ``nonce``,
    ``c = utf8(s) XOR HMAC-SHA256(K_enc, nonce | i)`` for the 32-byte blocks ``i = 0, 1, ...``
    (HMAC as a pseudorandom function in counter mode: a stream cipher, as NIST SP 800-108's
    counter-mode derivation) and ``tag = HMAC-SHA256(K_mac, "v1" | nonce | c)[:16]``
    (encrypt-then-MAC), where ``K_enc`` and ``K_mac`` are HMAC-SHA256 of the station's key
    with their purposes.  Only the standard library: no cipher package needed for 200 bytes.
    """

    PREFIX = "v1:"

    def __init__(self, key_file: str | Path):
        key = self._key(Path(key_file))
        self._enc = hmac.new(key, b"layerscan webhook secret: encryption", hashlib.sha256).digest()
        self._mac = hmac.new(key, b"layerscan webhook secret: authentication", hashlib.sha256).digest()

    @staticmethod
    def _key(path: Path) -> bytes:
        """The key in ``path``, made first if there is none (written aside and linked into place,
        so two processes starting at once end up with the same one, never a half-written file)."""
        import secrets

        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
            fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_hex(32) + "\n")
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, path)
                log.info(
                    "made the station key %s (it opens the webhook secrets: keep it with the database's backups, apart from them)",
                    path,
                )
            except FileExistsError:
                pass  # another process made it first: that one counts
            finally:
                os.unlink(tmp)
        if path.stat().st_mode & 0o077:
            os.chmod(path, 0o600)
        try:
            key = bytes.fromhex(path.read_text().strip())
        except ValueError:
            key = b""
        if len(key) != 32:
            raise ValueError(
                f"{path}: not a station key (64 hex digits); move it away and a new one is made (webhooks registered with the old one must then be registered again)"
            )
        return key

    def _stream(self, nonce: bytes, n: int) -> bytes:
        blocks = (
            hmac.new(self._enc, nonce + i.to_bytes(4, "big"), hashlib.sha256).digest() for i in range((n + 31) // 32)
        )
        return b"".join(blocks)[:n]

    def _tag(self, nonce: bytes, c: bytes) -> bytes:
        return hmac.new(self._mac, b"v1" + nonce + c, hashlib.sha256).digest()[:16]

    def seal(self, secret: str) -> str:
        import base64
        import secrets

        plain = secret.encode()
        nonce = secrets.token_bytes(16)
        c = bytes(a ^ b for a, b in zip(plain, self._stream(nonce, len(plain))))
        return self.PREFIX + base64.urlsafe_b64encode(nonce + c + self._tag(nonce, c)).decode()

    def unseal(self, sealed: str) -> str:
        """The secret, or :class:`SecretUnreadable`."""
        import base64

        if not self.is_sealed(sealed):
            raise SecretUnreadable("not a sealed secret")
        try:
            raw = base64.urlsafe_b64decode(sealed[len(self.PREFIX) :].encode())
        except ValueError:
            raise SecretUnreadable("not a sealed secret") from None
        nonce, c, tag = raw[:16], raw[16:-16], raw[-16:]
        if len(raw) < 32 or not hmac.compare_digest(tag, self._tag(nonce, c)):
            raise SecretUnreadable("the station key does not open this secret (another key, or the value was altered)")
        return bytes(a ^ b for a, b in zip(c, self._stream(nonce, len(c)))).decode()

    @classmethod
    def is_sealed(cls, value: str) -> bool:
        return value.startswith(cls.PREFIX)


def seal_stored_secrets(db: Database, box: SecretBox) -> int:
    """Seal the secrets that a version before this one stored as they were; returns how many."""
    n = 0
    with db.write() as s:
        for w in s.scalars(sa.select(Webhook)):
            if not SecretBox.is_sealed(w.secret):
                w.secret = box.seal(w.secret)
                n += 1
    return n


def signature(secret: str, body: bytes) -> str:
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def webhook_dict(w: Webhook) -> dict[str, Any]:
    return {"id": w.id, "url": mask_url(w.url), "event_types": w.event_types, "active": w.active, "last_event_id": w.last_event_id,
            "created_by": w.created_by, "created_at": w.created_at.isoformat()}  # fmt: skip


def delivery_dict(d: WebhookDelivery) -> dict[str, Any]:
    return {"id": d.id, "webhook_id": d.webhook_id, "event_id": d.event_id, "state": d.state, "attempts": d.attempts, "last_status": d.last_status,
            "last_error": d.last_error, "next_attempt_at": d.next_attempt_at.isoformat() if d.next_attempt_at else None,
            "delivered_at": d.delivered_at.isoformat() if d.delivered_at else None}  # fmt: skip


def mask_url(url: str) -> str:
    """The URL as the API shows it: a password in it (``https://user:secret@host``) and the
    query's values masked (receivers put tokens there too)."""
    try:
        u = httpx.URL(url)
    except Exception:
        return "(invalid URL)"
    if u.password:
        u = u.copy_with(username=u.username, password="***")
    if u.query:
        u = u.copy_with(query="&".join(f"{k}=***" for k, _ in u.params.multi_items()).encode())
    return str(u)


class TargetRefused(ValueError):
    """A webhook URL that the policy refuses (the message says why and which setting allows it)."""


# Names of cloud metadata services and other names that are never a studio's receiver.
METADATA_NAMES = frozenset({"metadata", "metadata.google.internal", "metadata.goog", "instance-data", "instance-data.ec2.internal",
                            "metadata.azure.internal", "metadata.packet.net", "metadata.platformequinix.com", "kubernetes.default",
                            "kubernetes.default.svc", "localhost", "localhost.localdomain", "ip6-localhost", "ip6-loopback"})  # fmt: skip
_INTERNAL_SUFFIXES = (".localhost", ".local", ".internal", ".localdomain", ".home.arpa", ".svc", ".cluster.local")


def _literal_ip(host: str):
    """The address a host string stands for when it is one, in any of the spellings a resolver
    accepts (``127.1``, ``0x7f.0.0.1``, ``2130706433``, ``0177.0.0.1``, ``[::ffff:127.0.0.1]``); else None."""
    import ipaddress
    import socket

    h = host.strip("[]")
    try:
        return ipaddress.ip_address(h)
    except ValueError:
        pass
    try:
        return ipaddress.IPv4Address(socket.inet_aton(h))
    except (OSError, ValueError):
        return None


def _internal(ip) -> bool:
    """Loopback, private, link-local (169.254.169.254 included), shared, multicast, reserved or
    unspecified: anything but a global unicast address (IPv4 inside IPv6 judged as IPv4)."""
    mapped = getattr(ip, "ipv4_mapped", None) or getattr(ip, "sixtofour", None)
    if mapped is not None and _internal(mapped):
        return True
    return not ip.is_global or ip.is_multicast


class TargetPolicy:
    """Which webhook targets may be called: public addresses only, unless ``allow`` (the
    ``webhook_allow`` setting) names the host, address or network (each optionally ``:PORT``).

    A host name is refused if it is a metadata or local name, or if any address it resolves to
    is internal (checked at registration and again before every delivery, so a name that later
    resolves inward is caught then).
    """

    def __init__(self, allow: list[str] | tuple[str, ...] = ()):
        import ipaddress

        self.names: list[tuple[str, int | None]] = []
        self.nets: list[tuple[object, int | None]] = []
        for entry in allow:
            e = entry.strip()
            if not e:
                continue
            port = None
            host = e
            if e.startswith("["):  # [v6]:port
                host, _, rest = e[1:].partition("]")
                port = int(rest[1:]) if rest.startswith(":") and rest[1:].isdigit() else None
            elif e.count(":") == 1:
                host, _, p = e.partition(":")
                port = int(p) if p.isdigit() else None
            try:
                self.nets.append((ipaddress.ip_network(host, strict=False), port))
                continue
            except ValueError:
                pass
            ip = _literal_ip(host)
            if ip is not None:
                self.nets.append((ipaddress.ip_network(ip), port))
            else:
                self.names.append((host.lower().rstrip("."), port))

    def _allowed_name(self, host: str, port: int) -> bool:
        return any(n == host and (p is None or p == port) for n, p in self.names)

    def _allowed_ip(self, ip, port: int) -> bool:
        return any(ip.version == net.version and ip in net and (p is None or p == port) for net, p in self.nets)

    def check(self, url: str, resolve: bool = True) -> str:
        """The normalised URL, or :class:`TargetRefused`."""
        import socket

        try:
            u = httpx.URL(url)
        except Exception as e:
            raise TargetRefused(f"invalid URL: {e}") from None
        if u.scheme not in ("http", "https") or not u.host:
            raise TargetRefused("a webhook URL must be http:// or https:// with a host")
        host = u.host.lower().rstrip(".")
        port = u.port or (443 if u.scheme == "https" else 80)
        hint = "; an operator who means it can allow it with the webhook_allow setting"
        if self._allowed_name(host, port):
            return str(u)
        ip = _literal_ip(host)
        if ip is not None:
            if _internal(ip) and not self._allowed_ip(ip, port):
                raise TargetRefused(
                    f"the webhook target {host} is an internal address (loopback, private, link-local or reserved){hint}"
                )
            return str(u)
        if host in METADATA_NAMES or host.endswith(_INTERNAL_SUFFIXES) or "." not in host:
            raise TargetRefused(f"the webhook target {host} is a local or metadata name{hint}")
        if resolve:
            try:
                infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
            except OSError:
                raise TargetRefused(f"the webhook target {host} does not resolve") from None
            for info in infos:
                a = _literal_ip(info[4][0].split("%", 1)[0])
                if a is None or (_internal(a) and not self._allowed_ip(a, port)):
                    raise TargetRefused(f"the webhook target {host} resolves to an internal address{hint}")
        return str(u)


def validate_url(url: str, allow: list[str] | tuple[str, ...] = ()) -> str:
    """The normalised URL if the policy (:class:`TargetPolicy` with ``allow``) accepts it."""
    return TargetPolicy(allow).check(url)


# What the API says about a failed attempt: the same whatever happened (a refused connection, a
# time-out, a 404 or a 500), so the deliveries cannot be used to scan ports; the daemon's log
# has the actual reason.
NOT_DELIVERED = "not delivered: no 2xx answer within webhook_timeout (the station's log has the reason)"
MAX_SENDERS = 16


class Dispatcher:
    """Turns new events into deliveries (one thread in the daemon) and sends them from one queue
    per webhook: each target is drained by a thread of its own (at most MAX_SENDERS at once),
    with short time-outs, and a target that failed is held back for a while (2, 4, ... 60 s)
    before its next delivery is tried, so a receiver that never answers delays no other."""

    def __init__(self, settings: ServiceSettings, db: Database, period: float = 0.5):
        self.s = settings
        self.db = db
        self.period = period
        self.policy = TargetPolicy(settings.webhook_allow)
        self.box = SecretBox(settings.resolved_secret_key_file)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        t = settings.webhook_timeout
        self._client = httpx.Client(
            timeout=httpx.Timeout(t, connect=min(2.0, t)), follow_redirects=False, trust_env=False
        )
        self._senders: dict[int, threading.Thread] = {}
        self._hold: dict[
            int, tuple[float, int]
        ] = {}  # webhook id -> (monotonic time before which it waits, failures in a row)
        self._lock = threading.Lock()

    def start(self) -> None:
        if n := seal_stored_secrets(self.db, self.box):
            log.info("sealed %d webhook secret(s) stored in the clear by an earlier version", n)
        self._thread = threading.Thread(target=self._loop, name="webhooks", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        deadline = time.monotonic() + 1.0
        for t in list(self._senders.values()):
            t.join(
                timeout=max(0.0, deadline - time.monotonic())
            )  # a sender stuck on a dead receiver is a daemon thread: not waited for
        self._client.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.fan_out()
                self._start_senders()
            except Exception:
                log.exception("webhook dispatch")
            self._stop.wait(self.period)

    def fan_out(self) -> int:
        """Create deliveries for events newer than each webhook's cursor; returns how many."""
        made = 0
        with self.db.read() as db:  # most of the time there is nothing new: no write transaction then
            behind = db.scalar(sa.select(sa.func.min(Webhook.last_event_id)).where(Webhook.active.is_(True)))
            if behind is None or db.scalar(sa.select(Event.id).where(Event.id > behind).limit(1)) is None:
                return 0
        with self.db.write() as db:
            for w in db.scalars(sa.select(Webhook).where(Webhook.active.is_(True))):
                evs = list(db.scalars(sa.select(Event).where(Event.id > w.last_event_id).order_by(Event.id).limit(500)))
                for ev in evs:
                    if w.event_types and not any(ev.type.startswith(t) for t in w.event_types):
                        continue
                    db.add(WebhookDelivery(webhook_id=w.id, event_id=ev.id, next_attempt_at=utcnow()))
                    made += 1
                if evs:
                    w.last_event_id = evs[-1].id
        return made

    def _start_senders(self) -> None:
        with self.db.read() as db:
            due = list(
                db.scalars(
                    sa.select(WebhookDelivery.webhook_id)
                    .where(WebhookDelivery.state == "pending", WebhookDelivery.next_attempt_at <= utcnow())
                    .distinct()
                )
            )
        now = time.monotonic()
        with self._lock:
            self._senders = {k: t for k, t in self._senders.items() if t.is_alive()}
            for wid in due:
                if wid in self._senders or self._hold.get(wid, (0.0, 0))[0] > now:
                    continue
                if len(self._senders) >= MAX_SENDERS:
                    break
                t = threading.Thread(target=self._drain, args=(wid,), name=f"webhook-{wid}", daemon=True)
                self._senders[wid] = t
                t.start()

    def _drain(self, webhook_id: int) -> None:
        try:
            while not self._stop.is_set() and self.send_due(limit=20, webhook_id=webhook_id) == 20:
                if self._hold.get(webhook_id, (0.0, 0))[0] > time.monotonic():
                    return
        except Exception:
            log.exception("webhook %s dispatch", webhook_id)

    def _post(self, url: str, body: bytes, headers: dict) -> tuple[int | None, str | None]:
        """(HTTP status or None, the actual reason it failed or None)."""
        try:
            self.policy.check(url)  # again at delivery: a name may resolve elsewhere by now
        except TargetRefused as e:
            return None, f"refused by the webhook policy: {e}"
        try:
            r = self._client.post(url, content=body, headers=headers)
        except httpx.HTTPError as e:
            return None, f"{type(e).__name__}: {e}"
        if 200 <= r.status_code < 300:
            return r.status_code, None
        return r.status_code, f"HTTP {r.status_code}"

    def send_due(self, limit: int = 50, webhook_id: int | None = None) -> int:
        """POST the deliveries that are due (of one webhook, or all); returns how many were tried.
        After a failure the rest of that webhook's deliveries wait (it is held back)."""
        with self.db.read() as db:
            q = sa.select(WebhookDelivery).where(
                WebhookDelivery.state == "pending", WebhookDelivery.next_attempt_at <= utcnow()
            )
            if webhook_id is not None:
                q = q.where(WebhookDelivery.webhook_id == webhook_id)
            due = [(d.id, d.webhook_id, d.event_id) for d in db.scalars(q.order_by(WebhookDelivery.id).limit(limit))]
            hooks = (
                {
                    w.id: (w.url, w.secret, w.active)
                    for w in db.scalars(sa.select(Webhook).where(Webhook.id.in_({x[1] for x in due})))
                }
                if due
                else {}
            )
            evs = (
                {e.id: as_dict(e) for e in db.scalars(sa.select(Event).where(Event.id.in_({x[2] for x in due})))}
                if due
                else {}
            )
        tried = 0
        failed_hooks: set[int] = set()
        for did, wid, eid in due:
            if self._stop.is_set():
                break
            if wid in failed_hooks:
                continue
            tried += 1
            url, secret, active = hooks.get(wid, (None, None, False))
            ev = evs.get(eid)
            status, error = None, None
            if not active or ev is None:
                error = "webhook removed or disabled"
            else:
                body = json.dumps(ev, separators=(",", ":")).encode()
                try:
                    key = (
                        self.box.unseal(secret) if SecretBox.is_sealed(secret) else secret
                    )  # in the clear: not sealed yet by start()
                except SecretUnreadable as e:
                    status, error = None, f"its secret cannot be read: {e}"
                else:
                    headers = {"content-type": "application/json", "x-layerscan-event": ev["type"], "x-layerscan-delivery": str(did),
                               "x-layerscan-signature": signature(key, body), "user-agent": "layerscan-station"}  # fmt: skip
                    status, error = self._post(url, body, headers)
                if error is not None:
                    log.info("webhook %s delivery %s to %s failed: %s", wid, did, mask_url(url), error)
            with self._lock:
                if error is None:
                    self._hold.pop(wid, None)
                elif active and ev is not None:
                    n = self._hold.get(wid, (0.0, 0))[1] + 1
                    self._hold[wid] = (time.monotonic() + min(2.0**n, 60.0), n)
                    failed_hooks.add(wid)
            with self.db.write() as db:
                d = db.get(WebhookDelivery, did)
                if d is None:  # removed while it was being sent (its subject or webhook was deleted)
                    continue
                d.attempts += 1
                if error is None:
                    d.last_status, d.last_error = status, None
                    d.state, d.delivered_at = "delivered", utcnow()
                else:
                    d.last_status = None
                    d.last_error = "webhook removed or disabled" if (not active or ev is None) else NOT_DELIVERED
                    if not active or ev is None or d.attempts >= self.s.webhook_max_attempts:
                        d.state = "failed"
                    else:
                        d.next_attempt_at = utcnow() + dt.timedelta(seconds=min(2.0**d.attempts, 600.0))
        return tried
