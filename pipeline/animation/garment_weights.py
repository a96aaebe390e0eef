"""Skin weights for garment layers from the body (paper Sec. 7: every layer is skinned to the skeleton).

A layer extracted from a scan arrives with the weights it was cut with (``Layer.skin_weights`` of
``pipeline.formats.character``: the aligned body model's, at the nearer scan vertex, in the scan's
own pose).  The animation solves them again here, on the layered surface at the rest placement,
because it needs them smoothed across the garment and needs each vertex's rest distance to the body.

Closest point.  Each garment vertex g_i (at the rest placement) is projected onto the closest
triangle (a, b, c) of the rigged body, at barycentric coordinates (u, v, 1 - u - v); its raw weights
are the body's interpolated there,

    W0_i = u w_a + v w_b + (1 - u - v) w_c          (J,) per vertex, ``closest_point_weights``,

and d_i = |g_i - p_i| is its distance to the body.

Smoothed across the garment.  Raw weights copy every discontinuity of the body below: a skirt's
front panel hangs over both thighs, so raw weights jump from ``thigh_l`` to ``thigh_r`` along the
midline and linear blend skinning tears it apart there as the legs part.  The weights are therefore
re-solved over the garment's own surface, trusting the projection where the cloth lies on the body
and less where it hangs away from it:

    W = argmin  sum_i c_i |W_i - W0_i|^2  +  lambda sum_{(i,j) in E} |W_i - W_j|^2
      <=>  (C + lambda L) W = C W0,         c_i = exp(-(d_i / sigma)^2),

with L the graph Laplacian of the garment's edges E, C = diag(c).  Close to the body (d << sigma)
W ~ W0 smoothed over about one edge; far from it (the free part of a skirt, d >> sigma) W is the
harmonic interpolation of the confident vertices around it, so the weights change gradually from
the left thigh through the pelvis to the right thigh instead of switching at the midline.  The
system is an M-matrix with rows of C W0 summing to c_i and rows of L to 0, so W stays >= 0 and its
rows sum to 1.  Each vertex then keeps its ``max_influences`` largest weights, renormalised.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import scipy.sparse
import scipy.sparse.linalg

from pipeline.body.rig import sparse_influences

SIGMA = 0.02  # metres: cloth farther than this from the body trusts its projection less and less
LAMBDA = 1.0
MAX_INFLUENCES = 8


@dataclasses.dataclass
class GarmentWeights:
    """Skin weights of one garment layer.

    Attributes:
        indices: (N, I) int32 joint per influence.  weights: (N, I) float64, rows sum to 1.
        distance: (N,) float64 rest distance of each vertex to the body surface, metres.
        raw: (N, J) float64 the closest-point weights W0 before smoothing.
    """

    indices: np.ndarray
    weights: np.ndarray
    distance: np.ndarray
    raw: np.ndarray


def dense_weights(indices: np.ndarray, weights: np.ndarray, n_joints: int) -> np.ndarray:
    """(V, I) sparse influences -> (V, J) dense weights."""
    W = np.zeros((len(indices), n_joints))
    np.add.at(W, (np.arange(len(indices))[:, None], np.asarray(indices)), np.asarray(weights, dtype=np.float64))
    return W


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Closest point on a triangle mesh for each query point.

    Returns:
        triangle (N,) int64, barycentric (N, 3) float64 weights of the triangle's corners, and
        distance (N,) float64 metres.
    """
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, dtype=np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, dtype=np.uint32))
    scene.add_triangles(mesh)
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    p = ans["points"].numpy().astype(np.float64)
    bary = np.c_[1.0 - uv.sum(1), uv]  # open3d's uv weigh the 2nd and 3rd corners
    return tri, bary, np.linalg.norm(np.asarray(points, dtype=np.float64) - p, axis=1)


def edges_of(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges of a triangle mesh, sorted per row."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def laplacian(edges: np.ndarray, n: int) -> scipy.sparse.csr_matrix:
    """(n, n) graph Laplacian D - A of undirected edges (E, 2)."""
    A = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    A = A + A.T
    return (scipy.sparse.diags(np.asarray(A.sum(1)).ravel()) - A).tocsr()


def closest_point_weights(
    garment_vertices: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray, body_weights: np.ndarray
):
    """W0 (N, J) and d (N,): the body's weights at each garment vertex's closest body point."""
    tri, bary, d = closest_points(garment_vertices, body_vertices, body_faces)
    corners = np.asarray(body_faces, dtype=np.int64)[tri]
    W0 = np.einsum("nc,ncj->nj", bary, body_weights[corners])
    return W0, d


def garment_weights(
    garment_vertices: np.ndarray,
    garment_faces: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    body_indices: np.ndarray,
    body_weights: np.ndarray,
    n_joints: int,
    sigma: float = SIGMA,
    lam: float = LAMBDA,
    max_influences: int = MAX_INFLUENCES,
    smooth: bool = True,
) -> GarmentWeights:
    """Skin weights of a garment from the body (see the module docstring).

    Args:
        garment_vertices: (N, 3), garment_faces: (M, 3): the layer at the rest placement.
        body_vertices: (V, 3), body_faces: (F, 3): the rigged body at the same placement.
        body_indices, body_weights: (V, I) the body's sparse skin weights.
        n_joints: J.
        sigma: distance scale of the confidence c_i, metres.  lam: smoothing strength lambda.
        smooth: False returns the raw closest-point weights (the baseline that splits skirts).
    """
    gv = np.asarray(garment_vertices, dtype=np.float64)
    gf = np.asarray(garment_faces, dtype=np.int64)
    if gv.ndim != 2 or gv.shape[1] != 3 or len(gv) == 0:
        raise ValueError(f"garment vertices must be (N, 3), got {gv.shape}")
    if sigma <= 0 or lam < 0:
        raise ValueError(f"sigma must be > 0 and lambda >= 0, got {sigma}, {lam}")
    Wb = dense_weights(body_indices, body_weights, n_joints)
    W0, d = closest_point_weights(gv, body_vertices, body_faces, Wb)
    W = W0
    if smooth and lam > 0:
        n = len(gv)
        cols = np.flatnonzero(W0.any(0))
        c = np.exp(-((d / sigma) ** 2))
        # Keep every connected piece anchored: its most confident vertex is trusted at least a little.
        c = np.maximum(c, 1e-6)
        M = (scipy.sparse.diags(c) + lam * laplacian(edges_of(gf), n)).tocsc()
        sol = scipy.sparse.linalg.splu(M).solve(c[:, None] * W0[:, cols])
        W = np.zeros_like(W0)
        W[:, cols] = np.clip(sol, 0.0, None)
        W /= np.maximum(W.sum(1, keepdims=True), 1e-12)
    idx, w = sparse_influences(W, max_influences)
    return GarmentWeights(indices=idx.astype(np.int32), weights=w, distance=d, raw=W0)
