"""Mean value coordinates of points with respect to a closed triangle mesh.

Ju, Schaefer and Warren, "Mean Value Coordinates for Closed Triangular Meshes" (2005), the
coordinates the paper uses for its joints (Hu et al. 2017, Eq. 1):

    x = sum_i lambda_i(x) p_i,   sum_i lambda_i(x) = 1,

so once lambda is computed on the template, a joint follows any deformation of the mesh as the same
weighted sum of the deformed vertices.  Per triangle t = (p1, p2, p3) seen from x, with
u_i = (p_i - x) / d_i and d_i = |p_i - x| (indices cyclic):

    l_i     = |u_{i+1} - u_{i-1}|,      theta_i = 2 arcsin(l_i / 2),     h = (theta_1 + theta_2 + theta_3) / 2
    c_i     = 2 sin(h) sin(h - theta_i) / (sin(theta_{i+1}) sin(theta_{i-1})) - 1
    s_i     = sign(det[u1 u2 u3]) sqrt(1 - c_i^2)
    w_i    += (theta_i - c_{i+1} theta_{i-1} - c_{i-1} theta_{i+1}) / (d_i sin(theta_{i+1}) s_{i-1})

and lambda = w / sum(w).  Triangles nearly coplanar with x (|s_i| <= eps) contribute nothing; a
point on a triangle gets that triangle's barycentric coordinates.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def mean_value_coordinates(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Mean value coordinates of ``points`` with respect to the mesh.

    Args:
        vertices: (V, 3) float mesh vertices, metres.
        faces: (F, 3) int triangles of a closed (watertight) mesh, consistently oriented.
        points: (P, 3) float query points (inside or outside the mesh).

    Returns:
        (P, V) float64 weights; each row sums to 1 and reproduces its point:
        ``weights @ vertices == points`` up to round-off.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3) triangles, got {faces.shape}")
    if points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {points.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError("faces index outside the vertex array")

    out = np.zeros((len(points), len(vertices)))
    for row, x in enumerate(points):
        out[row] = _mvc_one(vertices, faces, x)
    return out


def _mvc_one(vertices: np.ndarray, faces: np.ndarray, x: np.ndarray) -> np.ndarray:
    diff = vertices - x
    d = np.linalg.norm(diff, axis=1)
    hit = d < _EPS
    if hit.any():  # x is a vertex
        w = np.zeros(len(vertices))
        w[np.argmax(hit)] = 1.0
        return w
    u = diff / d[:, None]

    p = faces  # (F, 3)
    U = u[p]  # (F, 3, 3): u_1, u_2, u_3 per triangle
    D = d[p]  # (F, 3)
    # l_i = |u_{i+1} - u_{i-1}|
    nxt = [1, 2, 0]
    prv = [2, 0, 1]
    l = np.linalg.norm(U[:, nxt] - U[:, prv], axis=2)
    theta = 2.0 * np.arcsin(np.clip(l / 2.0, 0.0, 1.0))
    h = theta.sum(1) / 2.0

    # x lies on a triangle: barycentric coordinates of that triangle.
    on_tri = np.pi - h < 1e-7
    if on_tri.any():
        t = np.argmax(on_tri)
        sin_t = np.sin(theta[t])
        bw = sin_t * D[t, prv] * D[t, nxt]
        w = np.zeros(len(vertices))
        np.add.at(w, p[t], bw / bw.sum())
        return w

    sin_theta = np.sin(theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = 2.0 * np.sin(h)[:, None] * np.sin(h[:, None] - theta) / (sin_theta[:, nxt] * sin_theta[:, prv]) - 1.0
        sign = np.sign(np.linalg.det(U))
        s = sign[:, None] * np.sqrt(np.clip(1.0 - c**2, 0.0, None))
        valid = np.all(np.abs(s) > _EPS, axis=1) & np.all(sin_theta > _EPS, axis=1)
        wi = (theta - c[:, nxt] * theta[:, prv] - c[:, prv] * theta[:, nxt]) / (D * sin_theta[:, nxt] * s[:, prv])
    wi[~valid] = 0.0
    w = np.zeros(len(vertices))
    np.add.at(w, p.ravel(), wi.ravel())
    total = w.sum()
    if not np.isfinite(total) or abs(total) < _EPS:
        raise ValueError(f"mean value coordinates are degenerate at {x}")
    return w / total
