"""Turntable axis calibration from ChArUco board poses at several platter angles.

A board stands on the platter; the platter turns it to a few angles and the camera sees it at each.
Each view gives the board's pose in the camera frame, (R_i, t_i) (OpenCV ``solvePnP`` on the
detected ChArUco corners).  Between two views the board has turned about the axis only, so

    R_ij = R_j R_i^T  is a rotation about the axis direction w (camera frame), and
    (I - R_ij) c = t_j - R_ij t_i  for any point c on the axis.

w is the unit eigenvector of R_ij for eigenvalue 1 (averaged over all pairs, signs aligned with the
platter's direction of turn), and c the least-squares solution of the stacked equations (rank 2:
the component along w is fixed by taking the axis point level with the board's bottom edge, which
stands on the platter top, so c is the platter centre).

Units: metres, degrees in reports.  Frames: OpenCV camera frame (x right, y down, z forward).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pipeline.geometry import rodrigues


@dataclasses.dataclass(frozen=True)
class BoardSpec:
    """A printed ChArUco board: (columns, rows) squares, square and marker sizes (metres), dictionary."""

    squares: tuple[int, int] = (5, 4)
    square_m: float = 0.10
    marker_m: float = 0.075
    dictionary: str = "DICT_4X4_50"

    def board(self):
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_m, self.marker_m, d)


@dataclasses.dataclass
class BoardPose:
    """The board seen in one image: board-to-camera rotation (3, 3), translation (3,) metres, and the
    reprojection RMS (pixels) of the ``corners`` ChArUco corners used."""

    rotation: np.ndarray
    translation: np.ndarray
    rms_px: float
    corners: int
    plane: tuple[np.ndarray, float] | None = None  # (unit normal n, offset d): n . x = d, from depth
    object_points: np.ndarray | None = None  # (C, 3) the detected corners on the board, metres
    image_points: np.ndarray | None = None  # (C, 2) ... where they were found in the image, pixels


@dataclasses.dataclass
class AxisCalibration:
    """The turntable axis in the camera frame.

    Attributes:
        direction: (3,) unit axis, pointing up out of the platter (camera frame).
        centre: (3,) platter centre on its top surface (camera frame), metres.
        residual_mm: RMS of the circle equations over all view pairs, millimetres.
        views: number of board views used.
        angles_deg: platter angles of the views, relative to the first.
    """

    direction: np.ndarray
    centre: np.ndarray
    residual_mm: float
    views: int
    angles_deg: list[float]

    def camera_to_turntable(self) -> np.ndarray:
        """(4, 4) ``T_turntable_camera``: maps camera coordinates into turntable coordinates
        (origin at the platter centre, +Y up the axis, +Z towards the camera).

        It is also the camera's pose in the turntable frame: its translation is the camera's
        position there (about (0, 1.0, 1.7) m on the virtual rig).  This is the matrix a Rotation
        manifest stores as ``camera_to_turntable``; pass it as it is, never its inverse."""
        y = self.direction / np.linalg.norm(self.direction)
        to_cam = -self.centre  # from the centre towards the camera (at the camera origin)
        z = to_cam - (to_cam @ y) * y
        z /= np.linalg.norm(z)
        x = np.cross(y, z)
        R = np.stack([x, y, z])  # rows: turntable axes in camera coordinates
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ self.centre
        return T

    def to_dict(self) -> dict:
        return {
            "direction": self.direction.tolist(),
            "centre_m": self.centre.tolist(),
            "residual_mm": self.residual_mm,
            "views": self.views,
            "angles_deg": self.angles_deg,
            "camera_to_turntable": self.camera_to_turntable().tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> AxisCalibration:
        """The calibration from a document's fields; ``ValueError`` naming what is missing or
        not finite (the stored ``camera_to_turntable`` is derived, so it is not read back)."""
        try:
            direction = np.asarray(d["direction"], float)
            centre = np.asarray(d["centre_m"], float)
            residual, views, angles = float(d["residual_mm"]), int(d["views"]), [float(a) for a in d["angles_deg"]]
        except KeyError as e:
            raise ValueError(f"axis calibration lacks {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ValueError(f"axis calibration has a malformed field ({e})") from None
        if direction.shape != (3,) or centre.shape != (3,):
            raise ValueError("axis calibration: direction and centre_m must be 3-vectors")
        if not (np.all(np.isfinite(direction)) and np.all(np.isfinite(centre)) and np.isfinite(residual)):
            raise ValueError("axis calibration: values must be finite")
        if np.linalg.norm(direction) < 1e-6:
            raise ValueError("axis calibration: direction must not be zero")
        return cls(direction, centre, residual, views, angles)


def detect_board(
    image: np.ndarray, camera_matrix: np.ndarray, spec: BoardSpec, min_corners: int = 6
) -> BoardPose | None:
    """Find the board in an image and estimate its pose.

    Args:
        image: (H, W, 3) uint8 RGB or (H, W) uint8 grey.
        camera_matrix: (3, 3) intrinsics K (no distortion: rectified images).
        min_corners: fewer detected ChArUco corners than this and the view is rejected.
    Returns:
        The pose, or None when the board is not found well enough.
    """
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    board = spec.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    if corners is None or ids is None or len(corners) < min_corners:
        return None
    obj = board.getChessboardCorners()[ids.ravel()].astype(np.float64)
    img = corners.reshape(-1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera_matrix, None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera_matrix, None)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    R, _ = cv2.Rodrigues(rvec)
    return BoardPose(R, tvec.ravel(), rms, len(corners), object_points=obj, image_points=img)


def refine_with_depth(pose: BoardPose, depth_mm: np.ndarray, camera_matrix: np.ndarray, spec: BoardSpec) -> BoardPose:
    """Correct a board pose's tilt and distance with the depth image.

    PnP on a board seen from 1.5 m is weakest in its tilt and along the viewing direction; the
    thousands of depth pixels on the board fix exactly those.  A plane n . x = d is fitted (least
    squares, 3-sigma outliers dropped) to the depth points inside the board, inset by one square so
    silhouette (flying) pixels stay out; the pose is tilted by the smallest rotation taking its
    normal onto the plane's, about the board centre, and moved along the normal onto the plane.
    The in-plane position and rotation stay PnP's: the corners fix those well.

    Args:
        pose: from :func:`detect_board`.
        depth_mm: (H, W) uint16 depth aligned to the image the pose came from, millimetres.
    Returns:
        The refined pose.  The input pose when too few depth pixels fall
        on the board.
    """
    import cv2

    cols, rows = spec.squares
    sq = spec.square_m
    inset = np.array(
        [[sq, sq, 0], [(cols - 1) * sq, sq, 0], [(cols - 1) * sq, (rows - 1) * sq, 0], [sq, (rows - 1) * sq, 0]]
    )
    rvec, _ = cv2.Rodrigues(pose.rotation)
    poly, _ = cv2.projectPoints(inset, rvec, pose.translation, camera_matrix, None)
    mask = np.zeros(depth_mm.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(poly.reshape(-1, 2)).astype(np.int32), 1)
    v, u = np.nonzero((mask > 0) & (depth_mm > 0))
    if len(u) < 200:
        return pose
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    K = camera_matrix
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    n = pose.rotation[:, 2]  # board z axis in the camera frame: the plane normal
    keep = np.ones(len(pts), dtype=bool)
    for _ in range(3):
        c = pts[keep].mean(0)
        _, _, vt = np.linalg.svd(pts[keep] - c, full_matrices=False)
        n_fit = vt[2] * np.sign(vt[2] @ n)
        r = (pts - c) @ n_fit
        sigma = max(np.std(r[keep]), 1e-4)
        keep = np.abs(r) < 3 * sigma
    d = float(c @ n_fit)
    # Tilt the board onto the fitted normal (the smallest rotation taking n to n_fit) about its
    # centre, then move it along the normal onto the plane.
    axis = np.cross(n, n_fit)
    sin = np.linalg.norm(axis)
    tilt = rodrigues(axis / sin * np.arctan2(sin, float(n @ n_fit))) if sin > 1e-12 else np.eye(3)
    centre_board = np.array([cols * sq / 2, rows * sq / 2, 0.0])
    centre_cam = pose.rotation @ centre_board + pose.translation
    R = tilt @ pose.rotation
    centre_cam = centre_cam + (d - n_fit @ centre_cam) * n_fit
    t = centre_cam - R @ centre_board
    return BoardPose(
        R,
        t,
        pose.rms_px,
        pose.corners,
        plane=(n_fit, d),
        object_points=pose.object_points,
        image_points=pose.image_points,
    )


def _rotation_axis(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit axis and angle (radians, >= 0) of a rotation matrix."""
    angle = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(w)
    if n < 1e-9:
        return np.zeros(3), 0.0
    return w / n, angle


def axis_from_poses(poses: list[BoardPose], spec: BoardSpec, min_angle_deg: float = 5.0) -> AxisCalibration:
    """Recover the turntable axis from board poses at several platter angles (see module doc).

    Raises:
        ValueError: fewer than 3 views, or the views do not span enough rotation to tell the axis.
    """
    if len(poses) < 3:
        raise ValueError(f"need the board at 3 or more platter angles, got {len(poses)} usable views")
    axes, weights, rows, rhs = [], [], [], []
    for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
            Rij = poses[j].rotation @ poses[i].rotation.T
            w, angle = _rotation_axis(Rij)
            if np.degrees(angle) < min_angle_deg:
                continue
            axes.append(w)
            weights.append(np.sin(angle / 2))  # small relative turns give noisy axes
            rows.append(np.eye(3) - Rij)
            rhs.append(poses[j].translation - Rij @ poses[i].translation)
    if len(axes) < 2:
        raise ValueError(f"the views span too little rotation (need pairs more than {min_angle_deg} degrees apart)")
    axes = np.array(axes)
    # Align signs (a pair turned the other way gives -w), then average.
    ref = axes[np.argmax(weights)]
    axes *= np.sign(axes @ ref)[:, None]
    w = (axes * np.array(weights)[:, None]).sum(0)
    w /= np.linalg.norm(w)
    # The axis points up out of the platter: the board's "up" (-y of the board, which is printed
    # upright) has a positive component along it.
    board_up = -poses[0].rotation[:, 1]
    if board_up @ w < 0:
        w = -w
    if all(p.plane is not None for p in poses):
        w, c_perp, residual = _axis_from_planes(poses, w)
        return _finish(poses, spec, w, c_perp, residual)
    A = np.concatenate(rows)
    b = np.concatenate(rhs)
    # Least squares with the along-axis component pinned: c = c_perp + s w, fix s afterwards.
    P = np.eye(3) - np.outer(w, w)
    c_perp, *_ = np.linalg.lstsq(A @ P, b, rcond=None)
    c_perp = P @ c_perp
    residual = float(np.sqrt(np.mean((A @ c_perp - b) ** 2)) * 1000)
    return _finish(poses, spec, w, c_perp, residual)


def _axis_from_planes(poses: list[BoardPose], w_guess: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Axis from the board planes the depth images give (thousands of points each, so far
    steadier than the corners' PnP translation).

    The board turns about the axis, so its plane normals n_i all lie in the plane normal to the
    axis: w is the direction least present in the differences n_i - n_j.  The board is rigid on the
    platter, so its plane keeps one signed distance rho from the axis:  n_i . c - d_i = -rho for
    every view, linear in (c, rho); c is taken normal to w here (its height is set later).
    Returns (w, c_perp, RMS of the plane equations in mm).
    """
    normals = np.array([p.plane[0] for p in poses])
    offsets = np.array([p.plane[1] for p in poses])
    diffs = (normals[:, None, :] - normals[None, :, :]).reshape(-1, 3)
    _, _, vt = np.linalg.svd(diffs, full_matrices=False)
    w_planes = vt[-1] * np.sign(vt[-1] @ w_guess)
    # The relative rotations (corners and planes together) and the plane normals alone err
    # differently; their mean is steadier than either on the virtual booth.
    w = w_planes + w_guess
    w /= np.linalg.norm(w)
    # Unknowns (c, rho); one more row pins c . w = 0.
    A = np.c_[normals, np.ones(len(poses))]
    A = np.r_[A, np.r_[w, 0.0][None, :]]
    b = np.r_[offsets, 0.0]
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c_perp = sol[:3] - (sol[:3] @ w) * w
    residual = float(np.sqrt(np.mean((A[:-1] @ sol - b[:-1]) ** 2)) * 1000)
    return w, c_perp, residual


def _finish(
    poses: list[BoardPose], spec: BoardSpec, w: np.ndarray, c_perp: np.ndarray, residual: float
) -> AxisCalibration:
    # Level with the board's bottom edge (board y = rows * square, in board coordinates).
    bottom = np.array([0.0, spec.squares[1] * spec.square_m, 0.0])
    bottoms = np.array([p.rotation @ bottom + p.translation for p in poses])
    s = float(np.mean((bottoms - c_perp) @ w))
    centre = c_perp + s * w
    # Platter angles of the views relative to the first, signed about w.
    angles = []
    for p in poses:
        ax, ang = _rotation_axis(p.rotation @ poses[0].rotation.T)
        angles.append(float(np.degrees(ang) * (1 if ax @ w >= 0 else -1)))
    return AxisCalibration(direction=w, centre=centre, residual_mm=residual, views=len(poses), angles_deg=angles)


def refine_axis(
    poses: list[BoardPose],
    platter_deg: list[float],
    camera_matrix: np.ndarray,
    spec: BoardSpec,
    initial: AxisCalibration,
    pixel_sigma: float = 0.3,
    depth_sigma_m: float = 0.001,
) -> AxisCalibration:
    """All views at once: the axis, the board on the platter, and the platter angles the turntable
    reports, fitted to every detected corner (and each view's depth plane) together.

    The pairwise estimate (:func:`axis_from_poses`) takes each view's PnP pose as given and
    averages what pairs of them imply; each pose's own error (PnP is weakest in tilt and depth)
    goes straight into the axis.  Here the views share one model: with the axis (w, c) in the
    camera frame, the board's pose at the first view (R_0, t_0), and the platter angle phi_i of
    view i relative to the first (from the motor, signed about w),

        R_i = Rot(w, phi_i) R_0,      t_i = c + Rot(w, phi_i) (t_0 - c)

    and the parameters minimise (``scipy.optimize.least_squares``)

        sum_i sum_k |pi(K (R_i X_k + t_i)) - u_ik|^2 / sigma_px^2
      + sum_i sum_q (n_i . (R_i Q_q + t_i) - d_i)^2 / sigma_d^2

    with X_k the board corners seen in view i at pixels u_ik (``object_points``,
    ``image_points``), (n_i, d_i) the plane fitted to the depth on the board (when there is one)
    and Q_q the board's four inset corners.  Ten unknowns: w (2, tangent to the initial axis),
    c (2, normal to it: its height along the axis is fixed by the board's bottom edge, as in
    :func:`axis_from_poses`), R_0 (3), t_0 (3).

    Args:
        poses: board views with ``object_points`` and ``image_points`` (from :func:`detect_board`).
        platter_deg: (V,) the turntable's angle at each view, degrees (any zero).
        camera_matrix: (3, 3) K.
        initial: the pairwise estimate to start from.
        pixel_sigma, depth_sigma_m: the corner and depth-plane noise, which weigh the two terms.
    Returns:
        The refined calibration; ``residual_mm`` is the RMS distance of the corners' rays from
        the model's corners at their depth, millimetres.
    """
    from scipy.optimize import least_squares

    if len(poses) != len(platter_deg):
        raise ValueError(f"{len(poses)} views but {len(platter_deg)} platter angles")
    if any(p.object_points is None or p.image_points is None for p in poses):
        raise ValueError("every view needs its detected corners (object_points, image_points)")
    K = np.asarray(camera_matrix, float)
    w0 = initial.direction / np.linalg.norm(initial.direction)
    # The turntable's angles turn the board about +w or -w depending on the motor's direction
    # of positive rotation; the pairwise estimate's own angles tell which.
    told = np.asarray(platter_deg, float) - platter_deg[0]
    sign = 1.0 if float(np.dot(told, initial.angles_deg)) >= 0 else -1.0
    phi = np.radians(sign * told)
    e1 = np.cross(w0, [1.0, 0.0, 0.0] if abs(w0[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(w0, e1)
    c0 = initial.centre - (initial.centre @ w0) * w0
    R00, t00 = poses[0].rotation, poses[0].translation
    cols, rows = spec.squares
    sq = spec.square_m
    inset = np.array(
        [[sq, sq, 0], [(cols - 1) * sq, sq, 0], [(cols - 1) * sq, (rows - 1) * sq, 0], [sq, (rows - 1) * sq, 0]]
    )

    def unpack(x):
        w = w0 + x[0] * e1 + x[1] * e2
        w /= np.linalg.norm(w)
        c = c0 + x[2] * e1 + x[3] * e2
        R0 = rodrigues(x[4:7]) @ R00
        t0 = t00 + x[7:10]
        return w, c, R0, t0

    def view(i, w, c, R0, t0):
        Ri = rodrigues(w * phi[i])
        return Ri @ R0, c + Ri @ (t0 - c)

    def residuals(x):
        w, c, R0, t0 = unpack(x)
        out = []
        for i, p in enumerate(poses):
            R, t = view(i, w, c, R0, t0)
            P = p.object_points @ R.T + t
            uv = P[:, :2] / P[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            out.append(((uv - p.image_points) / pixel_sigma).ravel())
            if p.plane is not None:
                n, d = p.plane
                out.append(((inset @ R.T + t) @ n - d) / depth_sigma_m)
        return np.concatenate(out)

    sol = least_squares(residuals, np.zeros(10), method="lm", x_scale=np.full(10, 1e-3))
    # w stays on the initial axis' side (it moves by a tangent step), so "up out of the platter" holds.
    w, c, R0, t0 = unpack(sol.x)
    refined = []
    ray_err = []
    for i, p in enumerate(poses):
        R, t = view(i, w, c, R0, t0)
        refined.append(BoardPose(R, t, p.rms_px, p.corners, p.plane, p.object_points, p.image_points))
        P = p.object_points @ R.T + t
        uv = P[:, :2] / P[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        ray_err.append(np.linalg.norm(uv - p.image_points, axis=1) * P[:, 2] / K[0, 0])
    return _finish(refined, spec, w, c - (c @ w) * w, float(np.sqrt(np.mean(np.concatenate(ray_err) ** 2)) * 1000))
