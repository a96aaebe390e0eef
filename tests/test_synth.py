"""Virtual subjects: garments nest without interpenetration, ground truth is complete, bad input refused.

Clearance is checked here with trimesh's closest-point queries, independently of the open3d
queries the generator itself uses to push layers out (Eq. 7).
"""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.body.model import BodyModel
from pipeline.layering import boundary_loops
from pipeline.synth.garments import CATALOGUE, check_order
from pipeline.synth.subject import make_subject, read_scan, write_subject

STACKS = [
    ["tshirt", "trousers", "coat"],
    ["longsleeve", "skirt", "coat"],
    ["tshirt", "dress"],
    ["shorts", "tshirt", "longsleeve"],
    ["trousers", "longsleeve", "coat"],
    ["dress", "coat"],
    ["tshirt", "shorts", "skirt"],
    ["longsleeve", "tshirt", "trousers", "coat"],
]


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


def _clearance(points, vertices, faces, closed=False):
    """Signed distance to the inner surface (sign from the normal at the closest point, or for a
    closed surface from a ray-cast inside test wherever that normal says "inside": at an edge in a
    cleft it can be wrong); NaN where the closest point is within 1.5 mm of the surface's boundary
    (the point is past a hem)."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    closest, dist, tri = trimesh.proximity.closest_point(mesh, points)
    side = np.einsum("ij,ij->i", points - closest, mesh.face_normals[tri])
    if closed and (side < 0).any():
        maybe = np.flatnonzero(side < 0)
        side[maybe] = np.where(mesh.contains(points[maybe]), -1.0, 1.0)
    d = np.where(side < 0, -dist, dist)
    edges = mesh.edges_sorted
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    boundary = uniq[count == 1]
    if len(boundary):
        # distance from each closest point to the nearest boundary segment
        a, b = mesh.vertices[boundary[:, 0]], mesh.vertices[boundary[:, 1]]
        near = np.full(len(points), np.inf)
        for s in range(0, len(boundary), 512):
            ab = b[s : s + 512] - a[s : s + 512]
            ap = closest[:, None, :] - a[None, s : s + 512]
            t = np.clip(np.einsum("pki,ki->pk", ap, ab) / np.einsum("ki,ki->k", ab, ab), 0, 1)
            q = a[None, s : s + 512] + t[..., None] * ab[None]
            near = np.minimum(near, np.linalg.norm(closest[:, None] - q, axis=2).min(1))
        d = np.where(near < 0.0015, np.nan, d)
    return d


def _check_clearance(name, d, tau):
    """No vertex inside (d > 0); at least half the thickness everywhere; the full thickness for all
    but 0.5% of the vertices (the exceptions sit in armpit and crotch creases, where four layers
    meet in a few millimetres)."""
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return
    assert d.min() > 0, f"{name}: {(d <= 0).sum()} vertices inside (worst {d.min() * 1000:.2f} mm)"
    assert d.min() >= 0.5 * tau, f"{name}: only {d.min() * 1000:.2f} mm, thickness {tau * 1000} mm"
    short = (d < tau - 2e-4).mean()
    assert short <= 0.005, f"{name}: {short:.2%} of vertices closer than the thickness {tau * 1000} mm"


@pytest.mark.parametrize("seed,stack", list(enumerate(STACKS, start=11)))
def test_every_layer_clears_the_ones_below(model, seed, stack):
    """Many seeds and stacks: every garment vertex is outside the body and outside each lower layer,
    standing off it by its own thickness."""
    s = make_subject(seed, stack, model=model)
    last = s.scans[-1]
    for k, g in enumerate(last.garments):
        tau = g.type.thickness
        d_body = _clearance(g.vertices, last.body, s.faces, closed=True)
        # the body is closed: nearly every vertex is over it (the rest face an edge or a corner)
        assert np.isfinite(d_body).mean() > 0.95
        _check_clearance(f"{g.type.name} over the body", d_body, tau)
        for lower in last.garments[:k]:
            d = _clearance(g.vertices, lower.vertices, lower.faces)
            # where the two overlap on the body, the check really tests something
            assert np.isfinite(d).any() or not (lower.covers & g.covers).any()
            _check_clearance(f"{g.type.name} over {lower.type.name}", d, tau)


def test_garments_are_open_meshes_with_their_hems(model):
    """A t-shirt has four openings (neck, two sleeves, waist), trousers three (waist, two legs), a
    skirt two (waist, hem); each is one connected piece."""
    s = make_subject(5, ["tshirt", "trousers", "skirt"], model=model)
    expected = {"tshirt": 4, "trousers": 3, "skirt": 2}
    for g in s.scans[-1].garments:
        mesh = trimesh.Trimesh(g.vertices, g.faces, process=False)
        assert not mesh.is_watertight
        assert len(trimesh.graph.connected_components(mesh.face_adjacency)) == 1
        big_loops = [lp for lp in boundary_loops(g.faces) if len(lp) >= 8]
        assert len(big_loops) == expected[g.type.name], g.type.name


def test_skirt_hangs_free_of_the_legs(model):
    """The skirt's free part spans the gap between the legs: its lowest ring encloses both knees,
    and its hem is level (it does not follow each leg)."""
    s = make_subject(6, ["skirt"], model=model)
    scan = s.scans[-1]
    skirt = scan.garments[0]
    assert skirt.free.any() and (~skirt.free).any()
    free = skirt.vertices[skirt.free]
    hem = free[free[:, 1] < free[:, 1].min() + 0.005]
    assert np.ptp(hem[:, 1]) < 0.01  # level hem
    from scipy.spatial import Delaunay

    hull = Delaunay(hem[:, [0, 2]])
    knees = scan.joints[[model.joint_index("calf_l"), model.joint_index("calf_r")]]
    thigh_mid = (scan.joints[[model.joint_index("thigh_l")]] + knees[:1]) / 2
    assert (hull.find_simplex(np.r_[knees[:, [0, 2]], thigh_mid[:, [0, 2]]]) >= 0).all()
    # the point between the knees at hem height is inside the skirt too
    between = np.array([[(knees[0, 0] + knees[1, 0]) / 2, (knees[0, 2] + knees[1, 2]) / 2]])
    assert hull.find_simplex(between)[0] >= 0


def test_ground_truth_labels(model):
    """Labels say which garment covers each body point: the coat hides the t-shirt's torso, the
    head and feet stay skin, the trousers cover the shins."""
    s = make_subject(7, ["tshirt", "trousers", "coat"], model=model)
    scan = s.scans[-1]
    lab = scan.labels(model.n_vertices)
    cov = scan.covers(model.n_vertices)
    assert cov.shape == (3, model.n_vertices)
    assert (lab[model.part_mask("head")] == 0).all() and (lab[model.part_mask("foot_l", "foot_r")] == 0).all()
    assert (lab[model.part_mask("torso_upper")] == 3).mean() > 0.95
    assert (lab[model.part_mask("shin_l", "shin_r")] == 2).mean() > 0.8
    assert cov[0][model.part_mask("torso_lower")].mean() > 0.95
    assert not cov[0][model.part_mask("shin_l")].any()


def test_scans_differ_by_breathing_and_posture(model):
    """Each scan has its own body: small posture and breathing changes, not a copy."""
    s = make_subject(8, ["tshirt"], model=model)
    d = np.linalg.norm(s.scans[0].body - s.scans[1].body, axis=1)
    assert 0.0005 < d.max() < 0.05
    assert d.mean() < 0.01


@pytest.mark.parametrize(
    "stack,message",
    [
        (["tshirt", "jumper"], "unknown garment 'jumper'"),
        (["coat", "tshirt"], "cannot go over a coat"),
        (["coat", "coat"], "cannot go over a coat"),
        (["skirt", "trousers"], "cannot go over a skirt"),
        (["dress", "shorts"], "cannot go over a dress"),
        (["trousers", "shorts"], "only one pair"),
    ],
)
def test_impossible_stacks_are_refused(stack, message):
    with pytest.raises(ValueError, match=message):
        check_order(stack)


def test_unknown_body_is_refused(model):
    with pytest.raises(ValueError, match="12 held-out bodies"):
        make_subject(1, [], body="heldout:12", model=model)
    with pytest.raises(ValueError, match="random"):
        make_subject(1, [], body="smpl", model=model)


def test_heldout_body_subject(model, tmp_path):
    """A subject on a held-out anny body (not from the PCA) is written and read back."""
    s = make_subject(3, ["longsleeve"], body="heldout:9", model=model)
    write_subject(s, tmp_path / "h", preview=False)
    scan = read_scan(tmp_path / "h", 1)
    assert scan.names == ["body", "longsleeve"]
    assert json.loads((tmp_path / "h" / "manifest.json").read_text())["body"] == "heldout:9"


def test_station_synth_writes_the_described_files(tmp_path):
    """`station synth OUT --seed 1 --layers tshirt,trousers,coat` writes meshes, manifest, labels and
    a preview that shows a person."""
    out = tmp_path / "s"
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "synth", str(out), "--seed", "1", "--layers", "tshirt,trousers,coat"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert [g["type"] for g in m["garments"]] == ["tshirt", "trousers", "coat"]
    assert len(m["scans"]) == 4
    for s in m["scans"]:
        body = trimesh.load(out / s["files"]["body"], process=False)
        assert body.vertices.shape == (13718, 3)
        assert len(s["files"]["layers"]) == s["layer"]
        labels = np.load(out / f"scan_{s['layer']}" / "labels.npy")
        covers = np.load(out / f"scan_{s['layer']}" / "covers.npy")
        assert labels.shape == (13718,) and covers.shape == (s["layer"], 13718)
        for i, p in enumerate(s["files"]["layers"], start=1):
            g = trimesh.load(out / p, process=False)
            free = np.load(out / f"scan_{s['layer']}" / f"layer_{i}_free.npy")
            assert free.shape == (len(g.vertices),)
    img = np.asarray(Image.open(out / "preview.png").convert("RGB")).astype(int)
    assert img.shape[0] > 1000 and img.shape[1] > 600
    # the person fills a real share of each tile, in more than two colours (skin + garments)
    not_bg = (np.abs(img - 247).sum(2) > 30) & (img.sum(2) < 740)
    assert 0.05 < not_bg.mean() < 0.6
    colours = {tuple(c) for c in (img[not_bg] // 64)}
    assert len(colours) >= 4


def test_station_synth_refuses_bad_arguments(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "station.cli", "synth", str(tmp_path / "x"), "--layers", "coat,tshirt"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    assert "cannot go over a coat" in r.stderr
    assert not (tmp_path / "x").exists()


def test_catalogue_has_the_required_garments():
    assert {"tshirt", "longsleeve", "shorts", "trousers", "skirt", "dress", "coat"} <= set(CATALOGUE)
