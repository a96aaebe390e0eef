"""Fusion: one rotation of RGBD frames becomes a Scan, a clean triangle mesh of the subject in the
turntable frame (the paper fuses with KinectFusion, then decimates, denoises and smooths).

Poses.  The subject turns with the platter, the camera stands still.  With T_tc the camera pose in
the turntable frame (from the axis calibration) and R_y(theta) the platter's rotation by theta
about its axis (+Y), a subject point p appears in the camera at

    p_cam = E(theta) p,      E(theta) = T_tc^-1 R_y(theta)          (subject -> camera, "extrinsic")

theta starts as the motor angle and is refined by ICP constrained to that rotation: one degree of
freedom, delta, in point-to-plane form against the model ray-cast from the TSDF at the predicted
pose (projective association, KinectFusion's frame-to-model tracking):

    min_delta  sum_i ((R_y(-delta) p_i - q_i) . n_i)^2 + lambda delta^2
    r_i = (p_i - q_i) . n_i,   J_i = -(y x p_i) . n_i,   delta = -sum(J_i r_i) / (sum(J_i^2) + lambda)

with p_i the frame's points in the subject frame, q_i, n_i the model's vertex and normal at the same
pixel, and lambda the motor prior.  Free 6-DoF ICP slides on a turning body; the motor angle
as a prior and the single degree of freedom keep it on the axis.

Loop closure: when the platter has come round, the last frames are registered against a model of
the first frames alone (a second, coarse TSDF of the first ``anchor_deg`` degrees); their angle
correction is the drift, which is spread linearly over the rotation and, when larger than
``redo_drift_deg``, the volume is integrated again with the corrected angles.

Integration: TSDF fusion into Open3D's ``VoxelBlockGrid`` (the legacy scalable volume integrates
nothing in open3d 0.20), depth and colour, only of the subject: each depth pixel whose point falls
outside a cylinder above the platter (the platter itself, the floor, the walls) is dropped first.

Mesh: marching cubes, decimation to a target size, the large connected pieces (a dressed subject
has several: the head and the legs below a coat are not joined to the coat), holes filled, Taubin
smoothing, consistent outward normals.

Units: metres and degrees; depth images uint16 millimetres.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import scipy.spatial
import open3d as o3d
import open3d.core as o3c

from pipeline.folders import atomic_write, write_json_atomic
from pipeline.formats.rotation import platter_rotation
from pipeline.progress import Progress, part, silent

log = logging.getLogger(__name__)

# open3d's VoxelBlockGrid logs every buffer reallocation at INFO/WARNING level.
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


@dataclasses.dataclass(frozen=True)
class FusionSettings:
    """Fusion parameters (chosen for 1-2 mm accuracy at 1.5-2 m and real-time speed on 2 cores).

    Attributes:
        voxel_size: TSDF voxel edge, metres.
        trunc_voxels: truncation distance in voxels (the TSDF band is +-trunc_voxels * voxel_size).
        block_resolution, block_count: VoxelBlockGrid block size (voxels per edge) and capacity.
        depth_max: depth beyond this is ignored, metres.
        crop_radius: radius of the capture cylinder about the axis, metres.
        crop_floor: points lower than this above the platter top are dropped (the platter), metres.
        crop_top: points higher than this are dropped, metres.
        frame_step: integrate every n-th frame.
        icp_every: refine the angle on every n-th integrated frame (the others keep the latest
            correction); 0 = trust the motor angles.
        icp_scale: ICP works on every n-th pixel in each direction.
        icp_min_facing: ICP uses model points whose normal faces the camera at least this much (cos).
        icp_points: points per ICP frame.  icp_max_distance: correspondence gate, metres.
        icp_iterations: Gauss-Newton steps.  icp_prior_deg: standard deviation of the motor angle's
            error, degrees.  icp_precision_deg: how far one registration is trusted, degrees; the
            refined angle weighs the two (lambda above).
        anchor_deg: the first this-many degrees also build the loop-closure model.
        redo_drift_deg: re-integrate with the corrected angles when the drift is larger.
        weight_threshold: minimum TSDF weight for a surface to be extracted.
        target_vertices: decimate the mesh to about this many vertices (0 = keep).
        taubin_iterations: smoothing passes.
        hole_size: largest hole to close (VTK's measure: the radius of its bounding sphere), metres.
        min_piece: connected pieces with fewer than this share of the triangles are dropped.
    """

    voxel_size: float = 0.004
    trunc_voxels: float = 4.0
    block_resolution: int = 8
    block_count: int = 30000
    depth_max: float = 2.6
    crop_radius: float = 0.75
    crop_floor: float = 0.008
    crop_top: float = 2.3
    frame_step: int = 2
    icp_every: int = 0
    icp_scale: int = 2
    icp_min_facing: float = 0.7
    icp_points: int = 4000
    icp_max_distance: float = 0.02
    icp_iterations: int = 4
    icp_prior_deg: float = 0.1
    icp_precision_deg: float = 0.1
    anchor_deg: float = 40.0
    redo_drift_deg: float = 0.5
    weight_threshold: float = 2.0
    target_vertices: int = 60000
    taubin_iterations: int = 10
    hole_size: float = 0.08
    min_piece: float = 0.01


@dataclasses.dataclass
class Scan:
    """A fused scan in the turntable frame.

    Attributes:
        vertices: (V, 3) float64 metres.  faces: (F, 3) int32, outward.  normals: (V, 3).
        colors: (V, 3) uint8 RGB.
        meta: voxel size, frames used, angle corrections, ICP residuals, drift, timings, warnings.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    meta: dict


class Fusion:
    """Streaming fusion of one rotation: :meth:`add` frames as they arrive, then :meth:`finish`.

    Args:
        K: (3, 3) intrinsics of the depth (and aligned colour) images.
        width, height: image size, pixels.
        camera_to_turntable: (4, 4) camera pose T_tc in the turntable frame.
        settings: :class:`FusionSettings`.
    """

    def __init__(
        self,
        K: np.ndarray,
        width: int,
        height: int,
        camera_to_turntable: np.ndarray,
        settings: FusionSettings = FusionSettings(),
    ):
        self.s = settings
        self.K = np.asarray(K, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.T_tc = np.asarray(camera_to_turntable, dtype=np.float64)
        self.T_ct = np.linalg.inv(self.T_tc)
        self._K_t = o3c.Tensor(self.K, o3c.float64)
        self._vbg = self._grid(settings.voxel_size)
        self._anchor = self._grid(settings.voxel_size * 2)
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        self._rays = np.stack(
            [(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones(u.shape)], axis=-1
        )
        self._rays_flat = self._rays.reshape(-1, 3).astype(np.float32)  # (H W, 3) z = 1 ray per pixel
        self._frames: list[dict] = []  # kept for loop closure and re-integration
        self._n_seen = 0
        self._n_integrated = 0
        self._corrections: list[tuple[float, float]] = []  # (motor angle, ICP delta), degrees
        self._outside = 0.0
        self._t_integrate = 0.0
        self._rng = np.random.default_rng(0)

    def _grid(self, voxel: float):
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=voxel,
            block_resolution=self.s.block_resolution,
            block_count=self.s.block_count,
            device=o3c.Device("CPU:0"),
        )

    # ---- per frame --------------------------------------------------------------------------
    def extrinsic(self, angle_deg: float) -> np.ndarray:
        """E(theta) = T_tc^-1 R_y(theta): subject (turntable at angle 0) to camera."""
        R = np.eye(4)
        R[:3, :3] = platter_rotation(angle_deg)
        return self.T_ct @ R

    def _crop(self, depth_mm: np.ndarray, angle_deg: float) -> np.ndarray:
        """(H, W) uint16 depth with everything outside the capture cylinder removed.

        Only the pixels with a depth in range are taken to the subject frame, in float32 (a
        millimetre depth needs no more): the full-image float64 version took 26 ms a frame here,
        more than the integration itself.
        """
        idx = np.flatnonzero((depth_mm > 0) & (depth_mm < self.s.depth_max * 1000.0))
        z = depth_mm.ravel()[idx].astype(np.float32) * np.float32(0.001)
        E_inv = np.linalg.inv(self.extrinsic(angle_deg)).astype(np.float32)
        # p_subject = R^-1 (z ray) + t^-1; only its x, z (radius about the axis) and y are needed.
        ps = (self._rays_flat[idx] * z[:, None]) @ E_inv[:3, :3].T + E_inv[:3, 3]
        r = np.hypot(ps[:, 0], ps[:, 2])
        inside = (r < self.s.crop_radius) & (ps[:, 1] > self.s.crop_floor) & (ps[:, 1] < self.s.crop_top)
        kept = idx[inside]
        # A subject partly outside the crop leaves a dense cut just inside the cylinder wall (flying
        # pixels, sparse, do not): the share of kept points in the last 3 cm is reported.
        rim = kept[r[inside] > self.s.crop_radius - 0.03]
        if len(rim):
            surface = ~depth_edges(depth_mm, 10, at=rim)  # surface pixels only (mm), not flying ones
            self._outside = max(self._outside, float(surface.sum()) / float(len(kept)))
        out = np.zeros(depth_mm.size, np.uint16)
        out[kept] = depth_mm.ravel()[kept]
        return out.reshape(depth_mm.shape)

    def _integrate(self, vbg, depth_mm: np.ndarray, color: np.ndarray | None, angle_deg: float) -> None:
        E = o3c.Tensor(self.extrinsic(angle_deg), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_mm)))
        rgb = color if color is not None else np.full((self.height, self.width, 3), 128, np.uint8)
        col = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb)))
        blocks = vbg.compute_unique_block_coordinates(
            depth, self._K_t, E, 1000.0, self.s.depth_max, self.s.trunc_voxels
        )
        vbg.integrate(blocks, depth, col, self._K_t, self._K_t, E, 1000.0, self.s.depth_max, self.s.trunc_voxels)

    def _model(
        self, vbg, angle_deg: float, depth_mm: np.ndarray, scale: int = 2
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Vertex and normal maps (subject frame; zero where nothing was hit) ray-cast from the TSDF
        at ``angle_deg``, at 1/``scale`` resolution."""
        if vbg.hashmap().size() == 0:
            return None
        # Cast only through the blocks this frame's depth touches (the whole hash map's key buffer
        # holds unused slots too, and casting through those hangs open3d 0.20).
        E = o3c.Tensor(self.extrinsic(angle_deg), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_mm)))
        blocks = vbg.compute_unique_block_coordinates(
            depth, self._K_t, E, 1000.0, self.s.depth_max, self.s.trunc_voxels
        )
        K = self.K.copy()
        K[:2] /= scale
        w, h = self.width // scale, self.height // scale
        r = vbg.ray_cast(
            block_coords=blocks,
            intrinsic=o3c.Tensor(K, o3c.float64),
            extrinsic=E,
            width=w, height=h, render_attributes=["vertex", "normal"],
            depth_scale=1000.0, depth_min=0.2, depth_max=self.s.depth_max, weight_threshold=1.0,
        )  # fmt: skip
        # Open3D ray-casts into the camera frame: take vertices and normals to the subject frame.
        E_inv = np.linalg.inv(self.extrinsic(angle_deg))
        V = r["vertex"].numpy().astype(np.float64)
        N = r["normal"].numpy().astype(np.float64)
        hit = np.abs(V).sum(-1) > 0
        V = np.where(hit[..., None], V @ E_inv[:3, :3].T + E_inv[:3, 3], 0.0)
        N = N @ E_inv[:3, :3].T
        return V, N

    def _register(
        self, vbg, depth_mm: np.ndarray, angle_deg: float, prior_deg: float = 0.0, scale: int = 2
    ) -> tuple[float, float, int]:
        """1-DoF point-to-plane ICP about the axis (module doc), from ``angle_deg``.

        ``prior_deg`` is how far ``angle_deg`` already is from the motor angle: the prior pulls the
        total correction (prior + delta) towards zero, so small biases cannot accumulate.
        Returns (delta deg, RMS m, pairs).
        """
        model = self._model(vbg, angle_deg, depth_mm, scale)
        if model is None:
            return 0.0, float("nan"), 0
        V, N = model
        full = depth_mm.astype(np.float64) / 1000.0
        # Silhouette pixels (flying pixels, mixed depths) bias the fit.
        d = np.where(depth_edges(full), 0.0, full)[::scale, ::scale][: V.shape[0], : V.shape[1]]
        rays = self._rays[::scale, ::scale][: V.shape[0], : V.shape[1]]
        valid = (d > 0) & np.isfinite(V).all(-1) & (np.abs(V).sum(-1) > 0) & (np.linalg.norm(N, axis=-1) > 0.5)
        # Only surfaces facing the camera: the model's oblique parts (a turning subject's leading
        # edge, seen by few frames and all from one side) are biased along the turn.
        E_inv = np.linalg.inv(self.extrinsic(angle_deg))
        ray_s = rays @ E_inv[:3, :3].T
        ray_s /= np.linalg.norm(ray_s, axis=-1, keepdims=True)
        valid &= np.abs(np.einsum("hwc,hwc->hw", N, ray_s)) > self.s.icp_min_facing
        idx = np.flatnonzero(valid)
        if len(idx) < 100:
            return 0.0, float("nan"), 0
        if len(idx) > self.s.icp_points:
            idx = self._rng.choice(idx, self.s.icp_points, replace=False)
        pc = (rays.reshape(-1, 3)[idx]) * d.reshape(-1)[idx, None]
        q = V.reshape(-1, 3)[idx].astype(np.float64)
        n = N.reshape(-1, 3)[idx].astype(np.float64)
        y = np.array([0.0, 1.0, 0.0])
        delta = 0.0
        rms, pairs = float("nan"), 0
        for _ in range(self.s.icp_iterations):
            E_inv = np.linalg.inv(self.extrinsic(angle_deg + delta))
            p = pc @ E_inv[:3, :3].T + E_inv[:3, 3]
            r = np.einsum("ij,ij->i", p - q, n)
            ok = np.abs(r) < self.s.icp_max_distance
            if ok.sum() < 50:
                break
            # p(theta + delta') = R_y(-delta') p(theta + delta): dp/d(delta') = -(y x p)
            J = -np.einsum("ij,ij->i", np.cross(y, p[ok]), n[ok])
            # Prior: the motor angle is good to icp_prior_deg.  The registration's errors are not
            # independent per point (a biased model biases them all), so its precision is taken
            # as icp_precision_deg, not rms / sqrt(sum J^2):  lambda = sum(J^2) (s_icp / s_motor)^2.
            lam = float(np.sum(J**2)) * (self.s.icp_precision_deg / self.s.icp_prior_deg) ** 2
            step = -(np.sum(J * r[ok]) + lam * np.radians(prior_deg + delta)) / (np.sum(J**2) + lam)
            delta += np.degrees(step)
            rms, pairs = float(np.sqrt(np.mean(r[ok] ** 2))), int(ok.sum())
            if abs(np.degrees(step)) < 1e-3:
                break
        return float(delta), rms, pairs

    def wants_next(self) -> bool:
        """Whether the next frame given to :meth:`add` will be integrated (``frame_step``)."""
        return self._n_seen % self.s.frame_step == 0

    def add(self, depth_mm: np.ndarray | None, color: np.ndarray | None, angle_deg: float) -> dict:
        """Integrate one frame (or skip it, by ``frame_step``).

        Args:
            depth_mm: (H, W) uint16 millimetres; may be None for a frame that ``frame_step`` skips
                (:meth:`wants_next` False), so a caller reading frames from files need not read it.
            color: (H, W, 3) uint8 RGB or None.
            angle_deg: the motor's platter angle since the start, degrees.
        Returns:
            {"integrated", "angle_deg" (refined), "icp_rms_m", "icp_pairs"}.
        """
        n = self._n_seen
        if n % self.s.frame_step:
            self._n_seen += 1
            return {"integrated": False, "angle_deg": angle_deg}
        if depth_mm is None or depth_mm.shape != (self.height, self.width) or depth_mm.dtype != np.uint16:
            got = "none" if depth_mm is None else f"{depth_mm.shape} {depth_mm.dtype}"
            raise ValueError(f"depth must be ({self.height}, {self.width}) uint16 mm, got {got}")
        if color is not None and color.shape != (self.height, self.width, 3):
            raise ValueError(f"colour must be ({self.height}, {self.width}, 3), got {color.shape}")
        self._n_seen += 1
        t0 = time.perf_counter()
        cropped = self._crop(depth_mm, angle_deg)
        # Tracking: refine on some frames, carry the latest correction to the others.
        correction = self._corrections[-1][1] if self._corrections else 0.0
        rms, pairs = float("nan"), 0
        if self.s.icp_every and self._n_integrated >= 4 and (self._n_integrated % self.s.icp_every == 0):
            delta, rms, pairs = self._register(
                self._vbg, cropped, angle_deg + correction, prior_deg=correction, scale=self.s.icp_scale
            )
            correction += delta
            self._corrections.append((angle_deg, correction))
        theta = angle_deg + correction
        self._integrate(self._vbg, cropped, color, theta)
        if angle_deg <= self.s.anchor_deg:
            self._integrate(self._anchor, cropped, None, theta)
        self._frames.append(
            {"seen": n, "depth": cropped, "color": color, "motor": angle_deg, "angle": theta, "rms": rms}
        )
        self._n_integrated += 1
        self._t_integrate += time.perf_counter() - t0
        return {"integrated": True, "angle_deg": theta, "icp_rms_m": rms, "icp_pairs": pairs}

    def reangle(self, motor_deg: np.ndarray, tolerance_deg: float = 0.02, progress: Progress | None = None) -> float:
        """Replace the motor angles of the frames added so far (all of them, in the order given to
        :meth:`add`) with final ones, e.g. a live capture's provisional angles with the angles the
        finished turn gives; the volume is integrated again when any integrated frame moves by
        more than ``tolerance_deg`` (0.02 degree is 0.2 mm at 0.5 m from the axis, a twentieth of
        a voxel).  Frame-to-model corrections (ICP) are kept on top of the new angles.

        Args:
            motor_deg: (frames seen,) degrees.
            progress: ``progress(fraction, message)`` per frame integrated again (none when no frame moved).
        Returns:
            The largest change of an integrated frame's angle, degrees.
        """
        motor_deg = np.asarray(motor_deg, dtype=np.float64)
        if len(motor_deg) != self.frames_seen:
            raise ValueError(f"{len(motor_deg)} angles for {self.frames_seen} frames")
        moved = 0.0
        for f in self._frames:
            change = float(motor_deg[f["seen"]]) - f["motor"]
            moved = max(moved, abs(change))
            f["motor"] += change
            f["angle"] += change
        if moved > tolerance_deg:
            t0 = time.perf_counter()
            self._reintegrate(anchor=True, progress=progress or silent)
            self._t_integrate += time.perf_counter() - t0
        return moved

    def _reintegrate(self, anchor: bool, progress: Progress = silent) -> None:
        """Integrate the kept frames again at their (corrected) angles into a new volume (and a
        new loop-closure model, with ``anchor``); ``progress`` per frame."""
        self._vbg = self._grid(self.s.voxel_size)
        if anchor:
            self._anchor = self._grid(self.s.voxel_size * 2)
        n = len(self._frames)
        for i, f in enumerate(self._frames):
            self._integrate(self._vbg, f["depth"], f["color"], f["angle"])
            if anchor and f["motor"] <= self.s.anchor_deg:
                self._integrate(self._anchor, f["depth"], None, f["angle"])
            progress((i + 1) / n, f"integrating the frames again at their corrected angles: {i + 1} of {n}")

    @property
    def frames_seen(self) -> int:
        """Frames given to :meth:`add` so far (integrated or skipped by ``frame_step``)."""
        return self._n_seen

    def preview(self, cell: float = 0.012) -> tuple[np.ndarray, np.ndarray]:
        """The surface fused so far, coarse (vertex clustering at ``cell`` metres), for a live view.

        Returns:
            vertices (V, 3) float32 metres in the subject frame, faces (F, 3) int32.
        """
        if self._n_integrated == 0:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
        mesh = _extract(self._vbg, self.s.weight_threshold)
        if len(mesh.triangles):
            mesh = mesh.simplify_vertex_clustering(voxel_size=cell)
            mesh.remove_degenerate_triangles()
        return np.array(mesh.vertices, dtype=np.float32), np.array(mesh.triangles, dtype=np.int32)

    # ---- end of the rotation ----------------------------------------------------------------
    def loop_drift(self) -> float | None:
        """Angle correction (degrees) that registers the closing frames (the last six, within the
        last 20 degrees of a full turn) onto the model of the first ``anchor_deg`` degrees; None
        when the rotation does not come round to 340 degrees.  It is measured with the same 1-DoF
        registration as the tracking, so it includes that registration's own bias (about 0.2
        degree on the virtual booth)."""
        if not self._frames or self._frames[-1]["motor"] < 340.0:
            return None
        closing = [f for f in self._frames if f["motor"] >= 340.0][-6:]
        deltas = []
        for f in closing:
            # At theta >= 340 the subject shows the side the first frames saw at theta - 360.
            delta, rms, pairs = self._register(self._anchor, f["depth"], f["angle"] - 360.0, prior_deg=0.0, scale=2)
            if pairs > 200:
                deltas.append(delta)
        return float(np.median(deltas)) if deltas else None

    def finish(self, progress: Progress | None = None) -> Scan:
        """Close the loop, extract and clean the mesh.

        ``progress(fraction, message)`` as each step starts.  The steps' shares of 0..1 are their
        shares of the time here: cleaning (decimation above all) 0.6-0.8, the loop closure and
        marching cubes about 0.1-0.2 each, from 64 frames at 6 mm voxels to the booth's 4 mm
        decimated to 60,000 vertices; a loop closed again takes the loop's share with its frames.
        """
        if self._n_integrated < 3:
            raise ValueError(f"only {self._n_integrated} frames integrated; nothing to fuse")
        report = progress or silent
        t0 = time.perf_counter()
        warnings = []
        report(0.0, "closing the loop: the last frames against the first")
        drift = self.loop_drift()
        redone = False
        if drift is not None and abs(drift) > self.s.redo_drift_deg:
            # Spread the correction linearly over the turn and integrate again.
            for f in self._frames:
                f["angle"] += drift * f["motor"] / 360.0
            self._reintegrate(anchor=False, progress=part(report, 0.05, 0.15))
            redone = True
        if drift is None:
            warnings.append("the rotation does not close (less than 340 degrees): no loop-closure check")
        if self._outside > 0.005:
            warnings.append(
                f"the subject reaches the edge of the {self.s.crop_radius:.2f} m capture cylinder ({self._outside:.1%} of a view's points at its wall): parts may be cut off; centre them on the platter"
            )
        report(0.15, "extracting the surface (marching cubes)")
        mesh = _extract(self._vbg, self.s.weight_threshold)
        if len(mesh.triangles) == 0:
            raise ValueError(
                "the fused volume holds no surface: is the subject inside the capture cylinder and in range?"
            )
        report(0.25, f"cleaning the mesh: decimating {len(mesh.vertices):,} vertices, filling holes, smoothing")
        V, F, N, C = clean_mesh(mesh, self.s)
        if not len(F) or not np.isfinite(V).all() or np.ptp(V, axis=0).max() < 0.05:
            # Open3D has handed back freed memory before (every vertex at the origin): never
            # store such a mesh as the subject's scan.
            raise ValueError(
                f"the cleaned mesh is degenerate ({len(V)} vertices spanning {np.ptp(V, axis=0).max() if len(V) else 0:.3f} m); fuse the rotation again"
            )
        angles = np.array([f["angle"] - f["motor"] for f in self._frames])
        meta = {
            "voxel_size_m": self.s.voxel_size,
            "trunc_m": self.s.voxel_size * self.s.trunc_voxels,
            "frames_seen": self._n_seen,
            "frames_integrated": self._n_integrated,
            "frame_step": self.s.frame_step,
            "angle_correction_deg": {"mean": float(angles.mean()), "max_abs": float(np.abs(angles).max())},
            "icp_rms_mm": float(np.nanmedian([f["rms"] for f in self._frames]) * 1000)
            if any(np.isfinite(f["rms"]) for f in self._frames)
            else None,
            "loop_drift_deg": drift,
            "reintegrated": redone,
            "integrate_seconds": round(self._t_integrate, 3),
            "finish_seconds": round(time.perf_counter() - t0, 3),
            "vertices": int(len(V)),
            "faces": int(len(F)),
            "warnings": warnings,
        }
        report(1.0, f"mesh of {len(V):,} vertices")
        return Scan(V, F, N, C, meta)


def depth_edges(z: np.ndarray, jump: float = 0.01, at: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels whose depth differs from a 4-neighbour's by more than ``jump`` (the
    same units as ``z``): silhouettes, where flying pixels live.  With ``at`` (K,) flat pixel
    indices: (K,) bool, the same test at those pixels only."""
    if at is None:
        pad = np.pad(z, 1, mode="edge")
        neighbours = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
        return np.max(np.abs(neighbours - z), axis=0) >= jump
    h, w = z.shape
    row, col = np.divmod(at, w)
    here = z[row, col].astype(np.float64)
    worst = np.zeros(len(at))
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        worst = np.maximum(worst, np.abs(z[np.clip(row + dr, 0, h - 1), np.clip(col + dc, 0, w - 1)] - here))
    return worst >= jump


def _drop_strays(mesh: o3d.geometry.TriangleMesh, s: FusionSettings) -> None:
    """Remove vertices (and their triangles) that are not finite, lie outside the capture
    cylinder, or are spikes (most of their edges longer than 10 voxels, where marching cubes and
    decimation make edges of about one): decimation and hole filling can each throw one far
    away, also to a place inside the cylinder (seen: a few vertices together at the platter
    centre, wired to the body a metre above)."""
    V = np.asarray(mesh.vertices)
    stray = (
        ~np.isfinite(V).all(1)
        | (np.hypot(V[:, 0], V[:, 2]) > s.crop_radius + 0.05)
        | (V[:, 1] < -0.05)
        | (V[:, 1] > s.crop_top + 0.05)
    )
    F = np.asarray(mesh.triangles)
    if len(F):
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        long = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1) > 10 * s.voxel_size
        n_edges = np.bincount(e.ravel(), minlength=len(V))
        n_long = np.bincount(e[long].ravel(), minlength=len(V))
        stray |= 2 * n_long > n_edges
    del V, F
    if stray.any():
        mesh.remove_vertices_by_mask(stray)


def _extract(vbg, weight_threshold: float) -> o3d.geometry.TriangleMesh:
    """Marching cubes on the TSDF as a legacy mesh (vertices, triangles, colours, normals) built
    from copies: the tensor mesh is kept alive while they are taken (a ``.to_legacy()`` of a
    temporary is how Open3D 0.20 hands back freed memory, see :func:`_fill_holes`)."""
    tmesh = vbg.extract_triangle_mesh(weight_threshold=weight_threshold)
    V = np.array(tmesh.vertex.positions.numpy(), dtype=np.float64, copy=True)
    F = (
        np.array(tmesh.triangle.indices.numpy(), dtype=np.int32, copy=True)
        if "indices" in tmesh.triangle
        else np.zeros((0, 3), np.int32)
    )
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    for key, attr in (("colors", "vertex_colors"), ("normals", "vertex_normals")):
        if key in tmesh.vertex:
            values = np.array(tmesh.vertex[key].numpy(), dtype=np.float64, copy=True)
            if len(values) == len(V):
                setattr(mesh, attr, o3d.utility.Vector3dVector(values))
    del tmesh
    return mesh


def _fill_holes(mesh: o3d.geometry.TriangleMesh, hole_size: float) -> o3d.geometry.TriangleMesh:
    """The mesh with its holes up to ``hole_size`` (m, VTK's measure) closed, colours kept.

    Open3D 0.20's ``from_legacy(...).fill_holes(...).to_legacy()`` hands back a mesh read partly
    from freed memory: garbled vertex colours in most runs, and once in 17 bench scans every vertex
    at the origin.  So the tensor mesh is built from arrays this function owns, kept alive while
    the result is copied out, and the result is checked: VTK's filter only adds triangles, so the
    vertices must come back as they went in (else the mesh stays unfilled).
    """
    V = np.array(mesh.vertices, dtype=np.float64, copy=True)
    F = np.array(mesh.triangles, dtype=np.int64, copy=True)
    C = np.array(mesh.vertex_colors, dtype=np.float64, copy=True)
    if not len(F):
        return mesh
    tmesh = o3d.t.geometry.TriangleMesh()
    tmesh.vertex.positions = o3c.Tensor(V.astype(np.float32))
    tmesh.triangle.indices = o3c.Tensor(F.astype(np.int32))
    try:
        filled = tmesh.fill_holes(hole_size=hole_size)
    except RuntimeError:
        return mesh  # fill_holes needs VTK; without it the mesh stays open where it was unseen
    V2 = np.array(filled.vertex.positions.numpy(), dtype=np.float64, copy=True)
    F2 = np.array(filled.triangle.indices.numpy(), dtype=np.int64, copy=True)
    del filled, tmesh
    if (
        len(V2) != len(V)
        or not np.allclose(V2, V, atol=1e-6)
        or len(F2) < len(F)
        or F2.min(initial=0) < 0
        or F2.max(initial=0) >= len(V)
    ):
        log.warning(
            "hole filling returned a different mesh (%d vertices for %d); the scan keeps its holes", len(V2), len(V)
        )
        return mesh
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F2.astype(np.int32)))
    if len(C) == len(V):
        out.vertex_colors = o3d.utility.Vector3dVector(C)
    return out


def clean_mesh(mesh: o3d.geometry.TriangleMesh, s: FusionSettings):
    """Decimated, large pieces only, holes filled, Taubin smoothing, outward normals.

    Decimation first (vertex clustering at 1.5 voxels, then quadric decimation to the target if
    still above it), so every later step works on the small mesh: quadric decimation of the full
    marching-cubes mesh alone takes seconds here.
    Returns vertices (V, 3) float64, faces (F, 3) int32, normals (V, 3), colours (V, 3) uint8.
    """
    # Outward reference normals from the TSDF gradient (marching cubes on the raw volume): the
    # later steps can leave the winding inconsistent where the surface is non-manifold, and
    # Open3D's orient_triangles then flips whole regions (legs, head) inward.
    if not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    ref_points = np.asarray(mesh.vertices).copy()
    ref_normals = np.asarray(mesh.vertex_normals).copy()
    if s.target_vertices and len(mesh.vertices) > s.target_vertices:
        mesh = mesh.simplify_vertex_clustering(voxel_size=1.5 * s.voxel_size)
        if len(mesh.vertices) > 1.2 * s.target_vertices:
            mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=2 * s.target_vertices)
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_non_manifold_edges()
    _drop_strays(mesh, s)
    # Floaters out: keep the large pieces.  Not only the largest: over a coat, the head and the
    # legs below its hem are pieces of their own (the gap under the cloth is never seen).
    clusters, counts, _ = mesh.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    if len(counts):
        big = np.flatnonzero(counts >= s.min_piece * counts.sum())
        mesh.remove_triangles_by_mask(~np.isin(clusters, big))
        mesh.remove_unreferenced_vertices()
    # Holes (the top of the head, armpits) closed where they are small.
    mesh = _fill_holes(mesh, s.hole_size)
    if s.taubin_iterations:
        colors = np.asarray(mesh.vertex_colors).copy()
        mesh = mesh.filter_smooth_taubin(number_of_iterations=s.taubin_iterations)
        if len(colors) == len(mesh.vertices):
            mesh.vertex_colors = o3d.utility.Vector3dVector(colors)
    _drop_strays(mesh, s)
    mesh.remove_unreferenced_vertices()
    # Copies, not views: np.asarray of an Open3D vector shares its memory, which is freed with
    # ``mesh`` when this function returns (a scan whose vertices turned to zeros past some index).
    V = np.array(mesh.vertices, dtype=np.float64, copy=True)
    F = np.asarray(mesh.triangles).astype(np.int32)
    # Outward, face by face: each face turns to agree with the TSDF normals where it lies.
    _, nearest = scipy.spatial.cKDTree(ref_points).query(V)
    tri = V[F]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ref = ref_normals[nearest][F].sum(1)
    inward = np.einsum("ij,ij->i", face_n, ref) < 0
    if inward.any():
        F[inward] = F[inward][:, [0, 2, 1]]
        mesh.triangles = o3d.utility.Vector3iVector(F)
    mesh.compute_vertex_normals()
    N = np.array(mesh.vertex_normals, dtype=np.float64, copy=True)
    C = np.array(mesh.vertex_colors, dtype=np.float64, copy=True)
    if len(C) == len(V):
        # The TSDF's colour channel averages the uint8 images as they came: 0-255.
        C = np.clip(np.round(C if np.median(C) > 1.5 else C * 255), 0, 255).astype(np.uint8)
    else:
        C = np.full((len(V), 3), 128, np.uint8)
    return V, F, N, C


# The frames' share of a fusion's time, the rest being Fusion.finish's: 0.7-0.8 here, from 64
# frames at 6 mm voxels (finish 1.4 of 6.7 s) to 150 frames at the booth's 4 mm decimated to
# 60,000 vertices (finish about 7 of 22 s).
FRAMES_SHARE = 0.72


def fuse_rotation(rotation, settings: FusionSettings = FusionSettings(), progress: Progress | None = None) -> Scan:
    """Fuse a :class:`pipeline.formats.rotation.Rotation` (frames read one at a time).

    ``progress(fraction, message)`` per frame, then as each step of :meth:`Fusion.finish` starts.
    """
    report = progress or silent
    fusion = Fusion(rotation.K, rotation.width, rotation.height, rotation.camera_to_turntable, settings)
    n = len(rotation)
    report(0.0, f"fusing {n} frames")
    for i, f in enumerate(rotation.frames()):
        fusion.add(f.depth, f.color, f.angle_deg)
        report(FRAMES_SHARE * (i + 1) / n, f"fused {i + 1} of {n} frames")
    return fusion.finish(part(report, FRAMES_SHARE, 1.0))


def write_scan(scan: Scan, path, extra: dict | None = None) -> dict:
    """Write the Scan as PLY (vertices, faces, normals, colours) plus ``<name>.json`` metadata,
    each to a temporary file renamed into place.  Returns the metadata written."""
    from pathlib import Path

    path = Path(path)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(scan.vertices), o3d.utility.Vector3iVector(scan.faces))
    mesh.vertex_normals = o3d.utility.Vector3dVector(scan.normals)
    mesh.vertex_colors = o3d.utility.Vector3dVector(scan.colors.astype(np.float64) / 255.0)
    meta = {"kind": "layerscan.scan", "units": "metres, turntable frame (+Y up the axis)", **scan.meta, **(extra or {})}
    with atomic_write(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise OSError(f"could not write {path}")
    write_json_atomic(path.with_suffix(".json"), meta)  # after the PLY: its JSON says the scan is whole
    return meta
