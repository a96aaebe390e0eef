"""Artifact folders written atomically: everything goes into a hidden temporary folder beside the
target, which is renamed into place only when all of it is written, so a reader never sees half a
folder and a failure leaves the previous one as it was."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def check_replaceable(out_dir: Path, marker: str, what: str, kind: str | None = None) -> None:
    """FileExistsError unless ``out_dir`` is absent, empty, or a ``what`` folder (holding
    ``marker``, whose JSON "kind" is ``kind`` when given): the folders :func:`staged_folder` may replace."""
    if out_dir.exists() and any(out_dir.iterdir()):
        doc = out_dir / marker
        same = doc.exists()
        if same and kind is not None:
            try:
                same = json.loads(doc.read_text()).get("kind") == kind
            except (json.JSONDecodeError, OSError):
                same = False
        if not same:
            raise FileExistsError(
                f"{out_dir} exists, is not empty and is not a {what} folder; refusing to overwrite it"
            )


def read_document(path: Path) -> tuple[dict | None, object]:
    """(the JSON object in ``path``, its "kind"); (None, None) when the file holds JSON that is not
    an object.  ValueError naming the file when it is not JSON: the first step of every format's reader."""
    try:
        doc = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    return (doc, doc.get("kind")) if isinstance(doc, dict) else (None, None)


@contextlib.contextmanager
def staged_folder(out_dir: str | Path, marker: str, what: str, kind: str | None = None) -> Iterator[Path]:
    """Yield an empty temporary folder; on a normal exit it replaces ``out_dir``.

    An existing, non-empty ``out_dir`` is replaced only when it holds ``marker`` (and, with
    ``kind``, that JSON file's "kind" is ``kind``): anything else raises FileExistsError naming
    ``what`` the folder should have been.  On an exception the temporary folder is removed.
    """
    out_dir = Path(out_dir)
    check_replaceable(out_dir, marker, what, kind)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        yield tmp
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def atomic_write(path: str | Path) -> Iterator[Path]:
    """Yield a temporary file name beside ``path`` (not yet created, with ``path``'s suffix, since
    some writers choose the format by it); on a normal exit the file written there replaces
    ``path`` by a rename, so a reader sees the old file or the new one, never half of one.  On an
    exception, or when nothing was written, the temporary file is removed and ``path`` is left as it
    was.  The parent folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(path: str | Path, doc: object) -> None:
    """Write ``doc`` as indented JSON to ``path`` atomically (:func:`atomic_write`)."""
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, as hex (read in 1 MiB pieces)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()
