"""Layer clearance and push-out (Hu et al. 2017, Sec. 6.3, Eq. 7).

Each garment mesh is the OUTER surface of its cloth, faces oriented outwards.  An outer layer clears
an inner surface by its own thickness tau when, for each of its vertices v whose closest point p on
the inner surface lies inside that surface (not on its hem),

    d(v) = sign((v - p) . n(p)) |v - p| >= tau,

the signed distance to the surface, with n(p) its outward normal at p.  Eq. 7 pushes every
offending vertex out:  v' = v + k d n  with d = tau - d(v) the shortfall, k >= 1 a safety factor
(``k`` here) and n the unit gradient of the signed distance, sign(d(v)) (v - p) / |v - p|: the face
normal over a face's interior, and the bisector in a crease such as an armpit, where pushing along
either face's normal would push the vertex into the other face.  Repeated over all inner surfaces
until no vertex is short, since a push out of one surface may push a vertex into another.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import scipy.spatial

# A closest point within this distance of the inner surface's boundary is on its hem: the vertex is
# past the hem, not over the surface, and is not tested.  Metres.
_HEM_TOLERANCE = 0.0015
_MAX_STEP = 0.02  # metres per push-out pass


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


@dataclasses.dataclass
class Closest:
    """Closest points on a surface (:meth:`Surface.closest`).

    Attributes:
        points: (N, 3) float32 the query points.  foot: (N, 3) their closest points.
        face: (N,) the triangle each lies on.  bary: (N, 3) its barycentric weights there
            (corners 0, 1, 2).  face_normal: (N, 3) that triangle's unit normal.
    """

    points: np.ndarray
    foot: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    face_normal: np.ndarray


@dataclasses.dataclass(frozen=True)
class PseudoNormals:
    """A mesh's angle-weighted pseudonormals (:func:`pseudo_normals`).

    Attributes:
        vertex: (V, 3) unit angle-weighted vertex normals.
        edge: (F, 3, 3) per face edge (slot j runs from corner j to corner j + 1) the sum of the
            unit normals of the faces on that edge.
        vertex_folded, edge_folded, face_folded: (V,), (F, 3), (F,) bool: a face at that vertex or
            on that edge faces against their sum; the face faces against those across its edges.
    """

    vertex: np.ndarray
    edge: np.ndarray
    vertex_folded: np.ndarray
    edge_folded: np.ndarray
    face_folded: np.ndarray


def pseudo_normals(vertices: np.ndarray, faces: np.ndarray) -> PseudoNormals:
    """The angle-weighted pseudonormals of a triangle mesh and where it folds over itself."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    t = V[F]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    vn = np.zeros_like(V)
    for j in range(3):
        a = t[:, (j + 1) % 3] - t[:, j]
        b = t[:, (j + 2) % 3] - t[:, j]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-20)
        np.add.at(vn, F[:, j], np.arccos(np.clip(cos, -1.0, 1.0))[:, None] * n)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)
    e = np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1).reshape(-1, 2)
    lo, hi = e.min(1), e.max(1)
    _, inv = np.unique(lo * (int(F.max(initial=0)) + 1) + hi, return_inverse=True)
    inv = inv.ravel()
    n_rep = np.repeat(n, 3, axis=0)
    en = np.zeros((inv.max() + 1, 3))
    np.add.at(en, inv, n_rep)
    edge_min = np.full(inv.max() + 1, np.inf)
    np.minimum.at(
        edge_min, inv, np.einsum("ij,ij->i", n_rep, en[inv]) / np.maximum(np.linalg.norm(en[inv], axis=1), 1e-20)
    )
    vertex_min = np.full(len(V), np.inf)
    np.minimum.at(vertex_min, F.ravel(), np.einsum("ij,ij->i", n_rep, vn[F.ravel()]))
    per_face = en[inv].reshape(len(F), 3, 3)
    neighbours = per_face.sum(1) - 3.0 * n  # the normals of the faces across its three edges
    return PseudoNormals(
        vn, per_face, vertex_min < 0, (edge_min[inv] < 0).reshape(len(F), 3), np.einsum("ij,ij->i", n, neighbours) < 0
    )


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
        self._hem = None if closed else _boundary_samples(self.vertices, self.faces, _HEM_TOLERANCE / 2)
        self._pseudo: PseudoNormals | None = None

    def closest(self, points: np.ndarray) -> "Closest":
        """The closest point on the surface to each of ``points`` (N, 3): one query, which
        :meth:`clearance` and :meth:`side` can share."""
        pts = np.asarray(points, dtype=np.float32)
        ans = self._scene.compute_closest_points(o3d.core.Tensor(pts))
        uv = ans["primitive_uvs"].numpy().astype(np.float64)
        return Closest(points=pts, foot=ans["points"].numpy().astype(np.float64), face=ans["primitive_ids"].numpy().astype(np.int64),
                       bary=np.c_[1.0 - uv.sum(1), uv], face_normal=ans["primitive_normals"].numpy().astype(np.float64))  # fmt: skip

    @property
    def pseudo_normals(self) -> "PseudoNormals":
        """The mesh's pseudonormals (computed once, on first use)."""
        if self._pseudo is None:
            self._pseudo = pseudo_normals(self.vertices, self.faces)
        return self._pseudo

    def side(self, closest: "Closest", eps: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
        """Which side of the surface each queried point is on, by the angle-weighted pseudonormal
        at its closest point (Baerentzen and Aanaes 2005): the face's normal inside a face, the
        sum of the two faces' normals on an edge, the angle-weighted normal at a vertex.  The
        closest face's normal alone is wrong near a sharp fold: a point in front of a ridge whose
        faces bend by more than 90 degrees has its closest point on the ridge and can lie behind
        the plane of one of its faces.

        Args:
            closest: :meth:`closest` of the points.
            eps: a barycentric weight below this puts the closest point on an edge or a vertex.
        Returns:
            side (N,) +1 in front, -1 behind; folded (N,) bool: the faces where the closest point
            lies face opposite ways (the surface folds over itself there, and no normal tells).
        """
        pn = self.pseudo_normals
        fid, zero = closest.face, closest.bary < eps
        n_zero = zero.sum(1)
        normal = closest.face_normal.copy()
        folded = pn.face_folded[fid].copy()
        at_vertex = np.flatnonzero(n_zero >= 2)
        if len(at_vertex):
            corner = self.faces[fid[at_vertex], np.argmax(closest.bary[at_vertex], axis=1)].astype(np.int64)
            normal[at_vertex] = pn.vertex[corner]
            folded[at_vertex] |= pn.vertex_folded[corner]
        on_edge = np.flatnonzero(n_zero == 1)
        if len(on_edge):
            # the edge opposite the zero weight: corners (k+1, k+2) of the face, edge slot (k+1) % 3
            slot = (np.argmax(zero[on_edge], axis=1) + 1) % 3
            normal[on_edge] = pn.edge[fid[on_edge], slot]
            folded[on_edge] |= pn.edge_folded[fid[on_edge], slot]
        diff = closest.points.astype(np.float64) - closest.foot
        return np.where(np.einsum("ij,ij->i", diff, normal) >= 0, 1.0, -1.0), folded

    def clearance(self, points: np.ndarray, closest: "Closest | None" = None) -> Clearance:
        """Signed distance of ``points`` (N, 3) to the surface and its unit gradient (``closest``:
        their :meth:`closest`, when it was queried already)."""
        q = self.closest(points) if closest is None else closest
        pts = q.points
        p = q.foot
        n = q.face_normal.copy()
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        diff = pts.astype(np.float64) - p
        length = np.linalg.norm(diff, axis=1)
        if self.closed:
            # Watertight: the sign from the normal at the closest point is unreliable at edges and
            # vertices; the inside test is exact.
            outside = self._scene.compute_occupancy(o3d.core.Tensor(pts)).numpy() < 0.5
        else:
            outside = np.einsum("ij,ij->i", diff, n) >= 0
        sign = np.where(outside, 1.0, -1.0)
        d = sign * length
        far = length > 1e-7
        grad = n.copy()
        grad[far] = sign[far, None] * diff[far] / length[far, None]
        if self._hem is not None:
            on_hem = self._hem.query(p, distance_upper_bound=_HEM_TOLERANCE)[0] < _HEM_TOLERANCE
            d = np.where(on_hem, np.nan, d)
        return Clearance(d, grad)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(B, 2) the edges used by one triangle only, in the direction their triangle runs them
    (so a boundary loop can be followed edge to edge)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    if len(directed) == 0:
        return directed.reshape(0, 2)
    # One int64 key per undirected edge: np.unique on these is many times faster than
    # np.unique(axis=0) on the sorted pairs (seconds on a 120k-triangle scan).
    lo, hi = np.minimum(directed[:, 0], directed[:, 1]), np.maximum(directed[:, 0], directed[:, 1])
    _, inv, count = np.unique(lo * (int(hi.max()) + 1) + hi, return_inverse=True, return_counts=True)
    return directed[count[inv.ravel()] == 1]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops (each (L,) int, L >= 3) of a mesh's boundary edges: hems and holes."""
    nxt = {int(a): int(b) for a, b in boundary_edges(np.asarray(faces))}
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if len(loop) >= 3:
            loops.append(np.array(loop))
    return loops


def _boundary_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> scipy.spatial.cKDTree | None:
    """KD-tree of points every ``spacing`` metres along the mesh's boundary edges (None if closed)."""
    b = boundary_edges(faces)
    if len(b) == 0:
        return None
    a, c = vertices[b[:, 0]].astype(np.float64), vertices[b[:, 1]].astype(np.float64)
    n = np.maximum(1, np.ceil(np.linalg.norm(c - a, axis=1) / spacing).astype(int))
    t = np.concatenate([np.arange(k + 1) / k for k in n])
    idx = np.repeat(np.arange(len(b)), n + 1)
    return scipy.spatial.cKDTree(a[idx] + t[:, None] * (c[idx] - a[idx]))


def push_out(
    vertices: np.ndarray,
    inner: list[Surface],
    thickness: float,
    k: float = 1.2,
    max_iterations: int = 50,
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
    # Only a vertex that moved in the last pass can be short now (the surfaces do not move): each
    # pass queries those alone, the first pass all.
    check = np.arange(len(v))
    for it in range(max_iterations):
        if len(check) == 0:
            break
        # First passes push out of one surface at a time.  Later passes let all surfaces see the
        # same v and add their pushes: between two walls (a cleft, an armpit) one-at-a-time
        # bounces a vertex from wall to wall, while the sum cancels across the gap and moves it out.
        moved_now = np.zeros(len(v), dtype=bool)
        if it < max_iterations // 2:
            for surface in inner:
                c = surface.clearance(v[check])
                short = c.covered & (c.distance < thickness)
                if short.any():
                    ids = check[short]
                    moved_now[ids] = True
                    step = np.minimum(k * (thickness - c.distance[short]) + 1e-4, _MAX_STEP)
                    v[ids] += step[:, None] * c.normal[short]
        else:
            push = np.zeros((len(check), 3))
            for surface in inner:
                c = surface.clearance(v[check])
                short = c.covered & (c.distance < thickness)
                if short.any():
                    d = thickness - c.distance[short]  # shortfall
                    push[short] += (k * d + 1e-4)[:, None] * c.normal[short]
            length = np.linalg.norm(push, axis=1)
            active = length > 0
            # Bounded per pass: a vertex deep on the wrong side of a fold moves gradually.
            v[check[active]] += push[active] * (np.minimum(length[active], _MAX_STEP) / length[active])[:, None]
            moved_now[check[active]] = True
        moved |= moved_now
        check = np.flatnonzero(moved_now)
    return v, int(moved.sum())


def min_clearance(vertices: np.ndarray, inner: list[Surface]) -> float:
    """Smallest clearance of ``vertices`` over any inner surface (inf when none is covered), metres."""
    best = np.inf
    for surface in inner:
        c = surface.clearance(vertices)
        if c.covered.any():
            best = min(best, float(np.nanmin(c.distance)))
    return best
