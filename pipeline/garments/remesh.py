"""The paint mesh for reviewer corrections: a quad remesh of the scan (Instant Meshes, as the paper
used for its painting interface), labels carried between it and the scan.

- :func:`paint_mesh`: Instant Meshes (``pyinstantmeshes``) remeshes the scan to a few thousand
  evenly sized, quad-dominant faces that a brush paints cleanly; it returns the quads split into
  triangle pairs, which :func:`quads_from_pairs` joins back.  Each paint vertex starts with the
  label of the nearest scan vertex (the automatic segmentation).
- :func:`labels_from_paint`: painted labels back on the scan: each scan vertex takes the label of
  the paint-mesh triangle closest to it, by the barycentric vote of its three corners (> 1/2 is
  garment).
- :func:`correction_outcome`: what the re-extraction kept of the painting, and why not the rest.

Re-extracting with the painted labels is :func:`pipeline.garments.extract.reextract`; the
corrected layer is a new version, the automatic one stays as it was.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os

import numpy as np
import open3d as o3d
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial


@dataclasses.dataclass
class PaintMesh:
    """What the painting tool edits.

    Attributes:
        vertices: (Q, 3) float64, the scan's frame.  faces: (T, 3) int32 triangles.
        quads: (P, 4) int32 the quad faces (pairs of triangles), for a tool that paints quads.
        labels: (Q,) int8, 1 = garment, 0 = not (from the automatic segmentation).
    """

    vertices: np.ndarray
    faces: np.ndarray
    quads: np.ndarray
    labels: np.ndarray

    def save(self, path) -> None:
        np.savez_compressed(path, vertices=self.vertices, faces=self.faces, quads=self.quads, labels=self.labels)

    @classmethod
    def load(cls, path) -> PaintMesh:
        with np.load(path) as z:
            return cls(z["vertices"], z["faces"], z["quads"], z["labels"])


@contextlib.contextmanager
def _quiet_stdout():
    """Instant Meshes prints its whole log to the process's stdout (C level): send it to /dev/null."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def quads_from_pairs(faces: np.ndarray) -> np.ndarray:
    """(P, 4) quads from consecutive triangle pairs (a, b, c), (d, a, c) that share an edge.

    Instant Meshes writes each quad as two consecutive triangles; a triangle without a partner stays out.
    It also writes the odd degenerate triangle (a corner twice, e.g. (0, 1, 1), half of a collapsed
    quad): that pair stays out too.
    """
    out = []
    i = 0
    while i < len(faces) - 1:
        t, u = [int(x) for x in faces[i]], [int(x) for x in faces[i + 1]]
        if len(set(t)) < 3:
            i += 1
            continue
        shared = set(t) & set(u)
        if len(shared) == 2 and len(set(u)) < 3:
            i += 2  # t's partner is the degenerate one: the quad collapsed
        elif len(shared) == 2:
            lone_t = next(x for x in t if x not in shared)
            lone_u = next(x for x in u if x not in shared)
            k = t.index(lone_t)
            out.append((lone_t, t[(k + 1) % 3], lone_u, t[(k + 2) % 3]))
            i += 2
        else:
            i += 1
    return np.array(out, dtype=np.int32).reshape(-1, 4)


def paint_mesh(
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    labels: np.ndarray,
    target_vertices: int = 8000,
    seed_deterministic: bool = True,
) -> PaintMesh:
    """Quad remesh of the scan with the segmentation's labels.

    Args:
        scan_vertices: (N, 3).  scan_faces: (F, 3).  labels: (N,) bool per scan vertex.
        target_vertices: about this many paint vertices.
    Raises:
        ValueError: the remesher gave back nothing (a scan too small or broken).
    """
    import pyinstantmeshes

    V = np.ascontiguousarray(scan_vertices, dtype=np.float32)
    F = np.ascontiguousarray(scan_faces, dtype=np.int32)
    with _quiet_stdout():
        pv, pf = pyinstantmeshes.remesh(
            V, F, target_vertex_count=int(target_vertices), deterministic=seed_deterministic
        )
    pv, pf = np.asarray(pv, dtype=np.float64), np.asarray(pf, dtype=np.int32)
    if len(pv) == 0 or len(pf) == 0:
        raise ValueError("the quad remesher returned an empty mesh")
    _, nearest = scipy.spatial.cKDTree(np.asarray(scan_vertices)).query(pv, workers=2)
    return PaintMesh(pv, pf, quads_from_pairs(pf), np.asarray(labels, dtype=np.int8)[nearest])


def labels_from_paint(paint: PaintMesh, painted: np.ndarray, scan_vertices: np.ndarray) -> np.ndarray:
    """(N,) bool scan labels from labels painted on the paint mesh (see the module docstring).

    Args:
        paint: the paint mesh.  painted: (Q,) 0/1 per paint vertex.  scan_vertices: (N, 3).
    Raises:
        ValueError: ``painted`` does not have one label per paint vertex.
    """
    painted = np.asarray(painted)
    if painted.shape != (len(paint.vertices),):
        raise ValueError(
            f"painted labels must be one per paint-mesh vertex, ({len(paint.vertices)},); got {painted.shape}"
        )
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(paint.vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(paint.faces.astype(np.uint32))
    scene.add_triangles(mesh)
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(scan_vertices, dtype=np.float32)))
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.c_[1.0 - uv.sum(1), uv]  # open3d's uv weigh the 2nd and 3rd corners
    vote = np.einsum("nc,nc->n", bary, (painted[paint.faces[tri]] > 0).astype(np.float64))
    return vote > 0.5


def _vertex_components(n: int, faces: np.ndarray, mask: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the vertices in ``mask`` over the faces' edges: (count, (n,) label, -1 outside)."""
    F = np.asarray(faces, dtype=np.int64)
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    E = E[mask[E[:, 0]] & mask[E[:, 1]]]
    g = scipy.sparse.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    k, comp = scipy.sparse.csgraph.connected_components(g, directed=False)
    comp = np.where(mask, comp, -1)
    used = np.unique(comp[mask])
    relabel = np.full(k, -1)
    relabel[used] = np.arange(len(used))
    return len(used), np.where(mask, relabel[np.maximum(comp, 0)], -1)


def correction_outcome(
    faces: np.ndarray, base: np.ndarray, painted: np.ndarray, result: np.ndarray, min_piece_m2: float
) -> dict:
    """What a re-extraction kept of a reviewer's painting, and why it changed the rest, on the paint mesh.

    The re-extraction (:func:`pipeline.garments.segment.cut_garment`) keeps the painting but drops
    a separate painted piece smaller than ``min_piece_m2``, fills a hole painted inside the garment
    smaller than that, and smooths the hem to within about one quad of the painted edge.

    Args:
        faces: (T, 3) paint-mesh triangles.  base: (Q,) 0/1 labels painted on.  painted: (Q,) 0/1
        the reviewer's labels.  result: (Q,) 0/1 labels of the re-extracted version.
    Returns:
        ``added``/``removed`` (paint vertices the reviewer changed), ``added_kept``/``removed_kept``,
        ``changed_unpainted`` (vertices the reviewer left that changed at the hem) and ``reverted``:
        one entry per painted region not fully kept, {kind, vertices, kept, reason}.
    """
    base, painted, result = (np.asarray(x).astype(bool) for x in (base, painted, result))
    if not (base.shape == painted.shape == result.shape):
        raise ValueError(
            f"base, painted and result must be one label per paint vertex; got {base.shape}, {painted.shape}, {result.shape}"
        )
    n = len(base)
    cm2 = f"{min_piece_m2 * 1e4:.0f} cm²"
    out: dict = {
        "added": 0,
        "added_kept": 0,
        "removed": 0,
        "removed_kept": 0,
        "reverted": [],
        "min_piece_cm2": round(min_piece_m2 * 1e4, 1),
    }
    for kind, change, want in (("addition", painted & ~base, True), ("removal", ~painted & base, False)):
        kept = change & (result == want)
        out["added" if want else "removed"] = int(change.sum())
        out["added_kept" if want else "removed_kept"] = int(kept.sum())
        # The piece of the painted labels (garment for an addition, not garment for a removal) each change is in:
        # apart from the largest such piece, it is a separate piece (an addition) or a hole (a removal).
        k, piece = _vertex_components(n, faces, painted == want)
        main = int(np.argmax(np.bincount(piece[piece >= 0], minlength=max(k, 1)))) if k else -1
        r, region = _vertex_components(n, faces, change)
        for i in range(r):
            m = region == i
            if kept[m].all():
                continue
            apart = bool(np.any(piece[m] != main))
            if want:
                reason = (
                    f"a piece painted apart from the garment and smaller than {cm2} is taken for a slip of the brush: paint it larger or join it to the garment"
                    if apart and not kept[m].any()
                    else "the hem is smoothed: the cut follows the painted edge to within about one quad"
                )
            else:
                reason = (
                    f"a hole painted inside the garment and smaller than {cm2} is filled: paint a larger area, or out to the garment's edge"
                    if apart and not kept[m].any()
                    else "the hem is smoothed: the cut follows the painted edge to within about one quad"
                )
            out["reverted"].append(
                {"kind": kind, "vertices": int(m.sum()), "kept": int(kept[m].sum()), "reason": reason}
            )
    out["changed_unpainted"] = int(((painted == base) & (result != painted)).sum())
    return out
