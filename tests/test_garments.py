"""Garment layers (issue 6): articulated ICP with the body inside (Eq. 5-6), segmentation, layering (Eq. 7),
corrections, the CLI and bad input.

Ground truth: one virtual subject (a t-shirt, then a skirt over it) scanned through the real path
(simulated turntable, virtual camera with its noise model, fusion) naked and after each garment;
its true body, joints and garment meshes per scan.  The three fused scans are made once per module
(each costs tens of seconds); everything else reuses them.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from pipeline.body.fit import ALL_JOINTS, FitSettings, fit_body
from pipeline.body.model import BodyModel
from pipeline.garments.align import AlignError, _Articulated
from pipeline.garments.character import DressedCharacter, GarmentLayer, SkinnedSurface
from pipeline.garments.segment import NoNewGarment, cut_along_level, graph_cut, hem_loops, simple_loops
from pipeline.garments.templates import BAND, CORE, GARMENT_TYPES, OUT, spec, template
from pipeline.synth.subject import make_subject, read_scan, write_subject
from station.bench_garments import evaluate_extraction, truth_labels

LAYERS = ["tshirt", "skirt"]


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def dressed(model, tmp_path_factory):
    """Subject seed 2 (t-shirt, skirt) fused naked and per layer; the body fitted; both layers extracted from files."""
    from pipeline.body.rig import rig_scan
    from pipeline.fusion import write_scan
    from station.body import write_body_dir
    from station.garments import extract_garment_files
    from station.virtual_scan import capture_and_fuse

    tmp = tmp_path_factory.mktemp("garments")
    subj = make_subject(2, LAYERS, model=model)
    write_subject(subj, tmp / "subject", preview=False)
    scans = []
    for k in range(len(LAYERS) + 1):
        scan = capture_and_fuse(tmp / "subject", k, tmp / f"rotation_{k}")
        write_scan(scan, tmp / f"scan_{k}.ply")
        scans.append(scan)
    # The naked fit from a start near the truth (the coarse stages are test_fit's business).
    truth0 = subj.scans[0]
    fit = fit_body(scans[0].vertices, scans[0].normals, model, FitSettings(), init=(subj.betas, truth0.pose, np.eye(4)))
    rigged = rig_scan(scans[0].vertices, scans[0].faces, fit, model, scans[0].colors)
    write_body_dir(tmp / "body", rigged, fit.vertices, model.faces, {"kind": "layerscan.body", "version": 1, "input": {}})
    extractions, docs, under = [], [], []
    for k, name in enumerate(LAYERS, start=1):
        doc, ex = extract_garment_files(tmp / "body", tmp / f"scan_{k}.ply", name, under, tmp / f"layer_{k}", model=model, return_extraction=True)
        extractions.append(ex)
        docs.append(doc)
        under.append(tmp / f"layer_{k}")
    return {"tmp": tmp, "subject": subj, "scans": scans, "rigged": rigged, "extractions": extractions, "docs": docs, "layer_dirs": under}


# ---- pieces, on small inputs ---------------------------------------------------------------


def test_articulated_jacobian_is_exact(model):
    """d(n . v)/d[global rotation, translation, joint rotations] of a re-posed skinned surface vs central differences."""
    rng = np.random.default_rng(0)
    betas = rng.normal(size=model.n_shape)
    pose_s = rng.normal(0, 0.2, (model.n_joints, 3))
    T_s = np.eye(4)
    T_s[:3, 3] = [0.1, 0.0, -0.2]
    v, _ = model.posed(betas, pose_s, T_s)
    surf = SkinnedSurface(v, model.faces, np.zeros((len(v), 3), np.uint8), model.skin_indices, model.skin_weights, pose_s, T_s)
    joints = [model.joint_index(n) for n in ALL_JOINTS]
    vid = rng.choice(len(v), 200, replace=False)
    art = _Articulated(model, betas, surf, vid, joints)
    pose = pose_s + rng.normal(0, 0.1, pose_s.shape)
    T = T_s.copy()
    T[:3, 3] += [0.01, 0.02, 0.0]
    H = art.H(pose, T)
    x = art.vertices(H)
    n = rng.normal(size=(len(vid), 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    c = x.mean(0)
    rows = art.rows(H, x, n, c)
    eps = 1e-6
    for k in range(rows.shape[1]):
        d = np.zeros(rows.shape[1])
        d[k] = eps
        plus = art.vertices(art.H(*art.retract(pose, T, d, H, c)))
        minus = art.vertices(art.H(*art.retract(pose, T, -d, H, c)))
        fd = np.einsum("nc,nc->n", n, plus - minus) / (2 * eps)
        assert np.abs(fd - rows[:, k]).max() < 1e-5, f"parameter {k}"
    # Re-posing to the captured placement gives the surface back.
    np.testing.assert_allclose(surf.posed(model, betas, pose_s, T_s), v, atol=1e-6)


def test_graph_cut_is_the_exact_minimum():
    """On a 10-vertex graph the s-t cut equals the brute-force minimum over all 1024 labellings."""
    rng = np.random.default_rng(3)
    n = 10
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.4])
    w = rng.uniform(0, 1, len(edges))
    cf, cb = rng.uniform(0, 2, n), rng.uniform(0, 2, n)

    def energy(lab):
        return float(np.where(lab, cf, cb).sum() + w[lab[edges[:, 0]] != lab[edges[:, 1]]].sum())

    best = min(energy(np.array([(m >> i) & 1 for i in range(n)], dtype=bool)) for m in range(2**n))
    got = graph_cut(cf, cb, edges, w, scale=1e4)
    assert energy(got) == pytest.approx(best, abs=1e-3)


def test_level_set_cut_gives_one_simple_hem_per_opening():
    """A tube cut by a function that is high in its middle: the cut keeps the middle band and has
    exactly two hem loops, simple and closed, at the level set's height."""
    tube = trimesh.creation.cylinder(radius=0.1, height=1.0, sections=64)
    tube = tube.subdivide().subdivide()
    V, F = np.asarray(tube.vertices), np.asarray(tube.faces)
    f = 1.0 - np.abs(V[:, 2]) * 2.2 + 0.013 * np.sin(7 * np.arctan2(V[:, 1], V[:, 0]))  # > 0.5 for |z| < ~0.23
    cut = cut_along_level(V, F, f)
    loops = hem_loops(cut.faces)
    side = [l for l in loops if np.abs(cut.vertices[l, 2]).max() < 0.4]
    assert len(side) == 2 and simple_loops(side)
    on_level = np.concatenate(side)
    fi = cut.interpolate(f)
    np.testing.assert_allclose(fi[on_level], 0.5, atol=1e-9)  # hem vertices sit on the level set
    assert np.all(fi[np.setdiff1d(np.arange(len(fi)), on_level)] > 0.5 - 1e-9)


def test_templates_cover_what_each_type_covers(model):
    """Each type's template on landmark vertices: what it must, may and cannot cover."""
    J = model.joints()
    y = model.template[:, 1]
    parts = np.array(model.part_names)[model.part_labels]
    chest = int(np.argmin(np.linalg.norm(model.template - (J[model.joint_index("spine_03")] + [0, 0, 0.12]), axis=1)))
    shin = int(np.flatnonzero(parts == "shin_l")[np.argmin(np.abs(y[parts == "shin_l"] - 0.3))])
    wrist = int(np.argmin(np.linalg.norm(model.template - J[model.joint_index("hand_l")], axis=1)))
    head = int(np.argmax(y))
    expect = {
        "tshirt": {chest: CORE, shin: OUT, wrist: OUT, head: OUT},
        "longsleeve": {chest: CORE, shin: OUT, wrist: BAND},
        "trousers": {chest: OUT, shin: CORE, head: OUT},
        "skirt": {chest: OUT, shin: BAND},
        "coat": {chest: CORE, wrist: BAND, head: OUT},
        "other": {chest: BAND, head: OUT},
    }
    for name, marks in expect.items():
        t = template(model, name)
        for v, want in marks.items():
            assert t[v] == want, (name, v, t[v], want)
    assert set(GARMENT_TYPES) >= set(expect)
    with pytest.raises(ValueError, match="unknown garment type"):
        spec("cape")


# ---- the whole path on fused scans ------------------------------------------------------------


@pytest.mark.slow
def test_layers_meet_the_issue_targets(model, dressed):
    """IoU >= 0.95 per layer without corrections, garment error <= 3 mm, no body vertex outside the
    new scan by > 1 mm after the ICP, the aligned pose close to the truth, one hem per opening."""
    subj, scans = dressed["subject"], dressed["scans"]
    fit_joints = model.posed(dressed["rigged"].betas, dressed["rigged"].pose, dressed["rigged"].global_transform)[1]
    body_joints = [model.joint_index(n) for n in ALL_JOINTS]
    for k, ex in enumerate(dressed["extractions"], start=1):
        truth = [(np.asarray(m.vertices), np.asarray(m.faces)) for m in read_scan(dressed["tmp"] / "subject", k).meshes]
        e = evaluate_extraction(ex, scans[k].vertices, scans[k].faces, truth, k, subj.scans[k].garments[k - 1].free)
        assert e["iou"] >= 0.95, e
        assert e["garment_error_mm"] <= 3.0, e
        assert e["icp_outside_max_mm"] <= 1.0, e
        # The projection of Eq. 6 only tidies up: before it the ICP itself had the body inside but
        # for a few millimetres here and there (noise, breathing).
        assert ex.alignment.figures["body_outside_1mm_before"] < 0.1 * ex.alignment.figures["body_vertices"], e
        assert ex.alignment.figures["body_max_outside_mm_before"] < 20.0, e
        # The change of joint positions between the scans is recovered (the truth moved a few mm).
        _, jk = model.posed(dressed["rigged"].betas, ex.alignment.pose, ex.alignment.transform)
        change_err = np.linalg.norm((jk - fit_joints) - (subj.scans[k].joints - subj.scans[0].joints), axis=1)[body_joints]
        assert change_err.mean() < 0.004, change_err
        assert e["confidence"] >= 0.75, e
        assert not dressed["docs"][k - 1]["warnings"] or all("hem" in w for w in dressed["docs"][k - 1]["warnings"])
        hems = [h for h in ex.segmentation.hems]
        assert len(hems) >= spec(ex.layer.type).openings and simple_loops(hems), ex.segmentation.figures


@pytest.mark.slow
def test_skirt_is_split_into_an_upper_and_a_free_part(dressed):
    subj, scans = dressed["subject"], dressed["scans"]
    ex = dressed["extractions"][1]
    truth = [(np.asarray(m.vertices), np.asarray(m.faces)) for m in read_scan(dressed["tmp"] / "subject", 2).meshes]
    e = evaluate_extraction(ex, scans[2].vertices, scans[2].faces, truth, 2, subj.scans[2].garments[1].free)
    assert 0.2 < ex.layer.free.mean() < 0.9
    assert e["free_agreement"] >= 0.9, e
    assert not dressed["extractions"][0].layer.free.any()  # a t-shirt has no free part


def _inside_count(points, vertices, faces, rays: bool = False, band: float = 0.04) -> int:
    """Vertices inside a surface by their closest points (Open3D's exact point-triangle search; trimesh's
    takes minutes here): the face normal's sign within ``band`` of it (farther away the sign says
    nothing), and for a closed body also the ray parity."""
    import open3d as o3d

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    scene = o3d.t.geometry.RaycastingScene()
    tm = o3d.t.geometry.TriangleMesh()
    tm.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
    tm.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.uint32))
    scene.add_triangles(tm)
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    closest = ans["points"].numpy().astype(np.float64)
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    dist = np.linalg.norm(points - closest, axis=1)
    s = np.einsum("ij,ij->i", points - closest, mesh.face_normals[tri])
    inside = (s < -1e-5) & (dist < band)
    edges = mesh.edges_sorted
    _, inv, count = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    rim = np.unique(edges[count[inv.ravel()] == 1])
    if len(rim):  # past a hem, not over the surface
        import scipy.spatial

        inside &= scipy.spatial.cKDTree(mesh.vertices[rim]).query(closest)[0] > 0.003
    if rays:
        inside &= scene.compute_occupancy(o3d.core.Tensor(np.asarray(points, np.float32)), nsamples=5).numpy() > 0.5
    return int(inside.sum())


@pytest.mark.slow
def test_dress_leaves_no_layer_inside_the_body_or_a_lower_layer(model, dressed):
    from station.garments import dress_files

    out = dressed["tmp"] / "character"
    doc = dress_files(dressed["tmp"] / "body", dressed["layer_dirs"], out)
    assert doc["penetrating_vertices"] == 0, doc["layering"]
    ch = DressedCharacter.load(out / "character.npz")
    assert [g.type for g in ch.layers] == LAYERS
    body = (ch.body_vertices, ch.body_faces)
    lv = ch.layered_vertices
    assert _inside_count(lv[0], *body, rays=True) == 0
    assert _inside_count(lv[1], *body, rays=True) == 0
    assert _inside_count(lv[1], lv[0], ch.layers[0].faces) == 0
    # Eq. 7 keeps the shape where nothing was inside: most vertices do not move.
    for g, v in zip(ch.layers, lv):
        moved = np.linalg.norm(v - g.vertices, axis=1)
        assert np.mean(moved > 1e-4) < 0.5 and moved.max() < 0.05
    for f in ("body.ply", "layer_1_tshirt.ply", "layer_2_skirt.ply", "preview.png"):
        assert (out / f).exists(), f


@pytest.mark.slow
def test_layer_folder_and_cli(model, dressed, tmp_path):
    """`station extract` / `station dress` through the command line; the folder holds what the issue lists."""
    import typer
    from typer.testing import CliRunner

    from station.garments_cmd import dress, extract

    d = dressed["layer_dirs"][0]
    doc = json.loads((d / "layer.json").read_text())
    assert doc["kind"] == "layerscan.garment_layer" and doc["index"] == 1 and doc["type"] == "tshirt"
    assert set(doc["pose_axis_angle"]) == set(model.joint_names)
    labels = np.load(d / "labels.npy")
    assert labels.shape == (len(dressed["scans"][1].vertices),) and set(np.unique(labels)) <= {0, 1}
    g = trimesh.load(d / "garment.ply", process=False)
    assert len(g.vertices) > 1000 and np.asarray(g.visual.vertex_colors).std() > 1.0  # the scan's colours
    assert GarmentLayer.load(d / "layer.npz").index == 1
    assert (d / "preview.png").stat().st_size > 10000

    app = typer.Typer()
    app.command(name="extract")(extract)
    app.command(name="dress")(dress)
    runner = CliRunner()
    tmp = dressed["tmp"]
    r = runner.invoke(app, ["extract", "--body", str(tmp / "body"), "--scan", str(tmp / "scan_2.ply"), "--garment", "skirt",
                            "--under", str(d), "--out", str(tmp_path / "skirt")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "layer 2 (skirt)" in r.output and (tmp_path / "skirt" / "layer.json").exists()
    r = runner.invoke(app, ["dress", str(tmp / "body"), str(d), str(tmp_path / "skirt"), "--out", str(tmp_path / "character")])
    assert r.exit_code == 0, r.output
    assert "0 penetrating vertices" in r.output
    r = runner.invoke(app, ["dress", str(tmp / "body"), str(tmp_path / "skirt"), "--out", str(tmp_path / "c2")])
    assert r.exit_code == 1 and "layers 1..1" in r.output
    assert not (tmp_path / "c2").exists()


@pytest.mark.slow
def test_painted_correction_is_a_new_version(model, dressed, tmp_path):
    """Quad remesh for painting; paint the whole left sleeve off the t-shirt; re-extract: a new
    version without it, the automatic layer untouched."""
    from station.garments import apply_correction_files, load_layer_dir, paint_mesh_files

    d = dressed["layer_dirs"][0]
    before = (d / "layer.npz").read_bytes()
    info = paint_mesh_files(d, tmp_path / "paint.npz", target_vertices=4000)
    assert info["quads"] > 0.3 * info["triangles"] / 2
    from pipeline.garments.remesh import PaintMesh

    paint = PaintMesh.load(tmp_path / "paint.npz")
    painted = paint.labels.copy()
    arm = paint.vertices[:, 0] > 0.18  # the subject's left arm and shoulder edge (+X)
    painted[arm] = 0
    doc = apply_correction_files(dressed["tmp"] / "body", d, tmp_path / "paint.npz", painted, tmp_path / "corrected", model=model)
    assert doc["version"] == 2 and doc["corrected_from"]["version"] == 1
    layer, scan, _ = load_layer_dir(tmp_path / "corrected")
    assert layer.version == 2 and layer.scanned_vertices[:, 0].max() < 0.2
    assert (d / "layer.npz").read_bytes() == before
    with pytest.raises(FileExistsError):
        apply_correction_files(dressed["tmp"] / "body", d, tmp_path / "paint.npz", painted, d, model=model)


# ---- bad input ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_nothing_new_put_on_is_refused(model, dressed, tmp_path):
    """The t-shirt scan given again as the next layer: nothing stands out from the layer below."""
    from station.garments import extract_garment_files

    tmp = dressed["tmp"]
    with pytest.raises(NoNewGarment, match="no new garment found"):
        extract_garment_files(tmp / "body", tmp / "scan_1.ply", "skirt", [dressed["layer_dirs"][0]], tmp_path / "l2", model=model)
    assert not (tmp_path / "l2").exists()


@pytest.mark.slow
def test_wrong_garment_type_is_flagged(model, dressed, tmp_path):
    """The t-shirt scan extracted as trousers: low confidence, and the type it looks like."""
    from station.garments import extract_garment_files

    tmp = dressed["tmp"]
    doc = extract_garment_files(tmp / "body", tmp / "scan_1.ply", "trousers", [], tmp_path / "l1", model=model)
    assert doc["confidence"] < 0.75
    assert any("low confidence" in w and "tshirt" in w for w in doc["warnings"]), doc["warnings"]
    assert dressed["docs"][0]["confidence"] > doc["confidence"] + 0.3


@pytest.mark.slow
def test_a_different_person_is_refused(model, dressed, tmp_path):
    """Another subject in a t-shirt, and this subject's own scan scaled 6% (a taller, broader person)."""
    from pipeline.body.rig import RiggedBody
    from pipeline.garments.extract import ScanMesh, body_surface, extract_garment

    rigged: RiggedBody = dressed["rigged"]
    other = make_subject(11, ["tshirt"], model=model).scans[1]
    parts = [trimesh.Trimesh(other.body, model.faces, process=False), trimesh.Trimesh(other.garments[0].vertices, other.garments[0].faces, process=False)]
    colors = [np.full((len(parts[0].vertices), 3), (200, 150, 120), np.uint8), np.full((len(parts[1].vertices), 3), (40, 80, 200), np.uint8)]
    m = trimesh.util.concatenate(parts)
    other_scan = ScanMesh(np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.vertex_normals), np.concatenate(colors))
    s1 = dressed["scans"][1]
    scaled = ScanMesh(s1.vertices * 1.06, s1.faces, s1.normals, s1.colors)
    for scan in (other_scan, scaled):
        with pytest.raises(AlignError, match="same person"):
            extract_garment(model, rigged, body_surface(rigged), scan, "tshirt", 1)
