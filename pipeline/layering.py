"""Layer clearance and push-out (Hu et al. 2017, Sec. 6.3, Eq. 7).

Each garment mesh is the OUTER surface of its cloth, faces oriented outwards.  An outer layer clears
an inner surface by its own thickness tau when, for each of its vertices v whose closest point p on
the inner surface lies inside that surface (not past its hem),

    d(v) = (v - p) . n(p) >= tau,

with n(p) the inner surface's outward normal at p.  Eq. 7 pushes every offending vertex out along
that normal:  v' = v + k d n  with d = tau - d(v) the shortfall and k >= 1 a safety factor
(``k`` here), repeated until no vertex is short (a vertex may be pushed into another surface).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d

# A closest point past the inner surface's hem (on its boundary) makes v - p oblique to n(p).  Below
# this |cos| the vertex is not over the surface and is not tested.
_OVER_SURFACE_COS = 0.95


@dataclasses.dataclass
class Clearance:
    """Per-vertex clearance of a point set over one surface.

    Attributes:
        distance: (N,) float64 signed distance d(v) along the surface normal, metres; NaN where the
            vertex is not over the surface (its closest point is on the surface's boundary).
        normal: (N, 3) float64 outward normal n(p) at the closest point.
    """

    distance: np.ndarray
    normal: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """(N,) bool: vertices that are over the surface."""
        return np.isfinite(self.distance)


class Surface:
    """A triangle mesh prepared for closest-point queries (open3d raycasting scene).

    Args:
        vertices: (V, 3) float vertices, metres.
        faces: (F, 3) int triangles, outward oriented.
        closed: True when the mesh is watertight; then every query point is "over" it.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, closed: bool = False):
        self.vertices = np.asarray(vertices, dtype=np.float32)
        self.faces = np.asarray(faces, dtype=np.uint32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or len(self.vertices) == 0:
            raise ValueError(f"vertices must be a non-empty (V, 3) array, got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"faces must be a non-empty (F, 3) array, got {self.faces.shape}")
        self.closed = closed
        self._scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self.vertices)
        mesh.triangle.indices = o3d.core.Tensor(self.faces)
        self._scene.add_triangles(mesh)

    def clearance(self, points: np.ndarray) -> Clearance:
        """Signed distance of ``points`` (N, 3) along the normal at their closest surface point."""
        pts = np.asarray(points, dtype=np.float32)
        ans = self._scene.compute_closest_points(o3d.core.Tensor(pts))
        p = ans["points"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        diff = pts.astype(np.float64) - p
        d = np.einsum("ij,ij->i", diff, n)
        if self.closed:
            # Watertight: the sign from the normal at the closest point is unreliable at edges and
            # vertices; use the inside test and the exact distance instead.
            inside = self._scene.compute_occupancy(o3d.core.Tensor(pts)).numpy() > 0.5
            dist = np.linalg.norm(diff, axis=1)
            d = np.where(inside, -dist, dist)
            return Clearance(d, n)
        length = np.linalg.norm(diff, axis=1)
        over = (length < 1e-6) | (np.abs(d) >= _OVER_SURFACE_COS * length)
        return Clearance(np.where(over, d, np.nan), n)


def push_out(
    vertices: np.ndarray,
    inner: list[Surface],
    thickness: float,
    k: float = 1.2,
    max_iterations: int = 20,
) -> tuple[np.ndarray, int]:
    """Eq. 7: push vertices out of every inner surface until each clears it by ``thickness``.

    Args:
        vertices: (N, 3) outer-layer vertices, metres.
        inner: surfaces the layer must stay outside (the body and every lower layer).
        thickness: tau, the outer layer's thickness, metres.
        k: safety factor on the shortfall (>= 1).
        max_iterations: passes over all inner surfaces.
    Returns:
        (N, 3) pushed vertices and the number of vertices that were moved.
    """
    if thickness < 0:
        raise ValueError(f"thickness must be >= 0, got {thickness}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    v = np.array(vertices, dtype=np.float64)
    moved = np.zeros(len(v), dtype=bool)
    for _ in range(max_iterations):
        any_short = False
        for surface in inner:
            c = surface.clearance(v)
            short = c.covered & (c.distance < thickness)
            if short.any():
                any_short = True
                moved |= short
                d = thickness - c.distance[short]  # shortfall
                v[short] += (k * d + 1e-4)[:, None] * c.normal[short]
        if not any_short:
            break
    return v, int(moved.sum())


def min_clearance(vertices: np.ndarray, inner: list[Surface]) -> float:
    """Smallest clearance of ``vertices`` over any inner surface (inf when none is covered), metres."""
    best = np.inf
    for surface in inner:
        c = surface.clearance(vertices)
        if c.covered.any():
            best = min(best, float(np.nanmin(c.distance)))
    return best
