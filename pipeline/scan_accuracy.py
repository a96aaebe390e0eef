"""Accuracy of a scan against ground truth (a virtual subject's exact meshes).

- accuracy: distance from each scan vertex to the true outer surface (the union of the body and
  every worn garment), millimetres: mean and 95th percentile;
- completeness: the share of the true *visible* surface within ``tolerance`` of the scan.  The
  visible surface is sampled by casting the camera's own rays at the true meshes from views all
  round the turntable: what no camera ray reaches (soles, the inside of a sleeve, a layer under
  another) is not asked for.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pipeline.formats.rotation import platter_rotation


def _scene(meshes: list[tuple[np.ndarray, np.ndarray]]) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for v, f in meshes:
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(np.asarray(v, dtype=np.float32))
        m.triangle.indices = o3d.core.Tensor(np.asarray(f, dtype=np.uint32))
        scene.add_triangles(m)
    return scene


def distance_to(points: np.ndarray, meshes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(N,) unsigned distance (metres) from each point to the nearest of ``meshes``."""
    pts = np.asarray(points, dtype=np.float32)
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN or inf")
    return _scene(meshes).compute_distance(o3d.core.Tensor(pts)).numpy().astype(np.float64)


def visible_samples(
    meshes: list[tuple[np.ndarray, np.ndarray]],
    K: np.ndarray,
    width: int,
    height: int,
    camera_to_turntable: np.ndarray,
    angles_deg: np.ndarray,
    stride: int = 4,
    crop_floor: float = 0.008,
) -> np.ndarray:
    """(M, 3) points of the true surface that camera rays reach, in the subject frame.

    Casts every ``stride``-th pixel's ray from the camera at each platter angle (the subject turned
    by the angle, so the camera turned by minus the angle in the subject frame).
    """
    scene = _scene(meshes)
    u, v = np.meshgrid(np.arange(0, width, stride), np.arange(0, height, stride))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], axis=-1).reshape(-1, 3)
    out = []
    for a in angles_deg:
        Ry = platter_rotation(-a)
        R = Ry @ camera_to_turntable[:3, :3]
        o = Ry @ camera_to_turntable[:3, 3]
        d = d_cam @ R.T
        rays = np.concatenate([np.broadcast_to(o, d.shape), d], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        p = o + d[hit] * t[hit, None]
        out.append(p[p[:, 1] > crop_floor])
    return np.concatenate(out)


def scan_accuracy(
    scan_vertices: np.ndarray,
    scan_faces: np.ndarray,
    truth: list[tuple[np.ndarray, np.ndarray]],
    visible: np.ndarray,
    tolerance: float = 0.005,
) -> dict:
    """Mean and 95th-percentile scan-to-truth distance (mm), and completeness of ``visible``."""
    d = distance_to(scan_vertices, truth)
    to_scan = distance_to(visible, [(scan_vertices, scan_faces)])
    return {
        "mean_error_mm": round(float(d.mean() * 1000), 3),
        "p95_error_mm": round(float(np.percentile(d, 95) * 1000), 3),
        "completeness": round(float((to_scan <= tolerance).mean()), 4),
        "visible_samples": int(len(visible)),
    }
