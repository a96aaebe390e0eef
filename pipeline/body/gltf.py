"""Skinned glTF 2.0 binary (GLB) export of a rigged body, with an optional skeletal animation.

Pure: numpy arrays in, GLB bytes (or a file) out.  The GLB container, the JSON and the binary
buffer are written here with numpy and json only (glTF 2.0 spec, sections 3.6-3.7 and 4).

Conventions at the format boundary
----------------------------------
- glTF is right-handed, +Y up, +Z front, metres, seconds, radians: the same as Layerscan (see
  ``shared/DESIGN.md``), so positions go out unchanged.  A body faces +Z, which is glTF's "front".
- Quaternions are (x, y, z, w), unit length, with w last (numpy arrays here use the same order).
- Matrices in the file (``inverseBindMatrices``) are 4x4, column-major: the 16 floats of one matrix
  are its columns one after another.  In numpy they are row-major ``(J, 4, 4)`` acting on column
  vectors; they are transposed on the way out.
- Vertex colours: ``COLOR_0`` is *linear* RGB(A) in glTF.  The colours given here are taken as what
  a camera, a PLY file or an image stores, i.e. sRGB-encoded, and are converted to linear (the sRGB
  transfer function; alpha stays linear).

The rig
-------
The caller gives each joint's world rest transform W_j = [O_j | p_j]: ``joint_positions`` p_j and
``joint_rotations`` O_j (columns = the bone's local axes in world coordinates; identity is fine).
In the file:

- one node per joint, in the given order, with local TRS relative to its parent:
  rotation L_j = O_parent^T O_j and translation t_j = O_parent^T (p_j - p_parent)
  (for the root, relative to the world: L_0 = O_0, t_0 = p_0);
- a skin over those nodes whose inverse bind matrices are W_j^-1 (composed from the written TRS);
- one mesh node (no transform, a sibling of the root joint, as the spec recommends for skinned
  meshes) with POSITION, NORMAL, JOINTS_n/WEIGHTS_n and, optionally, COLOR_0.

A glTF viewer then skins every vertex as v' = sum_k w_k N_k W_k^-1 v, with N_k the current world
matrix of joint node k.  For the body model's Eq. 3 (``pipeline/body/model.py``), with pose theta_j
an axis-angle in joint j's rest bone frame O_j, the matching node rotation is
L_j exp([theta_j]x) (:func:`pose_to_local_quaternions`), and the node translations stay at rest.

Animation
---------
``animation`` = ``{"times": (T,) s, "rotations": (T, J, 4) xyzw, "root_translation": (T, 3) m}``
(or ``"translations": (T, J, 3)`` instead of ``root_translation``, optional ``"name"``).  Rotations
are the full local rotation of each joint node relative to its parent per frame (not a delta from
rest); translations are the node's local translation (for the root: its world position).  Emitted
as one animation with LINEAR samplers (spherical linear interpolation for rotations), one rotation
channel per joint and one translation channel for the root (or for every joint).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from pipeline.folders import atomic_write
from pipeline.geometry import rodrigues, vertex_normals

# glTF enums
_FLOAT = 5126
_UNSIGNED_BYTE = 5121
_UNSIGNED_SHORT = 5123
_UNSIGNED_INT = 5125
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_TRIANGLES = 4

_GLB_MAGIC = 0x46546C67  # b"glTF"
_CHUNK_JSON = 0x4E4F534A  # b"JSON"
_CHUNK_BIN = 0x004E4942  # b"BIN\0"

_MAX_INFLUENCES = 8
_ROTATION_TOL = 1e-4


# ---- small rotation helpers ---------------------------------------------------------------------
def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of rotation matrices, w >= 0.

    Args:
        R: (..., 3, 3) rotation matrices (orthonormal, det +1).
    Returns:
        (..., 4) float64 unit quaternions, xyzw.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Squared magnitudes of each component (4 w^2 = 1 + tr, 4 x^2 = 1 + m00 - m11 - m22, ...); take
    # the largest as the pivot so that the division below is well conditioned (Shepperd's method).
    cand = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], axis=-1)
    pivot = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    s = np.sqrt(np.maximum(np.take_along_axis(cand, pivot[..., None], -1)[..., 0], 1e-300)) * 2.0  # 4 |q_pivot|
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s21, s02, s10 = R[..., 2, 1] + R[..., 1, 2], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 0] + R[..., 0, 1]
    rows = [
        np.stack([s / 4, s10 / s, s02 / s, d21 / s], -1),  # x pivot
        np.stack([s10 / s, s / 4, s21 / s, d02 / s], -1),  # y pivot
        np.stack([s02 / s, s21 / s, s / 4, d10 / s], -1),  # z pivot
        np.stack([d21 / s, d02 / s, d10 / s, s / 4], -1),  # w pivot
    ]
    for p in range(4):
        sel = pivot == p
        q[sel] = rows[p][sel]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions xyzw (normalised here) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def rest_local_rotations(parents: np.ndarray, joint_rotations: np.ndarray) -> np.ndarray:
    """Rest rotation of each joint node relative to its parent, L_j = O_parent^T O_j (root: O_0).

    Args:
        parents: (J,) int, -1 for the root.
        joint_rotations: (J, 3, 3) world rest bone frames O_j.
    Returns:
        (J, 3, 3) float64.
    """
    O = np.asarray(joint_rotations, dtype=np.float64)
    parents = np.asarray(parents)
    Op = np.where(parents[:, None, None] >= 0, O[np.maximum(parents, 0)], np.eye(3))
    return np.swapaxes(Op, -1, -2) @ O


def pose_to_local_quaternions(parents: np.ndarray, joint_rotations: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """glTF node rotations for a body-model pose: L_j exp([theta_j]x) as quaternions.

    The body model (``BodyModel.posed``) rotates joint j by O_j exp(theta_j) O_j^T in the world,
    composed down the chain; with joint nodes whose rest world frames are O_j, that is the local
    node rotation L_j exp(theta_j), L_j = O_parent^T O_j.  Feed the result to ``animation``.

    Args:
        parents: (J,) int, -1 for the root.
        joint_rotations: (J, 3, 3) world rest bone frames O_j.
        pose: (..., J, 3) axis-angle per joint in its rest bone frame, radians.
    Returns:
        (..., J, 4) float64 unit quaternions xyzw, each joint's full local rotation.
    """
    pose = np.asarray(pose, dtype=np.float64)
    L = rest_local_rotations(parents, joint_rotations)
    if pose.shape[-2:] != L.shape[:1] + (3,):
        raise ValueError(f"pose must be (..., {L.shape[0]}, 3) axis-angle, got {pose.shape}")
    return quat_from_matrix(L @ rodrigues(pose))


# ---- input checks -------------------------------------------------------------------------------
def _finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contain NaN or inf")


def _check_rig(vertices, faces, joint_names, parents, joint_positions, joint_rotations, skin_indices, skin_weights):
    V = np.asarray(vertices)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
        raise ValueError(f"vertices must be (V, 3) with V > 0, got shape {V.shape}")
    V = V.astype(np.float64)
    _finite("vertices", V)
    nv = V.shape[0]

    F = np.asarray(faces)
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
        raise ValueError(f"faces must be (F, 3) triangles with F > 0, got shape {F.shape}")
    if not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"faces must be integers, got dtype {F.dtype}")
    if F.min() < 0 or F.max() >= nv:
        raise ValueError(f"faces index vertices outside 0..{nv - 1} (min {F.min()}, max {F.max()})")

    names = [str(n) for n in joint_names]
    nj = len(names)
    if nj == 0:
        raise ValueError("the rig needs at least one joint")
    if len(set(names)) != nj:
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"joint names must be unique (they become vertex group names); repeated: {dup}")

    P = np.asarray(parents)
    if P.shape != (nj,) or not np.issubdtype(P.dtype, np.integer):
        raise ValueError(f"parents must be ({nj},) int (one per joint name), got shape {P.shape} dtype {P.dtype}")
    P = P.astype(np.int64)
    if P[0] != -1:
        raise ValueError(f"joint 0 ({names[0]!r}) must be the root (parent -1), got parent {P[0]}")
    roots = np.flatnonzero(P < 0)
    if roots.size != 1 or np.any(P < -1):
        raise ValueError(
            f"the rig must have exactly one root (parent -1) so the skin has a common root; roots: {[names[r] for r in roots]}"
        )
    bad = np.flatnonzero(P[1:] >= np.arange(1, nj)) + 1
    if bad.size:
        j = int(bad[0])
        raise ValueError(
            f"parents are not topologically ordered: joint {j} ({names[j]!r}) has parent {P[j]}, "
            "which does not come before it (parents must precede their children)"
        )

    Jp = np.asarray(joint_positions, dtype=np.float64)
    if Jp.shape != (nj, 3):
        raise ValueError(f"joint_positions must be ({nj}, 3), got {Jp.shape}")
    _finite("joint_positions", Jp)
    O = np.asarray(joint_rotations, dtype=np.float64)
    if O.shape != (nj, 3, 3):
        raise ValueError(f"joint_rotations must be ({nj}, 3, 3), got {O.shape}")
    _finite("joint_rotations", O)
    orth = np.abs(O @ np.swapaxes(O, -1, -2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(O)
    bad = np.flatnonzero((orth > _ROTATION_TOL) | (np.abs(det - 1) > _ROTATION_TOL))
    if bad.size:
        j = int(bad[0])
        raise ValueError(
            f"joint_rotations[{j}] ({names[j]!r}) is not a rotation (|O O^T - I| = {orth[j]:.2g}, det {det[j]:.4g})"
        )

    idx = np.asarray(skin_indices)
    w = np.asarray(skin_weights)
    if idx.ndim != 2 or idx.shape[0] != nv or not 1 <= idx.shape[1] <= _MAX_INFLUENCES:
        raise ValueError(f"skin_indices must be (V={nv}, I) with 1 <= I <= {_MAX_INFLUENCES}, got {idx.shape}")
    if w.shape != idx.shape:
        raise ValueError(f"skin_weights must have the shape of skin_indices {idx.shape}, got {w.shape}")
    if not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"skin_indices must be integers, got dtype {idx.dtype}")
    w = w.astype(np.float64)
    _finite("skin_weights", w)
    if idx.min() < 0 or idx.max() >= nj:
        raise ValueError(f"skin_indices outside 0..{nj - 1} (min {idx.min()}, max {idx.max()})")
    if w.min() < 0:
        v = int(np.argwhere(w < 0)[0, 0])
        raise ValueError(f"skin_weights must be >= 0; vertex {v} has {w[v].tolist()}")
    sums = w.sum(axis=1)
    if sums.min() <= 1e-12:
        v = int(np.argmin(sums))
        raise ValueError(f"every vertex needs a positive skin weight; vertex {v} has weights summing to {sums[v]}")
    return V, F.astype(np.int64), names, P, Jp, O, idx.astype(np.int64), w


# ---- skin weights and attributes ----------------------------------------------------------------
def _pack_influences(idx: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge repeated joints, sort by weight, pad to a multiple of 4, quantise.

    Returns:
        joints (V, 4n) int64 and weights (V, 4n) float32 whose rows sum to 1 in float32 and float64
        (the residual of rounding goes to the largest weight); zero weights have joint 0.
    """
    order = np.argsort(idx, axis=1, kind="stable")
    idx = np.take_along_axis(idx, order, 1)
    w = np.take_along_axis(w, order, 1).copy()
    for k in range(idx.shape[1] - 1, 0, -1):  # right to left, so chains of equal indices add up
        same = idx[:, k] == idx[:, k - 1]
        w[same, k - 1] += w[same, k]
        w[same, k] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    order = np.argsort(-w, axis=1, kind="stable")
    idx = np.take_along_axis(idx, order, 1)
    w = np.take_along_axis(w, order, 1)
    used = max(1, int((w > 0).sum(axis=1).max()))
    width = 4 * ((used + 3) // 4)
    joints = np.zeros((w.shape[0], width), dtype=np.int64)
    weights = np.zeros((w.shape[0], width), dtype=np.float64)
    n = min(used, idx.shape[1])
    joints[:, :n] = idx[:, :n]
    weights[:, :n] = w[:, :n]
    w32 = weights.astype(np.float32)
    w32[:, 0] = np.float32(1.0) - w32[:, 1:].sum(axis=1, dtype=np.float32)  # column 0 is the largest
    joints[w32 == 0] = 0
    return joints, w32


def _linear_colors(colors, nv: int) -> np.ndarray:
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[0] != nv or c.shape[1] not in (3, 4):
        raise ValueError(f"vertex_colors must be (V={nv}, 3) or (V, 4), got {c.shape}")
    if c.dtype == np.uint8:
        c = c.astype(np.float64) / 255.0
    elif np.issubdtype(c.dtype, np.floating):
        c = c.astype(np.float64)
        _finite("vertex_colors", c)
        if c.min() < 0 or c.max() > 1:
            raise ValueError(f"float vertex_colors must lie in [0, 1], got range [{c.min():.3g}, {c.max():.3g}]")
    else:
        raise ValueError(f"vertex_colors must be uint8 0-255 or float 0-1, got dtype {c.dtype}")
    rgb = c[:, :3]
    c[:, :3] = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)  # sRGB -> linear
    return c.astype(np.float32)


def _check_animation(animation: dict, nj: int) -> dict:
    if not isinstance(animation, dict):
        raise ValueError(
            f"animation must be a dict with times, rotations and root_translation; got {type(animation).__name__}"
        )
    unknown = set(animation) - {"times", "rotations", "root_translation", "translations", "name"}
    if unknown:
        raise ValueError(
            f"unknown animation keys {sorted(unknown)}; expected times, rotations, root_translation or translations, name"
        )
    if "times" not in animation or "rotations" not in animation:
        raise ValueError("animation needs 'times' (T,) and 'rotations' (T, J, 4)")
    t = np.asarray(animation["times"], dtype=np.float64)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"animation times must be (T,) with T >= 1, got {t.shape}")
    _finite("animation times", t)
    if t[0] < 0 or np.any(np.diff(t) <= 0):
        raise ValueError("animation times must be >= 0 and strictly increasing (seconds)")
    T = t.size
    q = np.asarray(animation["rotations"], dtype=np.float64)
    if q.shape != (T, nj, 4):
        raise ValueError(f"animation rotations must be (T={T}, J={nj}, 4) xyzw, got {q.shape}")
    _finite("animation rotations", q)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if norm.min() < 1e-6:
        raise ValueError("animation rotations contain a zero quaternion")
    q = q / norm
    # Keep consecutive keys in the same hemisphere so that slerp takes the short way.
    for k in range(1, T):
        flip = np.einsum("jc,jc->j", q[k], q[k - 1]) < 0
        q[k, flip] = -q[k, flip]
    if "root_translation" in animation and "translations" in animation:
        raise ValueError("give either root_translation (T, 3) or translations (T, J, 3), not both")
    tr, tr_nodes = None, []
    if "root_translation" in animation:
        tr = np.asarray(animation["root_translation"], dtype=np.float64)
        if tr.shape != (T, 3):
            raise ValueError(f"animation root_translation must be (T={T}, 3) metres, got {tr.shape}")
        tr, tr_nodes = tr[:, None, :], [0]
    elif "translations" in animation:
        tr = np.asarray(animation["translations"], dtype=np.float64)
        if tr.shape != (T, nj, 3):
            raise ValueError(f"animation translations must be (T={T}, J={nj}, 3) metres, got {tr.shape}")
        tr_nodes = list(range(nj))
    if tr is not None:
        _finite("animation translations", tr)
    return {
        "times": t,
        "rotations": q,
        "translations": tr,
        "translation_nodes": tr_nodes,
        "name": str(animation.get("name", "animation")),
    }


# ---- the binary buffer and the container ------------------------------------------------------------
class _Buffer:
    """Accumulates buffer views (4-byte aligned) and accessors into one binary chunk."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: np.ndarray, target: int | None = None) -> int:
        raw = np.ascontiguousarray(data).astype(data.dtype.newbyteorder("<"), copy=False).tobytes()
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        pad = (-len(raw)) % 4
        self.parts.append(raw + b"\0" * pad)
        self.length += len(raw) + pad
        self.views.append(view)
        return len(self.views) - 1

    def accessor(
        self,
        data: np.ndarray,
        component: int,
        type_: str,
        target: int | None = None,
        *,
        minmax: bool = False,
        normalized: bool = False,
        view: int | None = None,
        offset: int = 0,
        count: int | None = None,
    ) -> int:
        acc = {
            "bufferView": self.view(data, target) if view is None else view,
            "componentType": component,
            "count": int(data.shape[0] if count is None else count),
            "type": type_,
        }
        if offset:
            acc["byteOffset"] = offset
        if normalized:
            acc["normalized"] = True
        if minmax:
            flat = data.reshape(data.shape[0], -1)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _glb(gltf: dict, binary: bytes) -> bytes:
    js = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode("utf-8")
    js += b" " * ((-len(js)) % 4)  # JSON chunk padded with spaces
    binary += b"\0" * ((-len(binary)) % 4)  # BIN chunk padded with zeros
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join(
        [
            struct.pack("<III", _GLB_MAGIC, 2, total),
            struct.pack("<II", len(js), _CHUNK_JSON),
            js,
            struct.pack("<II", len(binary), _CHUNK_BIN),
            binary,
        ]
    )


def skinned_glb(
    vertices: np.ndarray,
    faces: np.ndarray,
    joint_names,
    parents: np.ndarray,
    joint_positions: np.ndarray,
    joint_rotations: np.ndarray,
    skin_indices: np.ndarray,
    skin_weights: np.ndarray,
    vertex_colors: np.ndarray | None = None,
    name: str = "body",
    animation: dict | None = None,
) -> bytes:
    """A skinned mesh with its skeleton (and optionally an animation) as a GLB file's bytes.

    Args:
        vertices: (V, 3) float rest vertices, metres, world frame (+Y up).
        faces: (F, 3) int triangles, counter-clockwise seen from outside (glTF front faces).
        joint_names: J unique joint names (node names and, in Blender, vertex group names).
        parents: (J,) int parent index, -1 for the root (joint 0); parents come before children.
        joint_positions: (J, 3) float world rest positions of the joints, metres.
        joint_rotations: (J, 3, 3) float world rest bone frames (columns = the bone's local axes in
            world coordinates); identity for all is fine.
        skin_indices: (V, I) int joint per influence, I <= 8.
        skin_weights: (V, I) float >= 0 weights; renormalised per vertex, repeated joints merged.
        vertex_colors: optional (V, 3) or (V, 4) sRGB colours, uint8 0-255 or float 0-1; written as
            linear float COLOR_0.
        name: name of the mesh node (also prefixes the mesh, skin and material names).
        animation: optional dict, see the module docstring: ``times`` (T,) s, ``rotations``
            (T, J, 4) xyzw local joint rotations, ``root_translation`` (T, 3) or
            ``translations`` (T, J, 3) metres.
    Returns:
        The GLB file as bytes (glTF 2.0 binary: 12-byte header, JSON chunk, BIN chunk).
    Raises:
        ValueError: on mismatched shapes, NaN/inf, negative or all-zero weights, indices out of
            range, parents not topologically ordered, non-rotation bone frames, a bad animation.
    """
    V, F, names, P, Jp, O, idx, w = _check_rig(
        vertices, faces, joint_names, parents, joint_positions, joint_rotations, skin_indices, skin_weights
    )
    nv, nj = V.shape[0], len(names)
    colors = None if vertex_colors is None else _linear_colors(vertex_colors, nv)
    anim = None if animation is None else _check_animation(animation, nj)

    # Local rest TRS from the world rest frames, then the world matrices glTF will compose from
    # exactly those TRS, and their inverses as the bind matrices.
    Op = np.where(P[:, None, None] >= 0, O[np.maximum(P, 0)], np.eye(3))
    pp = np.where(P[:, None] >= 0, Jp[np.maximum(P, 0)], 0.0)
    q_local = quat_from_matrix(np.swapaxes(Op, -1, -2) @ O)
    t_local = np.einsum("jba,jb->ja", Op, Jp - pp)  # O_parent^T (p_j - p_parent)
    local = np.zeros((nj, 4, 4))
    local[:, :3, :3] = matrix_from_quat(q_local)
    local[:, :3, 3] = t_local
    local[:, 3, 3] = 1.0
    world = np.empty_like(local)
    for j in range(nj):
        world[j] = local[j] if P[j] < 0 else world[P[j]] @ local[j]
    ibm = np.zeros_like(world)
    ibm[:, :3, :3] = np.swapaxes(world[:, :3, :3], -1, -2)
    ibm[:, :3, 3] = -np.einsum("jba,jb->ja", world[:, :3, :3], world[:, :3, 3])
    ibm[:, 3, 3] = 1.0

    buf = _Buffer()
    attributes = {
        "POSITION": buf.accessor(V.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
        "NORMAL": buf.accessor(vertex_normals(V, F).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER),
    }
    joints, weights = _pack_influences(idx, w)
    jtype, jdtype = (_UNSIGNED_BYTE, np.uint8) if nj <= 256 else (_UNSIGNED_SHORT, np.uint16)
    for s in range(joints.shape[1] // 4):
        attributes[f"JOINTS_{s}"] = buf.accessor(
            joints[:, 4 * s : 4 * s + 4].astype(jdtype), jtype, "VEC4", _ARRAY_BUFFER
        )
        attributes[f"WEIGHTS_{s}"] = buf.accessor(weights[:, 4 * s : 4 * s + 4], _FLOAT, "VEC4", _ARRAY_BUFFER)
    if colors is not None:
        attributes["COLOR_0"] = buf.accessor(colors, _FLOAT, "VEC3" if colors.shape[1] == 3 else "VEC4", _ARRAY_BUFFER)
    # 65535 is the primitive-restart value and may not be used as an index.
    itype, idtype = (_UNSIGNED_SHORT, np.uint16) if nv < 65535 else (_UNSIGNED_INT, np.uint32)
    indices = buf.accessor(F.reshape(-1).astype(idtype), itype, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    ibm_acc = buf.accessor(np.swapaxes(ibm, -1, -2).astype(np.float32).reshape(nj, 16), _FLOAT, "MAT4")  # column-major

    nodes = []
    for j in range(nj):
        nodes.append(
            {
                "name": names[j],
                "translation": [float(x) for x in t_local[j]],
                "rotation": [float(x) for x in q_local[j]],
            }
        )
    for j in range(1, nj):
        nodes[P[j]].setdefault("children", []).append(j)
    mesh_node = nj
    nodes.append({"name": name, "mesh": 0, "skin": 0})

    gltf: dict = {
        "asset": {"version": "2.0", "generator": "Layerscan pipeline.body.gltf"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0, mesh_node]}],
        "nodes": nodes,
        "meshes": [
            {
                "name": f"{name}_mesh",
                "primitives": [{"attributes": attributes, "indices": indices, "mode": _TRIANGLES, "material": 0}],
            }
        ],
        "materials": [
            {
                "name": f"{name}_material",
                "pbrMetallicRoughness": {
                    "baseColorFactor": [1.0, 1.0, 1.0, 1.0] if colors is not None else [0.8, 0.8, 0.8, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.8,
                },
            }
        ],
        "skins": [{"name": f"{name}_skin", "joints": list(range(nj)), "skeleton": 0, "inverseBindMatrices": ibm_acc}],
    }

    if anim is not None:
        t = anim["times"].astype(np.float32)
        T = t.size
        times = buf.accessor(t, _FLOAT, "SCALAR", minmax=True)
        samplers, channels = [], []
        rot = np.ascontiguousarray(np.swapaxes(anim["rotations"], 0, 1)).astype(np.float32)  # (J, T, 4)
        rot_view = buf.view(rot)
        for j in range(nj):
            acc = buf.accessor(rot[j], _FLOAT, "VEC4", view=rot_view, offset=j * T * 16, count=T)
            samplers.append({"input": times, "output": acc, "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "rotation"}})
        if anim["translations"] is not None:
            tr = np.ascontiguousarray(np.swapaxes(anim["translations"], 0, 1)).astype(np.float32)  # (N, T, 3)
            tr_view = buf.view(tr)
            for k, j in enumerate(anim["translation_nodes"]):
                acc = buf.accessor(tr[k], _FLOAT, "VEC3", view=tr_view, offset=k * T * 12, count=T)
                samplers.append({"input": times, "output": acc, "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "translation"}})
        gltf["animations"] = [{"name": anim["name"], "samplers": samplers, "channels": channels}]

    binary = buf.bytes()
    gltf["buffers"] = [{"byteLength": len(binary)}]
    gltf["bufferViews"] = buf.views
    gltf["accessors"] = buf.accessors
    return _glb(gltf, binary)


def write_skinned_glb(path: str | Path, *args, **kwargs) -> None:
    """Write :func:`skinned_glb` (same arguments) to ``path`` atomically (temp file + rename)."""
    data = skinned_glb(*args, **kwargs)
    with atomic_write(path) as tmp:
        tmp.write_bytes(data)
