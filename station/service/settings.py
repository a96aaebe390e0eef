"""Settings of the station service.

Every field can be set, highest priority first, by:

1. keyword arguments to :func:`load_settings` (what the command line passes),
2. an environment variable ``LAYERSCAN_<FIELD>`` (``LAYERSCAN_DATABASE_URL=postgresql://...``),
3. a TOML file named by ``LAYERSCAN_CONFIG`` (or ``config_file=``), keys as the field names,
4. the defaults below: one booth PC, nothing else running.

The embedded defaults put everything under ``data_dir``::

    data_dir/station.db        metadata (SQLite, WAL)
    data_dir/station.key       the key that seals webhook secrets in the database (secret_key_file)
    data_dir/queue.db          the Huey job queue (SQLite storage)
    data_dir/artifacts/        the artifact store (write-once, content-addressed folders)
    data_dir/virtual_subject/  the virtual subject, when ``camera = "virtual"``
    data_dir/station.lock      held by the running daemon

Motion clips for the animation preview come from ``mocap_dir`` (default: ``../shared/data/mocap``
beside the checkout, where the project's real clips are); operators may also upload a BVH.

Scaled out: ``database_url = "postgresql://user@host/db"`` (psycopg 3) and ``queue_url =
"redis://host:6379/0"``, with ``data_dir`` on storage every worker shares.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict, TomlConfigSettingsSource

ENV_PREFIX = "LAYERSCAN_"
CONFIG_ENV = "LAYERSCAN_CONFIG"
SECRET_FIELDS = ("bootstrap_admin_token",)


class ServiceSettings(BaseSettings):
    """The station service's settings (see the module docstring for where they come from)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", validate_default=True)

    # Where things live.
    data_dir: Path = Field(
        Path("data"), description="Root of the database file, the queue file and the artifact store."
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL of the metadata database; default sqlite:///DATA_DIR/station.db. postgresql://... uses psycopg 3.",
    )
    queue_url: str | None = Field(
        None,
        description="Job queue: sqlite:///PATH (Huey SQLite storage, default DATA_DIR/queue.db) or redis://HOST:PORT/DB.",
    )
    queue_name: str = Field(
        "layerscan", description="Huey queue name (several stations may share one Redis with different names)."
    )

    # The API.
    host: str = Field("127.0.0.1", description="Address uvicorn listens on.")
    port: int = Field(
        8470, ge=0, le=65535, description="Port uvicorn listens on (0 = any free port, printed at start)."
    )
    max_upload_bytes: int = Field(1024**3, gt=0, description="Largest accepted upload (a zipped Rotation), bytes.")
    max_unpacked_bytes: int = Field(
        2 * 1024**3,
        gt=0,
        description="Largest total size of an uploaded archive once unpacked, bytes (a 30 s rotation at 30 fps is about 0.3 GB).",
    )
    max_concurrent_uploads: int = Field(
        2,
        ge=1,
        le=64,
        description="Rotation and clip uploads received at once; more are refused with 429 (Retry-After).",
    )
    min_free_bytes: int = Field(
        1024**3,
        ge=0,
        description="Free space the artifact store's file system keeps: an upload that would leave less is refused (507).",
    )
    max_body_bytes: int = Field(
        8 * 1024**2,
        gt=0,
        description="Largest request body of the other routes (JSON), bytes; checked before it is read.",
    )
    cors_origins: list[str] = Field(
        default_factory=list, description="Browser origins allowed to call the API (the web UI served elsewhere)."
    )
    allowed_hosts: list[str] = Field(
        default_factory=list,
        description="Host names or addresses (no port; *.example.org for its subdomains, * for any) that requests may name in their Host header besides the loopback ones (localhost, 127.x.x.x, [::1]), which are always accepted. Empty: a station listening on a loopback address answers only to loopback names (a web page whose name was made to resolve to 127.0.0.1, DNS rebinding, is refused with 421); one listening on other addresses answers any name. Not empty: enforced wherever it listens.",
    )
    read_cache_seconds: float = Field(
        1.0,
        ge=0,
        le=60,
        description="Life of a cached answer to a polling read (GET /devices: at most 0.25 s; GET /sessions), twice that while it is being made again; any change made through this process drops them at once, so this bounds only how late the booth's own progress or another replica's writes show. 0: no cache.",
    )
    audit_window_seconds: float = Field(
        60.0,
        gt=0,
        le=3600,
        description="Repeated reads and refusals (same client, token, method, path and status) within this many seconds make one audit row and one with their count.",
    )
    forwarded_allow_ips: list[str] = Field(
        default_factory=list,
        description="Proxies whose X-Forwarded-For / X-Forwarded-Proto are believed (addresses or CIDRs); empty: none, the audit log records the peer's own address.",
    )
    bootstrap_admin_token: str | None = Field(
        None,
        description="If set, an admin token with exactly this secret is ensured at start (for containers); format lsk_<8>_<32>.",
    )

    # Devices.
    devices: bool = Field(
        True,
        description="This process owns the booth's camera and turntable (False for an API replica without devices).",
    )
    camera: str = Field(
        "virtual", description="virtual (a virtual subject under DATA_DIR), virtual:SUBJECT_DIR, or oakd[:DEVICE_ID]."
    )
    calibration_camera: str | None = Field(
        None, description="Camera for axis calibration; default: virtual:board for a virtual camera, else the camera."
    )
    turntable: str = Field(
        "simulated", description="simulated (GRBL firmware on a pseudo-terminal) or the controller's serial port."
    )
    time_scale: float = Field(1.0, gt=0, description="Turntable seconds per host second (simulated turntable only).")
    fps: float = Field(30.0, gt=0, description="Camera frames per turntable second.")
    capture_seconds: float = Field(30.0, gt=0, description="Duration of one revolution, turntable seconds.")
    virtual_subject_seed: int = Field(1, description="Seed of the virtual subject built when camera = virtual.")
    virtual_subject_layers: str = Field(
        "tshirt,trousers,coat", description="Garments of that virtual subject, innermost first."
    )

    # Fusion (the fuse stage).
    fusion_voxel_size: float = Field(0.004, gt=0, description="TSDF voxel size, metres.")
    fusion_frame_step: int = Field(2, ge=1, description="Integrate every n-th frame.")
    fusion_icp_every: int = Field(
        0, ge=0, description="Axis-constrained ICP on every n-th integrated frame (0 = motor angles)."
    )
    fusion_target_vertices: int = Field(
        60000, ge=0, description="Decimate scans to about this many vertices (0 = keep)."
    )
    fusion_live_deadline: float = Field(
        120.0,
        gt=0,
        le=3600,
        description="Host seconds the live fusion has, once the turn ends, to write the Scan; past them (or when its process dies) the fuse job goes to a worker, which fuses the stored Rotation.",
    )
    fusion_live: bool = Field(
        True,
        description="Fuse the frames while the rotation is captured (a fusion process beside the daemon); the Scan is then ready seconds after the turn, and a fused preview shows during it. Off: the fuse job runs on a worker after the capture.",
    )

    # Animation (the animate stage and the clip library).
    mocap_dir: Path = Field(
        default_factory=lambda: default_mocap_dir(),
        description="Folder of BVH clips offered for animation (its *.bvh files).",
    )
    max_clip_bytes: int = Field(64 * 1024**2, gt=0, description="Largest accepted BVH upload, bytes.")
    animation_max_seconds: float = Field(
        10.0,
        gt=0,
        le=600,
        description="Longest stretch of a clip an animation job bakes (a request without seconds gets this much).",
    )

    # Jobs.
    embedded_worker: bool = Field(True, description="The daemon starts and supervises one worker process itself.")
    worker_threads: int = Field(1, ge=1, le=64, description="Jobs one worker process runs at once.")
    job_max_attempts: int = Field(
        3, ge=1, description="Attempts before a job is failed for good (a crash counts as one)."
    )
    job_retry_delay: float = Field(
        5.0, ge=0, description="Seconds before the first retry; doubled at each further attempt."
    )
    job_lease_seconds: float = Field(
        30.0, gt=0, description="A running job whose worker has not renewed its lease for this long is taken over."
    )

    # Webhooks.
    webhook_timeout: float = Field(
        5.0,
        gt=0,
        le=60,
        description="Seconds to wait for a webhook receiver (connecting: at most 2 of them); each receiver has a queue of its own, so a slow one delays no other.",
    )
    webhook_max_attempts: int = Field(8, ge=1, description="Deliveries tried before one is given up.")
    secret_key_file: Path | None = Field(
        None,
        description="The station key that seals the webhook secrets in the database (made at first start, 0600); default DATA_DIR/station.key, beside station.db. Keep it out of the database's backups (a backup with both opens the secrets); lost, webhooks must be registered again.",
    )
    webhook_allow: list[str] = Field(
        default_factory=list,
        description="Webhook targets allowed although they are loopback, private, link-local or otherwise internal: host names, addresses or CIDRs (10.0.0.0/8), each optionally with :PORT. Empty: only public addresses.",
    )

    log_level: str = Field("info", description="debug, info, warning or error.")

    @field_validator("data_dir", "mocap_dir", "secret_key_file")
    @classmethod
    def _absolute(cls, v: Path | None) -> Path | None:
        return None if v is None else Path(os.path.abspath(os.path.expanduser(v)))

    @field_validator("allowed_hosts")
    @classmethod
    def _hosts(cls, v: list[str]) -> list[str]:
        import ipaddress

        out = []
        for h in v:
            h = h.strip().lower().rstrip(".").removeprefix("[").removesuffix("]")
            name = h[2:] if h.startswith("*.") else h
            try:
                out.append(
                    str(ipaddress.ip_address(h))
                )  # an address, IPv6 too (as a Host header gives it, without brackets)
                continue
            except ValueError:
                pass
            if h != "*" and (not name or any(c in name for c in "/:@ *[]") or name.startswith(".")):
                raise ValueError(
                    f"allowed_hosts entry {h!r}: a host name or address without a port (*.example.org for subdomains, * for any)"
                )
            out.append(h)
        return out

    @field_validator("log_level")
    @classmethod
    def _level(cls, v: str) -> str:
        v = v.lower()
        if v not in ("debug", "info", "warning", "error"):
            raise ValueError("log_level must be debug, info, warning or error")
        return v

    @field_validator("bootstrap_admin_token")
    @classmethod
    def _token_format(cls, v: str | None) -> str | None:
        if v == "":
            return None  # an empty variable (compose's ${X:-}) means none
        if v is not None:
            from station.service.auth import parse_token

            parse_token(v)  # raises ValueError naming the format
        return v

    @model_validator(mode="after")
    def _check_urls(self) -> ServiceSettings:
        db = self.resolved_database_url
        if not (db.startswith("sqlite") or db.startswith("postgresql")):
            raise ValueError(f"database_url {db!r}: use sqlite:///PATH or postgresql://USER@HOST/DB")
        q = self.resolved_queue_url
        if not (q.startswith("sqlite:///") or q.startswith("redis://") or q.startswith("rediss://")):
            raise ValueError(f"queue_url {q!r}: use sqlite:///PATH or redis://HOST:PORT/DB")
        if self.turntable != "simulated" and self.time_scale != 1.0:
            raise ValueError("time_scale only applies to the simulated turntable; use 1.0 with a real one")
        return self

    # Derived values.
    @property
    def resolved_database_url(self) -> str:
        url = self.database_url or f"sqlite:///{self.data_dir / 'station.db'}"
        if url.startswith("postgresql://") or url.startswith("postgres://"):
            url = "postgresql+psycopg://" + url.split("://", 1)[1]
        return url

    @property
    def resolved_queue_url(self) -> str:
        return self.queue_url or f"sqlite:///{self.data_dir / 'queue.db'}"

    @property
    def resolved_secret_key_file(self) -> Path:
        return self.secret_key_file or self.data_dir / "station.key"

    @property
    def artifacts_dir(self) -> Path:
        return self.data_dir / "artifacts"

    @property
    def virtual_subject_dir(self) -> Path:
        return self.data_dir / "virtual_subject"

    def public_dict(self) -> dict[str, Any]:
        """The settings with secrets and passwords in URLs masked: safe to print or serve."""
        d = self.model_dump(mode="json")
        for k in SECRET_FIELDS:
            if d.get(k):
                d[k] = "***"
        d["database_url"] = mask_url(self.resolved_database_url)
        d["queue_url"] = mask_url(self.resolved_queue_url)
        return d

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        path = os.environ.get(CONFIG_ENV)
        if path:
            if not Path(path).is_file():
                raise ValueError(f"{CONFIG_ENV}={path}: no such file")
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=Path(path)))
        return tuple(sources)


def default_mocap_dir() -> Path:
    """``shared/data/mocap`` beside the checkout (the project's real clips: ``<project>/../shared``)."""
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap"


def mask_url(url: str) -> str:
    """``scheme://user:secret@host/db`` -> ``scheme://user:***@host/db``."""
    head, sep, rest = url.partition("://")
    if not sep or "@" not in rest:
        return url
    creds, _, tail = rest.rpartition("@")
    user, colon, _ = creds.partition(":")
    return f"{head}://{user}{':***' if colon else ''}@{tail}"


def load_settings(config_file: str | Path | None = None, **overrides: Any) -> ServiceSettings:
    """Settings from overrides, the environment, the TOML file and the defaults (in that order).

    ``None`` overrides are ignored (an option the user did not give).
    Raises:
        ValueError: a value is invalid; the message names the field.
    """
    from pydantic import ValidationError

    given = {k: v for k, v in overrides.items() if v is not None}
    old = os.environ.get(CONFIG_ENV)
    try:
        if config_file is not None:
            os.environ[CONFIG_ENV] = str(config_file)
        return ServiceSettings(**given)
    except ValidationError as e:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in err['loc']) or 'settings'}: {err['msg']}" for err in e.errors()
        )
        raise ValueError(f"invalid settings: {problems}") from None
    finally:
        if config_file is not None:
            if old is None:
                os.environ.pop(CONFIG_ENV, None)
            else:
                os.environ[CONFIG_ENV] = old
