"""Skinned glTF export of the body model (pipeline/body/gltf.py), checked three ways:

- our own small GLB reader (written here, independently of the writer): the container, the
  accessors, the rig (inverse bind matrices against the nodes' world rest matrices) and linear blend
  skinning recomputed from the file alone against ``BodyModel.posed``;
- the Khronos glTF-Validator (tools/gltf-validator, through tools/gltf_check.py), skipped when node
  is not installed;
- Blender's glTF importer, headless (tools/blender_check.py), skipped when blender is not installed.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.body import gltf as G
from pipeline.body.model import BodyModel
from pipeline.geometry import rodrigues

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("gltf_check", ROOT / "tools" / "gltf_check.py")
gltf_check = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gltf_check)

needs_node = pytest.mark.skipif(
    shutil.which("node") is None,
    reason="node is not installed: the Khronos glTF-Validator runs on node (apt-get install -y nodejs npm)",
)
needs_blender = pytest.mark.skipif(
    shutil.which("blender") is None,
    reason="blender is not installed (apt-get install -y blender python3-numpy); the headless import check needs it",
)


# ---- an independent GLB reader ------------------------------------------------------------------
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def read_glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    gltf = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942 and blen % 4 == 0
    assert 28 + jlen + blen == len(data)
    binary = data[28 + jlen : 28 + jlen + blen]
    assert gltf["buffers"][0]["byteLength"] <= blen
    return gltf, binary


def accessor(gltf: dict, binary: bytes, i: int) -> np.ndarray:
    acc = gltf["accessors"][i]
    view = gltf["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_COMPONENTS[acc["componentType"]]).newbyteorder("<")
    width = _WIDTH[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    assert start % 4 == 0 and view.get("byteOffset", 0) % 4 == 0
    stride = view.get("byteStride", width * dtype.itemsize)
    rows = (
        [np.frombuffer(binary, dtype, width, start + k * stride) for k in range(acc["count"])]
        if stride != width * dtype.itemsize
        else None
    )
    a = (
        np.stack(rows)
        if rows is not None
        else np.frombuffer(binary, dtype, acc["count"] * width, start).reshape(acc["count"], width)
    )
    assert (
        start + (acc["count"] - 1) * stride + width * dtype.itemsize <= view.get("byteOffset", 0) + view["byteLength"]
    )
    if acc.get("normalized"):
        a = a.astype(np.float64) / np.iinfo(dtype).max
    return a.reshape(acc["count"], 4, 4).transpose(0, 2, 1) if acc["type"] == "MAT4" else a  # column-major


def quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def node_locals(gltf: dict) -> list[np.ndarray]:
    out = []
    for node in gltf["nodes"]:
        M = np.eye(4)
        if "matrix" in node:
            M = np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
        else:
            M[:3, :3] = quat_matrix(node.get("rotation", [0, 0, 0, 1])) * np.array(node.get("scale", [1, 1, 1]))
            M[:3, 3] = node.get("translation", [0, 0, 0])
        out.append(M)
    return out


def node_worlds(gltf: dict, locals_: list[np.ndarray]) -> list[np.ndarray]:
    world: list[np.ndarray | None] = [None] * len(gltf["nodes"])

    def walk(i: int, parent: np.ndarray) -> None:
        world[i] = parent @ locals_[i]
        for c in gltf["nodes"][i].get("children", []):
            walk(c, world[i])

    for i in gltf["scenes"][gltf.get("scene", 0)]["nodes"]:
        walk(i, np.eye(4))
    return world


def skin_from_file(gltf: dict, binary: bytes, locals_: list[np.ndarray]) -> np.ndarray:
    """Linear blend skinning exactly as a glTF viewer does it, from the file's data only."""
    mesh_node = next(i for i, n in enumerate(gltf["nodes"]) if "skin" in n)
    skin = gltf["skins"][gltf["nodes"][mesh_node]["skin"]]
    prim = gltf["meshes"][gltf["nodes"][mesh_node]["mesh"]]["primitives"][0]
    pos = accessor(gltf, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    world = node_worlds(gltf, locals_)
    ibm = accessor(gltf, binary, skin["inverseBindMatrices"]).astype(np.float64)
    A = np.stack([world[j] for j in skin["joints"]]) @ ibm  # (J, 4, 4) joint matrices
    out = np.zeros_like(pos)
    s = 0
    while f"JOINTS_{s}" in prim["attributes"]:
        jt = accessor(gltf, binary, prim["attributes"][f"JOINTS_{s}"]).astype(np.int64)
        wt = accessor(gltf, binary, prim["attributes"][f"WEIGHTS_{s}"]).astype(np.float64)
        for k in range(4):
            M = A[jt[:, k]]
            out += wt[:, k, None] * (np.einsum("vab,vb->va", M[:, :3, :3], pos) + M[:, :3, 3])
        s += 1
    return out


def animated_locals(gltf: dict, binary: bytes, frame: int) -> list[np.ndarray]:
    """Node local matrices with the animation's key ``frame`` applied."""
    anim = gltf["animations"][0]
    trs = {
        i: {"translation": n.get("translation", [0, 0, 0]), "rotation": n.get("rotation", [0, 0, 0, 1])}
        for i, n in enumerate(gltf["nodes"])
    }
    for ch in anim["channels"]:
        sampler = anim["samplers"][ch["sampler"]]
        assert sampler["interpolation"] == "LINEAR"
        trs[ch["target"]["node"]][ch["target"]["path"]] = accessor(gltf, binary, sampler["output"])[frame]
    return node_locals({"nodes": [{**gltf["nodes"][i], **trs[i]} for i in range(len(gltf["nodes"]))]})


# ---- fixtures -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel.load()


@pytest.fixture(scope="module")
def rig(model) -> dict:
    return dict(
        vertices=model.template,
        faces=model.faces,
        joint_names=model.joint_names,
        parents=model.parents,
        joint_positions=model.joints(),
        joint_rotations=model.rest_rotations,
        skin_indices=model.skin_indices,
        skin_weights=model.skin_weights,
    )


@pytest.fixture(scope="module")
def body_glb(rig, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gltf") / "body.glb"
    t0 = time.perf_counter()
    G.write_skinned_glb(path, **rig)
    print(f"\nexported the mean body in {time.perf_counter() - t0:.3f} s, {path.stat().st_size / 1e6:.3f} MB")
    return path


def _animation(model: BodyModel, n: int = 4) -> tuple[dict, np.ndarray, np.ndarray]:
    """n frames bending the left elbow and right knee, turning the head, walking the root forward."""
    P = np.zeros((model.n_joints, 3))
    P[model.joint_index("lowerarm_l")] = [np.pi / 3, 0, 0]
    P[model.joint_index("calf_r")] = [0, 0, -0.8]
    P[model.joint_index("head")] = [0.2, 0.4, 0.0]
    P[model.joint_index("spine_02")] = [0.1, 0.0, 0.15]
    s = np.linspace(0, 1, n)
    poses = s[:, None, None] * P  # (T, J, 3)
    shift = np.stack([0.05 * s, 0.02 * s, 0.3 * s], axis=1)  # (T, 3) metres
    anim = {
        "times": np.arange(n) * 0.5,
        "rotations": G.pose_to_local_quaternions(model.parents, model.rest_rotations, poses),
        "root_translation": model.joints()[0] + shift,
    }
    return anim, poses, shift


def _translation(d: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = d
    return T


# ---- the file, read back ------------------------------------------------------------------------
def test_glb_container_and_mesh_attributes(body_glb, model):
    gltf, binary = read_glb(body_glb.read_bytes())
    assert gltf["asset"]["version"] == "2.0"
    for v in gltf["bufferViews"]:
        assert v["byteOffset"] % 4 == 0
    prim = gltf["meshes"][0]["primitives"][0]
    attrs = prim["attributes"]
    assert set(attrs) == {
        "POSITION",
        "NORMAL",
        "JOINTS_0",
        "WEIGHTS_0",
        "JOINTS_1",
        "WEIGHTS_1",
    }  # 6 influences -> 2 sets

    pos = accessor(gltf, binary, attrs["POSITION"])
    assert pos.shape == (13718, 3) == model.template.shape
    np.testing.assert_allclose(pos, model.template, atol=1e-6)
    acc = gltf["accessors"][attrs["POSITION"]]
    np.testing.assert_array_equal(acc["min"], pos.min(axis=0))
    np.testing.assert_array_equal(acc["max"], pos.max(axis=0))
    np.testing.assert_array_equal(accessor(gltf, binary, prim["indices"]).reshape(-1, 3), model.faces)

    n = accessor(gltf, binary, attrs["NORMAL"]).astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    # Outward normals: on the body's front (+Z) surface at chest height they point forward.
    chest = (np.abs(pos[:, 1] - 1.3) < 0.05) & (np.abs(pos[:, 0]) < 0.05) & (pos[:, 2] > 0.05)
    assert chest.sum() > 3 and np.all(n[chest, 2] > 0.5)

    jt = np.concatenate([accessor(gltf, binary, attrs[f"JOINTS_{s}"]) for s in (0, 1)], axis=1).astype(np.int64)
    wt = np.concatenate([accessor(gltf, binary, attrs[f"WEIGHTS_{s}"]) for s in (0, 1)], axis=1)
    assert wt.dtype == np.float32 and wt.min() >= 0
    np.testing.assert_allclose(wt.astype(np.float64).sum(axis=1), 1.0, atol=2e-7)
    assert np.all(jt[wt == 0] == 0)  # zero weights point at joint 0, as the spec advises
    # Same influences as the model (dense comparison).
    dense_file = np.zeros((model.n_vertices, model.n_joints))
    np.add.at(dense_file, (np.arange(model.n_vertices)[:, None], jt), wt)
    dense_model = np.zeros_like(dense_file)
    np.add.at(dense_model, (np.arange(model.n_vertices)[:, None], model.skin_indices), model.skin_weights)
    np.testing.assert_allclose(dense_file, dense_model, atol=1e-6)


def test_repeated_joints_are_merged_and_weights_renormalised(model, rig, tmp_path):
    """8 influences, the first two repeated, not summing to 1: the file has unique joints, sums of 1."""
    idx = np.concatenate([model.skin_indices, model.skin_indices[:, :2]], axis=1)
    w = np.concatenate([model.skin_weights, model.skin_weights[:, :2]], axis=1)
    w *= np.random.default_rng(0).uniform(0.5, 3.0, (model.n_vertices, 1))
    path = tmp_path / "merged.glb"
    G.write_skinned_glb(path, **{**rig, "skin_indices": idx, "skin_weights": w})
    gltf, binary = read_glb(path.read_bytes())
    attrs = gltf["meshes"][0]["primitives"][0]["attributes"]
    jt = np.concatenate([accessor(gltf, binary, attrs[f"JOINTS_{s}"]) for s in (0, 1)], axis=1).astype(np.int64)
    wt = np.concatenate([accessor(gltf, binary, attrs[f"WEIGHTS_{s}"]) for s in (0, 1)], axis=1).astype(np.float64)
    np.testing.assert_allclose(wt.sum(axis=1), 1.0, atol=2e-7)
    for v in range(0, model.n_vertices, 97):
        used = jt[v][wt[v] > 0]
        assert len(used) == len(set(used.tolist())), f"vertex {v} repeats a joint: {jt[v]} {wt[v]}"
    rows = np.arange(model.n_vertices)[:, None]
    dense_file = np.zeros((model.n_vertices, model.n_joints))
    np.add.at(dense_file, (rows, jt), wt)
    dense_in = np.zeros_like(dense_file)
    np.add.at(dense_in, (rows, idx), w)
    np.testing.assert_allclose(dense_file, dense_in / dense_in.sum(axis=1, keepdims=True), atol=1e-6)
    if shutil.which("node"):
        _assert_clean(gltf_check.validate(path))


def test_inverse_bind_matrices_invert_the_joints_world_rest_matrices(body_glb, model):
    gltf, binary = read_glb(body_glb.read_bytes())
    skin = gltf["skins"][0]
    assert [gltf["nodes"][j]["name"] for j in skin["joints"]] == list(model.joint_names)
    world = node_worlds(gltf, node_locals(gltf))
    W = np.stack([world[j] for j in skin["joints"]])
    ibm = accessor(gltf, binary, skin["inverseBindMatrices"]).astype(np.float64)
    np.testing.assert_allclose(ibm @ W, np.broadcast_to(np.eye(4), W.shape), atol=1e-5)
    # The nodes' world rest frames are the model's joints and bone frames.
    np.testing.assert_allclose(W[:, :3, 3], model.joints(), atol=1e-7)  # bone frames are float32-exact only
    np.testing.assert_allclose(W[:, :3, :3], model.rest_rotations, atol=1e-6)
    # The skinned mesh node sits at the root with no transform of its own.
    mesh_node = next(i for i, n in enumerate(gltf["nodes"]) if "skin" in n)
    assert mesh_node in gltf["scenes"][0]["nodes"]
    assert not {"translation", "rotation", "scale", "matrix"} & set(gltf["nodes"][mesh_node])


@pytest.mark.parametrize("case", ["elbow_60deg", "several_joints"])
def test_skinning_by_the_file_matches_the_body_model(body_glb, model, case):
    gltf, binary = read_glb(body_glb.read_bytes())
    P = np.zeros((model.n_joints, 3))
    if case == "elbow_60deg":
        P[model.joint_index("lowerarm_l")] = [np.deg2rad(60), 0, 0]
    else:
        rng = np.random.default_rng(7)
        for name in (
            "pelvis",
            "spine_02",
            "upperarm_l",
            "lowerarm_l",
            "hand_l",
            "thigh_r",
            "calf_r",
            "neck_01",
            "head",
        ):
            P[model.joint_index(name)] = rng.normal(0, 0.4, 3)
    expected, _ = model.posed(pose=P)

    # A glTF viewer rotates node j by its local rest rotation times exp(theta_j) in its bone frame.
    locals_ = node_locals(gltf)
    index = {n["name"]: i for i, n in enumerate(gltf["nodes"])}
    for j, name in enumerate(model.joint_names):
        locals_[index[name]][:3, :3] = locals_[index[name]][:3, :3] @ rodrigues(P[j])
    got = skin_from_file(gltf, binary, locals_)

    moved = np.linalg.norm(expected - model.template, axis=1)
    assert moved.max() > 0.1  # the pose really moves the mesh: the comparison is not vacuous
    np.testing.assert_allclose(got, expected, atol=1e-4)
    # And at rest the file's skinning is the identity.
    np.testing.assert_allclose(skin_from_file(gltf, binary, node_locals(gltf)), model.template, atol=1e-5)


def test_pose_to_local_quaternions_matches_the_model(model):
    rng = np.random.default_rng(3)
    P = rng.normal(0, 0.3, (2, model.n_joints, 3))
    q = G.pose_to_local_quaternions(model.parents, model.rest_rotations, P)
    assert q.shape == (2, model.n_joints, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    # Compose the local rotations down the chain: world rotation = (model's R chain) O_j.
    Gm = model.joint_transforms(P, model.joints())
    for b in range(2):
        world = [None] * model.n_joints
        for j in range(model.n_joints):
            R = G.matrix_from_quat(q[b, j])
            p = model.parents[j]
            world[j] = R if p < 0 else world[p] @ R
        np.testing.assert_allclose(np.stack(world), Gm[b, :, :3, :3] @ model.rest_rotations, atol=1e-6)


def test_animation_keys_skin_like_the_model(model, rig):
    anim, poses, shift = _animation(model)
    gltf, binary = read_glb(G.skinned_glb(**rig, animation=anim))
    a = gltf["animations"][0]
    assert len(a["channels"]) == model.n_joints + 1
    times = accessor(gltf, binary, a["samplers"][0]["input"])
    np.testing.assert_allclose(times[:, 0], [0, 0.5, 1.0, 1.5])
    assert gltf["accessors"][a["samplers"][0]["input"]]["min"] == [0.0]
    assert gltf["accessors"][a["samplers"][0]["input"]]["max"] == [1.5]
    for k in (0, 2, 3):
        expected, _ = model.posed(pose=poses[k], global_transform=_translation(shift[k]))
        got = skin_from_file(gltf, binary, animated_locals(gltf, binary, k))
        np.testing.assert_allclose(got, expected, atol=1e-4)


# ---- the Khronos validator ----------------------------------------------------------------------
def _assert_clean(report: dict) -> None:
    issues = report["issues"]
    msgs = [f"{m['code']} ({m['severity']}) {m.get('pointer', '')}: {m['message']}" for m in issues["messages"]]
    assert issues["numErrors"] == 0, "\n".join(msgs)
    assert issues["numWarnings"] == 0, "\n".join(msgs)


@needs_node
def test_validator_accepts_the_body(body_glb):
    report = gltf_check.validate(body_glb)
    _assert_clean(report)
    info = report["info"]
    assert info["hasSkins"] and info["totalVertexCount"] == 13718 and info["maxInfluences"] == 8
    print(f"\nvalidator {report['validatorVersion']}: {report['issues']}")


@needs_node
def test_validator_accepts_an_animation_and_vertex_colours(model, rig, tmp_path):
    anim, _, _ = _animation(model, n=5)
    colors = (np.clip(model.template - model.template.min(0), 0, None) / np.ptp(model.template, axis=0) * 255).astype(
        np.uint8
    )
    path = tmp_path / "animated.glb"
    G.write_skinned_glb(path, **rig, vertex_colors=colors, animation=anim, name="subject")
    report = gltf_check.validate(path)
    _assert_clean(report)
    assert report["info"]["animationCount"] == 1

    gltf, binary = read_glb(path.read_bytes())
    c = accessor(gltf, binary, gltf["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"])
    srgb = colors / 255.0
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)  # COLOR_0 is linear
    np.testing.assert_allclose(c, linear, atol=1e-6)


@needs_node
def test_validator_catches_a_broken_file(body_glb, tmp_path):
    """The validator run is not a rubber stamp: a file with a bad accessor fails."""
    gltf, binary = read_glb(body_glb.read_bytes())
    gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["min"] = [0.0, 0.0, 0.0]
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    data = (
        struct.pack("<III", 0x46546C67, 2, 28 + len(js) + len(binary))
        + struct.pack("<II", len(js), 0x4E4F534A)
        + js
        + struct.pack("<II", len(binary), 0x004E4942)
        + binary
    )
    bad = tmp_path / "bad.glb"
    bad.write_bytes(data)
    report = gltf_check.validate(bad)
    assert report["issues"]["numErrors"] > 0
    assert any(m["code"] == "ACCESSOR_MIN_MISMATCH" for m in report["issues"]["messages"])


# ---- Blender ------------------------------------------------------------------------------------
@needs_blender
@pytest.mark.slow
def test_blender_imports_the_rigged_body(body_glb, model):
    report = gltf_check.blender_import(body_glb)
    print(
        f"\nblender {report['blender_version']} importer {report.get('importer_version')}: "
        f"{report['armatures']} armature, {report['bones']} bones, {report['meshes']} mesh, {report['vertices']} vertices"
    )
    assert report["armatures"] == 1
    assert report["bones"] == 53 and set(report["bone_names"]) == set(model.joint_names)
    assert report["meshes"] == 1 and report["vertices"] == 13718
    assert report["armature_modifier"] is True
    assert report["vertex_groups_are_joints"] is True, report["missing_vertex_groups"]


@needs_blender
@pytest.mark.slow
def test_blender_plays_the_animation_like_the_model(model, rig, tmp_path):
    """Blender's own skinning of the imported animation reproduces BodyModel.posed at a key."""
    anim, poses, shift = _animation(model)
    path = tmp_path / "animated.glb"
    G.write_skinned_glb(path, **rig, animation=anim)
    dump = tmp_path / "deformed.npy"
    report = gltf_check.blender_import(path, time=float(anim["times"][3]), dump=dump)
    assert report["actions"], "the importer made no action from the animation"
    got = np.load(dump)
    expected, _ = model.posed(pose=poses[3], global_transform=_translation(shift[3]))
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=1e-4)


# ---- bad input ----------------------------------------------------------------------------------
def _bad(rig: dict, model: BodyModel, case: str) -> dict:
    kw = dict(rig)
    if case == "faces_not_triangles":
        kw["faces"] = np.zeros((4, 4), dtype=np.int64)
    elif case == "faces_out_of_range":
        kw["faces"] = np.array([[0, 1, model.n_vertices]])
    elif case == "weights_shape":
        kw["skin_weights"] = model.skin_weights[:, :4]
    elif case == "joint_positions_shape":
        kw["joint_positions"] = model.joints()[:-1]
    elif case == "rotations_shape":
        kw["joint_rotations"] = np.eye(3)
    elif case == "nan_vertices":
        v = model.template.copy()
        v[100, 1] = np.nan
        kw["vertices"] = v
    elif case == "negative_weights":
        w = model.skin_weights.copy()
        w[5, 1] = -0.2
        kw["skin_weights"] = w
    elif case == "parents_unordered":
        p = model.parents.copy()
        p[2] = 7  # spine_01's parent would be lowerarm_l, which comes after it
        kw["parents"] = p
    elif case == "two_roots":
        p = model.parents.copy()
        p[45] = -1
        kw["parents"] = p
    elif case == "not_rotations":
        O = model.rest_rotations.copy()
        O[3] *= 2.0
        kw["joint_rotations"] = O
    elif case == "colours_shape":
        kw["vertex_colors"] = np.zeros((10, 3), dtype=np.uint8)
    elif case == "animation_times":
        anim, _, _ = _animation(model)
        anim["times"] = np.array([0.0, 0.5, 0.5, 1.0])
        kw["animation"] = anim
    elif case == "animation_shape":
        anim, _, _ = _animation(model)
        anim["rotations"] = anim["rotations"][:, :-1]
        kw["animation"] = anim
    return kw


@pytest.mark.parametrize(
    "case, message",
    [
        ("faces_not_triangles", r"faces must be \(F, 3\)"),
        ("faces_out_of_range", r"faces index vertices outside"),
        ("weights_shape", r"skin_weights must have the shape of skin_indices"),
        ("joint_positions_shape", r"joint_positions must be \(53, 3\)"),
        ("rotations_shape", r"joint_rotations must be \(53, 3, 3\)"),
        ("nan_vertices", r"vertices contain NaN"),
        ("negative_weights", r"skin_weights must be >= 0; vertex 5"),
        ("parents_unordered", r"parents are not topologically ordered: joint 2 \('spine_01'\)"),
        ("two_roots", r"exactly one root"),
        ("not_rotations", r"joint_rotations\[3\] \('spine_02'\) is not a rotation"),
        ("colours_shape", r"vertex_colors must be \(V=13718, 3\)"),
        ("animation_times", r"strictly increasing"),
        ("animation_shape", r"rotations must be \(T=4, J=53, 4\)"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(rig, model, case, message):
    with pytest.raises(ValueError, match=message):
        G.skinned_glb(**_bad(rig, model, case))


def test_write_leaves_no_file_on_bad_input(rig, model, tmp_path):
    path = tmp_path / "x.glb"
    with pytest.raises(ValueError):
        G.write_skinned_glb(path, **_bad(rig, model, "nan_vertices"))
    assert list(tmp_path.iterdir()) == []


# ---- the browser preview of a baked animation (pipeline.animation.export_gltf.preview_glb) --------
def _tube(nu: int, nv: int, r: float = 0.2, h: float = 0.5, y0: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """(nu*nv, 3) vertices and faces of an open cylinder around the body's waist, metres."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, nu, endpoint=False), np.linspace(0, 1, nv), indexing="ij")
    P = np.stack([r * np.cos(u), y0 + h * v, r * np.sin(u)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv - 1), indexing="ij")
    a, b = i * nv + j, ((i + 1) % nu) * nv + j
    return P, np.concatenate(
        [np.stack([a, b, a + 1], -1).reshape(-1, 3), np.stack([b, b + 1, a + 1], -1).reshape(-1, 3)]
    )


def _baked(model: BodyModel, nu: int, nv: int, frames: int = 31, flap: float = 0.0):
    """A baked Animation at 30 fps: the body walking forward 1.2 m/s and bending its left elbow
    by up to 60 degrees, a tube garment moving with it and waving (3 cm), and with ``flap`` 20 of
    its vertices jumping ``flap`` metres on odd frames (an increment an 8-bit target cannot hold
    within 1 mm)."""
    from pipeline.formats.animation import AnimatedLayer, Animation

    B = np.tile(np.eye(4), (model.n_joints, 1, 1))
    B[:, :3, :3], B[:, :3, 3] = model.rest_rotations, model.joints()
    t = np.arange(frames) / 30.0
    shift = np.stack([0.1 * t, 0 * t, 1.2 * t], 1)
    elbow = model.joint_index("lowerarm_l")
    forearm = [j for j in range(model.n_joints) if j == elbow or _descends(model.parents, j, elbow)]
    M = np.repeat(B[None], frames, 0)
    for f in range(frames):
        T = np.eye(4)
        T[:3, :3] = rodrigues(np.array([np.pi / 3 * f / max(frames - 1, 1), 0.0, 0.0]))
        T[:3, 3] = B[elbow, :3, 3] - T[:3, :3] @ B[elbow, :3, 3]  # about the elbow
        M[f, forearm] = T @ B[forearm]
    M[:, :, :3, 3] += shift[:, None]
    P, F = _tube(nu, nv)
    wave = 0.03 * np.sin(6 * t[:, None] + 8 * P[None, :, 1])[..., None] * np.array([1.0, 0.0, 0.5])
    pos = P[None] + shift[:, None] + wave
    pos[:, :20, 1] += flap * (np.arange(frames) % 2)[:, None]
    layer = AnimatedLayer(
        type="tshirt",
        faces=F,
        positions=pos.astype(np.float32),
        color=np.array([0.2, 0.4, 0.8]),
        physics_weight=np.ones(len(P)),
    )
    return Animation(fps=30.0, mode="blend", weighting="smooth", joint_names=tuple(model.joint_names), parents=model.parents, bind_transforms=B,
                     joint_transforms=M, body_vertices=model.template, body_faces=model.faces, body_skin_indices=model.skin_indices,
                     body_skin_weights=model.skin_weights, body_color=np.array([0.8, 0.6, 0.5]), layers=[layer], info={})  # fmt: skip


def _descends(parents, j: int, ancestor: int) -> bool:
    while parents[j] >= 0:
        j = parents[j]
        if j == ancestor:
            return True
    return False


def _garment_at_keys(gltf: dict, binary: bytes, node_name: str) -> np.ndarray:
    """(keys, V, 3): what a viewer shows of a garment node at each animation key, from the file
    alone: base POSITION + sum_t weight_t(key) * target_t, the weights read from the animation."""
    index = next(i for i, n in enumerate(gltf["nodes"]) if n.get("name") == node_name)
    prim = gltf["meshes"][gltf["nodes"][index]["mesh"]]["primitives"][0]
    base = accessor(gltf, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    targets = np.stack([accessor(gltf, binary, t["POSITION"]).astype(np.float64) for t in prim["targets"]])  # (n, V, 3)
    anim = gltf["animations"][0]
    ch = next(c for c in anim["channels"] if c["target"] == {"node": index, "path": "weights"})
    w = accessor(gltf, binary, anim["samplers"][ch["sampler"]]["output"]).astype(np.float64).reshape(-1, len(targets))
    return base[None] + np.einsum("kt,tvc->kvc", w, targets)


@pytest.fixture(scope="module")
def flapping(model):
    return _baked(model, 60, 40, flap=0.2)


def test_preview_plays_the_bake_within_a_millimetre(flapping):
    """At every key the preview's garment, as a viewer sums it from the file, is within the 1 mm
    tolerance of the bake; the targets are 8-bit where that holds and 16-bit where it does not (the
    flap), the garment has no normals (shaded flat from the morphed triangles), the skeleton
    keys are the bake's, and the file declares KHR_mesh_quantization."""
    from pipeline.animation.export_gltf import preview_glb

    data, info = preview_glb(flapping)
    gltf, binary = read_glb(data)
    assert gltf["extensionsRequired"] == gltf["extensionsUsed"] == ["KHR_mesh_quantization"]
    assert (
        info["frame_step"] == 1
        and info["frames"] == 31
        and gltf["asset"]["extras"]["preview"]["frames"] == list(range(31))
    )
    prim = next(m for m in gltf["meshes"] if m["name"] == "layer_1_tshirt_mesh")["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION"}
    kinds = [gltf["accessors"][t["POSITION"]]["componentType"] for t in prim["targets"]]
    assert set(kinds) == {5120, 5122}, kinds  # BYTE targets and, for the flap's jumps, SHORT ones
    for t in prim["targets"]:
        acc = gltf["accessors"][t["POSITION"]]
        assert gltf["bufferViews"][acc["bufferView"]]["byteStride"] == (4 if acc["componentType"] == 5120 else 8)
    shown = _garment_at_keys(gltf, binary, "layer_1_tshirt")
    baked = flapping.layers[0].positions.astype(np.float64)
    err = np.linalg.norm(shown - baked, axis=2)
    assert err.max() <= 1e-3 + 1e-6, err.max()
    assert (
        abs(err.max() - info["position_error_max_m"]) < 1e-6 and err.max() > 1e-5
    )  # the figure it reports is the file's; quantised, not exact
    assert np.abs(shown[1:] - shown[:-1]).max() > 0.19  # the flap's jumps are in the file
    # The body (16-bit weights, 8-bit normals) skins from the file to the baked body at a key.
    body = gltf["meshes"][0]["primitives"][0]["attributes"]
    assert (
        gltf["accessors"][body["WEIGHTS_0"]]["componentType"] == 5123
        and gltf["accessors"][body["NORMAL"]]["componentType"] == 5120
    )
    k = 27
    skinned = skin_from_file(gltf, binary, animated_locals(gltf, binary, k))
    assert (
        np.abs(flapping.body_positions(k) - flapping.body_positions(0)).max() > 0.3
    )  # the forearm bent, the body walked
    np.testing.assert_allclose(skinned, flapping.body_positions(k), atol=1e-4)


@pytest.fixture(scope="module")
def dense(model):
    return _baked(model, 100, 50)


def test_preview_decimates_the_garments_to_fit_the_budget(dense):
    """Over the budget at every frame, the garments are decimated to fit and every frame is kept:
    each preview vertex is within the tolerance of the bake's surface at every key, the bake's
    vertices are within a millimetre of the preview's surface (p99), and the hems stay."""
    from pipeline.animation.export_gltf import preview_glb
    from pipeline.animation.garment_weights import closest_points

    every, info1 = preview_glb(dense, mb_per_second=50.0)
    assert info1["frame_step"] == 1 and info1["garment_fraction"] == 1.0 and info1["garment_vertices"] == 5000
    budget = 0.75 * len(every) / 1e6  # per second: the clip is 1 s long
    data, info = preview_glb(dense, mb_per_second=budget)
    assert info["within_budget"] and len(data) / 1e6 <= budget
    assert (
        info["frame_step"] == 1
        and info["frames"] == 31
        and info["garment_fraction"] < 1
        and info["garment_vertices"] < 5000
    )
    gltf, binary = read_glb(data)
    assert gltf["asset"]["extras"]["preview"]["garment_vertices"] == info["garment_vertices"]
    shown = _garment_at_keys(gltf, binary, "layer_1_tshirt")
    prim = next(m for m in gltf["meshes"] if m["name"] == "layer_1_tshirt_mesh")["primitives"][0]
    low_faces = accessor(gltf, binary, prim["indices"]).reshape(-1, 3).astype(np.int64)
    L = dense.layers[0]
    baked = L.positions.astype(np.float64)
    on_bake = max(closest_points(shown[k], baked[k], L.faces)[2].max() for k in range(31))
    assert on_bake <= 1e-3 + 1e-5, on_bake
    to_preview = np.concatenate([closest_points(baked[k], shown[k], low_faces)[2] for k in (0, 15, 30)])
    assert np.percentile(to_preview, 99) < 1e-3 and info["surface_error_p99_m"] < 1e-3, (
        np.percentile(to_preview, 99),
        info,
    )
    # The hems: the preview's open edges lie on the tube's two rims (y 0.9 and 1.4 at rest), both kept whole.
    tri_edges = np.sort(np.concatenate([low_faces[:, [0, 1]], low_faces[:, [1, 2]], low_faces[:, [2, 0]]]), axis=1)
    edges, counts = np.unique(tri_edges, axis=0, return_counts=True)
    rim = np.unique(edges[counts == 1])  # edges of one triangle only: the open ones
    y = shown[0][rim, 1]
    assert np.all((np.abs(y - 0.9) < 1e-3) | (np.abs(y - 1.4) < 1e-3)), y
    assert np.abs(shown[0][:, 1].min() - 0.9) < 1e-3 and np.abs(shown[0][:, 1].max() - 1.4) < 1e-3


def test_preview_keeps_fewer_frames_only_below_the_decimation_floor(dense):
    """When the garments may not be decimated that far, every k-th frame for the smallest k that
    fits, the last frame kept, the key times the bake's; in between the viewer interpolates, and
    the figure for that error is the interpolation's against the bake."""
    from pipeline.animation.export_gltf import preview_glb

    every, _ = preview_glb(dense, mb_per_second=50.0)
    budget = 0.75 * len(every) / 1e6
    data, info = preview_glb(dense, mb_per_second=budget, min_fraction=0.95)
    assert (
        info["within_budget"]
        and len(data) / 1e6 <= budget
        and info["frame_step"] > 1
        and info["garment_fraction"] == 0.95
    )
    gltf, binary = read_glb(data)
    kept = gltf["asset"]["extras"]["preview"]["frames"]
    assert kept[0] == 0 and kept[-1] == 30 and len(kept) == info["frames"] < 31
    a = gltf["animations"][0]
    np.testing.assert_allclose(
        accessor(gltf, binary, a["samplers"][0]["input"])[:, 0], np.array(kept) / 30.0, atol=1e-6
    )
    from pipeline.animation.garment_weights import closest_points

    shown = _garment_at_keys(gltf, binary, "layer_1_tshirt")
    prim = next(m for m in gltf["meshes"] if m["name"] == "layer_1_tshirt_mesh")["primitives"][0]
    low_faces = accessor(gltf, binary, prim["indices"]).reshape(-1, 3).astype(np.int64)
    f = kept[0] + 1  # a frame left out: the viewer shows the interpolation of its two keys
    u = (f - kept[0]) / (kept[1] - kept[0])
    off = closest_points(dense.layers[0].positions[f], (1 - u) * shown[0] + u * shown[1], low_faces)[2].max()
    at_key = closest_points(dense.layers[0].positions[kept[1]], shown[1], low_faces)[2].max()
    assert at_key < 1e-3 < off <= info["between_keys_error_max_m"] + 1e-3, (at_key, off, info)


def test_preview_refuses_bad_settings(flapping):
    from pipeline.animation.export_gltf import preview_glb

    for kw, msg in (({"mb_per_second": 0}, "mb_per_second"), ({"tolerance": -1e-3}, "tolerance"), ({"tolerance": float("nan")}, "tolerance"),
                    ({"min_fps": 0}, "min_fps"), ({"min_fraction": 0}, "min_fraction"), ({"min_fraction": 1.5}, "min_fraction")):  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            preview_glb(flapping, **kw)


@needs_node
def test_validator_accepts_the_preview(flapping, tmp_path):
    from pipeline.animation.export_gltf import write_preview

    info = write_preview(flapping, tmp_path / "preview.glb")
    report = gltf_check.validate(info["path"])
    _assert_clean(report)
    assert report["info"]["animationCount"] == 1


@needs_blender
@pytest.mark.slow
def test_blender_plays_the_preview(flapping, tmp_path):
    """Blender's importer reads the quantised targets and their weights (a shape key value per
    frame, kept under 1: Blender clamps them there) and the quantised body, and shows the bake at a
    key within 1 mm."""
    from pipeline.animation.export_gltf import write_preview
    from test_animation import _blender_dump

    path = Path(write_preview(flapping, tmp_path / "preview.glb")["path"])
    got = _blender_dump(path, 9, tmp_path)  # scene at 30 fps: frame 9 = key 9
    np.testing.assert_allclose(got["layer_1_tshirt"], flapping.layers[0].positions[9], atol=1e-3)
    np.testing.assert_allclose(
        got["body"], flapping.body_positions(9), atol=1e-3
    )  # 16-bit weights, 8-bit normals: the body as baked
    assert np.abs(got["layer_1_tshirt"] - flapping.layers[0].positions[0]).max() > 0.1  # it moved: not the rest shape
