"""The virtual RGBD camera: renders a virtual subject standing on the turntable, as an OAK-D would see it.

The booth: the platter (radius 0.40 m, its top at y = 0), the floor 0.10 m below, a wall behind;
the camera on a tripod in front of the subject (+Z), looking at the middle of the capture volume.
The subject (and a ChArUco board, for calibration) turn with the platter by the angle the turntable
is really at; the room does not.

Rendering is Open3D ray casting: one scene for what turns, one for the room, nearest hit wins.
The stereo noise model (:class:`StereoNoise`) is an OAK-D's: depth from disparity with Gaussian
disparity noise quantised to sub-pixel steps, so the depth error grows with the square of the
depth; no depth at grazing angles, outside the working range and at random dropouts; flying pixels
(depth between foreground and background) at silhouette edges; uint16 millimetre quantisation.

Frames follow an exact exposure timeline: frame k is exposed at t0 + k / (fps * time_scale) host
seconds, and a background thread asks the turntable where the platter was at that moment.  Rendering (the
sensor read-out, here) happens when the frame is read, so a slow consumer makes frames arrive late
but never changes what they show or when they were taken.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import open3d as o3d

from drivers.camera.base import Camera, CameraDisconnected, CameraError, Intrinsics, RGBDFrame
from drivers.child import start_child, stop_child

PLATTER_RADIUS = 0.40
PLATTER_HEIGHT = 0.10
WALL_DISTANCE = 1.6  # metres behind the turntable axis

# OAK-D colour camera, 640x400 output: about 69 degrees across the long side.
OAKD_LONG_SIDE_FOV_DEG = 69.0


@dataclasses.dataclass(frozen=True)
class StereoNoise:
    """Stereo depth error model.

    Attributes:
        disparity_sigma_px: standard deviation of the disparity error, pixels.
        baseline_m: stereo baseline, metres (OAK-D: 0.075).
        subpixel_bits: disparity quantisation, 2**-bits pixels (OAK-D sub-pixel modes: 3, 4, 5).
        grazing_deg: no depth where the surface is seen more obliquely than this.
        min_range_m, max_range_m: working range; no depth outside it.
        flying_prob: chance that a pixel on a depth edge gets a depth between the two sides.
        edge_jump_m: depth step between neighbours that counts as an edge.
        dropout: share of pixels randomly without depth.
        color_sigma: colour noise, 0-255 units.
    """

    disparity_sigma_px: float = 0.05
    baseline_m: float = 0.075
    subpixel_bits: int = 5
    grazing_deg: float = 78.0
    min_range_m: float = 0.35
    max_range_m: float = 4.0
    flying_prob: float = 0.5
    edge_jump_m: float = 0.05
    dropout: float = 0.003
    color_sigma: float = 2.0


class PrintedBoard(Protocol):
    """What the camera needs of a printed ChArUco board (``pipeline.calibration.BoardSpec`` is one):
    (columns, rows) squares, the square's side in metres, and the OpenCV board to draw it."""

    squares: tuple[int, int]
    square_m: float

    def board(self) -> Any: ...


@dataclasses.dataclass
class CharucoTarget:
    """A printed ChArUco board standing upright on the platter (turns with it).

    Attributes:
        spec: the board (squares, sizes, dictionary), as the calibration that looks for it has it.
        offset: (x, z) of the board's bottom-edge centre on the platter at angle 0, metres.
        yaw_deg: rotation of the board about the vertical axis at angle 0 (0 = facing +Z).
    """

    spec: PrintedBoard
    offset: tuple[float, float] = (0.0, 0.15)
    yaw_deg: float = 0.0

    def board(self):
        return self.spec.board()

    @property
    def squares(self) -> tuple[int, int]:
        return tuple(self.spec.squares)

    @property
    def square_m(self) -> float:
        return self.spec.square_m

    @property
    def size_m(self) -> tuple[float, float]:
        return self.spec.squares[0] * self.spec.square_m, self.spec.squares[1] * self.spec.square_m

    def board_to_platter(self) -> np.ndarray:
        """(4, 4) transform from OpenCV board coordinates (origin at the top-left corner of the
        printed board, x right, y down the board, z into it) to the platter frame at angle 0.
        The board's bottom edge stands on the platter top (y = 0)."""
        w, h = self.size_m
        yaw = np.radians(self.yaw_deg)
        right = np.array([np.cos(yaw), 0.0, -np.sin(yaw)])
        down = np.array([0.0, -1.0, 0.0])
        into = np.cross(right, down)  # points away from the viewer (-Z at yaw 0)
        T = np.eye(4)
        T[:3, :3] = np.stack([right, down, into], axis=1)
        bottom_centre = np.array([self.offset[0], 0.0, self.offset[1]])
        T[:3, 3] = bottom_centre - right * w / 2 - down * h
        return T


def platter_rotation(angle_deg: float) -> np.ndarray:
    """(3, 3) R_y(theta): the platter turned by ``angle_deg`` about +Y, right-handed; the same
    convention as ``pipeline.formats.rotation.platter_rotation`` (a test checks they agree), kept here so
    the driver depends on no pipeline code."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world pose of an OpenCV camera (x right, y down, z forward) at ``eye``."""
    fwd = np.asarray(target, float) - np.asarray(eye, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], axis=1)
    T[:3, 3] = eye
    return T


def _tmesh(vertices, faces) -> o3d.t.geometry.TriangleMesh:
    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(np.asarray(vertices, dtype=np.float32))
    m.triangle.indices = o3d.core.Tensor(np.asarray(faces, dtype=np.uint32))
    return m


def _room_meshes() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    import trimesh

    floor = trimesh.creation.box((8.0, 0.02, 8.0))
    floor.apply_translation([0, -PLATTER_HEIGHT - 0.01, 0])
    wall = trimesh.creation.box((8.0, 4.0, 0.02))
    wall.apply_translation([0, 1.5, -WALL_DISTANCE])
    platter = trimesh.creation.cylinder(radius=PLATTER_RADIUS, height=PLATTER_HEIGHT, sections=96)
    platter.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    platter.apply_translation([0, -PLATTER_HEIGHT / 2, 0])
    return [
        (floor.vertices, floor.faces, np.array([0.45, 0.45, 0.47])),
        (wall.vertices, wall.faces, np.array([0.82, 0.82, 0.80])),
        (platter.vertices, platter.faces, np.array([0.12, 0.12, 0.13])),
    ]


@dataclasses.dataclass
class _View:
    d_world: np.ndarray  # (H, W, 3) float32 ray directions with z_cam = 1, turntable frame
    d_unit: np.ndarray  # (H, W, 3) float32 unit directions
    z_room: np.ndarray  # (H, W) depth of the room, inf where nothing
    cos_room: np.ndarray  # (H, W) |cos| between ray and room surface
    color_room: np.ndarray  # (H, W, 3) float32 shaded room colour, 0-255


class VirtualScene:
    """What the virtual camera sees: the room, and what stands on the platter.

    Args:
        meshes: (vertices (V, 3), faces (F, 3), rgb (3,) in [0, 1]) standing on the platter, in the
            platter frame at angle 0 (the subject's body and garments;
            :func:`station.rig.subject_scene` reads them from a virtual subject).
        board: an optional ChArUco board on the platter.
    """

    def __init__(self, meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]], board: CharucoTarget | None = None):
        self._meshes = [(np.asarray(v), np.asarray(f), np.asarray(c)) for v, f, c in meshes]
        self._turning = o3d.t.geometry.RaycastingScene()
        self._room = o3d.t.geometry.RaycastingScene()
        colors = []
        for v, f, c in meshes:
            self._turning.add_triangles(_tmesh(v, f))
            colors.append(np.asarray(c, dtype=np.float64))
        self.board = board
        self._board_id = None
        if board is not None:
            w, h = board.size_m
            corners = np.array([[0, 0, 0, 1], [w, 0, 0, 1], [w, h, 0, 1], [0, h, 0, 1]], dtype=float)
            quad = (board.board_to_platter() @ corners.T).T[:, :3]
            self._board_id = self._turning.add_triangles(_tmesh(quad, [[0, 2, 1], [0, 3, 2]]))
            colors.append(np.ones(3))
            px = 100  # texture pixels per square
            img = board.board().generateImage((board.squares[0] * px, board.squares[1] * px), marginSize=0)
            self._board_texture = img.astype(np.float64) / 255.0
            self._board_px_per_m = px / board.square_m
        self._turning_colors = np.array(colors) if colors else np.zeros((1, 3))
        room = _room_meshes()
        for v, f, _ in room:
            self._room.add_triangles(_tmesh(v, f))
        self._room_colors = np.array([c for _, _, c in room], dtype=np.float32)
        self._turning_colors = self._turning_colors.astype(np.float32)
        self._view_cache = None

    def __reduce__(self):
        # Ray-casting scenes do not pickle: a render process rebuilds them from the meshes.
        return (VirtualScene, (self._meshes, self.board))

    def render(
        self,
        intrinsics: Intrinsics,
        camera_to_world: np.ndarray,
        platter_angle_deg: float,
        noise: StereoNoise | None = None,
        rng: np.random.Generator | None = None,
        supersample: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render one frame.

        Args:
            intrinsics: pinhole intrinsics.
            camera_to_world: (4, 4) OpenCV camera pose in the turntable frame.
            platter_angle_deg: the platter's rotation about +Y, degrees.
            noise: the stereo noise model; None renders exact depth (float precision, then mm).
            supersample: colour rays per pixel along each side (the colour is their mean, as a
                sensor integrates over its pixel; point sampling biases sub-pixel corner detection
                by up to half a pixel).  Depth keeps one ray per pixel.
        Returns:
            depth (H, W) uint16 mm along the optical axis, colour (H, W, 3) uint8 RGB.
        """
        rng = rng or np.random.default_rng()
        if supersample > 1:
            s = int(supersample)
            K = intrinsics
            fine = Intrinsics(
                K.width * s, K.height * s, K.fx * s, K.fy * s, (K.cx + 0.5) * s - 0.5, (K.cy + 0.5) * s - 0.5
            )
            _, color_fine = self.render(fine, camera_to_world, platter_angle_deg, None, rng)
            depth, color = self.render(K, camera_to_world, platter_angle_deg, noise, rng)
            color = color_fine.reshape(K.height, s, K.width, s, 3).mean(axis=(1, 3))
            if noise is not None:
                color = color + rng.normal(0.0, noise.color_sigma, color.shape)
            return depth, np.clip(np.round(color), 0, 255).astype(np.uint8)
        K = intrinsics
        view = self._view(K, camera_to_world)
        eye = camera_to_world[:3, 3]
        # What turns: cast in the platter frame (rotate the rays back instead of the meshes).
        Rp = platter_rotation(platter_angle_deg)
        d_p = view.d_world @ Rp.astype(np.float32)  # row vectors: (Rp^T d^T)^T
        o_p = (Rp.T @ eye).astype(np.float32)
        rays_p = np.concatenate([np.broadcast_to(o_p, d_p.shape), d_p], axis=-1).astype(np.float32)
        hit_t = self._turning.cast_rays(o3d.core.Tensor(rays_p))
        t_t = hit_t["t_hit"].numpy()
        turning = t_t < view.z_room
        z = np.where(turning, t_t, view.z_room)  # the direction has z_cam = 1: t is the depth
        hit = np.isfinite(z)

        color = view.color_room.copy()
        cos = view.cos_room.copy()
        if turning.any():
            n = hit_t["primitive_normals"].numpy()[turning] @ Rp.T.astype(np.float32)
            gid = hit_t["geometry_ids"].numpy()[turning]
            albedo = self._turning_colors[np.minimum(gid, len(self._turning_colors) - 1)]
            if self._board_id is not None:
                on_board = gid == self._board_id
                if on_board.any():
                    p = o_p + d_p[turning][on_board] * t_t[turning][on_board][:, None]
                    local = (np.linalg.inv(self.board.board_to_platter()) @ np.c_[p, np.ones(len(p))].T).T
                    tex = self._board_texture
                    iu = np.clip((local[:, 0] * self._board_px_per_m).astype(int), 0, tex.shape[1] - 1)
                    iv = np.clip((local[:, 1] * self._board_px_per_m).astype(int), 0, tex.shape[0] - 1)
                    albedo[on_board] = tex[iv, iu][:, None] * 0.9 + 0.05
            c = np.abs(np.einsum("ij,ij->i", n, view.d_unit[turning]))
            cos[turning] = c
            color[turning] = albedo * (0.35 + 0.65 * c)[:, None] * 255.0  # a light at the camera plus ambient
        if noise is not None:
            color += np.float32(noise.color_sigma) * rng.standard_normal(color.shape, dtype=np.float32)
        color = np.clip(np.round(color), 0, 255).astype(np.uint8)

        depth = np.where(hit, z, 0.0).astype(np.float32)
        if noise is not None:
            depth = self._stereo(depth, cos, K, noise, rng)
        depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
        return depth_mm, color

    def _view(self, K: Intrinsics, camera_to_world: np.ndarray) -> "_View":
        """Per-camera constants: ray directions and the room as seen (the room never moves)."""
        key = (K, camera_to_world.tobytes())
        if self._view_cache is not None and self._view_cache[0] == key:
            return self._view_cache[1]
        u, v = np.meshgrid(np.arange(K.width, dtype=np.float32), np.arange(K.height, dtype=np.float32))
        d_cam = np.stack(
            [(u - float(K.cx)) / float(K.fx), (v - float(K.cy)) / float(K.fy), np.ones_like(u)], axis=-1
        )  # z = 1
        R, eye = camera_to_world[:3, :3].astype(np.float32), camera_to_world[:3, 3].astype(np.float32)
        d_world = d_cam @ R.T
        d_unit = d_world / np.linalg.norm(d_world, axis=-1, keepdims=True)
        rays = np.concatenate([np.broadcast_to(eye, d_world.shape), d_world], axis=-1).astype(np.float32)
        hit = self._room.cast_rays(o3d.core.Tensor(rays))
        z = hit["t_hit"].numpy()
        seen = np.isfinite(z)
        gid = np.where(seen, hit["geometry_ids"].numpy(), 0)
        cos = np.abs(np.einsum("hwc,hwc->hw", hit["primitive_normals"].numpy(), d_unit))
        color = self._room_colors[np.minimum(gid, len(self._room_colors) - 1)] * (0.35 + 0.65 * cos)[..., None] * 255.0
        color[~seen] = 0.0
        view = _View(
            d_world=d_world,
            d_unit=d_unit,
            z_room=z,
            cos_room=cos.astype(np.float32),
            color_room=color.astype(np.float32),
        )
        self._view_cache = (key, view)
        return view

    @staticmethod
    def _stereo(
        z: np.ndarray, cos: np.ndarray, K: Intrinsics, noise: StereoNoise, rng: np.random.Generator
    ) -> np.ndarray:
        """Apply the stereo error model to exact depth ``z`` (H, W) float32 metres (0 = none)."""
        f32 = np.float32
        valid = z > 0
        fb = f32(K.fx * noise.baseline_m)
        disp = fb / np.where(valid, z, f32(1.0))
        disp += f32(noise.disparity_sigma_px) * rng.standard_normal(z.shape, dtype=f32)
        step = f32(2.0**-noise.subpixel_bits)
        disp = np.round(disp / step) * step
        out = np.where(valid & (disp > 0), fb / np.maximum(disp, step), f32(0.0))
        # Flying pixels: on a depth edge (to the right or below), some pixels take a depth between
        # the two sides, as block matching does across a silhouette.
        nb = z.copy()
        right = np.abs(z[:, 1:] - z[:, :-1]) > noise.edge_jump_m
        nb[:, :-1] = np.where(right, z[:, 1:], nb[:, :-1])
        down = np.abs(z[1:, :] - z[:-1, :]) > noise.edge_jump_m
        nb[:-1, :] = np.where(down, z[1:, :], nb[:-1, :])
        edge = valid & (nb > 0) & (nb != z)
        u = rng.random(z.shape, dtype=f32)
        fly = edge & (u < noise.flying_prob)
        mix = f32(0.2) + f32(0.6) * u / f32(max(noise.flying_prob, 1e-6))  # reuse u: in [0.2, 0.8] where it flies
        out = np.where(fly, z * (1 - mix) + nb * mix, out)
        # No depth when seen too obliquely, out of range, or at random.
        bad = cos < np.cos(np.radians(noise.grazing_deg))
        bad |= (out < noise.min_range_m) | (out > noise.max_range_m)
        bad |= rng.random(z.shape, dtype=f32) < noise.dropout
        return np.where(bad, f32(0.0), out)


def default_rig(mount: str = "portrait") -> tuple[Intrinsics, np.ndarray]:
    """OAK-D-like intrinsics (640x400) and a tripod pose that sees the whole capture volume.

    ``mount``: ``portrait`` (long side vertical, 1.7 m away) or ``landscape`` (2.6 m away).
    Returns the intrinsics and the (4, 4) camera-to-turntable pose.
    """
    f = 320.0 / np.tan(np.radians(OAKD_LONG_SIDE_FOV_DEG) / 2)  # pixels, the same lens either way
    if mount == "portrait":
        K = Intrinsics(400, 640, f, f, 199.5, 319.5)
        distance = 1.7
    elif mount == "landscape":
        K = Intrinsics(640, 400, f, f, 319.5, 199.5)
        distance = 2.6
    else:
        raise ValueError(f"mount must be 'portrait' or 'landscape', got {mount!r}")
    pose = look_at(np.array([0.0, 1.0, distance]), np.array([0.0, 0.92, 0.0]))
    return K, pose


#: How far the renderer may work ahead of the reader, frames (bounds the memory of a backlog).
RENDER_AHEAD = 3


class _InlineRenderer:
    """Renders in the reading thread (for short unit tests; holds the interpreter lock while it casts rays)."""

    def __init__(
        self,
        scene: VirtualScene,
        K: Intrinsics,
        pose: np.ndarray,
        noise: StereoNoise | None,
        seed: int,
        supersample: int,
    ):
        self._args = (scene, K, pose, noise, np.random.default_rng(seed), supersample)
        self._queue: collections.deque[float] = collections.deque()

    def submit(self, angle: float) -> None:
        self._queue.append(angle)

    def result(self, timeout: float) -> tuple[np.ndarray, np.ndarray]:
        scene, K, pose, noise, rng, supersample = self._args
        return scene.render(K, pose, self._queue.popleft(), noise, rng, supersample=supersample)

    def close(self) -> None:
        self._queue.clear()


def _render_main(conn) -> None:
    """The render process: after its set-up message, one (depth, colour) per angle received, in
    order, until None."""
    scene, K, pose, noise, seed, supersample = conn.recv()
    rng = np.random.default_rng(seed)
    conn.send("ready")
    while True:
        try:
            angle = conn.recv()
        except EOFError:
            return
        if angle is None:
            return
        try:
            conn.send(scene.render(K, pose, angle, noise, rng, supersample=supersample))
        except Exception as e:  # the reader raises it as a CameraError
            conn.send(f"{type(e).__name__}: {e}")


class _ProcessRenderer:
    """Renders in a process of its own (:mod:`drivers.child`), as a real camera's sensor works beside the host:
    ray casting holds the interpreter lock for 70-150 ms at a time, which in the capture's process
    starves the turntable driver's reader on a busy host."""

    def __init__(
        self,
        scene: VirtualScene,
        K: Intrinsics,
        pose: np.ndarray,
        noise: StereoNoise | None,
        seed: int,
        supersample: int,
    ):
        self._proc, self._conn = start_child("drivers.camera.virtual:_render_main")
        try:
            self._conn.send((scene, K, pose, noise, seed, supersample))
            ready = self._conn.poll(120.0) and self._conn.recv() == "ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            self.close()
            raise CameraError("the virtual camera's render process did not start")

    def submit(self, angle: float) -> None:
        try:
            self._conn.send(float(angle))
        except OSError as e:
            raise CameraDisconnected(f"the virtual camera's render process went away: {e}") from e

    def result(self, timeout: float) -> tuple[np.ndarray, np.ndarray]:
        try:
            if not self._conn.poll(max(0.0, timeout)):
                if self._proc.poll() is not None:
                    raise CameraDisconnected("the virtual camera's render process died")
                raise TimeoutError(f"no frame rendered within {timeout:.1f} s")
            out = self._conn.recv()
        except (EOFError, OSError) as e:
            raise CameraDisconnected(f"the virtual camera's render process went away: {e}") from e
        if isinstance(out, str):
            raise CameraError(f"the virtual camera could not render a frame: {out}")
        return out

    def close(self) -> None:
        stop_child(self._proc, self._conn)


class VirtualCamera(Camera):
    """A camera that renders a :class:`VirtualScene` at the platter angle of each exposure.

    Each frame is rendered at the angle of its own exposure time: ``platter_angle(t)`` is asked for
    every exposure and may answer None while the angle at ``t`` is not known yet (a real
    turntable's next status report has not come in); the frame then waits for it, up to
    ``angle_wait`` host seconds, before it is rendered, so its image agrees with the angle a
    capture records for it.  (After that it takes the last angle known and counts the frame in
    :attr:`late_angles`.)

    Args:
        scene: what it sees.
        platter_angle: callable giving the platter's angle (degrees) at a host monotonic time, or
            None while it is not known yet (the simulated turntable's true position, or a real
            turntable driver's angle interpolated between its status reports).
        fps: frames per simulated second.
        time_scale: simulated seconds per host second (the simulated turntable's factor).
        mount: ``portrait`` or ``landscape`` (see :func:`default_rig`).
        noise: stereo noise model; None for exact depth.
        seed: noise seed.
        max_backlog: frames exposed but not yet read before the camera reports an overrun.
        supersample: colour rays per pixel side (see :meth:`VirtualScene.render`); 3 for
            calibration, where sub-pixel corners matter.
        knows_pose: report the rig's pose as :attr:`extrinsics`; False behaves as a real camera,
            whose pose on the turntable only an axis calibration gives.
        separate_process: render in a process of its own (the default, as a real camera's sensor
            works apart from the host); False renders in the reading thread.
        angle_wait: host seconds a frame waits for its angle to become known.
    """

    def __init__(
        self,
        scene: VirtualScene,
        platter_angle: Callable[[float], float | None],
        fps: float = 30.0,
        time_scale: float = 1.0,
        mount: str = "portrait",
        noise: StereoNoise | None = StereoNoise(),
        seed: int = 0,
        max_backlog: int = 200_000,
        supersample: int = 1,
        knows_pose: bool = True,
        separate_process: bool = True,
        angle_wait: float = 2.0,
    ):
        if fps <= 0 or time_scale <= 0:
            raise ValueError("fps and time_scale must be > 0")
        self.scene = scene
        self.platter_angle = platter_angle
        self.fps = fps
        self.time_scale = time_scale
        self.noise = noise
        self.seed = seed
        self.supersample = supersample
        self.knows_pose = knows_pose
        self.separate_process = separate_process
        self.angle_wait = angle_wait
        #: Frames whose angle was not known within ``angle_wait`` (rendered at the last one known).
        self.late_angles = 0
        self._K, self._pose = default_rig(mount)
        self._max_backlog = max_backlog
        self._exposed: collections.deque[tuple[int, float, float | None]] = collections.deque()
        self._cond = threading.Condition()
        self._inflight: collections.deque[tuple[int, float, float]] = collections.deque()
        self._renderer: _InlineRenderer | _ProcessRenderer | None = None
        self._last_angle = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._overrun = False

    @property
    def intrinsics(self) -> Intrinsics:
        return self._K

    @property
    def extrinsics(self) -> np.ndarray | None:
        """(4, 4) T_turntable_camera of the rig (None when ``knows_pose`` is False)."""
        return self._pose.copy() if self.knows_pose else None

    def open(self) -> None:
        if self._thread is not None:
            return
        make = _ProcessRenderer if self.separate_process else _InlineRenderer
        self._renderer = make(self.scene, self._K, self._pose, self.noise, self.seed, self.supersample)
        self._stop.clear()
        self._thread = threading.Thread(target=self._expose, name="virtual-camera", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        self._inflight.clear()
        self._exposed.clear()

    def _expose(self) -> None:
        """The exposure timeline: frame k at t0 + k / (fps * time_scale) host seconds."""
        period = 1.0 / (self.fps * self.time_scale)
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            t_k = t0 + k * period
            delay = t_k - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            # Asked now, while the moment is current: a simulator knows its true angle at once (and
            # only the current move's profile); a real turntable's answer comes with its next report.
            angle = self._angle(t_k, wait=False)
            with self._cond:
                if len(self._exposed) >= self._max_backlog:
                    self._overrun = True
                else:
                    self._exposed.append((k, t_k, angle))
                    self._cond.notify_all()
            k += 1

    def _angle(self, t_k: float, wait: bool) -> float | None:
        """The platter angle at ``t_k``; None if not known yet and ``wait`` is False.  Waiting
        ends ``angle_wait`` s after ``t_k``: then the angle of the frame before (counted late)."""
        deadline = t_k + self.angle_wait
        while True:
            try:
                angle = self.platter_angle(t_k)
            except Exception:  # the turntable went away: the camera keeps its timeline
                angle = None
            if angle is not None and np.isfinite(angle):
                return float(angle)
            if not wait:
                return None
            if time.monotonic() > deadline or self._stop.is_set():
                self.late_angles += 1
                return self._last_angle
            time.sleep(0.005)

    def _fill(self, deadline: float, ahead: int) -> None:
        """Hand exposures to the renderer, in order, while fewer than ``ahead`` are in flight;
        waits (until ``deadline``) only while nothing is in flight."""
        while len(self._inflight) < ahead:
            must = not self._inflight
            with self._cond:
                if not self._exposed and must:
                    self._cond.wait_for(
                        lambda: self._exposed or self._stop.is_set(), max(0.0, deadline - time.monotonic())
                    )
                if not self._exposed:
                    return
                k, t_k, angle = self._exposed[0]
            if angle is None:
                angle = self._angle(t_k, wait=must)
                if angle is None:
                    return
            with self._cond:
                self._exposed.popleft()
            self._renderer.submit(angle)
            self._inflight.append((k, t_k, angle))
            self._last_angle = angle

    def read(self, timeout: float = 2.0) -> RGBDFrame:
        if self._thread is None or self._renderer is None:
            raise CameraError("virtual camera is not open; call open() or use it as a context manager")
        if self._overrun:
            raise CameraError("virtual camera overrun: frames were exposed faster than they were read for too long")
        return self._next(time.monotonic() + timeout, RENDER_AHEAD, timeout)

    def read_after(self, t: float, timeout: float = 5.0) -> RGBDFrame:
        """The first frame exposed after ``t``; older exposures not yet rendered are skipped, and
        none is rendered ahead (the caller wants one frame, e.g. at each calibration stop)."""
        deadline = time.monotonic() + timeout
        while True:
            with self._cond:
                while self._exposed and self._exposed[0][1] <= t:
                    self._exposed.popleft()
            if self._thread is None or self._renderer is None:
                raise CameraError("virtual camera is not open; call open() or use it as a context manager")
            frame = self._next(deadline, 1, timeout)
            if frame.t_host > t:
                return frame

    def _next(self, deadline: float, ahead: int, timeout: float) -> RGBDFrame:
        """The oldest frame in flight (or the next exposure), rendered; ``ahead`` - 1 more are
        handed to the renderer while it works, so it is busy while the caller handles this one."""
        self._fill(deadline, 1)
        if not self._inflight:
            raise TimeoutError(f"no frame from the virtual camera within {timeout} s")
        k, t_k, angle = self._inflight.popleft()
        self._fill(0.0, ahead - 1)
        depth, color = self._renderer.result(60.0)  # a render takes what it takes
        return RGBDFrame(index=k, t_host=t_k, depth=depth, color=color, truth={"platter_angle_deg": angle})
