"""Unpacking uploaded archives (a zipped or tarred Rotation) without trusting them.

Every member name goes through :func:`station.service.storage.safe_relative` (no absolute paths,
no ``..``, no hidden names, no backslashes), links and device files are refused, the total
unpacked size and the member count are capped (a zip bomb stops at the cap, mid-member), and a
single top-level folder (``rot/manifest.json``) is stripped.
"""

from __future__ import annotations

import shutil
import tarfile
import zipfile
from pathlib import Path, PurePosixPath

from station.service.storage import UnsafePath, safe_relative


class ArchiveError(ValueError):
    """The upload is not an acceptable archive; the message says why."""


def _strip_common(names: list[PurePosixPath]) -> int:
    """1 if every member sits below one common top folder, else 0."""
    tops = {n.parts[0] for n in names}
    if len(tops) == 1 and all(len(n.parts) > 1 for n in names):
        return 1
    return 0


def unpack(archive: Path, dest: Path, max_bytes: int, max_files: int = 200_000) -> int:
    """Unpack a .zip or .tar[.gz|.bz2|.xz] into the empty folder ``dest``; returns the bytes written.

    Raises:
        ArchiveError: not an archive, an unsafe member (named), too large, too many members.
    """
    dest.mkdir(parents=True, exist_ok=True)
    if zipfile.is_zipfile(archive):
        return _unzip(archive, dest, max_bytes, max_files)
    try:
        is_tar = tarfile.is_tarfile(archive)
    except OSError:
        is_tar = False
    if is_tar:
        return _untar(archive, dest, max_bytes, max_files)
    raise ArchiveError("the upload is neither a zip nor a tar archive")


def _checked_names(raw: list[str]) -> list[PurePosixPath]:
    out = []
    for name in raw:
        try:
            out.append(safe_relative(name.rstrip("/")))
        except UnsafePath as e:
            raise ArchiveError(f"unsafe archive member: {e}") from None
    return out


def _copy(src, target: Path, budget: list[int]) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target, "xb") as out:
        while chunk := src.read(1 << 20):
            budget[0] -= len(chunk)
            if budget[0] < 0:
                raise ArchiveError("the archive unpacks to more than the station accepts (max_unpacked_bytes)")
            out.write(chunk)


def _unzip(archive: Path, dest: Path, max_bytes: int, max_files: int) -> int:
    budget = [max_bytes]
    try:
        with zipfile.ZipFile(archive) as z:
            infos = [i for i in z.infolist() if not i.is_dir()]
            if len(infos) > max_files:
                raise ArchiveError(f"the archive has {len(infos)} members; at most {max_files} are accepted")
            for i in infos:
                mode = (i.external_attr >> 16) & 0o170000
                if mode and mode != 0o100000:
                    raise ArchiveError(f"unsafe archive member {i.filename!r}: only regular files are accepted (no links)")
            names = _checked_names([i.filename for i in infos])
            strip = _strip_common(names)
            for i, n in zip(infos, names):
                target = dest.joinpath(*n.parts[strip:])
                with z.open(i) as src:
                    _copy(src, target, budget)
    except zipfile.BadZipFile as e:
        raise ArchiveError(f"corrupt zip archive: {e}") from None
    except FileExistsError as e:
        raise ArchiveError(f"the archive holds {Path(e.filename).name} twice") from None
    return max_bytes - budget[0]


def _untar(archive: Path, dest: Path, max_bytes: int, max_files: int) -> int:
    budget = [max_bytes]
    try:
        with tarfile.open(archive) as t:
            members = []
            for m in t:
                if m.isdir():
                    continue
                if not m.isfile():
                    raise ArchiveError(f"unsafe archive member {m.name!r}: only regular files are accepted (no links or devices)")
                members.append(m)
                if len(members) > max_files:
                    raise ArchiveError(f"the archive has more than {max_files} members")
            names = _checked_names([m.name for m in members])
            strip = _strip_common(names)
            for m, n in zip(members, names):
                src = t.extractfile(m)
                if src is None:
                    raise ArchiveError(f"cannot read archive member {m.name!r}")
                with src:
                    _copy(src, dest.joinpath(*n.parts[strip:]), budget)
    except tarfile.TarError as e:
        raise ArchiveError(f"corrupt tar archive: {e}") from None
    except FileExistsError as e:
        raise ArchiveError(f"the archive holds {Path(e.filename).name} twice") from None
    return max_bytes - budget[0]


def remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
