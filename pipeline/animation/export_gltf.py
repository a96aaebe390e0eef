"""glTF 2.0 (GLB) export of a baked Animation: skinned body with its skeletal animation, garments as
morph-target point caches.  A browser (three.js ``GLTFLoader``) or a DCC plays it as it is.

Pure: an :class:`pipeline.animation.bake.Animation` in, GLB bytes (or a file) out.  The container,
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
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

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


def animation_glb(anim, name: str = "character", normals: bool = True, frame_step: int = 1) -> bytes:
    """The GLB bytes of a baked animation (see the module docstring).

    Args:
        anim: :class:`pipeline.animation.bake.Animation`.
        normals: also write NORMAL morph deltas (correct shading of moving cloth, twice the size).
        frame_step: keep every k-th frame (the time stamps stay true; fewer morph targets).
    Raises:
        ValueError: an empty animation or a bad frame step.
    """
    if anim.n_frames < 1:
        raise ValueError("the animation has no frames")
    if frame_step < 1:
        raise ValueError(f"frame_step must be >= 1, got {frame_step}")
    frames = np.arange(0, anim.n_frames, frame_step)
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
    attributes = {
        "POSITION": buf.accessor(V.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
        "NORMAL": buf.accessor(vertex_normals(V, F).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER),
    }
    joints, weights = _pack_influences(np.asarray(anim.body_skin_indices, dtype=np.int64), np.asarray(anim.body_skin_weights, dtype=np.float64))
    jtype, jdtype = (_UNSIGNED_BYTE, np.uint8) if J <= 256 else (_UNSIGNED_SHORT, np.uint16)
    for s in range(joints.shape[1] // 4):
        attributes[f"JOINTS_{s}"] = buf.accessor(joints[:, 4 * s:4 * s + 4].astype(jdtype), jtype, "VEC4", _ARRAY_BUFFER)
        attributes[f"WEIGHTS_{s}"] = buf.accessor(weights[:, 4 * s:4 * s + 4], _FLOAT, "VEC4", _ARRAY_BUFFER)

    def indices(faces: np.ndarray, nv: int) -> int:
        itype, idtype = (_UNSIGNED_SHORT, np.uint16) if nv < 65535 else (_UNSIGNED_INT, np.uint32)
        return buf.accessor(np.asarray(faces).reshape(-1).astype(idtype), itype, "SCALAR", _ELEMENT_ARRAY_BUFFER)

    # World matrices glTF composes from the written rest TRS, and their inverses as bind matrices.
    world = np.empty_like(rest_local)
    for j in range(J):
        world[j] = rest_local[j] if P[j] < 0 else world[P[j]] @ rest_local[j]
    ibm = np.linalg.inv(world)
    ibm_acc = buf.accessor(np.swapaxes(ibm, -1, -2).astype(np.float32).reshape(J, 16), _FLOAT, "MAT4")

    nodes = [{"name": names[j], "translation": [float(x) for x in rest_local[j, :3, 3]], "rotation": [float(x) for x in q_rest[j]]} for j in range(J)]
    for j in range(1, J):
        nodes[P[j]].setdefault("children", []).append(j)
    meshes = [{"name": "body_mesh", "primitives": [{"attributes": attributes, "indices": indices(F, len(V)), "mode": _TRIANGLES, "material": 0}]}]
    materials = [{"name": "body_material", "pbrMetallicRoughness": {"baseColorFactor": _linear(anim.body_color), "metallicFactor": 0.0, "roughnessFactor": 0.8}}]
    nodes.append({"name": "body", "mesh": 0, "skin": 0})
    scene_nodes = [0, J]

    # ---- garments: morph-target point caches --------------------------------------------------
    garment_nodes = []
    for k, L in enumerate(anim.layers, start=1):
        pos = np.asarray(L.positions, dtype=np.float64)[frames]
        base = pos[0]
        prim = {
            "attributes": {"POSITION": buf.accessor(base.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)},
            "indices": indices(L.faces, len(base)), "mode": _TRIANGLES, "material": len(materials),
        }  # fmt: skip
        nrm = _normals(pos, L.faces) if normals else None
        if nrm is not None:
            prim["attributes"]["NORMAL"] = buf.accessor(nrm[0].astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)
        targets = []
        for t in range(1, T):
            tgt = {"POSITION": buf.accessor((pos[t] - base).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)}
            if nrm is not None:
                tgt["NORMAL"] = buf.accessor((nrm[t] - nrm[0]).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER)
            targets.append(tgt)
        mesh = {"name": f"layer_{k}_{L.type}_mesh", "primitives": [prim]}
        if targets:
            prim["targets"] = targets
            mesh["weights"] = [0.0] * len(targets)
            mesh["extras"] = {"targetNames": [f"frame_{int(frames[t]):04d}" for t in range(1, T)]}
        meshes.append(mesh)
        materials.append({"name": f"layer_{k}_{L.type}_material", "doubleSided": True,
                          "pbrMetallicRoughness": {"baseColorFactor": _linear(L.color), "metallicFactor": 0.0, "roughnessFactor": 0.9}})  # fmt: skip
        garment_nodes.append((len(nodes), len(targets)))
        scene_nodes.append(len(nodes))
        nodes.append({"name": f"layer_{k}_{L.type}", "mesh": len(meshes) - 1})

    gltf: dict = {
        "asset": {"version": "2.0", "generator": "Layerscan pipeline.animation.export_gltf"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": scene_nodes}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "skins": [{"name": "body_skin", "joints": list(range(J)), "skeleton": 0, "inverseBindMatrices": ibm_acc}],
    }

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
    for node, n_targets in garment_nodes:
        if n_targets == 0:
            continue
        w = np.zeros((T, n_targets), np.float32)
        w[np.arange(1, T), np.arange(n_targets)] = 1.0
        acc = buf.accessor(w.reshape(-1), _FLOAT, "SCALAR")
        samplers.append({"input": time_acc, "output": acc, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": "weights"}})
    gltf["animations"] = [{"name": f"{anim.mode}", "samplers": samplers, "channels": channels}]

    binary = buf.bytes()
    gltf["buffers"] = [{"byteLength": len(binary)}]
    gltf["bufferViews"] = buf.views
    gltf["accessors"] = buf.accessors
    return _glb(gltf, binary)


def write_gltf(anim, path: str | Path, **kwargs) -> Path:
    """Write :func:`animation_glb` to ``path`` atomically (temporary file + rename)."""
    data = animation_glb(anim, **kwargs)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
