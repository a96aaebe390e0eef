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
from pipeline.formats.character import load_character
from pipeline.garments.segment import NoNewGarment, cut_along_level, graph_cut, hem_loops, simple_loops
from pipeline.formats.garment_layer import load_garment_layer
from pipeline.garments.skinned import SkinnedSurface
from pipeline.garments.templates import BAND, CORE, GARMENT_TYPES, OUT, spec, template
from pipeline.synth.subject import make_subject, read_scan, write_subject
from station.bench.garments import evaluate_extraction

LAYERS = ["tshirt", "skirt"]


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def dressed(model, tmp_path_factory):
    """Subject seed 2 (t-shirt, skirt) fused naked and per layer; the body fitted; both layers extracted from files."""
    from pipeline.body.rig import rig_scan
    from pipeline.fusion import write_scan
    from pipeline.formats.body import write_body_dir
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
    write_body_dir(
        tmp / "body", rigged, fit.vertices, model.faces, {"kind": "layerscan.body", "version": 1, "input": {}}
    )
    extractions, docs, under = [], [], []
    for k, name in enumerate(LAYERS, start=1):
        doc, ex = extract_garment_files(
            tmp / "body", tmp / f"scan_{k}.ply", name, under, tmp / f"layer_{k}", model=model, return_extraction=True
        )
        extractions.append(ex)
        docs.append(doc)
        under.append(tmp / f"layer_{k}")
    return {
        "tmp": tmp,
        "subject": subj,
        "scans": scans,
        "rigged": rigged,
        "extractions": extractions,
        "docs": docs,
        "layer_dirs": under,
    }


# ---- pieces, on small inputs ---------------------------------------------------------------


def test_articulated_jacobian_is_exact(model):
    """d(n . v)/d[global rotation, translation, joint rotations] of a re-posed skinned surface vs central differences."""
    rng = np.random.default_rng(0)
    betas = rng.normal(size=model.n_shape)
    pose_s = rng.normal(0, 0.2, (model.n_joints, 3))
    T_s = np.eye(4)
    T_s[:3, 3] = [0.1, 0.0, -0.2]
    v, _ = model.posed(betas, pose_s, T_s)
    surf = SkinnedSurface(
        v, model.faces, np.zeros((len(v), 3), np.uint8), model.skin_indices, model.skin_weights, pose_s, T_s
    )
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


def _tube(radius, n_theta=96, n_z=160, z0=-0.5, z1=0.5):
    """An open tube along Y, radius(theta, y) in metres, outward faces: (V, 3), (F, 3)."""
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    T, Y = np.meshgrid(th, np.linspace(z0, z1, n_z))
    R = radius(T, Y)
    V = np.c_[(R * np.cos(T)).ravel(), Y.ravel(), (R * np.sin(T)).ravel()]
    i = np.arange(n_z - 1)[:, None] * n_theta + np.arange(n_theta)[None]
    j = np.arange(n_z - 1)[:, None] * n_theta + (np.arange(n_theta)[None] + 1) % n_theta
    a, b, c, d = i.ravel(), j.ravel(), (i + n_theta).ravel(), (j + n_theta).ravel()
    return V, np.r_[np.c_[a, c, b], np.c_[b, c, d]]


def test_breathing_under_the_new_garment_is_not_taken_for_it():
    """The previous layer re-scanned swollen by 5 mm (breathing) right up to the new garment's hem,
    where the template may go either way: the drift measured where the garment cannot be is taken
    off the offset, and the cut stops at the hem.  On offsets alone (drift off) the swollen band is
    taken for the garment (the cause of bench subject 1's trousers at IoU 0.936)."""
    from pipeline.garments.segment import SegmentSettings, segment_garment, vertex_areas
    from pipeline.layering import Surface

    r0 = 0.15
    previous = Surface(*_tube(lambda T, Y: np.full_like(Y, r0)))
    swell = lambda Y: 0.005 * np.clip((Y + 0.2) / 0.08, 0, 1)  # noqa: E731
    hem = lambda Y: 0.010 / (1 + np.exp((Y + 0.1) / 0.004))  # noqa: E731  the garment below y = -0.1 stands out 10 mm
    V, F = _tube(lambda T, Y: r0 + swell(Y) + hem(Y), z0=-0.45, z1=0.45)
    y = V[:, 1]
    tv = np.where(y > -0.04, OUT, np.where(y > -0.16, BAND, CORE))
    grey = np.full((len(V), 3), 128, np.uint8)
    area = vertex_areas(V, F)
    true = y < -0.1

    def iou(settings):
        lab = segment_garment(V, F, grey, tv, previous, grey, "trousers", settings=settings).labels
        return float(area[lab & true].sum() / area[lab | true].sum())

    assert iou(SegmentSettings()) >= 0.95
    assert iou(SegmentSettings(drift_max=0.0)) < 0.9


def test_offset_drift_is_measured_where_the_garment_cannot_be():
    from pipeline.garments.segment import SegmentSettings, edges_of, offset_drift

    V, F = _tube(lambda T, Y: np.full_like(Y, 0.15), n_z=200, z0=-1.0, z1=1.0)
    y = V[:, 1]
    rng = np.random.default_rng(1)
    o = 0.004 + rng.normal(0, 0.0005, len(V))  # the re-scan stands 4 mm off, with noise
    o[y < 0] = 0.015  # a garment: where it is measured it is no drift
    measured = y > 0.3
    o[measured & (np.abs(y - 0.6) < 0.03)] = 0.02  # something new in the measured part: left out
    o[::97] = np.nan
    s = SegmentSettings()
    b = offset_drift(o, measured, V, edges_of(F), s)
    assert np.abs(np.median(b[measured & (y > 0.4)]) - 0.004) < 0.0005
    assert np.abs(b[np.abs(y - 0.6) < 0.03] - 0.004).max() < 0.001
    assert np.abs(b[y < -0.6]).max() < 0.0005  # far from any measurement: none
    assert np.abs(b).max() <= s.drift_max
    assert not offset_drift(o, np.zeros(len(V), bool), V, edges_of(F), s).any()


def test_a_scan_hole_with_turned_rim_faces_is_no_hem():
    """A scan hole whose rim faces are turned against their neighbours (seen in a fused scan's
    crotch): the cut's un-pinching opens it along scan vertices inside the garment; such a loop
    (no level-set crossing on it, short) is a hole, capped, not a third hem of a band."""
    from pipeline.garments.segment import cut_garment

    n_theta = 96
    V, F = _tube(lambda T, Y: np.full_like(Y, 0.15), n_theta=n_theta)
    v0 = 80 * n_theta + 10  # a vertex in the middle of the tube
    around = np.flatnonzero((F == v0).any(1))
    keep = np.ones(len(F), bool)
    keep[around] = False
    rim = np.flatnonzero(keep & (np.isin(F, np.unique(F[around])).sum(1) >= 2))
    F = F.copy()
    F[rim[:2]] = F[rim[:2]][:, ::-1]
    seg = cut_garment(V, F[keep], np.abs(V[:, 1]) < 0.2)
    assert len(seg.hems) == 2 and simple_loops(seg.hems), seg.figures
    assert seg.figures["holes_capped"] >= 1
    np.testing.assert_allclose(seg.figures["hem_lengths_m"], 2 * np.pi * 0.15, rtol=0.01)


def test_a_piece_painted_apart_is_kept_and_a_speck_is_not_and_the_outcome_says_why():
    """A reviewer's painting (issue 21): a band of garment, a 10 x 10 cm patch painted apart from
    it and a 2 x 2 cm speck.  The re-extraction keeps the patch (it kept only the largest piece:
    every painted-apart stroke was silently reverted) and drops the speck, and the outcome on the
    paint mesh says which and why."""
    from pipeline.garments.remesh import correction_outcome
    from pipeline.garments.segment import SegmentSettings, cut_garment

    V, F = _tube(lambda T, Y: np.full_like(Y, 0.15))  # about 1 cm quads
    band = np.abs(V[:, 1]) < 0.1
    arc = 0.15 * np.arctan2(V[:, 2], V[:, 0])  # metres round the tube
    patch = (np.abs(V[:, 1] - 0.3) < 0.05) & (np.abs(arc) < 0.05)
    speck = (np.abs(V[:, 1] + 0.3) < 0.01) & (np.abs(arc - 0.2) < 0.01)
    painted = band | patch | speck
    seg = cut_garment(V, F, painted)
    assert seg.labels[patch].mean() > 0.8 and not seg.labels[speck].any()
    assert seg.figures["islands_kept"] == 1 and seg.figures["dropped_island_area_m2"] > 0
    out = correction_outcome(F, band, painted, seg.labels, SegmentSettings().min_hole_area)
    assert (out["added"], out["min_piece_cm2"]) == (int((patch | speck).sum()), 40.0)
    assert out["added_kept"] == int(seg.labels[patch | speck].sum()) >= 0.8 * patch.sum()
    dropped = [r for r in out["reverted"] if r["kept"] == 0]
    assert (
        len(dropped) == 1 and dropped[0]["vertices"] == int(speck.sum()) and "slip of the brush" in dropped[0]["reason"]
    ), out


def test_a_short_loop_touching_a_longer_one_round_the_same_patch_is_a_lobe():
    """A cuff split by the un-pinching into a long loop and a short one beside it, both round the
    hand (bench subjects 1 and 2's coats, 5 hems for 4): the short one is a lobe.  Loops round
    different patches, or apart, or long, are openings."""
    from pipeline.garments.segment import lobe_loops

    def circle(c, r, n=60):
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        return np.c_[c[0] + r * np.cos(t), c[1] + r * np.sin(t), np.zeros(n)]

    cuff = circle((0.0, 0.0), 0.1)  # 0.63 m round
    lobe = circle((0.125, 0.0), 0.022)  # 0.14 m round, 3 mm from the cuff
    far = circle((0.3, 0.0), 0.022)  # as short, 18 cm away
    lobe_flags, gaps = lobe_loops([cuff, lobe, far], [{1}, {1}, {1}], gap=0.008, max_length=0.25)
    assert lobe_flags.tolist() == [False, True, False]
    assert 0.002 < gaps[1] < 0.004 and np.isinf(gaps[0])
    # round another patch (a neck opening beside the sleeve's): an opening
    assert not lobe_loops([cuff, lobe], [{1}, {2}], 0.008, 0.25)[0].any()
    # a loop as long as a sleeve's cuff beside a longer one: an opening, whatever touches it
    big = circle((0.16, 0.0), 0.057)  # 0.36 m round
    assert not lobe_loops([cuff, big], [{1}, {1}], 0.008, 0.25)[0].any()


def test_hole_caps_follow_the_rim():
    from pipeline.garments.segment import cap_loop

    # A saddle-shaped hole rim 0.1 m across: a fan from one corner spans it with 44 slivers
    # longer than 5 cm; the ear clipping keeps most triangles short, along the rim.
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    rim = np.c_[0.05 * np.cos(t), 0.02 * np.cos(2 * t), 0.05 * np.sin(t)]
    caps = cap_loop(rim, np.arange(60))
    assert caps.shape == (58, 3) and len(np.unique(np.sort(caps, axis=1), axis=0)) == 58
    longest = np.linalg.norm(rim[caps] - rim[np.roll(caps, 1, axis=1)], axis=2).max(1)
    assert (longest > 0.05).sum() < 12
    # the cap runs the rim the other way: together with a strip along the rim, no edge is used twice the same way
    d = np.concatenate(
        [caps[:, [0, 1]], caps[:, [1, 2]], caps[:, [2, 0]], np.c_[np.arange(60), (np.arange(60) + 1) % 60]]
    )
    assert len(np.unique(d, axis=0)) == len(d)


def test_a_point_outside_by_the_rays_is_pushed_out_not_in():
    """Body surface: where the ray parity overrules the closest face (a face turned inwards), the
    gradient turns too, so Eq. 7 pushes a point just outside away from the body, not into it."""
    import open3d as o3d

    from pipeline.garments.layer import GuardedSurface
    from pipeline.layering import push_out

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    V, F = np.asarray(sphere.vertices), np.asarray(sphere.faces).copy()
    out = sphere.face_normals[100]
    F[100] = F[100][::-1]
    p = (V[F[100]].mean(0) + 0.0005 * out)[None]
    body = GuardedSurface(V, F, rays=True)
    c = body.clearance(p)
    assert c.distance[0] > 0 and c.normal[0] @ out > 0.9
    q, _ = push_out(p, [body], 0.002)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    assert scene.compute_occupancy(o3d.core.Tensor(q.astype(np.float32)), nsamples=5).numpy()[0] == 0
    assert body.clearance(q).distance[0] >= 0.002


def test_the_side_of_a_folded_lower_layer_is_its_winding_not_one_face():
    """A sheet with one vertex dragged over its neighbours, so two faces lie turned over: above
    them the closest face says "inside"; the layer's side (and Eq. 7's direction) is up."""
    from pipeline.garments.layer import GuardedSurface
    from pipeline.layering import Surface

    x, y = np.meshgrid(np.linspace(-0.05, 0.05, 21), np.linspace(-0.05, 0.05, 21))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    i = (np.arange(20)[:, None] * 21 + np.arange(20)[None]).ravel()
    F = np.r_[np.c_[i, i + 1, i + 22], np.c_[i, i + 22, i + 21]]
    V[220, 0] += 0.01
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert (n[:, 2] < 0).sum() == 2
    above, below = V[220] + [-0.004, 0.001, 0.002], V[220] + [-0.004, 0.001, -0.002]
    assert Surface(V, F).clearance(above[None]).distance[0] < 0  # one face alone: inside
    c = GuardedSurface(V, F).clearance(np.array([above, below]))
    np.testing.assert_allclose(c.distance, [0.002, -0.002], atol=1e-6)
    assert c.normal[0, 2] > 0.99 and c.normal[1, 2] > 0.99  # both ways out point up


def test_a_vertex_caught_in_a_crumpled_lower_layer_escapes_it():
    """A lower layer folded over itself three times (sheets facing up, down, up): a vertex between
    the upper two is inside by the closest sheet; it leaves past all of them along its outward normal."""
    from pipeline.garments.layer import GuardedSurface, _escape, penetrations

    def sheet(z, up):
        x, y = np.meshgrid(np.linspace(-0.05, 0.05, 21), np.linspace(-0.05, 0.05, 21))
        V = np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]
        i = (np.arange(20)[:, None] * 21 + np.arange(20)[None]).ravel()
        F = np.r_[np.c_[i, i + 1, i + 22], np.c_[i, i + 22, i + 21]]
        return V, (F if up else F[:, ::-1])

    parts = [sheet(0.0, True), sheet(0.002, False), sheet(0.004, True)]
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate([p[1] + 441 * k for k, p in enumerate(parts)])
    lower = GuardedSurface(V, F)
    p = np.array([[0.0012, 0.0013, 0.0031]])  # behind the top sheet, in front of the middle one
    assert penetrations(p, [lower])["inside"] == 1
    q = _escape(p, np.array([[0.0, 0.0, 1.0]]), [lower], 0.002)
    assert penetrations(q, [lower])["inside"] == 0
    assert q[0, 2] >= 0.004 + 0.002 - 1e-6 and np.allclose(q[0, :2], p[0, :2])


def test_a_scan_whose_vertices_fusion_garbled_is_refused_as_corrupt():
    """All vertices at the origin (a bench scan so), zeros past some index, NaN: corrupt; a mesh
    with one vertex per place passes."""
    from pipeline.garments.extract import CorruptScan, check_scan_vertices

    V = np.asarray(trimesh.creation.icosphere(subdivisions=5, radius=0.3).vertices) + [0.05, 0.9, 0.0]
    check_scan_vertices(V)
    for bad in (
        np.full_like(V, 1e-13),
        np.r_[V[:9000], np.zeros((len(V) - 9000, 3))],
        np.where(np.arange(len(V))[:, None] % 50 == 0, np.nan, V),
    ):
        with pytest.raises(CorruptScan, match="corrupt"):
            check_scan_vertices(bad)


def test_a_vertex_behind_a_lower_layer_with_the_body_beyond_it_escapes_between_them():
    """A vertex 1 mm behind a lower layer's sheet, the body 8 mm in front of the sheet (a sleeve
    against the torso): past the last crossing along its normal is inside the body; it goes past
    the sheet by the thickness instead, outside both."""
    from pipeline.garments.layer import GuardedSurface, _escape, penetrations

    x, y = np.meshgrid(np.linspace(-0.05, 0.05, 21), np.linspace(-0.05, 0.05, 21))
    V = np.c_[x.ravel(), y.ravel(), np.full(x.size, 0.004)]
    i = (np.arange(20)[:, None] * 21 + np.arange(20)[None]).ravel()
    sheet = GuardedSurface(V, np.r_[np.c_[i, i + 1, i + 22], np.c_[i, i + 22, i + 21]])
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.088))
    box.apply_translation((0.0, 0.0, 0.012 + 0.044))
    body = GuardedSurface(np.asarray(box.vertices), np.asarray(box.faces), rays=True)
    p = np.array([[0.001, 0.002, 0.003]])
    assert penetrations(p, [body, sheet])["inside"] == 1
    q = _escape(p, np.array([[0.0, 0.0, 1.0]]), [body, sheet], 0.002)
    assert penetrations(q, [body, sheet])["inside"] == 0
    assert 0.004 + 0.002 - 1e-6 <= q[0, 2] < 0.012 and np.allclose(q[0, :2], p[0, :2])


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
        change_err = np.linalg.norm((jk - fit_joints) - (subj.scans[k].joints - subj.scans[0].joints), axis=1)[
            body_joints
        ]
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
    ch = load_character(out)  # what `station animate` and the animate job read
    assert [g.type for g in ch.layers] == LAYERS
    body = (ch.body.vertices, ch.body.faces)
    lv = [g.vertices for g in ch.layers]
    assert _inside_count(lv[0], *body, rays=True) == 0
    assert _inside_count(lv[1], *body, rays=True) == 0
    assert _inside_count(lv[1], lv[0], ch.layers[0].faces) == 0
    # The figures after layering re-query only the vertices that moved: they are those of all vertices.
    from pipeline.garments.layer import GuardedSurface, penetrations

    inner = [GuardedSurface(ch.body.vertices, ch.body.faces, rays=True)]
    for g, v, r in zip(ch.layers, lv, doc["layering"]):
        assert penetrations(v, inner, g.thickness) == r["after"], r
        inner.append(GuardedSurface(v, g.faces))
    # Eq. 7 keeps the shape where nothing was inside: most vertices do not move.  Each layer keeps
    # the skin weights and scan colours it was extracted with.
    for g, d in zip(ch.layers, dressed["layer_dirs"]):
        extracted = load_garment_layer(d / "layer.npz")
        moved = np.linalg.norm(g.vertices - extracted.vertices, axis=1)
        assert np.mean(moved > 1e-4) < 0.5 and moved.max() < 0.05
        np.testing.assert_array_equal(g.skin_indices, extracted.skin_indices)
        np.testing.assert_array_equal(g.skin_weights, extracted.skin_weights)
        np.testing.assert_array_equal(g.vertex_colors, extracted.colors)
        np.testing.assert_array_equal(g.free, extracted.free)
    for f in ("body.ply", "layer_1_tshirt.ply", "layer_2_skirt.ply", "preview.png"):
        assert (out / f).exists(), f


@pytest.mark.slow
def test_layer_folder_and_cli(model, dressed, tmp_path):
    """`station extract` / `station dress` through the command line; the folder holds what the issue lists."""
    import typer
    from typer.testing import CliRunner

    from station.cli.garments import dress, extract

    d = dressed["layer_dirs"][0]
    doc = json.loads((d / "layer.json").read_text())
    assert doc["kind"] == "layerscan.garment_layer" and doc["index"] == 1 and doc["type"] == "tshirt"
    assert set(doc["pose_axis_angle"]) == set(model.joint_names)
    labels = np.load(d / "labels.npy")
    assert labels.shape == (len(dressed["scans"][1].vertices),) and set(np.unique(labels)) <= {0, 1}
    g = trimesh.load(d / "garment.ply", process=False)
    assert len(g.vertices) > 1000 and np.asarray(g.visual.vertex_colors).std() > 1.0  # the scan's colours
    assert load_garment_layer(d / "layer.npz").index == 1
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
    # progress as each step starts (stderr), in order
    steps = [
        r.output.find(m)
        for m in ("aligning the body inside scan 2", "cutting the skirt out", "skin weights and the skirt at rest")
    ]
    assert -1 not in steps and steps == sorted(steps), r.output
    r = runner.invoke(
        app, ["dress", str(tmp / "body"), str(d), str(tmp_path / "skirt"), "--out", str(tmp_path / "character")]
    )
    assert r.exit_code == 0, r.output
    assert "0 penetrating vertices" in r.output
    r = runner.invoke(app, ["dress", str(tmp / "body"), str(tmp_path / "skirt"), "--out", str(tmp_path / "c2")])
    assert r.exit_code == 1 and "layers 1..1" in r.output
    assert not (tmp_path / "c2").exists()


def test_quads_from_pairs_skips_collapsed_quads():
    """Instant Meshes' triangle pairs become quads; a degenerate triangle (a corner twice, seen in
    a CI run as (0, 1, 1) followed by (2, 0, 1)) and its partner stay out, and the pairs after
    them still pair up."""
    from pipeline.garments.remesh import quads_from_pairs

    faces = np.array([[0, 1, 1], [2, 0, 1],  # a collapsed quad, the degenerate half first
                      [3, 4, 5], [6, 3, 5],  # a quad
                      [7, 8, 9], [9, 9, 8],  # a collapsed quad, the degenerate half second
                      [10, 11, 12], [13, 10, 12]])  # fmt: skip
    quads = quads_from_pairs(faces)
    assert quads.tolist() == [[4, 5, 6, 3], [11, 12, 13, 10]]  # each the cycle round its two triangles


@pytest.mark.slow
def test_painted_correction_is_a_new_version(model, dressed, tmp_path):
    """Quad remesh for painting; paint the whole left sleeve off the t-shirt; re-extract: a new
    version without it, the automatic layer untouched."""
    from pipeline.formats.garment_layer import load_layer_dir
    from station.garments import apply_correction_files, paint_mesh_files

    d = dressed["layer_dirs"][0]
    before = (d / "layer.npz").read_bytes()
    info = paint_mesh_files(d, tmp_path / "paint.npz", target_vertices=4000)
    assert info["quads"] > 0.3 * info["triangles"] / 2
    from pipeline.garments.remesh import PaintMesh

    paint = PaintMesh.load(tmp_path / "paint.npz")
    painted = paint.labels.copy()
    arm = paint.vertices[:, 0] > 0.18  # the subject's left arm and shoulder edge (+X)
    painted[arm] = 0
    doc = apply_correction_files(
        dressed["tmp"] / "body", d, tmp_path / "paint.npz", painted, tmp_path / "corrected", model=model
    )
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
        extract_garment_files(
            tmp / "body", tmp / "scan_1.ply", "skirt", [dressed["layer_dirs"][0]], tmp_path / "l2", model=model
        )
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
def test_a_scan_missing_a_hand_is_still_the_same_person(model, dressed):
    """The same-person check compares where the new scan has surface: a hand the capture cylinder
    cut off (or fusion lost) is missing data, not a misfit (counted as misfits, such a scan came
    out at the 80 % limit with every compared vertex within 1 mm).  A garbled scan is corrupt,
    not another person."""
    from pipeline.garments.extract import CorruptScan, ScanMesh, body_surface, extract_garment

    rigged = dressed["rigged"]
    s1 = dressed["scans"][1]
    _, J = model.posed(rigged.betas, rigged.pose, rigged.global_transform)
    keep = np.ones(len(s1.vertices), bool)
    for hand in ("hand_l", "hand_r"):
        keep &= np.linalg.norm(s1.vertices - J[model.joint_index(hand)], axis=1) > 0.15
    F = s1.faces[keep[s1.faces].all(1)]
    ex = extract_garment(
        model, rigged, body_surface(rigged), ScanMesh(s1.vertices, F, s1.normals, s1.colors), "tshirt", 1
    )
    fig = ex.alignment.figures
    assert fig["check_seen"] < 0.8 and fig["check_seen_within_10mm"] > 0.95, fig
    garbled = s1.vertices.copy()
    garbled[len(garbled) // 3 :] = 0.0
    with pytest.raises(CorruptScan):
        extract_garment(
            model, rigged, body_surface(rigged), ScanMesh(garbled, s1.faces, s1.normals, s1.colors), "tshirt", 1
        )


@pytest.mark.slow
def test_a_different_person_is_refused(model, dressed, tmp_path):
    """Another subject in a t-shirt, and this subject's own scan scaled 6% (a taller, broader person)."""
    from pipeline.body.rig import RiggedBody
    from pipeline.garments.extract import ScanMesh, body_surface, extract_garment

    rigged: RiggedBody = dressed["rigged"]
    other = make_subject(11, ["tshirt"], model=model).scans[1]
    parts = [
        trimesh.Trimesh(other.body, model.faces, process=False),
        trimesh.Trimesh(other.garments[0].vertices, other.garments[0].faces, process=False),
    ]
    colors = [
        np.full((len(parts[0].vertices), 3), (200, 150, 120), np.uint8),
        np.full((len(parts[1].vertices), 3), (40, 80, 200), np.uint8),
    ]
    m = trimesh.util.concatenate(parts)
    other_scan = ScanMesh(
        np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.vertex_normals), np.concatenate(colors)
    )
    s1 = dressed["scans"][1]
    scaled = ScanMesh(s1.vertices * 1.06, s1.faces, s1.normals, s1.colors)
    for scan in (other_scan, scaled):
        with pytest.raises(AlignError, match="same person"):
            extract_garment(model, rigged, body_surface(rigged), scan, "tshirt", 1)
