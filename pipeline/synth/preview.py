"""Preview images of a virtual subject: front, side and back of every scan, each layer in its colour.

Rendered by ray casting (open3d ``RaycastingScene``, no display needed) with a head light and a
little ambient, orthographic-looking (narrow field of view from far away).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
from PIL import Image, ImageDraw


def render_meshes(
    meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    view: str,
    width: int = 320,
    height: int = 440,
    centre: np.ndarray | None = None,
) -> np.ndarray:
    """Render meshes seen from ``view`` (front, side, back).

    Args:
        meshes: list of (vertices (V, 3), faces (F, 3), rgb (3,) in [0, 1]).
        view: ``front`` (from +Z), ``side`` (from +X, the subject's left), ``back`` (from -Z).
        centre: (3,) point looked at; default the middle of the meshes' bounds.
    Returns:
        (height, width, 3) uint8 image.
    """
    scene = o3d.t.geometry.RaycastingScene()
    colors = []
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for v, f, c in meshes:
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(np.asarray(v, dtype=np.float32))
        m.triangle.indices = o3d.core.Tensor(np.asarray(f, dtype=np.uint32))
        scene.add_triangles(m)
        colors.append(c)
        lo, hi = np.minimum(lo, v.min(0)), np.maximum(hi, v.max(0))
    centre = (lo + hi) / 2 if centre is None else centre
    direction = {"front": np.array([0, 0, 1.0]), "side": np.array([1.0, 0, 0]), "back": np.array([0, 0, -1.0])}[view]
    distance = 12.0
    # open3d's field of view is horizontal; fit both the height and the width (arms out).
    span_w = max(hi[0] - lo[0], hi[2] - lo[2]) * 1.08
    span_h = max(hi[1] - lo[1], 0.5) * 1.08
    extent_w = max(span_w, span_h * width / height)
    fov = np.degrees(2 * np.arctan(extent_w / 2 / distance))
    eye = centre + direction * distance
    rays = scene.create_rays_pinhole(
        fov_deg=float(fov), center=centre.tolist(), eye=eye.tolist(), up=[0, 1, 0], width_px=width, height_px=height
    )
    ans = scene.cast_rays(rays)
    hit = np.isfinite(ans["t_hit"].numpy())
    gid = ans["geometry_ids"].numpy()
    n = ans["primitive_normals"].numpy()
    d = rays.numpy()[..., 3:]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    shade = np.abs(np.einsum("hwc,hwc->hw", n, d))  # open cloth: both sides lit
    shade = 0.25 + 0.75 * shade
    palette = np.array(colors)
    img = np.full((height, width, 3), 0.97)
    idx = np.where(hit, gid, 0)
    img[hit] = palette[idx[hit]] * shade[hit, None]
    # open3d's first ray row looks down and its first column to the camera's right: turn by 180 deg.
    img = img[::-1, ::-1]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def render_preview(subject, path: str | Path) -> Path:
    """Write a PNG grid: one row per scan (naked, then each added garment), front / side / back."""
    rows = []
    lo = subject.scans[-1].body.min(0)
    hi = subject.scans[-1].body.max(0)
    centre = (lo + hi) / 2
    for s in subject.scans:
        meshes = [(s.body, subject.faces, subject.skin_color)] + [(g.vertices, g.faces, g.color) for g in s.garments]
        tiles = [render_meshes(meshes, v, centre=centre) for v in ("front", "side", "back")]
        row = np.concatenate(tiles, axis=1)
        rows.append((row, "naked" if s.layer == 0 else " + ".join(g.type.name for g in s.garments)))
    h, w = rows[0][0].shape[:2]
    canvas = Image.new("RGB", (w, (h + 18) * len(rows)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for i, (row, label) in enumerate(rows):
        canvas.paste(Image.fromarray(row), (0, i * (h + 18) + 18))
        draw.text((6, i * (h + 18) + 3), f"scan {i}: {label}   (front, side, back)", fill=(20, 20, 20))
    path = Path(path)
    canvas.save(path)
    return path
