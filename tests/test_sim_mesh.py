"""The simulation mesh of a garment and the render mesh carried on it (issue 19, point 1).

The garment is the virtual subject's exact t-shirt made to look as a scan's extraction does:
subdivided (a fused scan's 4-6 mm edges), a corner of some triangles split off at 0.1 mm (near-zero
edges and needle triangles, as the extraction leaves them), a patch of faces turned the other way
(the extraction's mixed orientation).  Ground truth: the exact garment's own hems and surface.
"""

from __future__ import annotations

import numpy as np
import pytest
import open3d as o3d

from pipeline.formats.character import Layer
from pipeline.animation.sim_mesh import (
    Embedder,
    mesh_quality,
    needs_remesh,
    remesh,
    simulation_layer,
    target_edge,
)
from pipeline.body.model import BodyModel
from pipeline.geometry import rodrigues
from pipeline.layering import boundary_loops
from pipeline.synth.subject import make_subject

MIN_ANGLE_DEG = 15.0  # no sim triangle has a smaller angle
MIN_EDGE_FRACTION = 0.3  # nor an edge shorter than this share of the target
HEM_MM = 3.0  # each hem of the sim mesh within this of the garment's, both ways


def _subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One 1-to-4 midpoint subdivision."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    mid = len(v) + inv.ravel().reshape(3, -1).T  # (F, 3) midpoints of edges 01, 12, 20
    v2 = np.concatenate([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
    a, b, c = f.T
    m01, m12, m20 = mid.T
    return v2, np.concatenate([np.stack(t, 1) for t in ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))])


@pytest.fixture(scope="module")
def garment():
    """(exact t-shirt vertices, faces, scanned-like vertices, faces)."""
    model = BodyModel.load()
    g = make_subject(1, ["tshirt"], model=model).scans[-1].garments[0]
    v0, f0 = np.asarray(g.vertices, np.float64), np.asarray(g.faces, np.int64)
    v, f = _subdivide(v0, f0)
    rng = np.random.default_rng(7)
    # a corner split off 0.1 mm from it in one face of every 40: near-zero edges, needles
    pick = rng.choice(len(f), len(f) // 40, replace=False)
    a, b, c = f[pick].T
    p = v[a] + 1e-4 * (v[b] + v[c] - 2 * v[a]) / np.linalg.norm(v[b] + v[c] - 2 * v[a], axis=1, keepdims=True)
    n = len(v) + np.arange(len(pick))
    keep = np.ones(len(f), bool)
    keep[pick] = False
    f = np.concatenate([f[keep], np.stack([a, b, n], 1), np.stack([b, c, n], 1), np.stack([c, a, n], 1)])
    v = np.concatenate([v, p])
    # a patch turned the other way round
    centre = v[f].mean(1)
    turned = np.linalg.norm(centre - centre[0], axis=1) < 0.03
    f[turned] = f[turned][:, ::-1]
    return v0, f0, v, f


def _loop_distance_mm(pa: np.ndarray, pb: np.ndarray) -> float:
    """Largest distance from a point of closed polyline pa to polyline pb, mm (sampled every 1 mm)."""
    a0, a1 = pa, np.roll(pa, -1, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(a1 - a0, axis=1) / 1e-3).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    i = np.repeat(np.arange(len(pa)), n)
    pts = a0[i] + t[:, None] * (a1[i] - a0[i])
    b0, b1 = pb, np.roll(pb, -1, axis=0)
    d = b1 - b0
    s = np.clip(np.einsum("pij,ij->pi", pts[:, None] - b0[None], d) / np.einsum("ij,ij->i", d, d), 0, 1)
    q = b0[None] + s[..., None] * d[None]
    return float(np.linalg.norm(pts[:, None] - q, axis=2).min(1).max() * 1000)


def test_the_sim_mesh_of_a_scanned_like_garment_has_no_bad_element_and_keeps_its_hems(garment):
    v0, f0, v, f = garment
    L = target_edge("tshirt")
    q_in = mesh_quality(v, f)
    assert q_in["min_edge_m"] < 2e-4 and q_in["min_angle_deg"] < 1.0  # the input is as bad as a scan's
    assert needs_remesh(v, f, L) and not needs_remesh(v0, f0, L)  # the generator's own mesh is simulated as it is
    V, F = remesh(v, f, L)
    q = mesh_quality(V, F)
    assert q["min_angle_deg"] >= MIN_ANGLE_DEG, q
    assert q["min_edge_m"] >= MIN_EDGE_FRACTION * L, q
    assert 0.8 * L < q["median_edge_m"] < 1.2 * L, q
    # one manifold, consistently oriented surface, outward as the garment (the turned patch turned back)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    assert len(np.unique(e, axis=0)) == len(e), "a directed edge twice: mixed orientation or a non-manifold edge"
    # every hem kept open and in place
    hems, sim_loops = boundary_loops(f0), boundary_loops(F)
    assert len(sim_loops) == len(hems) == 4
    for h in hems:
        centre = v0[h].mean(0)
        s = min(sim_loops, key=lambda lp: np.linalg.norm(V[lp].mean(0) - centre))
        assert _loop_distance_mm(v0[h], V[s]) < HEM_MM and _loop_distance_mm(V[s], v0[h]) < HEM_MM
    # on the garment's surface
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v0.astype(np.float32)), o3d.core.Tensor(f0.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(V.astype(np.float32))).numpy()
    assert d.max() < 0.002, f"a sim vertex {d.max() * 1000:.1f} mm off the garment"


def test_the_render_mesh_follows_the_sim_mesh(garment):
    """Eq. E is exact at rest; after a bend and a twist of the sim mesh the render mesh is where the
    same deformation puts it, 99 % of its vertices within 1 mm and all within 4 mm (the few
    beyond the sim mesh's hem, whose offset turns with the frame); the Warp kernels agree with numpy."""
    _, _, v, f = garment
    layer = Layer(type="tshirt", vertices=v, faces=f, thickness=0.0015, free=None)
    sim, emb, info = simulation_layer(layer)
    assert emb is not None and info["remeshed"] and info["sim_vertices"] < len(v)
    assert np.abs(emb.apply(sim.vertices, sim.faces) - v).max() < 1e-9

    def deform(x: np.ndarray) -> np.ndarray:
        # twist about the vertical (0.8 rad per metre) and bend forwards (radius 0.6 m) from the hips up
        c = np.array([0.0, 1.0, 0.0])
        y = x[:, 1] - c[1]
        R = rodrigues(np.stack([np.zeros_like(y), 0.8 * y, np.zeros_like(y)], 1))
        x = np.einsum("nij,nj->ni", R, x - c) + c
        B = rodrigues(np.stack([y / 0.6, np.zeros_like(y), np.zeros_like(y)], 1))
        return np.einsum("nij,nj->ni", B, x - c) + c

    moved = deform(sim.vertices)
    want = deform(v)
    got_np = emb.apply(moved, sim.faces)
    got_wp = Embedder([len(sim.vertices)], [sim.faces], [emb])(moved)[0]
    assert np.abs(got_wp - got_np).max() < 1e-5
    err = np.linalg.norm(got_wp - want, axis=1)
    assert np.percentile(err, 99) < 1e-3 and err.max() < 4e-3, f"render vertices up to {err.max() * 1000:.2f} mm off"
