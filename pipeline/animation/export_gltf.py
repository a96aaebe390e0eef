"""glTF 2.0 (GLB) export of a baked Animation: skinned body with its skeletal animation, garments as
morph-target point caches.  A browser (three.js ``GLTFLoader``) or a DCC plays it as it is.

Pure: an :class:`pipeline.formats.animation.Animation` in, GLB bytes (or a file) out.  The container,
accessors and skin follow ``pipeline.body.gltf`` (and use its buffer and packing helpers).

Conventions at the format boundary (glTF 2.0 spec sections 3.7, 3.11, 5):

- metres, +Y up, +Z front: the same as Layerscan, positions go out unchanged; quaternions xyzw;
  matrices column-major in the file.
- Skeleton: one node per joint with the bind pose as its rest TRS, relative to its parent,
  L_j = B_parent^-1 B_j (B the world bone frames ``Animation.bind_transforms``); the skin's inverse
  bind matrices are B_j^-1.  The animation has one rotation channel per joint, the rotation part of
  M_parent(f)^-1 M_j(f) (M = ``Animation.joint_transforms``), and one translation channel for the
  root joint (its world position per frame).  Bones are rigid, so every other joint's local
  translation stays at its rest value.  A viewer then skins v' = sum_k w_k M_k(f) B_k^-1 v: the
  baked body exactly.
- Garments: one mesh node per layer, no skin, no transform.  The base POSITION is frame 0; morph
  target t (t = 1..F-1) holds POSITION (and NORMAL) deltas to frame t.  The node's weights are
  animated with one key per frame, key f = the unit vector e_f (key 0 all zero): with LINEAR
  interpolation a viewer moves linearly from frame f to frame f+1, the point cache exactly.
  ``mesh.extras.targetNames`` names the targets ``frame_0001``... (Blender's shape key names).
- Colours: material base colours (linear, converted from the sRGB colours of the artifact);
  garments are double sided (open cloth).

The browser preview (:func:`preview_glb`) is the same scene, made small enough to download
(``KHR_mesh_quantization``): a scanned character's garments carry 50k vertices, whose float
position and normal morph targets cost 83 MB for 2 s.  In the preview:

- morph target t holds the *increment* from the previously reconstructed frame, d_t = p_t - r_{t-1}
  (closed loop, so quantisation errors do not add up), as integers q_t = round(d_t qmax / s_t),
  s_t = max |d_t|, in a BYTE (qmax 127) when that keeps every vertex within the tolerance, else a
  SHORT (qmax 32767) (VEC3 padded to 4 or 8 bytes, the 4-byte alignment glTF asks of vertex
  attributes).  The integers are not normalized: the target's weight carries the step
  u_t = s_t / qmax (metres per unit), which stays well under 1 (Blender clamps shape key values
  to [0, 1]).  Key f sets w_t = u_t for t <= f and 0 after, so the viewer's morph sum base +
  sum_t w_t q_t is r_f, and LINEAR interpolation moves from r_f to r_{f+1} as before;
- garments carry no normals: a viewer then shades them flat from the morphed triangles (glTF 2.0
  section 3.7.2.1), exactly as they are at every frame, at no cost in bytes;
- the body's normals are BYTE and its skin weights UNSIGNED_SHORT (normalized, each vertex's
  summing to exactly 65535, so skinning moves by at most ~2e-5 of a bone's travel): the dressed
  character's body of 60k vertices otherwise costs 4.6 MB;
- when that still exceeds the budget (MB per second of animation), the garments are decimated
  (quadric, hems kept) to the share of their vertices that fits, and each preview vertex is carried
  by the bake's mesh (the closest point on it at frame 0, as barycentric weights of a triangle:
  its position at frame f is that blend of the bake's corners at f, quantised as above).  On the
  demo's scanned character at half the vertices the bake's vertices stay within 0.4 mm (lbs) to
  1.4 mm (blend) of the preview's surface (p99; measured and reported) and every frame is kept;
  only below a fifth of the vertices are frames dropped instead: every k-th (the last one always),
  the smallest k that fits, the skeleton keyed at the same frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.folders import atomic_write
from pipeline.body.gltf import (
    _ARRAY_BUFFER,
    _ELEMENT_ARRAY_BUFFER,
    _FLOAT,
    _TRIANGLES,
    _UNSIGNED_BYTE,
    _UNSIGNED_INT,
    _UNSIGNED_SHORT,
    _Buffer,
    _glb,
    _pack_influences,
    quat_from_matrix,
)
from pipeline.animation.garment_weights import closest_points
from pipeline.geometry import vertex_normals


def _linear(rgb) -> list[float]:
    c = np.clip(np.asarray(rgb, dtype=np.float64)[:3], 0, 1)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return [float(x) for x in lin] + [1.0]


def _local_transforms(parents: np.ndarray, world: np.ndarray) -> np.ndarray:
    """(..., J, 4, 4) world transforms -> local ones relative to the parent (root: world)."""
    P = np.asarray(parents)
    Wp = np.where((P >= 0)[:, None, None], world[..., np.maximum(P, 0), :, :], np.eye(4))
    return np.linalg.inv(Wp) @ world


def _normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, N, 3) per-frame unit vertex normals."""
    return np.stack([vertex_normals(p, faces) for p in positions])


_BYTE = 5120
_SHORT = 5122
_QUANTISATION = "KHR_mesh_quantization"


def animation_glb(anim, name: str = "character", normals: bool = True, frame_step: int = 1) -> bytes:
    """The GLB bytes of a baked animation, full resolution (see the module docstring).

    Args:
        anim: :class:`pipeline.formats.animation.Animation`.
        normals: also write NORMAL morph deltas (correct shading of moving cloth, twice the size).
        frame_step: keep every k-th frame (the time stamps stay true; fewer morph targets).
    Raises:
        ValueError: an empty animation or a bad frame step.
    """
    _check(anim)
    if frame_step < 1:
        raise ValueError(f"frame_step must be >= 1, got {frame_step}")
    gltf, binary, _ = _scene(anim, name, np.arange(0, anim.n_frames, frame_step), normals=normals, tolerance=None)
    return _glb(gltf, binary)


def preview_glb(
    anim,
    name: str = "character",
    mb_per_second: float = 5.0,
    tolerance: float = 1e-3,
    min_fps: float = 5.0,
    min_fraction: float = 0.2,
) -> tuple[bytes, dict]:
    """The browser preview of a baked animation (see the module docstring): quantised garment
    increments and a lighter body, the garments decimated to fit the budget, and only below
    ``min_fraction`` of their vertices every k-th frame instead.

    Args:
        anim: :class:`pipeline.formats.animation.Animation`.
        mb_per_second: the budget, MB (10^6 bytes) of file per second of animation.
        tolerance: metres; at every kept frame each preview garment vertex is within this
            distance of the bake's surface point it stands for (the quantisation's bound; the
            GPU's float32 sum adds ~1e-6 m).
        min_fps: never keep fewer frames per second than this, even over the budget.
        min_fraction: never decimate a garment below this share of its triangles.
    Returns:
        (GLB bytes, info): ``frame_step``, ``frames`` (kept), ``of_frames``, ``bytes``,
        ``seconds``, ``mb_per_second``, ``within_budget``, ``tolerance_m``, ``garment_fraction``
        (the share of the garments' triangles kept), ``garment_vertices`` / ``of_garment_vertices``,
        ``position_error_max_m`` (quantisation, at the kept frames), ``surface_error_p99_m`` and
        ``surface_error_max_m`` (decimation: distance of the bake's garment vertices to the preview
        surface, at up to 11 keys), ``between_keys_error_max_m`` (at the frames left out, of the
        linear interpolation the viewer shows), ``short_targets`` (16-bit ones), ``targets``.
    Raises:
        ValueError: an empty animation, or a budget, tolerance, rate or fraction out of range.
    """
    _check(anim)
    for label, x in (("mb_per_second", mb_per_second), ("tolerance", tolerance), ("min_fps", min_fps)):
        if not (np.isfinite(x) and x > 0):
            raise ValueError(f"{label} must be a positive number, got {x!r}")
    if not 0 < min_fraction <= 1:
        raise ValueError(f"min_fraction must be in (0, 1], got {min_fraction!r}")
    n = anim.n_frames
    seconds = (n - 1) / anim.fps if n > 1 else 1.0 / anim.fps
    budget = mb_per_second * 1e6 * seconds
    every = np.arange(n)
    gltf, binary, info = _scene(anim, name, every, normals=False, tolerance=tolerance)
    data, fraction, step, embeds = _glb(gltf, binary), 1.0, 1, None
    if len(data) > budget and anim.layers:
        # Garment bytes scale with their vertices: aim at the share that fits, then tighten.
        garments = sum(info["layer_bytes"])
        fraction = (0.97 * budget - (len(data) - garments)) / garments
        while True:
            fraction = float(np.clip(fraction, min_fraction, 0.999))
            embeds = [_decimated(L.positions[0], L.faces, fraction) for L in anim.layers]
            gltf, binary, info = _scene(anim, name, every, normals=False, tolerance=tolerance, embeds=embeds)
            data = _glb(gltf, binary)
            if len(data) <= budget or fraction <= min_fraction:
                break
            fraction *= 0.85
    max_step = max(1, min(n - 1, int(anim.fps // min_fps)))
    frames = every
    while len(data) > budget and step < max_step:
        step += 1
        frames = np.unique(np.r_[np.arange(0, n, step), n - 1])
        gltf, binary, info = _scene(anim, name, frames, normals=False, tolerance=tolerance, embeds=embeds)
        data = _glb(gltf, binary)
    info.pop("layer_bytes")
    info.update(frame_step=step, frames=int(len(frames)), of_frames=int(n), bytes=len(data), seconds=seconds,
                mb_per_second=len(data) / 1e6 / seconds, budget_mb_per_second=mb_per_second, within_budget=len(data) <= budget,
                tolerance_m=tolerance, garment_fraction=1.0 if embeds is None else round(float(fraction), 4),
                of_garment_vertices=int(sum(L.positions.shape[1] for L in anim.layers)))  # fmt: skip
    return data, info


def _check(anim) -> None:
    if anim.n_frames < 1:
        raise ValueError("the animation has no frames")


def _quantised_increments(pos: np.ndarray, tolerance: float) -> tuple[list[tuple[np.ndarray, float]], np.ndarray]:
    """Closed-loop quantisation of a point cache into per-frame increments.

    Args:
        pos: (T, V, 3) float64 positions, metres.
        tolerance: metres, the largest distance allowed between r_t and p_t.
    Returns:
        ([(q_t, u_t)] for t = 1..T-1, r): q_t (V, 4) int8 or int16 (the VEC3 padded with a zero)
        and u_t its step, metres per unit (float32), so that r_t = r_{t-1} + u_t q_t; r (T, V, 3)
        float64 the reconstruction the file gives (r_0 = p_0 in float32).
    """
    r = np.empty_like(pos)
    r[0] = pos[0].astype(np.float32)
    out = []
    for t in range(1, len(pos)):
        d = pos[t] - r[t - 1]
        s = float(np.abs(d).max())
        for dtype in (np.int8, np.int16):
            qmax = np.iinfo(dtype).max
            u = float(np.float32(s / qmax)) if s > 0 else 0.0  # the weight the file stores
            q = np.zeros(d.shape, dtype) if s == 0 else np.clip(np.rint(d / u), -qmax, qmax).astype(dtype)
            step = q.astype(np.float64) * u
            if dtype is np.int16 or np.linalg.norm(step - d, axis=1).max() <= tolerance:
                break
        r[t] = r[t - 1] + step
        out.append((np.pad(q, ((0, 0), (0, 1))), u))
    return out, r


def _garment_quantised(
    buf: _Buffer, pos: np.ndarray, tolerance: float
) -> tuple[dict, list[dict], np.ndarray, np.ndarray]:
    """(base attributes, targets, (T, T-1) weight keys, (T, V, 3) reconstruction) of a preview garment."""
    increments, recon = _quantised_increments(pos, tolerance)
    attributes = {"POSITION": buf.accessor(recon[0].astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)}
    targets = []
    for q, _ in increments:
        view = buf.view(q, _ARRAY_BUFFER)
        buf.views[view]["byteStride"] = 4 * q.itemsize
        acc = buf.accessor(q, _BYTE if q.dtype == np.int8 else _SHORT, "VEC3", view=view)
        buf.accessors[acc]["min"] = [int(x) for x in q[:, :3].min(axis=0)]
        buf.accessors[acc]["max"] = [int(x) for x in q[:, :3].max(axis=0)]
        targets.append({"POSITION": acc})
    T = len(pos)
    keys = np.zeros((T, T - 1), np.float32)
    scales = np.array([s for _, s in increments], np.float32)
    for f in range(1, T):
        keys[f, :f] = scales[:f]
    return attributes, targets, keys, recon


def _garment_float(
    buf: _Buffer, pos: np.ndarray, faces: np.ndarray, normals: bool
) -> tuple[dict, list[dict], np.ndarray]:
    """(base attributes, targets, (T, T-1) one-hot weight keys) of a full-resolution garment."""
    T = len(pos)
    base = pos[0]
    attributes = {"POSITION": buf.accessor(base.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)}
    nrm = _normals(pos, faces) if normals else None
    if nrm is not None:
        attributes["NORMAL"] = buf.accessor(nrm[0].astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)
    targets = []
    for t in range(1, T):
        tgt = {"POSITION": buf.accessor((pos[t] - base).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)}
        if nrm is not None:
            tgt["NORMAL"] = buf.accessor((nrm[t] - nrm[0]).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)
        targets.append(tgt)
    keys = np.zeros((T, T - 1), np.float32)
    keys[np.arange(1, T), np.arange(T - 1)] = 1.0
    return attributes, targets, keys


def _between_keys_error(pos_all: np.ndarray, frames: np.ndarray, recon: np.ndarray) -> float:
    """Metres: the largest distance, over the frames left out, between the bake and the linear
    interpolation of the reconstruction at the kept frames (pos_all (N, V, 3), recon (T, V, 3))."""
    worst = 0.0
    for i in range(len(frames) - 1):
        a, b = int(frames[i]), int(frames[i + 1])
        for f in range(a + 1, b):
            u = (f - a) / (b - a)
            worst = max(worst, float(np.linalg.norm((1 - u) * recon[i] + u * recon[i + 1] - pos_all[f], axis=1).max()))
    return worst


class _Embedding:
    """A decimated garment carried by the bake's mesh: vertex i of the preview is the barycentric
    blend ``bary[i]`` of the corners ``corners[i]`` of a triangle of the full mesh."""

    def __init__(self, faces: np.ndarray, corners: np.ndarray, bary: np.ndarray):
        self.faces, self.corners, self.bary = faces, corners, bary  # (Fd, 3), (Vd, 3) int64, (Vd, 3)

    def positions(self, pos: np.ndarray) -> np.ndarray:
        """(T, V, 3) positions of the full mesh -> (T, Vd, 3) of the preview's vertices."""
        return np.einsum("vk,tvkc->tvc", self.bary, np.asarray(pos, dtype=np.float64)[:, self.corners])


def _decimated(vertices: np.ndarray, faces: np.ndarray, fraction: float) -> _Embedding:
    """Quadric decimation of a garment at rest (``vertices`` (V, 3), ``faces`` (F, 3)) to about
    ``fraction`` of its triangles, open edges (hems, waistbands) weighted to stay, embedded in it."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, dtype=np.int32)),
    )
    low = mesh.simplify_quadric_decimation(max(4, int(round(len(faces) * fraction))), boundary_weight=100.0)
    low.remove_degenerate_triangles()
    low.remove_unreferenced_vertices()
    tri, bary, _ = closest_points(np.asarray(low.vertices), vertices, faces)
    return _Embedding(np.asarray(low.triangles, dtype=np.int64), np.asarray(faces, dtype=np.int64)[tri], bary)


def _surface_error(pos_all: np.ndarray, shown: np.ndarray, low_faces: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Metres: distances of the bake's vertices at frames ``keys[i]`` to the preview's surface
    ``shown[i]`` (at up to 11 of the keys, evenly spread, first and last included)."""
    pick = np.unique(np.linspace(0, len(keys) - 1, min(11, len(keys))).round().astype(int))
    return np.concatenate([closest_points(pos_all[keys[i]], shown[i], low_faces)[2] for i in pick])


def _quantised_body(
    buf: _Buffer, normals: np.ndarray, weights: np.ndarray, joints: np.ndarray
) -> tuple[int, list[int], np.ndarray]:
    """(NORMAL accessor as normalized BYTE VEC3, WEIGHTS_s accessors as normalized UNSIGNED_SHORT
    VEC4, the joints) of the body: (V, 3) unit normals, (V, 4S) weights summing to 1 per vertex and
    their joints.  Weights are rounded down to 1/65535 and the missing units go to the largest
    remainders, so that each vertex's sum is exactly 65535 (the validator's and the viewers' 1); a
    weight rounded to 0 gets joint 0, as the spec advises."""
    n = np.pad(np.clip(np.rint(normals * 127), -127, 127).astype(np.int8), ((0, 0), (0, 1)))
    view = buf.view(n, _ARRAY_BUFFER)
    buf.views[view]["byteStride"] = 4
    nrm = buf.accessor(n, _BYTE, "VEC3", view=view, normalized=True)
    scaled = np.asarray(weights, dtype=np.float64) * 65535
    q = np.floor(scaled).astype(np.int64)
    missing = 65535 - q.sum(axis=1)
    order = np.argsort(-(scaled - q), axis=1, kind="stable")
    bump = np.arange(q.shape[1])[None, :] < missing[:, None]
    np.add.at(q, (np.repeat(np.arange(len(q)), q.shape[1])[bump.ravel()], order[bump]), 1)
    accs = [
        buf.accessor(q[:, 4 * s : 4 * s + 4].astype(np.uint16), _UNSIGNED_SHORT, "VEC4", _ARRAY_BUFFER, normalized=True)
        for s in range(q.shape[1] // 4)
    ]
    return nrm, accs, np.where(q > 0, joints, 0)


def _scene(
    anim, name: str, frames: np.ndarray, normals: bool, tolerance: float | None, embeds: list | None = None
) -> tuple[dict, bytes, dict]:
    """(glTF JSON, binary chunk, preview figures) of the animation at the key ``frames``; garments
    as float morph targets (``tolerance`` None) or as quantised increments within ``tolerance``
    (and then a quantised body, and the garments decimated where ``embeds[k]`` is an embedding)."""
    T = len(frames)
    times = (frames / anim.fps).astype(np.float32)
    names = list(anim.joint_names)
    P = np.asarray(anim.parents, dtype=np.int64)
    J = len(names)
    B = np.asarray(anim.bind_transforms, dtype=np.float64)
    rest_local = _local_transforms(P, B)
    q_rest = quat_from_matrix(rest_local[:, :3, :3])
    buf = _Buffer()

    # ---- body: skinned mesh -------------------------------------------------------------------
    V = np.asarray(anim.body_vertices, dtype=np.float64)
    F = np.asarray(anim.body_faces, dtype=np.int64)
    attributes = {"POSITION": buf.accessor(V.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)}
    joints, weights = _pack_influences(
        np.asarray(anim.body_skin_indices, dtype=np.int64), np.asarray(anim.body_skin_weights, dtype=np.float64)
    )
    jtype, jdtype = (_UNSIGNED_BYTE, np.uint8) if J <= 256 else (_UNSIGNED_SHORT, np.uint16)
    if tolerance is None:
        attributes["NORMAL"] = buf.accessor(vertex_normals(V, F).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)
        weight_accs = [
            buf.accessor(weights[:, 4 * s : 4 * s + 4], _FLOAT, "VEC4", _ARRAY_BUFFER)
            for s in range(joints.shape[1] // 4)
        ]
    else:
        attributes["NORMAL"], weight_accs, joints = _quantised_body(buf, vertex_normals(V, F), weights, joints)
    for s in range(joints.shape[1] // 4):
        attributes[f"JOINTS_{s}"] = buf.accessor(
            joints[:, 4 * s : 4 * s + 4].astype(jdtype), jtype, "VEC4", _ARRAY_BUFFER
        )
        attributes[f"WEIGHTS_{s}"] = weight_accs[s]

    def indices(faces: np.ndarray, nv: int) -> int:
        itype, idtype = (_UNSIGNED_SHORT, np.uint16) if nv < 65535 else (_UNSIGNED_INT, np.uint32)
        return buf.accessor(np.asarray(faces).reshape(-1).astype(idtype), itype, "SCALAR", _ELEMENT_ARRAY_BUFFER)

    # World matrices glTF composes from the written rest TRS, and their inverses as bind matrices.
    world = np.empty_like(rest_local)
    for j in range(J):
        world[j] = rest_local[j] if P[j] < 0 else world[P[j]] @ rest_local[j]
    ibm = np.linalg.inv(world)
    ibm_acc = buf.accessor(np.swapaxes(ibm, -1, -2).astype(np.float32).reshape(J, 16), _FLOAT, "MAT4")

    nodes = [
        {
            "name": names[j],
            "translation": [float(x) for x in rest_local[j, :3, 3]],
            "rotation": [float(x) for x in q_rest[j]],
        }
        for j in range(J)
    ]
    for j in range(1, J):
        nodes[P[j]].setdefault("children", []).append(j)
    meshes = [
        {
            "name": "body_mesh",
            "primitives": [
                {"attributes": attributes, "indices": indices(F, len(V)), "mode": _TRIANGLES, "material": 0}
            ],
        }
    ]
    materials = [
        {
            "name": "body_material",
            "pbrMetallicRoughness": {
                "baseColorFactor": _linear(anim.body_color),
                "metallicFactor": 0.0,
                "roughnessFactor": 0.8,
            },
        }
    ]
    nodes.append({"name": "body", "mesh": 0, "skin": 0})
    scene_nodes = [0, J]

    # ---- garments: morph-target point caches --------------------------------------------------
    garment_nodes = []
    info = {"position_error_max_m": 0.0, "between_keys_error_max_m": 0.0, "surface_error_p99_m": 0.0, "surface_error_max_m": 0.0,
            "short_targets": 0, "targets": 0, "garment_vertices": 0, "layer_bytes": []}  # fmt: skip
    for k, L in enumerate(anim.layers, start=1):
        start = buf.length
        embed = embeds[k - 1] if embeds else None
        pos_all = np.asarray(L.positions, dtype=np.float64) if embed is None else embed.positions(L.positions)
        faces = np.asarray(L.faces) if embed is None else embed.faces
        pos = pos_all[frames]
        if tolerance is None:
            attrs, targets, keys = _garment_float(buf, pos, faces, normals)
        else:
            attrs, targets, keys, recon = _garment_quantised(buf, pos, tolerance)
            info["position_error_max_m"] = max(
                info["position_error_max_m"], float(np.linalg.norm(recon - pos, axis=2).max())
            )
            info["between_keys_error_max_m"] = max(
                info["between_keys_error_max_m"], _between_keys_error(pos_all, frames, recon)
            )
            info["short_targets"] += sum(buf.accessors[t["POSITION"]]["componentType"] == _SHORT for t in targets)
            info["targets"] += len(targets)
            if embed is not None:
                d = _surface_error(np.asarray(L.positions, dtype=np.float64), recon, faces, frames)
                info["surface_error_p99_m"] = max(info["surface_error_p99_m"], float(np.percentile(d, 99)))
                info["surface_error_max_m"] = max(info["surface_error_max_m"], float(d.max()))
        info["garment_vertices"] += int(pos.shape[1])
        prim = {
            "attributes": attrs,
            "indices": indices(faces, len(pos[0])),
            "mode": _TRIANGLES,
            "material": len(materials),
        }
        mesh = {"name": f"layer_{k}_{L.type}_mesh", "primitives": [prim]}
        if targets:
            prim["targets"] = targets
            mesh["weights"] = [0.0] * len(targets)
            mesh["extras"] = {"targetNames": [f"frame_{int(frames[t]):04d}" for t in range(1, T)]}
        meshes.append(mesh)
        materials.append({"name": f"layer_{k}_{L.type}_material", "doubleSided": True,
                          "pbrMetallicRoughness": {"baseColorFactor": _linear(L.color), "metallicFactor": 0.0, "roughnessFactor": 0.9}})  # fmt: skip
        garment_nodes.append((len(nodes), keys))
        scene_nodes.append(len(nodes))
        nodes.append({"name": f"layer_{k}_{L.type}", "mesh": len(meshes) - 1})
        info["layer_bytes"].append(buf.length - start)

    gltf: dict = {
        "asset": {"version": "2.0", "generator": "Layerscan pipeline.animation.export_gltf"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": scene_nodes}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "skins": [{"name": "body_skin", "joints": list(range(J)), "skeleton": 0, "inverseBindMatrices": ibm_acc}],
    }
    if tolerance is not None and info["targets"]:
        gltf["extensionsUsed"] = [_QUANTISATION]
        gltf["extensionsRequired"] = [_QUANTISATION]  # a viewer without it would read the targets as floats
        gltf["asset"]["extras"] = {"preview": {"frames": [int(f) for f in frames], "tolerance_m": tolerance, "garment_vertices": info["garment_vertices"],
                                               "of_garment_vertices": int(sum(L.positions.shape[1] for L in anim.layers)),
                                               "full_resolution": "station export --format gltf"}}  # fmt: skip

    # ---- animation ----------------------------------------------------------------------------
    M = np.asarray(anim.joint_transforms, dtype=np.float64)[frames]
    local = _local_transforms(P, M)
    q = quat_from_matrix(local[..., :3, :3])  # (T, J, 4)
    for t in range(1, T):  # keep consecutive keys in one hemisphere so slerp takes the short way
        flip = np.einsum("jc,jc->j", q[t], q[t - 1]) < 0
        q[t, flip] = -q[t, flip]
    time_acc = buf.accessor(times, _FLOAT, "SCALAR", minmax=True)
    samplers, channels = [], []
    rot = np.ascontiguousarray(np.swapaxes(q, 0, 1)).astype(np.float32)  # (J, T, 4)
    rot_view = buf.view(rot)
    for j in range(J):
        acc = buf.accessor(rot[j], _FLOAT, "VEC4", view=rot_view, offset=j * T * 16, count=T)
        samplers.append({"input": time_acc, "output": acc, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "rotation"}})
    roots = np.flatnonzero(P < 0)
    for j in roots:
        acc = buf.accessor(np.ascontiguousarray(local[:, j, :3, 3]).astype(np.float32), _FLOAT, "VEC3")
        samplers.append({"input": time_acc, "output": acc, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": int(j), "path": "translation"}})
    for node, keys in garment_nodes:
        if keys.shape[1] == 0:
            continue
        acc = buf.accessor(keys.reshape(-1), _FLOAT, "SCALAR")
        samplers.append({"input": time_acc, "output": acc, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": "weights"}})
    gltf["animations"] = [{"name": f"{anim.mode}", "samplers": samplers, "channels": channels}]

    binary = buf.bytes()
    gltf["buffers"] = [{"byteLength": len(binary)}]
    gltf["bufferViews"] = buf.views
    gltf["accessors"] = buf.accessors
    return gltf, binary, info


def write_gltf(anim, path: str | Path, **kwargs) -> Path:
    """Write :func:`animation_glb` to ``path`` atomically (temporary file + rename)."""
    return _write(animation_glb(anim, **kwargs), Path(path))


def write_preview(anim, path: str | Path, **kwargs) -> dict:
    """Write :func:`preview_glb` to ``path`` atomically; returns its figures (with ``path``)."""
    data, info = preview_glb(anim, **kwargs)
    return {**info, "path": str(_write(data, Path(path)))}


def _write(data: bytes, path: Path) -> Path:
    with atomic_write(path) as tmp:
        tmp.write_bytes(data)
    return path
