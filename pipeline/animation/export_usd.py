"""USD export of a baked Animation (usd-core): UsdSkel body with its skeletal animation, garments as
meshes with time-sampled points.

Layout of the stage::

    /Character                      Xform, the default prim
    /Character/Body                 SkelRoot
    /Character/Body/Skeleton        Skeleton: joints (paths "Root/pelvis/spine_01", ...),
                                    bindTransforms (world bone frames at the bind pose),
                                    restTransforms (local, the bind pose), skel:animationSource
    /Character/Body/Animation       SkelAnimation: joints, translations, rotations, scales,
                                    time-sampled (local to the parent joint)
    /Character/Body/Mesh            Mesh at the bind pose with primvars:skel:jointIndices and
                                    jointWeights (vertex interpolation, elementSize I) and
                                    skel:geomBindTransform = identity
    /Character/Garments/layer_I_TYPE  Mesh with points (and extent) time-sampled per frame

Conventions at the format boundary: upAxis Y, metersPerUnit 1, timeCodesPerSecond = framesPerSecond
= the animation's fps, time code f = frame f.  USD matrices act on row vectors (translation in the
last row): a numpy (4, 4) M acting on column vectors is written as M^T.  Quaternions are written
(real, imaginary) as Gf.Quatf(w, x, y, z).  Face winding: counter-clockwise seen from outside
(USD's default ``rightHanded`` orientation).  Colours: primvars:displayColor, linear.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.folders import atomic_write
from pipeline.animation.export_gltf import _linear, _local_transforms
from pipeline.body.gltf import quat_from_matrix


def _joint_paths(names, parents) -> list[str]:
    paths: list[str] = []
    for j, n in enumerate(names):
        p = int(parents[j])
        paths.append(n if p < 0 else f"{paths[p]}/{n}")
    return paths


def write_usd(anim, path: str | Path, frame_step: int = 1) -> Path:
    """Write the animation as a USD stage (``.usda`` text or ``.usd``/``.usdc`` binary by suffix),
    atomically (temporary file + rename).

    Args:
        anim: :class:`pipeline.formats.animation.Animation`.
        frame_step: keep every k-th frame (time codes stay the frame numbers).
    Raises:
        ImportError: usd-core is not installed.
        ValueError: an empty animation, a bad frame step or suffix.
    """
    from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

    path = Path(path)
    if path.suffix not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"USD file name must end in .usda, .usd or .usdc, got {path.name}")
    if anim.n_frames < 1 or frame_step < 1:
        raise ValueError(f"need frames and frame_step >= 1 (frames {anim.n_frames}, step {frame_step})")
    frames = np.arange(0, anim.n_frames, frame_step)
    with atomic_write(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(anim.fps)
        stage.SetFramesPerSecond(anim.fps)
        stage.SetStartTimeCode(float(frames[0]))
        stage.SetEndTimeCode(float(frames[-1]))
        root = UsdGeom.Xform.Define(stage, "/Character")
        stage.SetDefaultPrim(root.GetPrim())

        # ---- skeleton and its animation ----
        names = list(anim.joint_names)
        P = np.asarray(anim.parents, dtype=np.int64)
        paths = _joint_paths(names, P)
        B = np.asarray(anim.bind_transforms, dtype=np.float64)
        UsdSkel.Root.Define(stage, "/Character/Body")
        skel = UsdSkel.Skeleton.Define(stage, "/Character/Body/Skeleton")
        skel.CreateJointsAttr(Vt.TokenArray(paths))
        skel.CreateJointNamesAttr(Vt.TokenArray(names))
        skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(m.T.tolist()) for m in B]))
        rest_local = _local_transforms(P, B)
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(m.T.tolist()) for m in rest_local]))
        sk_anim = UsdSkel.Animation.Define(stage, "/Character/Body/Animation")
        sk_anim.CreateJointsAttr(Vt.TokenArray(paths))
        tr_attr = sk_anim.CreateTranslationsAttr()
        rot_attr = sk_anim.CreateRotationsAttr()
        sc_attr = sk_anim.CreateScalesAttr()
        sc_attr.Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(names)))
        local = _local_transforms(P, np.asarray(anim.joint_transforms, dtype=np.float64)[frames])
        q = quat_from_matrix(local[..., :3, :3])
        for i, f in enumerate(frames):
            tr_attr.Set(Vt.Vec3fArray.FromNumpy(local[i, :, :3, 3].astype(np.float32)), float(f))
            rot_attr.Set(
                Vt.QuatfArray([Gf.Quatf(float(w), float(x), float(y), float(z)) for x, y, z, w in q[i]]), float(f)
            )
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([sk_anim.GetPath()])

        # ---- skinned body mesh ----
        V = np.asarray(anim.body_vertices, dtype=np.float64)
        F = np.asarray(anim.body_faces, dtype=np.int64)
        mesh = UsdGeom.Mesh.Define(stage, "/Character/Body/Mesh")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(V.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(F)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(F.reshape(-1).tolist()))
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*V.min(0).tolist()), Gf.Vec3f(*V.max(0).tolist())]))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([Gf.Vec3f(*_linear(anim.body_color)[:3])])
        )
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        idx = np.asarray(anim.body_skin_indices, dtype=np.int32)
        w = np.asarray(anim.body_skin_weights, dtype=np.float64)
        w = w / w.sum(1, keepdims=True)
        I = idx.shape[1]
        binding.CreateJointIndicesPrimvar(False, I).Set(Vt.IntArray(idx.reshape(-1).tolist()))
        binding.CreateJointWeightsPrimvar(False, I).Set(Vt.FloatArray(w.astype(np.float32).reshape(-1).tolist()))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))

        # ---- garments: time-sampled points ----
        UsdGeom.Scope.Define(stage, "/Character/Garments")
        for k, L in enumerate(anim.layers, start=1):
            g = UsdGeom.Mesh.Define(stage, f"/Character/Garments/layer_{k}_{L.type}")
            gf = np.asarray(L.faces, dtype=np.int64)
            g.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(gf)))
            g.CreateFaceVertexIndicesAttr(Vt.IntArray(gf.reshape(-1).tolist()))
            g.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            g.CreateDoubleSidedAttr(True)
            g.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*_linear(L.color)[:3])]))
            pts, ext = g.CreatePointsAttr(), g.CreateExtentAttr()
            for f in frames:
                p = np.asarray(L.positions[f], dtype=np.float32)
                pts.Set(Vt.Vec3fArray.FromNumpy(p), float(f))
                ext.Set(Vt.Vec3fArray([Gf.Vec3f(*p.min(0).tolist()), Gf.Vec3f(*p.max(0).tolist())]), float(f))
        stage.GetRootLayer().Save()
        del stage
    return path
