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
                    raise ArchiveError(
                        f"unsafe archive member {i.filename!r}: only regular files are accepted (no links)"
                    )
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
                    raise ArchiveError(
                        f"unsafe archive member {m.name!r}: only regular files are accepted (no links or devices)"
                    )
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


# --- what an uploaded Rotation must hold, checked from file headers (nothing is decoded) ---------

MAX_SIDE = 8192  # pixels: a depth camera's frame is a few hundred to a couple of thousand wide
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, read from its first 29
    bytes; ValueError when it is not a PNG."""
    import struct

    with open(path, "rb") as fh:
        head = fh.read(29)
    if len(head) < 29 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError("not a PNG")
    w, h, depth, ctype = struct.unpack(">IIBB", head[16:26])
    return w, h, depth, ctype


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG from its header (Pillow reads the header only); ValueError
    when it is neither."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            if im.format not in ("PNG", "JPEG"):
                raise ValueError(f"a {im.format} image, not a PNG or JPEG")
            return im.size
    except (UnidentifiedImageError, OSError) as e:
        raise ValueError("not a readable PNG or JPEG") from e


def check_rotation_files(rot) -> None:
    """Refuse (ValueError naming the frame, relative to the rotation's folder) a Rotation whose
    intrinsics are not finite numbers of a sane size, or whose frames the fusion would only
    fail on later: a depth image that is missing, empty, not a PNG, not single-channel 16-bit,
    or not the intrinsics' size; a colour image that is not a PNG or JPEG of the same size.
    Only headers are read, so a small file declaring a huge image is refused before anything
    decodes it."""
    import numpy as np

    K = np.asarray(rot.K, dtype=float)
    if not np.all(np.isfinite(K)):
        raise ValueError("the intrinsics must be finite numbers (no NaN or Infinity)")
    if not (0 < rot.width <= MAX_SIDE and 0 < rot.height <= MAX_SIDE):
        raise ValueError(f"the intrinsics say {rot.width}x{rot.height} pixels; at most {MAX_SIDE} a side is accepted")
    T = np.asarray(rot.camera_to_turntable, dtype=float)
    if not np.all(np.isfinite(T)):
        raise ValueError("the camera pose must be finite numbers")
    root = Path(rot.root)

    def name(p: Path) -> str:
        try:
            return Path(p).relative_to(root).as_posix()
        except ValueError:
            return Path(p).name

    for index, _angle, depth, color, _truth in rot.entries:
        d = Path(depth)
        if not d.is_file():
            raise ValueError(f"frame {index}: depth image {name(d)} is not in the upload")
        try:
            w, h, bits, ctype = png_header(d)
        except ValueError:
            raise ValueError(f"frame {index}: depth image {name(d)} is not a PNG") from None
        if bits != 16 or ctype != 0:
            raise ValueError(
                f"frame {index}: depth image {name(d)} must be a single-channel 16-bit PNG in millimetres (it is {bits}-bit, colour type {ctype})"
            )
        if (w, h) != (rot.width, rot.height):
            raise ValueError(
                f"frame {index}: depth image {name(d)} is {w}x{h}, the intrinsics say {rot.width}x{rot.height}"
            )
        if color is not None:
            c = Path(color)
            if not c.is_file():
                raise ValueError(f"frame {index}: colour image {name(c)} is not in the upload")
            try:
                cw, ch = image_size(c)
            except ValueError as e:
                raise ValueError(f"frame {index}: colour image {name(c)}: {e}") from None
            if (cw, ch) != (rot.width, rot.height):
                raise ValueError(
                    f"frame {index}: colour image {name(c)} is {cw}x{ch}, the depth is {rot.width}x{rot.height}"
                )


def free_bytes(path: Path) -> int:
    """Bytes free to an unprivileged writer on ``path``'s file system."""
    import os

    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def declared_size(archive: Path) -> int | None:
    """What the archive's headers say it unpacks to (bytes), or None if unknown."""
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                return sum(i.file_size for i in z.infolist())
        if tarfile.is_tarfile(archive):
            with tarfile.open(archive) as t:
                return sum(m.size for m in t if m.isfile())
    except (zipfile.BadZipFile, tarfile.TarError, OSError):
        return None
    return None
