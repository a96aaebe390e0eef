"""Blending cloth simulation with linear blend skinning (paper Sec. 7, Eq. 8 and Eq. 9).

Eq. 8, per garment vertex and frame:

    Mesh_blend = w_p Mesh_physical + w_lbs Mesh_LBS,      w_p + w_lbs = 1,

``x_phys`` the simulated positions, ``x_lbs`` the skinned ones (``pipeline.animation.garment_weights``),
``w_p`` the physics weight (:func:`blend`).  The simulation of frame f starts from the blended mesh
of frame f-1 (positions and the same blend of the two velocities), so the skinned part holds the
cloth where the body carries it (a coat on the shoulders) while the simulated part swings.

Eq. 9, the physics weight from the garment's distances to the body: cloth that lies on the body
moves with it, cloth that hangs away from it is free.  Per garment part P,

    w_p(P) = min(1, dbar_P / D),     dbar_P = mean over the part's vertices of d_i,

with d_i the rest distance of vertex i to the body surface and D = ``D_MAX``.  A skirt or a dress
has two parts, the upper part that follows the body (``free`` False) and the lower free part
(``free`` True); every other garment is one part (:func:`paper_weights`).

Beyond the paper: one weight per vertex, varying smoothly with the distance from the body
(:func:`smooth_weights`),

    w_p(i) = s((dtilde_i - D_0) / (D - D_0)),   s(t) = 3t^2 - 2t^3 on [0, 1] (0 below, 1 above),

with dtilde the rest distance averaged over the garment's edges (a few Jacobi sweeps of
dtilde_i <- (dtilde_i + mean of its neighbours) / 2) so single folds do not flicker in and out,
and D_0 = ``D_0``; then limited in slope along the cloth,

    w_p(i) <- min(w_p(i), min over neighbours j of w_p(j) + L |x_i - x_j|),   L = ``MAX_SLOPE``,

repeated until nothing changes, so where the cloth leaves the body abruptly (a skirt flaring out
over the legs) the weight still ramps up over at least 1/L of cloth.  A skirt's weight then rises
gradually from its waist to its hem: there is no seam where the two parts of Eq. 9 meet.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse

D_MAX = 0.06  # D: cloth this far from the body, on average, is fully simulated (metres)
D_0 = 0.008  # below this distance a vertex is fully skinned (smooth variant), metres
MAX_SLOPE = 8.0  # L: the smooth weight changes by at most this much per metre of cloth
TWO_PART_TYPES = ("skirt", "dress")


def blend(x_phys: np.ndarray, x_lbs: np.ndarray, w_p: np.ndarray) -> np.ndarray:
    """Eq. 8: w_p x_phys + (1 - w_p) x_lbs.

    Args:
        x_phys: (..., N, 3) simulated positions.  x_lbs: (..., N, 3) skinned positions.
        w_p: (N,) physics weights in [0, 1].
    Returns:
        (..., N, 3) float64.
    """
    w = np.asarray(w_p, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] != np.shape(x_phys)[-2] or np.shape(x_phys) != np.shape(x_lbs):
        raise ValueError(
            f"blend needs x_phys and x_lbs of one shape (..., N, 3) and w_p (N,), got {np.shape(x_phys)}, {np.shape(x_lbs)}, {w.shape}"
        )
    if w.size and (w.min() < 0 or w.max() > 1):
        raise ValueError("physics weights must lie in [0, 1]")
    return w[:, None] * np.asarray(x_phys, dtype=np.float64) + (1.0 - w[:, None]) * np.asarray(x_lbs, dtype=np.float64)


def paper_weights(garment_type: str, free: np.ndarray, distance: np.ndarray, d_max: float = D_MAX) -> np.ndarray:
    """Eq. 9: one physics weight per garment part (two parts for a skirt or a dress).

    Args:
        garment_type: the layer's type.  free: (N,) bool.  distance: (N,) rest distance to the body, m.
    Returns:
        (N,) float64 w_p, constant over each part.
    """
    d = np.asarray(distance, dtype=np.float64)
    free = np.asarray(free, dtype=bool)
    w = np.empty_like(d)
    parts = [free, ~free] if garment_type in TWO_PART_TYPES and free.any() and (~free).any() else [np.ones_like(free)]
    for part in parts:
        w[part] = min(1.0, float(d[part].mean()) / d_max)
    return w


def smooth_weights(distance: np.ndarray, faces: np.ndarray, vertices: np.ndarray | None = None, d0: float = D_0, d1: float = D_MAX,
                   sweeps: int = 4, max_slope: float = MAX_SLOPE) -> np.ndarray:  # fmt: skip
    """Per-vertex physics weight rising smoothly with the distance from the body (see the module docstring).

    Args:
        distance: (N,) rest distance to the body, metres.  faces: (M, 3) the garment's triangles.
        vertices: (N, 3) rest positions (for the slope limit; None: no limit).
        d0, d1: fully skinned below d0, fully simulated above d1 (metres).
        sweeps: neighbour-averaging sweeps of the distance.  max_slope: L, per metre.
    Returns:
        (N,) float64 in [0, 1].
    """
    if not 0 <= d0 < d1:
        raise ValueError(f"need 0 <= d0 < d1, got {d0}, {d1}")
    d = np.asarray(distance, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = len(d)
    A = scipy.sparse.coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
    ).tocsr()
    A.data[:] = 1.0
    deg = np.maximum(np.asarray(A.sum(1)).ravel(), 1.0)
    for _ in range(sweeps):
        d = 0.5 * (d + (A @ d) / deg)
    t = np.clip((d - d0) / (d1 - d0), 0.0, 1.0)
    w = t * t * (3.0 - 2.0 * t)
    if vertices is not None and max_slope > 0:
        v = np.asarray(vertices, dtype=np.float64)
        a, b = e[:, 0], e[:, 1]
        step = max_slope * np.linalg.norm(v[a] - v[b], axis=1)
        for _ in range(4 * n):  # converges in about (ramp length / edge length) rounds
            cap = w.copy()
            np.minimum.at(cap, a, w[b] + step)
            np.minimum.at(cap, b, w[a] + step)
            if np.allclose(cap, w, atol=1e-12):
                break
            w = cap
    return w


def physics_weights(
    kind: str,
    garment_type: str,
    free: np.ndarray,
    distance: np.ndarray,
    faces: np.ndarray,
    vertices: np.ndarray | None = None,
) -> np.ndarray:
    """The physics weights of a layer for blend weighting ``kind``: ``paper`` (Eq. 9) or ``smooth``."""
    if kind == "paper":
        return paper_weights(garment_type, free, distance)
    if kind == "smooth":
        return smooth_weights(distance, faces, vertices)
    raise ValueError(f"unknown blend weighting {kind!r}: use 'paper' (Eq. 9) or 'smooth'")
