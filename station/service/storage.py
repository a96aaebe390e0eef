"""The artifact store: write-once folders under ``DATA_DIR/artifacts``, named by their content.

Layout::

    artifacts/.staging/<label>-<random>/      work in progress (a capture, a job attempt, an upload)
    artifacts/<kind>/<h[:2]>/<h>/              a finished artifact: its files, never edited

``h`` is the folder's content hash: SHA-256 over the sorted lines ``<relative path> NUL <SHA-256 of
the file> NUL <size> LF``.  Producing a folder always happens in staging; :meth:`ArtifactStore.ingest`
hashes it and renames it into place (or drops it if an identical folder is already there), so a
crash leaves at most a staging folder, which :meth:`ArtifactStore.clean_staging` removes.

At rest, everything is the station user's alone: the store's folders are 0700 and its files
0600 whatever wrote them (:meth:`ArtifactStore.ingest` sets the modes of each folder it takes in),
and the station's processes run with :func:`keep_private`'s umask, so what they write before an
ingest (staging, the queue, spools) is private too.

Paths from requests: :meth:`ArtifactStore.member` turns an artifact's relative path plus a member
name from a URL into a file, refusing anything that is absolute, climbs with ``..``, holds a NUL
or backslash, is hidden, or resolves (through a symlink) outside the artifact's folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import tempfile
import time
from pathlib import Path, PurePosixPath

from pipeline.folders import file_sha256

MEDIA_TYPES = {
    ".ply": "application/octet-stream",
    ".json": "application/json",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".csv": "text/csv",
    ".npy": "application/octet-stream",
    ".npz": "application/octet-stream",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
    ".bvh": "application/octet-stream",
    ".txt": "text/plain",
}


PRIVATE_UMASK = 0o077  # files 0600, folders 0700
PRIVATE_FILE, PRIVATE_DIR = 0o600, 0o700


def keep_private() -> int:
    """Give this process the umask under which what it creates is its user's alone (the daemon
    and the workers call it first: subjects' scans are personal data); returns the one before."""
    return os.umask(PRIVATE_UMASK)


def make_private(root: Path) -> None:
    """Folders under ``root`` (and it) 0700, files 0600; symbolic links are left alone (an
    artifact holds none: :func:`folder_hash` refuses them)."""
    os.chmod(root, PRIVATE_DIR)
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames:
            p = os.path.join(dirpath, name)
            if not os.path.islink(p):
                os.chmod(p, PRIVATE_DIR)
        for name in filenames:
            p = os.path.join(dirpath, name)
            if not os.path.islink(p):
                os.chmod(p, PRIVATE_FILE)


class UnsafePath(ValueError):
    """A path from outside (a URL, an archive member) that would leave its folder, or is malformed."""


@dataclasses.dataclass(frozen=True)
class Stored:
    """A folder once ingested: its path relative to the store root, hash, total size, file count."""

    path: str
    content_hash: str
    size_bytes: int
    file_count: int


def folder_hash(root: Path) -> tuple[str, int, int]:
    """(content hash, total bytes, file count) of a folder of regular files (see module doc).

    Raises:
        UnsafePath: the folder holds a symlink or something that is not a file or folder.
    """
    lines = []
    total = 0
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in dirnames:
            if (Path(dirpath) / name).is_symlink():
                raise UnsafePath(f"{Path(dirpath) / name}: artifacts hold regular files only (a symlinked folder)")
        for name in sorted(filenames):
            p = Path(dirpath) / name
            if p.is_symlink() or not p.is_file():
                raise UnsafePath(f"{p}: artifacts hold regular files only")
            rel = p.relative_to(root).as_posix()
            size = p.stat().st_size
            total += size
            lines.append(f"{rel}\0{file_sha256(p)}\0{size}\n")
    lines.sort()
    return hashlib.sha256("".join(lines).encode()).hexdigest(), total, len(lines)


def safe_relative(name: str) -> PurePosixPath:
    """A member name from outside as a clean relative POSIX path, or :class:`UnsafePath`."""
    if not name or "\0" in name or "\\" in name:
        raise UnsafePath(f"invalid path {name[:100]!r}")
    if len(name) > 1024:
        raise UnsafePath(f"invalid path {name[:60]!r}...: longer than 1024 characters")
    p = PurePosixPath(name)
    if p.is_absolute() or name.startswith("/"):
        raise UnsafePath(f"invalid path {name!r}: absolute")
    parts = [x for x in p.parts if x not in ("", ".")]
    if not parts:
        raise UnsafePath(f"invalid path {name!r}")
    for part in parts:
        if len(part.encode("utf-8", "surrogatepass")) > 255:
            raise UnsafePath(f"invalid path {name[:60]!r}...: a name longer than 255 bytes")
        if part == ".." or part.startswith("."):
            raise UnsafePath(f"invalid path {name!r}: '..' and hidden names are not allowed")
        if ":" in part and len(part) >= 2 and part[1] == ":":
            raise UnsafePath(f"invalid path {name!r}: drive letters are not allowed")
    return PurePosixPath(*parts)


class ArtifactStore:
    """The artifact tree under ``root`` (see the module docstring)."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()
        self.staging_root = self.root / ".staging"
        self.staging_root.mkdir(parents=True, exist_ok=True, mode=PRIVATE_DIR)
        for p in (self.root, self.staging_root):
            os.chmod(p, PRIVATE_DIR)  # also a store made by an older version, or under a looser umask

    def staging(self, label: str) -> Path:
        """A new, empty staging folder whose name starts with ``label-``."""
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in label)
        return Path(tempfile.mkdtemp(prefix=f"{safe}-", dir=self.staging_root))

    def ingest(self, folder: Path, kind: str) -> Stored:
        """Move a finished staging folder into place under its content hash; returns where it went.

        If an identical folder is already stored, the staging one is removed and the stored one
        returned.
        """
        if not kind.isidentifier():
            raise ValueError(f"artifact kind {kind!r}: letters, digits and underscores only")
        folder = Path(folder)
        digest, size, count = folder_hash(folder)
        if count == 0:
            raise ValueError(f"{folder}: an artifact needs at least one file")
        rel = f"{kind}/{digest[:2]}/{digest}"
        final = self.root / rel
        make_private(folder)  # files copied in keep their source's mode (shutil.copy2): not here
        for p in (final.parent.parent, final.parent):
            p.mkdir(exist_ok=True, mode=PRIVATE_DIR)
        if final.exists():
            shutil.rmtree(folder, ignore_errors=True)
        else:
            try:
                os.rename(folder, final)
            except OSError:
                if not final.exists():  # anything but a concurrent identical ingest
                    raise
                shutil.rmtree(folder, ignore_errors=True)
        return Stored(rel, digest, size, count)

    def folder(self, rel: str) -> Path:
        """The folder of a stored artifact (``rel`` comes from the database, still checked)."""
        p = (self.root / safe_relative(rel)).resolve()
        if not p.is_relative_to(self.root) or p == self.root:
            raise UnsafePath(f"artifact path {rel!r} is outside the store")
        return p

    def member(self, rel: str, name: str) -> Path:
        """The file ``name`` (from a request) inside artifact ``rel``.

        Raises:
            UnsafePath: ``name`` is malformed or leads outside the artifact.
            FileNotFoundError: no such file in the artifact.
        """
        base = self.folder(rel)
        try:
            target = (base / safe_relative(name)).resolve()
            if not target.is_relative_to(base):
                raise UnsafePath(f"invalid path {name[:100]!r}: outside the artifact")
            if not target.is_file():
                raise FileNotFoundError(name)
        except (OSError, ValueError) as e:  # a name the file system refuses (too long, not encodable): no such file
            if isinstance(e, (UnsafePath, FileNotFoundError)):
                raise
            raise FileNotFoundError(name[:100]) from None
        return target

    def files(self, rel: str) -> list[dict]:
        """[{path, size, media_type}] of an artifact, sorted by path."""
        base = self.folder(rel)
        out = []
        for p in sorted(base.rglob("*")):
            if p.is_file():
                out.append(
                    {"path": p.relative_to(base).as_posix(), "size": p.stat().st_size, "media_type": media_type(p.name)}
                )
        return out

    def clean_staging(self, prefix: str = "", older_than: float = 0.0) -> list[str]:
        """Remove staging folders whose name starts with ``prefix`` and that were last changed more
        than ``older_than`` seconds ago; returns their names."""
        removed = []
        now = time.time()
        for p in self.staging_root.iterdir():
            if p.name.startswith(prefix) and now - p.stat().st_mtime >= older_than:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(p.name)
        return removed


def media_type(name: str) -> str:
    return MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")
