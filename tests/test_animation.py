"""Animation (issue 9, items 2-5): garment skin weights, Warp cloth, Eq. 8/9 blending, the Animation
artifact, glTF / USD export, the station commands.

The character is the virtual subject's exact garments (t-shirt, trousers, skirt, coat); the motion
the three real clips beside the checkout.  Clips are cut to a second or two and the warm-up
shortened to keep the file to about two minutes of CPU; the full-length figures come from
``station bench animate``.  Exports are checked three ways: an independent GLB reader (written here)
recomputing the skinned body and the morph targets from the file alone, the Khronos validator
(skipped without node), usd-core's own UsdSkel skinning, and Blender's importer (skipped without
blender; Debian's Blender has no USD importer, so that check is skipped with the reason).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import warp as wp
from typer.testing import CliRunner

from pipeline.animation import SimSettings, cloth_params
from pipeline.animation.bake import QualityMeter, animate, prepare, resample_motion
from pipeline.formats.animation import load_animation, save_animation
from pipeline.animation.blend import blend, paper_weights, smooth_weights
from pipeline.animation.skinning import skinning_matrices
from pipeline.animation.cloth import ClothParams, ClothSim, LayerSpec, waistband
from pipeline.animation.export_gltf import animation_glb, write_gltf
from pipeline.animation.garment_weights import edges_of
from pipeline.body.model import BodyModel, skin_vertices
from pipeline.formats.character import Character, Layer, load_character, save_character
from pipeline.layering import Surface
from pipeline.mocap import read_bvh, retarget
from pipeline.synth.character import character_from_subject
from pipeline.synth.subject import make_subject

ROOT = Path(__file__).resolve().parents[1]
MOCAP = ROOT.parent / "shared" / "data" / "mocap"
CLIPS = {
    "walk": MOCAP / "games105_walk60.bvh",
    "mixamo": MOCAP / "games105_mixamo_motion.bvh",
    "cmu": MOCAP / "cmu_01_01.bvh",
}
_spec = importlib.util.spec_from_file_location("gltf_check", ROOT / "tools" / "gltf_check.py")
gltf_check = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gltf_check)
needs_node = pytest.mark.skipif(
    shutil.which("node") is None, reason="node is not installed: the Khronos glTF-Validator runs on node"
)
needs_blender = pytest.mark.skipif(
    shutil.which("blender") is None, reason="blender is not installed (apt-get install -y blender python3-numpy)"
)
QUICK = {"warmup": 0.5, "settle": 0.25}


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def character(model):
    return character_from_subject(make_subject(1, ["tshirt", "trousers", "skirt", "coat"], model=model), model)


@pytest.fixture(scope="module")
def rig(character, model):
    return prepare(character, model, "smooth")


@pytest.fixture(scope="module")
def motions(model, character):
    out = {}
    for k, p in CLIPS.items():
        m = retarget(read_bvh(p), model, betas=character.body.betas)
        out[k] = (m, *resample_motion(m.poses, m.root_translation, m.fps, 30.0))
    return out


def clip(motions, key, seconds, start=0.0):
    _, poses, root = motions[key]
    a, b = int(start * 30), int((start + seconds) * 30) + 1
    return poses[a:b], root[a:b]


@pytest.fixture(scope="module")
def walk(character, model, rig, motions):
    """Two seconds of the walk in each mode."""
    poses, root = clip(motions, "walk", 2.0)
    return {
        mode: animate(character, poses, root, mode=mode, model=model, rig=rig, **QUICK)
        for mode in ("lbs", "physics", "blend")
    }


# ---- the character and its folder ---------------------------------------------------------------
def test_character_folder_round_trips(character, tmp_path):
    save_character(character, tmp_path / "c")
    back = load_character(tmp_path / "c")
    assert [L.type for L in back.layers] == ["tshirt", "trousers", "skirt", "coat"]
    for a, b in zip(character.layers, back.layers):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.free, b.free)
        np.testing.assert_array_equal(a.color, b.color)
        assert a.thickness == b.thickness and not b.skinned  # the subject's exact garments come unskinned
    np.testing.assert_array_equal(back.body.skin_indices, character.body.skin_indices)
    np.testing.assert_array_equal(back.body.model_vertices, character.body.model_vertices)
    np.testing.assert_allclose(back.body.pose, character.body.pose)
    assert back.body.joint_names == character.body.joint_names and back.name == character.name


def test_a_layer_keeps_the_skin_weights_and_colours_it_was_built_with(character, tmp_path):
    """What the dress stage stores per layer (the extraction's skin weights, the scan's colours)
    comes back as it went in, beside a producer's notes."""
    L = character.layers[2]
    rng = np.random.default_rng(0)
    n = len(L.vertices)
    idx = rng.integers(0, len(character.body.joint_names), (n, 4)).astype(np.int32)
    w = rng.random((n, 4))
    w /= w.sum(1, keepdims=True)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    layer = Layer(type=L.type, vertices=L.vertices, faces=L.faces, thickness=L.thickness, free=L.free,
                  vertex_colors=rgb, skin_indices=idx, skin_weights=w)  # fmt: skip
    doc = save_character(Character(body=character.body, layers=[layer]), tmp_path / "s", notes={"source": "test"})
    assert doc["layers"][0]["skinned"] and doc["layers"][0]["free_vertices"] == int(L.free.sum())
    assert json.loads((tmp_path / "s" / "character.json").read_text())["source"] == "test"
    back = load_character(tmp_path / "s").layers[0]
    np.testing.assert_array_equal(back.skin_indices, idx)
    np.testing.assert_array_equal(back.skin_weights, w)
    np.testing.assert_array_equal(back.vertex_colors, rgb)
    with pytest.raises(ValueError, match="format's own keys"):
        save_character(character, tmp_path / "t", notes={"layers": []})
    with pytest.raises(ValueError, match="together"):
        Layer(type="tshirt", vertices=L.vertices, faces=L.faces, thickness=L.thickness, free=None, skin_indices=idx)


def test_character_folder_refuses_bad_manifests(character, tmp_path):
    save_character(character, tmp_path / "c")
    good = json.loads((tmp_path / "c" / "character.json").read_text())

    def refused(meta, error, match):
        (tmp_path / "c" / "character.json").write_text(json.dumps(meta))
        with pytest.raises(error, match=match):
            load_character(tmp_path / "c")

    refused(
        {**good, "layers": [{**good["layers"][0], "arrays": "../../etc/passwd"}]},
        ValueError,
        "leaves the character folder",
    )
    refused({**good, "kind": "something.else"}, ValueError, "kind")
    refused({**good, "version": 1}, ValueError, "older Layerscan")
    refused(
        {**good, "layers": [{k: v for k, v in good["layers"][0].items() if k != "arrays"}]}, ValueError, "no 'arrays'"
    )
    with pytest.raises(FileNotFoundError):
        load_character(tmp_path / "nothing")


# ---- garment skin weights -----------------------------------------------------------------------
def _max_jump(W_idx, W_w, faces, mask, n_joints):
    from pipeline.animation.garment_weights import dense_weights

    W = dense_weights(W_idx, W_w, n_joints) if W_w is not None else W_idx
    e = edges_of(faces)
    e = e[mask[e[:, 0]] & mask[e[:, 1]]]
    return float((0.5 * np.abs(W[e[:, 0]] - W[e[:, 1]]).sum(1)).max())


def test_garment_weights_follow_the_body_and_do_not_split_the_skirt(character, model, rig):
    J = model.n_joints
    from pipeline.animation.garment_weights import dense_weights

    for L, gw in zip(character.layers, rig.layer_weights):
        assert np.all(gw.weights >= 0) and np.allclose(gw.weights.sum(1), 1.0)
        change = 0.5 * np.abs(dense_weights(gw.indices, gw.weights, J) - gw.raw).sum(
            1
        )  # 0 = the body's weights, 1 = none of them
        if L.type in ("tshirt", "trousers"):  # lying on the body: they keep the body's weights
            assert change.mean() < 0.15, L.type
        else:  # hanging away from it (skirt, coat): re-solved across the cloth
            assert change[gw.distance > 0.05].mean() > 0.5, L.type
    skirt = 2
    L = character.layers[skirt]
    raw_jump = _max_jump(rig.layer_weights[skirt].raw, None, L.faces, L.free, J)
    smooth_jump = _max_jump(rig.layer_weights[skirt].indices, rig.layer_weights[skirt].weights, L.faces, L.free, J)
    print(
        f"\nskirt free part, largest weight change across an edge: closest point {raw_jump:.2f}, smoothed {smooth_jump:.2f}"
    )
    assert raw_jump > 0.5 and smooth_jump < 0.5 * raw_jump

    # In a stride, skinning with the raw weights tears the skirt between the legs much more.
    stride = np.zeros((1, model.n_joints, 3))
    for side, sign in (("l", 1.0), ("r", -1.0)):
        j = model.joint_index(f"thigh_{side}")
        stride[0, j] = model.rest_rotations[j].T @ np.array([sign * 0.5, 0.0, 0.0])
    A = skinning_matrices(model, character, stride, np.zeros((1, 3)))[0]
    rest_len = None
    strains = {}
    for name, (idx, w) in {
        "raw": _sparse(rig.layer_weights[skirt].raw),
        "smooth": (rig.layer_weights[skirt].indices, rig.layer_weights[skirt].weights),
    }.items():
        x = skin_vertices(L.vertices, idx, w, A)
        e = edges_of(L.faces)
        rest_len = np.linalg.norm(L.vertices[e[:, 0]] - L.vertices[e[:, 1]], axis=1)
        strains[name] = float((np.abs(np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) - rest_len) / rest_len).max())
    print(
        f"skirt in a stride, max edge strain under LBS: closest point {strains['raw']:.2f}, smoothed {strains['smooth']:.2f}"
    )
    assert strains["smooth"] < 0.7 * strains["raw"]


def _sparse(W):
    from pipeline.body.rig import sparse_influences

    return sparse_influences(W, 8)


# ---- cloth --------------------------------------------------------------------------------------
def _box_and_cloth(angle_deg):
    import trimesh

    box = trimesh.creation.box((2.0, 0.2, 2.0))
    R = trimesh.transformations.rotation_matrix(np.radians(angle_deg), [0, 0, 1])
    box.apply_transform(R)
    n = 16
    g = np.linspace(-0.2, 0.2, n)
    X, Z = np.meshgrid(g, g, indexing="ij")
    P = np.stack([X.ravel(), np.full(n * n, 0.103), Z.ravel()], 1) @ R[:3, :3].T
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    if np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])[:, 1].mean() < 0:
        F = F[:, [0, 2, 1]]
    return box, P, F, R[:3, :3] @ np.array([0.0, 1.0, 0.0])


@pytest.mark.parametrize("angle, mu, sticks", [(20.0, 0.5, True), (20.0, 0.1, False)])
def test_cloth_friction_holds_or_slides_on_a_slope(angle, mu, sticks):
    """Coulomb: cloth rests on a 20-degree slope when mu > tan(20) = 0.36 and slides when it is less."""
    box, P, F, up = _box_and_cloth(angle)
    sim = ClothSim([LayerSpec(P, F, 0.002, ClothParams(friction=mu))], box.faces, box.vertices, SimSettings())
    sim.set_body(box.vertices)
    for _ in range(15):
        sim.step(box.vertices)
    x = sim.positions()
    moved = float(np.linalg.norm((x - P).mean(0)))
    height = float((x @ up).min() - 0.1)  # above the slope
    assert height > 0.0015  # resting on it at its thickness, not through it
    assert (moved < 0.005) if sticks else (moved > 0.1), moved


def test_a_lower_layer_turning_over_does_not_throw_the_layer_above_through_it():
    """A particle found 3 cm in front of a lower layer is not pushed 3.5 cm through it when that
    layer's triangles turn round before the next contact search (the skirt's waist exploding over
    a crumpled t-shirt hem in the bench: edges stretched 10x)."""
    box, P, F, _ = _box_and_cloth(0.0)
    box.apply_translation([0.0, -1.0, 0.0])  # the body, far below
    lower, upper = P.copy(), P + np.array([0.0, 0.03, 0.0])
    spec = lambda V: LayerSpec(V, F, 0.005, ClothParams(friction=0.0))  # noqa: E731
    sim = ClothSim([spec(lower), spec(upper)], box.faces, box.vertices, SimSettings())
    X = np.concatenate([lower, upper])
    sim.set_state(X)
    sim._detect(1.0, 0.0, margin=sim.max_depth)
    over = np.flatnonzero(sim.layer_face.numpy().reshape(sim.n, sim.slots)[len(P) :, 0] >= 0) + len(
        P
    )  # not over the hem
    assert len(over) > 0.5 * len(P)
    turned = X.copy()
    turned[: len(P), 0] *= -1.0  # the lower layer mirrored in its plane: the same sheet, facing down
    sim.x.assign(turned.astype(np.float32))
    wp.copy(sim.x_prev, sim.x)
    sim._collide(1.0, 1.0, sim.no_friction)
    y = sim.positions()
    assert np.abs(y[over] - turned[over]).max() < 1e-6
    # Found behind it, a particle is pushed out, as deep as it was found.
    behind = X.copy()
    behind[len(P) :, 1] = P[:, 1] - 0.02
    sim.set_state(behind)
    sim._detect(1.0, 0.0, margin=sim.max_depth)
    sim._collide(1.0, 1.0, sim.no_friction)
    over = np.flatnonzero(sim.layer_face.numpy().reshape(sim.n, sim.slots)[len(P) :, 0] >= 0) + len(P)
    assert len(over) > 0.5 * len(P) and np.allclose(sim.positions()[over, 1], P[0, 1] + 0.005, atol=1e-4)


def test_clean_up_pushes_every_layer_out_of_the_body_and_the_layers_below():
    """The clean-up's push-out on a box and two sheets over it: the lower sheet sunk 1 cm into the
    box, the upper one 1 cm behind the lower (its driven corner too): afterwards each clears what
    is below by its thickness, as closest points on the body and the lower sheet say."""
    box, P, F, _ = _box_and_cloth(0.0)  # box top at y = 0.1; sheet at y = 0.103
    lower, upper = P - np.array([0.0, 0.013, 0.0]), P - np.array([0.0, 0.003, 0.0])  # lower at 0.09, upper at 0.10
    driven = np.zeros(len(P), bool)
    driven[0] = True
    specs = [LayerSpec(lower, F, 0.002, ClothParams()), LayerSpec(upper, F, 0.004, ClothParams(), pinned=driven)]
    sim = ClothSim(specs, box.faces, box.vertices, SimSettings())
    sim.set_body(box.vertices)
    y = sim.project(np.concatenate([lower, upper]), relax=2)
    lo, up = y[sim.layer_slice(0)], y[sim.layer_slice(1)]
    inside = (np.abs(P[:, 0]) < 0.19) & (
        np.abs(P[:, 2]) < 0.19
    )  # the edge's vertices are past the lower sheet's hem, over the box only
    assert (
        lo[:, 1].min() > 0.1 + 0.002 - 1e-4 and up[:, 1].min() > 0.1 + 0.004 - 1e-4
    )  # out of the body by their thickness
    assert (up[inside, 1] - lo[inside, 1]).min() > 0.004 - 1e-4 and up[
        0, 1
    ] > 0.104 - 1e-4  # over the lower sheet; the driven corner out of the body
    assert (
        np.abs(y[:, [0, 2]] - np.concatenate([lower, upper])[:, [0, 2]]).max() < 0.003
    )  # pushed straight out, not sideways
    assert (sim.body_face.numpy()[sim.layer_slice(0)] >= 0).all()  # contacts kept for the next step
    with pytest.raises(ValueError, match="clean-up"):
        sim.project(y, omega=2.0)


def test_a_driven_particle_holds_the_layer_below_in():
    """A waistband (driven) over a shirt hem: the contact moves the shirt, not the band."""
    box, P, F, _ = _box_and_cloth(0.0)
    box.apply_translation([0.0, -1.0, 0.0])  # the body, far below
    band = P + np.array([0.0, 0.002, 0.0])  # 2 mm over the shirt, 5 mm thick
    specs = [
        LayerSpec(P, F, 0.002, ClothParams(friction=0.0)),
        LayerSpec(band, F, 0.005, ClothParams(friction=0.0), pinned=np.ones(len(P), bool)),
    ]
    sim = ClothSim(specs, box.faces, box.vertices, SimSettings())
    sim.set_state(np.concatenate([P, band]))
    sim._detect(1.0, 0.0)
    wp.copy(sim.x_prev, sim.x)
    sim._collide(1.0, 1.0, sim.no_friction)
    y = sim.positions()
    np.testing.assert_allclose(y[sim.layer_slice(1)], band, atol=1e-7)
    inner = y[sim.layer_slice(0)]
    interior = (np.abs(P[:, 0]) < 0.15) & (np.abs(P[:, 2]) < 0.15)
    assert np.all(inner[interior, 1] < P[interior, 1] - 0.002)  # pushed down, towards the 5 mm the band asks for
    # Lower triangles with only one free corner (a skirt's band over the trousers' band), and three
    # driven particles over them where that corner's share is 5 %: each contact moves the corner
    # by at most its shortfall (3 mm); the exact split (shortfall / share) threw it 6 cm per contact.
    v = len(P) // 2 + 8
    tris = [t for t in F if v in t][:3]
    over = np.array([0.05 * P[v] + 0.475 * (P[t[t != v][0]] + P[t[t != v][1]]) for t in tris]) + np.array(
        [0.0, 0.002, 0.0]
    )
    specs = [LayerSpec(P, F, 0.002, ClothParams(friction=0.0), pinned=np.arange(len(P)) != v),
             LayerSpec(over, np.array([[0, 1, 2]]), 0.005, ClothParams(friction=0.0), pinned=np.ones(3, bool))]  # fmt: skip
    sim = ClothSim(specs, box.faces, box.vertices, SimSettings())
    sim.set_state(np.concatenate([P, over]))
    sim._detect(1.0, 0.0)
    assert (sim.layer_face.numpy().reshape(sim.n, sim.slots)[len(P) :, 0] >= 0).all()
    wp.copy(sim.x_prev, sim.x)
    sim._collide(1.0, 1.0, sim.no_friction)
    moved = np.linalg.norm(sim.positions()[sim.layer_slice(0)] - P, axis=1)
    assert 0.002 < moved[v] <= 3 * 0.003 + 1e-6 and np.delete(moved, v).max() < 1e-6


def test_colour_launches_equal_the_single_cpu_launch():
    """On the CPU the sorted constraints in one launch are the colour-by-colour Gauss-Seidel."""
    box, P, F, _ = _box_and_cloth(10.0)
    out = []
    for colours in (False, True):
        sim = ClothSim(
            [LayerSpec(P, F, 0.002, ClothParams())], box.faces, box.vertices, SimSettings(colour_launches=colours)
        )
        sim.set_body(box.vertices)
        for _ in range(3):
            sim.step(box.vertices)
        out.append(sim.positions())
    assert len(sim.colour_ranges) > 4
    np.testing.assert_allclose(out[0], out[1], atol=1e-6)


def test_cloth_threads_give_the_same_animation(character, model, rig, motions):
    """The push-out and the layers' sweeps split over two CPU threads: the same positions to the
    bit as one thread (each particle's push-out and each layer's sweeps touch nothing the other
    thread does), with the split in use (the layers swept in two groups, push-outs dealt out)."""
    poses, root = clip(motions, "walk", 0.2)
    out = []
    for threads in (1, 2):
        a = animate(character, poses, root, mode="blend", model=model, rig=rig, measure=False, warmup=0.2, settle=0.1,
                    settings=SimSettings(threads=threads))  # fmt: skip
        out.append(np.concatenate([L.positions for L in a.layers], axis=1))
    sim = ClothSim(rig.specs, character.body.faces, character.body.vertices, SimSettings(threads=2))
    assert sim.split_layer is not None and 0 < sim.split_layer < len(rig.specs)
    assert sim.threads == 2 and min(len(L.vertices) for L in character.layers) >= 2 * 512
    sim.close()
    np.testing.assert_array_equal(out[0], out[1])
    with pytest.raises(ValueError, match="bad simulation settings"):
        SimSettings(threads=-1)


def test_cloth_parameters_validate_and_override():
    p = cloth_params("coat", {"friction": 0.2})
    assert p.friction == 0.2 and p.density == cloth_params("coat").density
    assert cloth_params("a kind of poncho") == cloth_params("other")
    with pytest.raises(ValueError, match="unknown cloth parameter"):
        cloth_params("coat", {"frction": 0.2})
    with pytest.raises(ValueError, match="density"):
        ClothParams(density=-1)
    with pytest.raises(ValueError, match="extra_iterations"):
        ClothParams(extra_iterations=1.5)
    with pytest.raises(ValueError, match="tether_slack"):
        SimSettings(tether_slack=-0.1)
    assert cloth_params("skirt").extra_iterations > 0 and cloth_params("coat").extra_iterations == 0


def _hanging_strip(rows: int = 30, cols: int = 4, spacing: float = 0.02):
    """A strip of cloth (rows x cols vertices, rows along -Y) whose top row is driven."""
    i, j = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    P = np.stack([j.ravel() * spacing, 1.0 - i.ravel() * spacing, np.zeros(rows * cols)], 1)
    a = (i[:-1, :-1] * cols + j[:-1, :-1]).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + cols + 1], 1), np.stack([a, a + cols + 1, a + cols], 1)])
    return P, F, P[:, 1] > 1.0 - 1e-9


def test_tethers_are_the_shortest_rest_paths_to_the_driven_particles():
    from pipeline.animation.cloth import tethers
    from pipeline.animation.garment_weights import edges_of

    P, F, top = _hanging_strip()
    particles, anchors, lengths = tethers(P, edges_of(F), top)
    assert set(particles.tolist()) == set(np.flatnonzero(~top).tolist()) and top[anchors].all()
    # straight down a column: the anchor is the top of that column, the length the column's rest length
    column = np.flatnonzero(np.isclose(P[particles, 0], 0.0))
    np.testing.assert_allclose(lengths[column], 1.0 - P[particles[column], 1], rtol=1e-9)
    np.testing.assert_allclose(P[anchors[column], 0], 0.0)
    assert (
        lengths >= np.linalg.norm(P[particles] - P[anchors], axis=1) - 1e-12
    ).all()  # a path is never shorter than the chord
    none = tethers(P, edges_of(F), np.zeros(len(P), bool))
    assert all(len(t) == 0 for t in none)


def test_tethers_keep_a_hanging_strip_from_sagging_past_its_rest_length():
    """A 58 cm strip hung from its top row with two constraint sweeps per substep: without tethers
    the unconverged sweeps let it sag by more than 2 % of its length; with them no particle is
    farther from its anchor than its rest path, and it sags by less than 0.5 %."""
    import trimesh

    P, F, top = _hanging_strip()
    far = trimesh.creation.box((0.1, 0.1, 0.1))
    far.apply_translation([0.0, -5.0, 0.0])  # a body out of reach
    drop = {}
    for slack in (None, 0.0):
        spec = LayerSpec(P, F, 0.002, ClothParams(density=0.3, friction=0.0), pinned=top)
        sim = ClothSim([spec], far.faces, far.vertices, SimSettings(tether_slack=slack))
        sim.set_body(far.vertices)
        for _ in range(30):
            sim.step(far.vertices, P)
        drop[slack] = float(P[:, 1].min() - sim.positions()[:, 1].min())
        if slack is not None:
            x = sim.positions()
            gap = np.linalg.norm(x[sim.tether_particles] - x[sim.tether_anchors], axis=1)
            assert (gap <= sim.tether_lengths + 1e-4).all()
    length = 1.0 - P[:, 1].min()
    print(
        f"\nhanging strip, lowest point sags: {1000 * drop[None]:.1f} mm untethered, {1000 * drop[0.0]:.1f} mm tethered (length {1000 * length:.0f} mm)"
    )
    assert drop[None] > 0.02 * length and drop[0.0] < 0.005 * length  # measured 15.9 mm (2.7 %) and 0


def test_layers_hang_on_a_still_body_without_crossing(character):
    """t-shirt and coat under gravity for half a second on the body at rest: the coat stays outside
    the t-shirt (inner layers push outer ones) and both outside the body."""
    b = character.body
    layers = [character.layers[0], character.layers[3]]
    sim = ClothSim(
        [LayerSpec(L.vertices, L.faces, L.thickness, cloth_params(L.type)) for L in layers],
        b.faces,
        b.vertices,
        SimSettings(),
    )
    sim.set_body(b.vertices)
    for _ in range(15):
        sim.step(b.vertices)
    x = sim.positions()
    tshirt, coat = x[sim.layer_slice(0)], x[sim.layer_slice(1)]
    assert (
        Surface(b.vertices, b.faces, closed=True).clearance(np.concatenate([tshirt, coat])).distance < 0
    ).mean() < 0.002
    c = Surface(tshirt, layers[0].faces).clearance(coat)
    assert (c.covered & (c.distance < 0)).mean() < 0.002
    d = x - np.concatenate([L.vertices for L in layers])
    assert np.isfinite(d).all() and np.linalg.norm(d, axis=1).max() < 0.3  # the flared hem falls in, nothing flies off
    fitted = ~layers[1].free
    assert np.median(-d[sim.layer_slice(1)][fitted, 1]) < 0.05  # the coat hangs on the shoulders


def test_waistband_is_the_top_hem(character):
    trousers = character.layers[1]
    band = waistband(trousers.vertices, trousers.faces, 0.03)
    assert 20 < band.sum() < 0.2 * len(band)
    assert trousers.vertices[band, 1].min() > trousers.vertices[:, 1].max() - 0.08


# ---- Eq. 8 and Eq. 9 ----------------------------------------------------------------------------
def test_arm_clearance_is_the_dressed_offsets(character, model, rig):
    """The arm keeps the outermost layer's rest offsets over the chest and over the arm from the
    torso: the coat's here (more than the t-shirt's alone), 5 mm naked."""
    from pipeline.animation.bake import MIN_ARM_CLEARANCE, layer_clearance

    full = layer_clearance(character, model, rig.layer_weights)
    shirt = layer_clearance(Character(body=character.body, layers=character.layers[:1]), model, rig.layer_weights[:1])
    assert layer_clearance(Character(body=character.body, layers=[]), model, []) == MIN_ARM_CLEARANCE
    coat = rig.layer_weights[3].distance[~character.layers[3].free]
    print(f"\narm clearance: t-shirt alone {1000 * shirt:.0f} mm, all four layers {1000 * full:.0f} mm")
    assert 0.01 < shirt < 0.03 < full < 0.1 and full > 2 * shirt
    assert full < 2 * np.percentile(coat, 50)  # quartiles of the coat's own offsets, not its loose hem


def test_blend_is_eq8():
    rng = np.random.default_rng(0)
    xp, xl, w = rng.normal(size=(5, 3)), rng.normal(size=(5, 3)), rng.uniform(size=5)
    np.testing.assert_allclose(blend(xp, xl, w), w[:, None] * xp + (1 - w[:, None]) * xl)
    with pytest.raises(ValueError):
        blend(xp, xl, w + 1)


def test_paper_weights_are_per_part_and_smooth_weights_have_no_seam(character, rig):
    skirt, coat = character.layers[2], character.layers[3]
    d = rig.layer_weights[2].distance
    wp = paper_weights("skirt", skirt.free, d)
    assert len(np.unique(wp)) == 2 and wp[skirt.free].mean() > wp[~skirt.free].mean()
    assert (
        len(np.unique(paper_weights("coat", coat.free, rig.layer_weights[3].distance))) == 1
    )  # one part: the paper splits skirts and dresses
    ws = smooth_weights(d, skirt.faces, skirt.vertices)
    e = edges_of(skirt.faces)
    length = np.linalg.norm(skirt.vertices[e[:, 0]] - skirt.vertices[e[:, 1]], axis=1)
    seam = skirt.free[e[:, 0]] != skirt.free[e[:, 1]]
    slope_paper = (np.abs(wp[e[:, 0]] - wp[e[:, 1]]) / length)[seam].max()
    slope_smooth = (np.abs(ws[e[:, 0]] - ws[e[:, 1]]) / length).max()
    print(f"\nskirt physics weight: Eq. 9 upper {wp[~skirt.free][0]:.2f} / lower {wp[skirt.free][0]:.2f} (a step of {slope_paper:.0f} per metre at the seam); "
          f"smooth: at most {slope_smooth:.1f} per metre, from {ws.min():.2f} to {ws.max():.2f}")  # fmt: skip
    assert slope_smooth <= 8.0 + 1e-9 and slope_smooth < 0.5 * slope_paper and ws.max() > 0.9


# ---- the Show on the walk, and the other two clips ----------------------------------------------
def _layer(anim, t):
    return next(L for L in anim.info["metrics"]["layers"] if L["type"] == t)


def test_physics_drops_the_coat_lbs_stretches_the_skirt_blend_avoids_both(walk):
    lbs, phys, bl = walk["lbs"], walk["physics"], walk["blend"]
    drop_phys, drop_blend = _layer(phys, "coat")["shoulder_drop_max_m"], _layer(bl, "coat")["shoulder_drop_max_m"]
    skirt_lbs, skirt_blend = _layer(lbs, "skirt")["edge_strain_max"], _layer(bl, "skirt")["edge_strain_max"]
    seam_lbs, seam_blend = _layer(lbs, "skirt")["seam_strain_max"], _layer(bl, "skirt")["seam_strain_max"]
    print(f"\ncoat shoulder drop: physics {1000 * drop_phys:.1f} mm, blend {1000 * drop_blend:.1f} mm; "
          f"skirt max edge strain: lbs {skirt_lbs:.2f}, blend {skirt_blend:.2f}")  # fmt: skip
    for name, a in walk.items():
        m = a.info["metrics"]
        print(f"  {name}: penetrating <= {100 * m['penetrating_fraction_max']:.2f}% (raw inside body {100 * m['inside_body_raw_fraction_max']:.2f}%), "
              f"strain mean {100 * m['edge_strain_mean']:.2f}%, {a.info['timings']['ms_per_frame_median']:.0f} ms/frame")  # fmt: skip
    assert drop_phys > 0.02 and drop_blend < 0.01
    assert _layer(lbs, "coat")["shoulder_drop_max_m"] == 0.0
    m = bl.info["metrics"]
    assert m["edge_strain_mean"] < 0.05  # the target; measured 3.5% on these two seconds
    assert m["penetrating_fraction_max"] <= 0.005  # the target; measured 0.03%
    assert lbs.info["metrics"]["penetrating_fraction_max"] > 20 * m["penetrating_fraction_max"]
    assert skirt_lbs > 0.1 and seam_lbs > 0.05 and seam_blend < 10 * seam_lbs
    legs_lbs, legs_blend = (
        _layer(lbs, "skirt")["between_legs_strain_max"],
        _layer(bl, "skirt")["between_legs_strain_max"],
    )
    print(f"  skirt between the legs, largest edge strain: lbs {legs_lbs:.3f}, blend {legs_blend:.3f}")
    # On the walk the legs part little and skinning stretches the skirt there little too: the blend
    # is not below it yet (0.094 / 0.075 here, 0.071 / 0.066 on the bench's 3 s; README, Known gaps),
    # but no longer far above it (0.216 on the bench's walk before the tethers and the warm-up's speed).
    assert legs_blend < 1.5 * legs_lbs
    assert (
        skirt_blend < 1.0
    )  # no exploding edge (measured 0.57; 3.5 on the bench's 10 s, was 9.9 before the lower-layer contact fix)


@pytest.mark.parametrize("key, start", [("mixamo", 1.0), ("cmu", 4.0)])
def test_blend_on_the_other_clips(character, model, rig, motions, key, start):
    poses, root = clip(motions, key, 1.0, start)
    a = animate(character, poses, root, mode="blend", model=model, rig=rig, **QUICK)
    lbs = animate(character, poses, root, mode="lbs", model=model, rig=rig, **QUICK)
    legs_lbs, legs_blend = (
        _layer(lbs, "skirt")["between_legs_strain_max"],
        _layer(a, "skirt")["between_legs_strain_max"],
    )
    print(f"\n{key}: skirt between the legs, largest edge strain: lbs {legs_lbs:.3f}, blend {legs_blend:.3f}")
    if key == "cmu":  # a stride: skinning splits the skirt (0.187 here), the blend does not (0.091)
        assert legs_blend < 0.7 * legs_lbs
    m = a.info["metrics"]
    print(f"\n{key} {start}-{start + 1} s: penetrating <= {100 * m['penetrating_fraction_max']:.2f}%, strain mean {100 * m['edge_strain_mean']:.2f}%, "
          f"coat shoulder drop {1000 * _layer(a, 'coat')['shoulder_drop_max_m']:.1f} mm")  # fmt: skip
    # The targets, penetration in every frame and strain over the whole clip (4.7% and 4.6%
    # on the bench's 10 s); measured 0.13% / 4.0% (mixamo) and 0.33% / 5.2% (cmu) on these seconds.
    assert m["penetrating_fraction_max"] <= 0.005
    assert m["edge_strain_mean"] < 0.06
    assert _layer(a, "coat")["shoulder_drop_max_m"] < 0.01


def test_quality_meter_agrees_with_trimesh(walk, character):
    """The penetration figure's inside test against trimesh's ray-parity containment."""
    import trimesh

    a = walk["lbs"]
    f = a.n_frames // 2
    body = a.body_positions(f)
    X = np.concatenate([L.positions[f] for L in a.layers]).astype(np.float64)
    q = QualityMeter(a.body_faces, [(L.vertices, L.faces) for L in character.layers]).measure(
        body, [L.positions[f].astype(np.float64) for L in a.layers]
    )
    inside = trimesh.Trimesh(body, a.body_faces, process=False).contains(X)
    assert inside.sum() > 20  # skinning alone does put cloth inside the body
    assert (inside == q["inside_raw"]).mean() > 0.999


def test_quality_meter_on_a_body_that_overlaps_itself():
    """Two overlapping boxes as one closed mesh, as a skinned arm sunk into the chest: a point in
    both is inside (ray parity alone says outside); a point in one box in front of the other's
    buried face is caught where the body overlaps itself (inside, not penetrating); a point deep in
    one box is penetrating."""
    import trimesh

    a, b = trimesh.creation.box((0.2, 0.2, 0.2)), trimesh.creation.box((0.2, 0.2, 0.2))
    b.apply_translation([0.15, 0.0, 0.0])
    body = np.concatenate([a.vertices, b.vertices])
    faces = np.concatenate([a.faces, b.faces + len(a.vertices)])
    pts = np.array([[0.07, 0.0, 0.0], [0.02, 0.0, 0.0], [-0.05, 0.0, 0.0]])  # in both; in a before b's face; deep in a
    q = QualityMeter(faces, [(pts, np.array([[0, 1, 2]]))]).measure(body, [pts])
    assert q["inside_raw"].tolist() == [True, True, True]
    assert q["in_body"].tolist() == [False, False, True]


def test_quality_meter_is_not_fooled_by_a_sharp_fold():
    """A lower layer folded into a sharp ridge (its faces' normals 150 degrees apart): a point just
    in front of the ridge has its closest point on the ridge, and may lie behind the plane of the
    face reported there, which the closest face's normal alone calls behind the layer; by the
    ridge's pseudonormal (the two faces' normals summed) it is in front.  A point under the ridge is
    behind by either test."""
    half = np.radians(15.0)  # each face 15 degrees from vertical: a narrow tent, ridge along x
    V = np.array([[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [-0.1, -np.cos(half), np.sin(half)], [0.1, -np.cos(half), np.sin(half)],
                  [-0.1, -np.cos(half), -np.sin(half)], [0.1, -np.cos(half), -np.sin(half)]]) * 0.1  # fmt: skip
    F = np.array([[0, 2, 3], [0, 3, 1], [0, 1, 5], [0, 5, 4]])  # the +z face and the -z face, both outward
    if np.cross(V[2] - V[0], V[3] - V[0])[2] < 0:
        F = F[:, [0, 2, 1]]
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    ridge = np.array([0.0, 0.0, 0.0])
    surface = Surface(V, F)
    probe = surface.clearance(np.array([ridge + [0.0, 0.002, 0.0]]))  # which face open3d reports on the ridge
    import open3d as o3d

    t = int(
        surface._scene.compute_closest_points(o3d.core.Tensor(np.array([ridge + [0.0, 0.002, 0.0]], np.float32)))[
            "primitive_ids"
        ].numpy()[0]
    )
    other = fn[(t + 2) % 4]  # a face of the other side
    front = ridge + 0.002 * other  # in front of the ridge, along the other face's normal: in its normal cone
    assert probe.covered[0] and surface.clearance(front[None]).distance[0] < 0  # the face-normal sign says behind
    behind = ridge - np.array([0.0, 0.004, 0.0])  # inside the tent
    body, body_faces = (
        np.array([[0, 5, 0], [1, 5, 0], [0, 6, 0], [0, 5, 1.0]]),
        np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
    )  # far away
    q = QualityMeter(
        body_faces, [(V, F), (np.array([front, behind, front + [0.001, 0, 0]]), np.array([[0, 1, 2]]))]
    ).measure(body.astype(float), [V, np.array([front, behind, front + [0.001, 0, 0]])])
    assert q["behind_layer"][len(V) :].tolist() == [False, True, False]


def test_warmup_accelerates_to_the_clips_first_speed():
    """The held part of the warm-up accelerates the root uniformly from rest to the clip's
    first-frame velocity and lands one frame before the clip's first position (no stop, no jump)."""
    from pipeline.animation.bake import warmup_sequence

    J = 3
    p0, p1 = np.zeros((J, 3)), np.full((J, 3), 0.1)
    r0, v0, fps = np.array([0.2, 0.9, 0.5]), np.array([0.0, 0.0, 1.4]), 30.0
    poses, root = warmup_sequence(p0, p1, r0, fps, 1.0, 0.5, root_velocity=v0)
    assert poses.shape == (45, J, 3) and root.shape == (45, 3)
    np.testing.assert_allclose(poses[-15:], np.broadcast_to(p1, (15, J, 3)), atol=1e-9)  # the pose is held
    path = np.vstack([root, r0])  # the clip's frame 0 follows
    speed = np.diff(path, axis=0) * fps
    assert np.linalg.norm(speed[-1] - v0) < 0.05 * np.linalg.norm(v0)  # arrives at the clip's speed
    assert np.linalg.norm(speed[29]) < 0.05  # at rest where the hold starts
    accel = np.linalg.norm(np.diff(speed[29:], axis=0), axis=1) * fps
    assert accel.max() < 1.2 * np.linalg.norm(v0) / 0.5  # uniform, about v0 / T
    _, still = warmup_sequence(p0, p1, r0, fps, 1.0, 0.5)
    np.testing.assert_allclose(still[-15:], np.broadcast_to(r0, (15, 3)))  # without a velocity: held at r0


def test_resample_motion_keeps_source_frames():
    rng = np.random.default_rng(1)
    poses = rng.normal(0, 0.3, (41, 4, 3))
    root = rng.normal(size=(41, 3))
    p, r = resample_motion(poses, root, 120.0, 30.0)
    assert len(p) == 11
    from scipy.spatial.transform import Rotation

    for k in (0, 5, 10):
        np.testing.assert_allclose(
            Rotation.from_rotvec(p[k]).as_matrix(), Rotation.from_rotvec(poses[4 * k]).as_matrix(), atol=1e-9
        )
    np.testing.assert_allclose(r, root[::4])


# ---- the artifact and its exports ---------------------------------------------------------------
@pytest.fixture(scope="module")
def short(walk):
    """The blended walk cut to 12 frames."""
    import copy

    a = copy.copy(walk["blend"])
    a.joint_transforms = a.joint_transforms[:12]
    a.layers = [copy.copy(L) for L in a.layers]
    for L in a.layers:
        L.positions = L.positions[:12]
    return a


_COMPONENTS = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _read_glb(data: bytes):
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    jlen, _ = struct.unpack_from("<II", data, 12)
    gltf = json.loads(data[20 : 20 + jlen])
    binary = data[28 + jlen :]

    def acc(i):
        a = gltf["accessors"][i]
        v = gltf["bufferViews"][a["bufferView"]]
        w = _WIDTH[a["type"]]
        start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
        out = np.frombuffer(binary, _COMPONENTS[a["componentType"]], a["count"] * w, start).reshape(a["count"], w)
        return out.reshape(-1, 4, 4).transpose(0, 2, 1) if a["type"] == "MAT4" else out

    return gltf, acc


def _quat(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def test_gltf_plays_the_bake_exactly(short):
    """Read back with an independent reader: the skeleton at key k skins the body to the baked
    body, and base + morph target k is the baked garment at frame k."""
    gltf, acc = _read_glb(animation_glb(short))
    anim = gltf["animations"][0]
    k = 7
    trs = {
        i: [np.array(n.get("translation", [0, 0, 0]), float), np.array(n.get("rotation", [0, 0, 0, 1]), float)]
        for i, n in enumerate(gltf["nodes"])
    }
    for ch in anim["channels"]:
        out = acc(anim["samplers"][ch["sampler"]]["output"])
        if ch["target"]["path"] in ("translation", "rotation"):
            trs[ch["target"]["node"]][0 if ch["target"]["path"] == "translation" else 1] = out[k].astype(float)
    world = {}

    def walk_nodes(i, parent):
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = _quat(trs[i][1]), trs[i][0]
        world[i] = parent @ M
        for c in gltf["nodes"][i].get("children", []):
            walk_nodes(c, world[i])

    for i in gltf["scenes"][0]["nodes"]:
        walk_nodes(i, np.eye(4))
    body_node = next(n for n in gltf["nodes"] if "skin" in n)
    prim = gltf["meshes"][body_node["mesh"]]["primitives"][0]
    skin = gltf["skins"][0]
    Jm = np.stack([world[j] for j in skin["joints"]]) @ acc(skin["inverseBindMatrices"]).astype(float)
    pos = acc(prim["attributes"]["POSITION"]).astype(float)
    v = np.zeros_like(pos)
    jt, wt = acc(prim["attributes"]["JOINTS_0"]).astype(int), acc(prim["attributes"]["WEIGHTS_0"]).astype(float)
    s = 1
    while f"JOINTS_{s}" in prim["attributes"]:
        jt = np.c_[jt, acc(prim["attributes"][f"JOINTS_{s}"])]
        wt = np.c_[wt, acc(prim["attributes"][f"WEIGHTS_{s}"])]
        s += 1
    for c in range(jt.shape[1]):
        M = Jm[jt[:, c]]
        v += wt[:, c, None] * (np.einsum("vab,vb->va", M[:, :3, :3], pos) + M[:, :3, 3])
    assert np.abs(v - short.body_positions(k)).max() < 1e-4
    for L, node in zip(short.layers, [n for n in gltf["nodes"] if n.get("name", "").startswith("layer_")]):
        p = gltf["meshes"][node["mesh"]]["primitives"][0]
        base = acc(p["attributes"]["POSITION"]).astype(float)
        x = base + acc(p["targets"][k - 1]["POSITION"])
        assert np.abs(x - L.positions[k]).max() < 1e-5
        ch = next(c for c in anim["channels"] if c["target"] == {"node": gltf["nodes"].index(node), "path": "weights"})
        w = acc(anim["samplers"][ch["sampler"]]["output"]).reshape(len(short.layers[0].positions), -1)
        assert w[k, k - 1] == 1.0 and w[k].sum() == 1.0 and w[0].sum() == 0.0


@needs_node
def test_gltf_passes_the_khronos_validator(short, tmp_path):
    path = write_gltf(short, tmp_path / "a.glb")
    report = gltf_check.validate(path)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]


def test_usd_skinning_matches_the_bake(short, tmp_path):
    pytest.importorskip("pxr", reason="usd-core is not installed")
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    from pipeline.animation.export_usd import write_usd

    path = write_usd(short, tmp_path / "a.usdc")
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    root = UsdSkel.Root(stage.GetPrimAtPath("/Character/Body"))
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    skq = cache.GetSkelQuery(binding.GetSkeleton())
    (target,) = binding.GetSkinningTargets()
    for f in (0, 9):
        pts = Vt.Vec3fArray(UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get())
        assert target.ComputeSkinnedPoints(skq.ComputeSkinningTransforms(f), pts, f)
        assert np.abs(np.array(pts) - short.body_positions(f)).max() < 1e-4
    for k, L in enumerate(short.layers, start=1):
        g = UsdGeom.Mesh(stage.GetPrimAtPath(f"/Character/Garments/layer_{k}_{L.type}"))
        assert np.abs(np.array(g.GetPointsAttr().Get(9)) - L.positions[9]).max() < 1e-6


_BLENDER_DUMP = r"""
import bpy, sys, json
import numpy as np
if "bool" not in np.__dict__:
    np.bool = bool  # Debian's Blender 3.4 glTF importer still says np.bool
args = sys.argv[sys.argv.index("--") + 1:]
path, frame, out = args[0], float(args[1]), args[2]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.context.scene.render.fps = 30
if path.endswith(".glb"):
    bpy.ops.import_scene.gltf(filepath=path)
else:
    bpy.ops.wm.usd_import(filepath=path)
bpy.context.scene.frame_set(int(frame))
deps = bpy.context.evaluated_depsgraph_get()
res = {}
for o in bpy.context.scene.objects:
    if o.type != "MESH":
        continue
    ev = o.evaluated_get(deps)
    m = ev.to_mesh()
    co = np.empty(len(m.vertices) * 3)
    m.vertices.foreach_get("co", co)
    M = np.array(ev.matrix_world)
    w = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    res[o.name] = np.stack([w[:, 0], w[:, 2], -w[:, 1]], 1)
    ev.to_mesh_clear()
np.savez(out, **res)
print("\nDUMPED " + json.dumps(sorted(res)))
"""


def _blender_dump(path: Path, frame: int, tmp_path: Path) -> dict:
    script = tmp_path / "dump.py"
    script.write_text(_BLENDER_DUMP)
    out = tmp_path / "dump.npz"
    proc = subprocess.run(["blender", "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(script), "--", str(path), str(frame), str(out)],
                          capture_output=True, text=True, timeout=600, env=gltf_check._blender_env(), check=False)  # fmt: skip
    assert proc.returncode == 0 and "DUMPED" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-2000:]
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


@needs_blender
def test_blender_imports_the_gltf_and_plays_it(short, tmp_path):
    path = write_gltf(short, tmp_path / "a.glb")
    got = _blender_dump(path, 9, tmp_path)  # scene at 30 fps: frame 9 = key 9
    body = next(v for k, v in got.items() if len(v) == len(short.body_vertices))
    assert np.abs(body - short.body_positions(9)).max() < 1e-3
    for k, L in enumerate(short.layers, start=1):
        mesh = next(v for name, v in got.items() if name.startswith(f"layer_{k}_"))
        assert np.abs(mesh - L.positions[9]).max() < 1e-3, L.type


def _blender_has_usd() -> bool:
    if shutil.which("blender") is None:
        return False
    proc = subprocess.run(["blender", "-b", "--factory-startup", "--python-expr", "import bpy; print('USD', bpy.app.build_options.usd)"],
                          capture_output=True, text=True, timeout=300, env=gltf_check._blender_env(), check=False)  # fmt: skip
    return "USD True" in proc.stdout


@needs_blender
def test_blender_imports_the_usd(short, tmp_path):
    pytest.importorskip("pxr", reason="usd-core is not installed")
    if not _blender_has_usd():
        pytest.skip(
            "this Blender is built without USD (bpy.app.build_options.usd is False; Debian's 3.4 package): no USD importer to try"
        )
    from pipeline.animation.export_usd import write_usd

    got = _blender_dump(write_usd(short, tmp_path / "a.usdc"), 9, tmp_path)
    assert any(
        np.abs(v - short.layers[3].positions[9]).max() < 1e-3
        for v in got.values()
        if len(v) == len(short.layers[3].positions[9])
    )


def test_animation_folder_round_trips(short, tmp_path):
    save_animation(short, tmp_path / "a", gltf=False)
    back = load_animation(tmp_path / "a")
    assert back.n_frames == short.n_frames and [L.type for L in back.layers] == [L.type for L in short.layers]
    np.testing.assert_allclose(back.body_positions(5), short.body_positions(5), atol=1e-9)
    np.testing.assert_array_equal(back.layers[2].positions, short.layers[2].positions)
    with pytest.raises(FileExistsError):
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "x").write_text("x")
        save_animation(short, tmp_path / "other")


# ---- the commands -------------------------------------------------------------------------------
def test_bench_animate_picks_its_clips(monkeypatch):
    from station.bench.animate import CLIPS, clips_to_run

    monkeypatch.delenv("LAYERSCAN_BENCH_ANIMATE_CLIPS", raising=False)
    assert clips_to_run() == ["cmu", "walk", "mixamo"] and all((MOCAP / f).exists() for f in CLIPS.values())
    monkeypatch.setenv("LAYERSCAN_BENCH_ANIMATE_CLIPS", "walk, mixamo")
    assert clips_to_run() == ["walk", "mixamo"]
    with pytest.raises(KeyError, match="unknown clip"):
        clips_to_run("walk,dance")


@pytest.fixture(scope="module")
def cli():
    """The station's own command line (what the README's commands call)."""
    from station.cli import app

    return app


def test_station_animate_and_export(cli, character, tmp_path):
    save_character(character, tmp_path / "c")
    r = CliRunner().invoke(cli, ["animate", str(tmp_path / "c"), "--motion", str(CLIPS["walk"]), "--out", str(tmp_path / "a"), "--seconds", "0.2",
                                 "--cloth", "coat.friction=0.3", "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.output.strip().splitlines()[-1])
    assert out["ok"] and out["frames"] == 7 and out["layer_types"] == ["tshirt", "trousers", "skirt", "coat"]
    assert (tmp_path / "a" / "animation.glb").exists()
    r = CliRunner().invoke(cli, ["export", str(tmp_path / "a"), "--format", "gltf", "--out", str(tmp_path / "b.glb")])
    assert r.exit_code == 0, r.output
    if importlib.util.find_spec("pxr"):
        r = CliRunner().invoke(cli, ["export", str(tmp_path / "a"), "--format", "usd"])
        assert r.exit_code == 0 and (tmp_path / "a.usdc").exists(), r.output
    r = CliRunner().invoke(
        cli,
        [
            "animate",
            str(tmp_path / "c"),
            "--motion",
            str(CLIPS["walk"]),
            "--out",
            str(tmp_path / "x"),
            "--cloth",
            "cape.friction=1",
        ],
    )
    assert r.exit_code == 2 and "no 'cape' layer" in r.output


def test_station_animate_fails_clearly_on_a_malformed_clip(cli, character, tmp_path):
    save_character(character, tmp_path / "c")
    text = CLIPS["walk"].read_text().splitlines()
    bad = tmp_path / "truncated.bvh"
    bad.write_text("\n".join(text[:20]) + "\n")  # cut inside the hierarchy
    r = CliRunner().invoke(cli, ["animate", str(tmp_path / "c"), "--motion", str(bad), "--out", str(tmp_path / "a")])
    assert r.exit_code == 1 and "error:" in r.output and not (tmp_path / "a").exists()


def test_a_character_without_layers_animates_the_body_only(cli, character, tmp_path, model):
    save_character(Character(body=character.body, layers=[], name="naked"), tmp_path / "n")
    r = CliRunner().invoke(
        cli,
        [
            "animate",
            str(tmp_path / "n"),
            "--motion",
            str(CLIPS["mixamo"]),
            "--out",
            str(tmp_path / "a"),
            "--seconds",
            "0.5",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "no garment layers" in r.output
    a = load_animation(tmp_path / "a")
    assert a.layers == [] and a.n_frames == 16
    v = a.body_positions(10)
    assert np.isfinite(v).all() and np.ptp(v[:, 1]) > 1.0
    if shutil.which("node"):
        assert gltf_check.validate(tmp_path / "a" / "animation.glb")["issues"]["numErrors"] == 0
