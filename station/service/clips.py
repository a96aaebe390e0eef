"""Motion clips for the ``animate`` stage: the station's clip library and uploaded BVH files.

A clip is named by its id:

- a library clip by its file name in the ``mocap_dir`` setting (``cmu_01_01.bvh``; the folder's
  ``*.bvh`` files, not its subfolders);
- an uploaded clip by ``upload:<artifact id>``: a ``clip`` artifact of the session (``POST
  /sessions/{id}/clips``), checked when it arrives (it must parse and drive the body model's
  skeleton) so that a malformed file is refused with the parser's message instead of failing a job.

Before an animation is queued, a library clip is stored as a ``clip`` artifact of the session
too (its bytes copied into the artifact store, ``clip.bvh``): the job's inputs are then two
artifacts (the character and the clip), its inputs key holds the clip's content hash, and an
animation keeps pointing at the motion it was made from even if the library file is replaced.

A clip artifact's folder is one file, ``clip.bvh``; its meta: ``name``, ``source`` (library or
upload), ``frames``, ``fps``, ``duration_s`` ((frames - 1) / fps: the time of the last frame),
``joints``, ``warnings`` (what the parser recovered from), and for uploads the ``convention``
the retargeting recognised.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import threading
from functools import lru_cache
from pathlib import Path
from typing import Any

import sqlalchemy as sa

CLIP_FILE = "clip.bvh"
UPLOAD_PREFIX = "upload:"
# A library clip's file name (no folders, no hidden files) or upload:<artifact id> (9 digits at most:
# ids are 32-bit integers on PostgreSQL).
CLIP_ID_PATTERN = r"^(upload:[0-9]{1,9}|[A-Za-z0-9][A-Za-z0-9._ -]{0,126}\.[bB][vV][hH])$"
_CLIP_ID = re.compile(CLIP_ID_PATTERN)
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._ -]{0,126}$"


class ClipError(ValueError):
    """A clip that cannot be used (unreadable, not a humanoid); the message is the parser's."""


@lru_cache(maxsize=1)
def _model():
    from pipeline.body.model import BodyModel

    return BodyModel.load()


def describe_text(text: str, source: str, check_humanoid: bool) -> dict[str, Any]:
    """Parse a BVH text and say what it holds: frames, fps, duration_s, joints, warnings (and,
    when ``check_humanoid``, the convention its joints were recognised as after retargeting it
    onto the body model's skeleton).

    Raises:
        ClipError: the parser's or the retargeter's message (file and line named).
    """
    from pipeline.mocap import parse_bvh, retarget

    try:
        clip = parse_bvh(text, source=source)
        out: dict[str, Any] = {"frames": clip.n_frames, "fps": float(clip.fps), "duration_s": float((clip.n_frames - 1) * clip.frame_time),
                               "joints": clip.n_joints, "warnings": list(clip.warnings)}  # fmt: skip
        if check_humanoid:
            motion = retarget(clip, _model())
            out["convention"] = motion.report.convention
            out["warnings"] += [w for w in motion.report.warnings if w not in out["warnings"]]
    except ValueError as e:  # BVHError and RetargetError are ValueErrors; so are the unit and axis checks
        raise ClipError(str(e)) from None
    return out


def describe_bytes(data: bytes, source: str, check_humanoid: bool) -> dict[str, Any]:
    """:func:`describe_text` on raw bytes, refusing binary data as ``read_bvh`` does."""
    if not data.strip():
        raise ClipError(f"{source}: empty file")
    if b"\x00" in data[:4096].rstrip(b"\x00"):
        raise ClipError(f"{source}: not a text file (binary data)")
    return describe_text(data.decode("utf-8", errors="replace"), source, check_humanoid)


# --- the library folder ------------------------------------------------------------------------

_LIBRARY_CACHE: dict[tuple[str, int, int], dict[str, Any]] = {}
_LOCK = threading.Lock()


def is_clip_id(clip_id: str) -> bool:
    return bool(_CLIP_ID.match(clip_id))


def library_file(mocap_dir: Path, name: str) -> Path | None:
    """The library clip ``name`` (a plain file name) inside ``mocap_dir``, or None when there is
    none.  A name with a folder in it, a hidden name or a link that leads out of the folder is
    not a library clip."""
    if name.startswith(UPLOAD_PREFIX) or not is_clip_id(name) or "/" in name or "\\" in name:
        return None
    root = Path(mocap_dir)
    if not root.is_dir():
        return None
    p = (root / name).resolve()
    if p.parent != root.resolve() or not p.is_file():
        return None
    return p


def library(mocap_dir: Path) -> list[dict[str, Any]]:
    """The library's clips, by name: [{id, name, source "library", frames, fps, duration_s,
    joints, warnings, error}] (``error``: why a file cannot be used; its figures are then None).

    Parsing is cached per file (path, size, modification time), so listing again costs a stat
    per file.
    """
    root = Path(mocap_dir)
    if not root.is_dir():
        return []
    out = []
    for p in sorted(root.iterdir(), key=lambda x: x.name.lower()):
        if not p.is_file() or not is_clip_id(p.name) or p.name.startswith(UPLOAD_PREFIX):
            continue
        st = p.stat()
        key = (str(p), st.st_size, st.st_mtime_ns)
        with _LOCK:
            doc = _LIBRARY_CACHE.get(key)
        if doc is None:
            try:
                doc = {**describe_bytes(p.read_bytes(), p.name, check_humanoid=False), "error": None}
            except (ClipError, OSError) as e:
                doc = {"frames": None, "fps": None, "duration_s": None, "joints": None, "warnings": [], "error": str(e)}
            with _LOCK:
                _LIBRARY_CACHE[key] = doc
        out.append({"id": p.name, "name": p.name, "source": "library", "artifact_id": None, **doc})
    return out


# --- clips as artifacts ------------------------------------------------------------------------


def clip_out(a) -> dict[str, Any]:
    """A ``clip`` artifact as the API shows a clip (ClipOut)."""
    m = a.meta or {}
    source = m.get("source", "upload")
    return {
        "id": f"{UPLOAD_PREFIX}{a.id}" if source == "upload" else str(m.get("name")), "name": str(m.get("name", CLIP_FILE)), "source": source,
        "artifact_id": a.id, "frames": m.get("frames"), "fps": m.get("fps"), "duration_s": m.get("duration_s"), "joints": m.get("joints"),
        "warnings": list(m.get("warnings", [])), "error": None,
    }  # fmt: skip


def store_clip(db, store, session_id: int, data: bytes | Path, meta: dict[str, Any]):
    """Store a BVH as a ``clip`` artifact of the session (layer 0); returns the Artifact row.

    Idempotent: the same bytes from the same source give the same row (inputs key = SHA-256 of
    source and content hash), so asking for a library clip twice, or uploading a file twice,
    stores it once.
    """
    from station.service.jobs import record_artifact

    staging = store.staging(f"clip-s{session_id}")
    try:
        target = staging / CLIP_FILE
        if isinstance(data, Path):
            shutil.copyfile(data, target)
        else:
            target.write_bytes(data)
        stored = store.ingest(staging, "clip")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    key = hashlib.sha256(f"clip:{meta['source']}:{stored.content_hash}".encode()).hexdigest()
    art, _ = record_artifact(
        db,
        session_id=session_id,
        scan_id=None,
        layer=0,
        kind="clip",
        stored=stored,
        inputs_key=key,
        meta=meta,
        job_id=None,
    )
    return art


def session_uploads(db, session_id: int) -> list:
    """The session's uploaded clip artifacts, newest first."""
    from station.service.models import Artifact

    rows = db.scalars(
        sa.select(Artifact)
        .where(Artifact.session_id == session_id, Artifact.kind == "clip")
        .order_by(Artifact.id.desc())
    )
    return [a for a in rows if (a.meta or {}).get("source") == "upload"]
