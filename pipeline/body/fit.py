"""Fit the statistical body model to a naked scan (Hu et al. 2017, Sec. 5.2, Eq. 4).

Eq. 4 finds the shape coefficients and joint angles that bring the model surface onto the scan:

    (beta*, theta*) = argmin_{beta, theta}  E_data(M(beta, theta), Y) + E_prior(beta, theta)

with, here (symbols -> names):

- M(beta, theta) = T_g LBS(T(beta), J(beta), theta) (Eq. 2, 1, 3 in ``model.py``): ``betas`` (K,),
  ``pose`` (J, 3) axis-angle per joint in its rest bone frame, ``T_g`` = ``global_transform`` (4, 4)
  the rigid placement of the model in the scan frame.
- Y = the scan: ``points`` (N, 3) with ``normals`` (N, 3), metres, +Y up.
- E_data, two-way and point-to-plane, robust:

      E_data = 1/|S| sum_{s in S} rho(n_m(s) . (v_m(s) - y_s))            scan -> model
             + 1/|M| sum_{i in M} c_i rho(n_y(i) . (v_i - y_y(i)))         model -> scan

  S a subsample of scan points, m(s) the model vertex closest to y_s, n_m its normal; M the model
  vertices whose closest scan point y_y(i) lies within ``max_match`` and faces the same way
  (n_i . n_y > cos ``max_normal_angle``), so holes in the scan (soles, top of the head, armpits)
  pull on nothing; c_i a per-part confidence (hands: their fingers are not fitted).
  rho(r) = r^2 sigma^2 / (r^2 + sigma^2) is Geman-McClure, minimised by iteratively reweighted least
  squares with weights (sigma^2 / (r^2 + sigma^2))^2, sigma annealed coarse to fine.
- E_prior = lambda_beta |beta|^2 + sum_j theta_j^T diag(lambda_j) theta_j: beta ~ N(0, I) over the
  training population; per-joint weights let the arms range from the A-pose to a T-pose while the
  spine, neck and feet stay near rest, and twist about a bone (its local Y) costs more than swing.

Minimised by Levenberg-Marquardt with analytic derivatives of the skinned vertices:

- joint j turned by a small world rotation omega_j about its centre c_j moves vertex i by
  omega_j x q_ij with q_ij = sum_{k in sub(j)} w_ik (A_k v_i) - W_ij c_j, W_ij = sum_{k in sub(j)}
  w_ik (the weight of the subtree below j); then d(n . v_i)/d omega_j = q_ij x n.
- the skinned vertex is linear in beta for fixed rotations: v_i = sum_k w_ik (R_k (T_i(beta) -
  J_k(beta)) + c_k(beta)), c_k = c_parent + R_parent (J_k - J_parent), so dv/dbeta is exact.
- the global rotation acts about the model's centroid, the translation directly.

The schedule is coarse to fine: (0) units, up axis, floor, facing and stature from the scan's extent
and principal axes, shape initialised to the stature; (1) placement and shape with the major joints
(spine, shoulders, elbows, hips, knees), from several arm elevations (A-pose to T-pose) and both
facings, keeping the best; (2) all body joints (fingers stay at rest: a scan does not resolve them).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.sparse
import scipy.spatial
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from pipeline.body.model import BodyModel
from pipeline.geometry import rodrigues
from pipeline.progress import Progress, Work


class FitError(ValueError):
    """The scan cannot be fitted: wrong units or axes, too few points, or not a person.  The message says why and what to do."""


class FitRefused(FitError):
    """The fit ran but its result is not a person on this scan (residuals too large).

    Attributes:
        attempt: the best :class:`FitResult` found, with its residuals, so the operator can see
            what went wrong (``station.body`` writes it as the attempt folder).
        reason: the message without advice, one line.
    """

    def __init__(self, message: str, attempt: FitResult):
        super().__init__(message)
        self.attempt = attempt
        self.reason = message


MAJOR_JOINTS = (
    "spine_01", "spine_02", "clavicle_l", "clavicle_r", "upperarm_l", "upperarm_r", "lowerarm_l", "lowerarm_r",
    "thigh_l", "thigh_r", "calf_l", "calf_r",
)  # fmt: skip
ALL_JOINTS = MAJOR_JOINTS + (
    "pelvis", "spine_03", "neck_01", "head", "hand_l", "hand_r", "foot_l", "foot_r", "ball_l", "ball_r",
)  # fmt: skip

# Pose prior lambda_j per joint (swing, on the bone's local X and Z) and the extra factor on twist (local Y).
_POSE_PRIOR = {
    "pelvis": 0.02, "spine_01": 0.02, "spine_02": 0.02, "spine_03": 0.04, "neck_01": 0.02, "head": 0.01,
    "clavicle_l": 0.05, "clavicle_r": 0.05, "upperarm_l": 0.0005, "upperarm_r": 0.0005,
    "lowerarm_l": 0.002, "lowerarm_r": 0.002, "hand_l": 0.1, "hand_r": 0.1,
    "thigh_l": 0.002, "thigh_r": 0.002, "calf_l": 0.004, "calf_r": 0.004,
    "foot_l": 0.02, "foot_r": 0.02, "ball_l": 0.05, "ball_r": 0.05,
}  # fmt: skip
_TWIST_FACTOR = 4.0
# Largest rotation from rest a fit may give a joint, radians: where a hand lies on the thigh (fused
# into one surface in a scan) the data term can fold the hand back over the wrist.
_JOINT_LIMITS = {"hand_l": 1.0, "hand_r": 1.0, "head": 1.2, "neck_01": 0.8, "ball_l": 0.8, "ball_r": 0.8}
_K_NEAREST = 6
_MAX_JOINT_STEP = 0.2  # radians per iteration


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """How the fit runs.

    Attributes:
        points_start, points_coarse, points_fine: (scan points, model vertices) used for the two
            terms when choosing the start, in stage 1 and in stage 2 (fixed random subsets).
        max_match: model -> scan pairs farther apart than this are ignored (holes), metres.
        max_normal_angle: ... or whose normals differ by more than this, degrees.
        shape_prior: lambda_beta, m^2 (the data term is a mean squared distance, m^2: 1e-8 makes
            one standard deviation of shape cost as much as a mean residual of 0.1 mm).
        pose_prior: lambda_j of a joint with relative weight 1 (``_POSE_PRIOR``), m^2 per rad^2.
        stage1_iterations, stage2_iterations, hand_iterations: LM iterations per stage (the hands
            join for the last few).
        sigma_coarse, sigma_fine: Geman-McClure scale in stage 1 and at the end of stage 2, metres.
        arm_elevations: stage-0 arm poses, degrees the upper arms are raised above the rest A-pose
            (-37 would be hanging at the sides, 48 a T-pose; a -35 start fitted an in-sample A-pose scan with its arms at its sides, refused: -20 and stage 1 take them down).
        starts: how many stage-0 starts stage 1a fits briefly: half at the best heading (scored by
            the share of the scan a posed model explains), half at its reverse, each with the arm
            elevations that explain most.
        max_points: a larger scan is fitted to a random subset of this many points.
        rose_margin: a compass heading replaces the principal axes' only when it explains this
            much more of the scan (a share).
        max_residual_p90_mm: a fit whose 90th-percentile scan -> model distance is larger fails
            (the scan is not a person, or not one the model can represent).
        min_inliers: ... or where fewer scan points than this share lie within 2 cm of the body.
        seed: the scan subsample.
    """

    points_start: tuple[int, int] = (1500, 1500)
    points_coarse: tuple[int, int] = (3000, 3000)
    points_fine: tuple[int, int] = (5000, 6000)
    max_match: float = 0.05
    max_normal_angle: float = 60.0
    shape_prior: float = 1e-8
    pose_prior: float = 1e-5
    stage1_iterations: int = 10
    stage2_iterations: int = 10
    hand_iterations: int = 3
    sigma_coarse: float = 0.03
    sigma_fine: float = 0.006
    arm_elevations: tuple[float, ...] = (-20.0, 0.0, 25.0, 50.0)
    starts: int = 6
    max_points: int = 200_000
    rose_margin: float = 0.05
    max_residual_p90_mm: float = 25.0
    min_inliers: float = 0.85
    seed: int = 0


@dataclasses.dataclass
class FitResult:
    """The fitted model M(beta, theta) in the scan frame.

    Attributes:
        betas: (K,) shape coefficients.
        pose: (J, 3) axis-angle per joint in its rest bone frame, radians.
        global_transform: (4, 4) rigid placement of the model (Root at the origin) in the scan frame.
        vertices: (V, 3) fitted model surface in the scan frame, metres.
        joints: (J, 3) fitted joint centres in the scan frame (Eq. 1 on the fitted shape, posed).
        residuals: scan -> model and model -> scan distances (mm: mean, median, p90, p95), the
            share of scan points within 1 and 2 cm, the share of model vertices matched.
        stages: one record per stage (iterations, cost, seconds, chosen start).
        warnings: what was converted or looked suspicious.
        seconds: total fitting time (wall clock).
        cpu_seconds: the CPU time this process spent on it (all threads): on a shared, busy machine
            a truer figure of the work than the wall clock.
        vertex_residuals: (V,) float32 distance from each fitted vertex to the closest scan point, metres.
    """

    betas: np.ndarray
    pose: np.ndarray
    global_transform: np.ndarray
    vertices: np.ndarray
    joints: np.ndarray
    residuals: dict
    stages: list[dict]
    warnings: list[str]
    seconds: float
    cpu_seconds: float = 0.0
    vertex_residuals: np.ndarray | None = None


# ---- input checks and the coarse placement ---------------------------------------------------


def prepare_scan(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Check units and up axis of a scan and bring it to metres, +Y up.

    Args:
        points: (N, 3) scan points as read from the file.
    Returns:
        (N, 3) float64 points in metres with +Y up, the (4, 4) transform applied, and warnings that say
        what was converted.
    Raises:
        FitError: empty, non-finite, or a size no person has in any unit.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise FitError(
            f"the scan has no points (got an array of shape {p.shape}); give a mesh or point cloud of a person"
        )
    if not np.all(np.isfinite(p)):
        raise FitError(
            f"the scan has {int((~np.isfinite(p)).any(1).sum())} points with NaN or inf coordinates; clean the file first"
        )
    if len(p) < 500:
        raise FitError(f"the scan has only {len(p)} points; a body scan needs thousands")
    warnings: list[str] = []
    T = np.eye(4)
    extent = p.max(0) - p.min(0)
    size = extent.max()
    for unit, factor in (("millimetres", 1e-3), ("centimetres", 1e-2)):
        if 0.9 < size * factor < 2.6 and size > 5.0:
            warnings.append(
                f"the scan is {size:.0f} units tall: read as {unit} and converted to metres (give metres to silence this)"
            )
            T = np.diag([factor, factor, factor, 1.0]) @ T
            p = p * factor
            extent = extent * factor
            size = extent.max()
            break
    if not 0.9 < size < 2.6:
        raise FitError(
            f"the scan spans {size:.3g} units at its largest; a standing person is 0.9-2.6 m tall. "
            "Give the scan in metres (or millimetres/centimetres, which are detected)"
        )
    up = int(np.argmax(extent))
    if up != 1:
        # A standing person is tallest along the up axis; arms in a T-pose can be as wide as tall, so
        # only convert when height clearly dominates.
        if extent[up] > 1.15 * extent[1]:
            name = "XYZ"[up]
            if up == 2:  # Z-up (Blender, anny): (x, y, z) -> (x, z, -y)
                R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
            else:  # X-up: (x, y, z) -> (-y, x, z)
                R = np.array([[0.0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]])
            warnings.append(
                f"the scan is tallest along {name}: read as {name}-up and turned to +Y up (give +Y up to silence this)"
            )
            p = p @ R.T
            T4 = np.eye(4)
            T4[:3, :3] = R
            T = T4 @ T
    return p, T, warnings


def _facing_candidates(points: np.ndarray) -> list[float]:
    """Yaw angles (radians about +Y) that could turn the model's front (+Z) toward the scan's front.

    The shoulders and the spread arms make left-right the widest horizontal direction of a standing
    person, so the front is perpendicular to the first principal axis of the horizontal spread; the
    sign is ambiguous from the extent alone, so both are returned, the one the feet point to first
    (toes lie in front of the ankles).
    """
    y = points[:, 1]
    h = y.max() - y.min()
    upper = points[y > y.min() + 0.55 * h][:, [0, 2]]
    c = upper - upper.mean(0)
    evals, evecs = np.linalg.eigh(c.T @ c)
    side = evecs[:, 1]  # widest: left-right
    front = np.array([-side[1], side[0]])  # (x, z) perpendicular
    feet = points[y < y.min() + 0.04 * h][:, [0, 2]]
    shins = points[(y > y.min() + 0.12 * h) & (y < y.min() + 0.25 * h)][:, [0, 2]]
    if len(feet) > 20 and len(shins) > 20 and (feet.mean(0) - shins.mean(0)) @ front < 0:
        front = -front
    yaw = float(np.arctan2(front[0], front[1]))  # model +Z turned by yaw about +Y lands on front
    return [yaw, yaw + np.pi]


# ---- the model and its derivatives -------------------------------------------------------


class _Problem:
    """Model evaluation and analytic Jacobians for one fit (see the module docstring)."""

    def __init__(self, model: BodyModel, points: np.ndarray, normals: np.ndarray, settings: FitSettings):
        self.m = model
        self.s = settings
        self.points = points
        self.normals = normals
        self.tree = scipy.spatial.cKDTree(points)
        rng = np.random.default_rng(settings.seed)
        # Fixed random orders: a stage that uses n points takes the first n, so coarse stages are cheap.
        self.scan_order = rng.permutation(len(points))
        self.model_order = rng.permutation(model.n_vertices)
        J = model.n_joints
        anc = np.zeros((J, J), dtype=bool)  # anc[k, j]: j is k or an ancestor of k
        for k in range(J):
            j = k
            while j >= 0:
                anc[k, j] = True
                j = model.parents[j]
        self.anc = anc.astype(np.float64)
        dense = np.zeros((model.n_vertices, J))
        np.add.at(dense, (np.arange(model.n_vertices)[:, None], model.skin_indices), model.skin_weights)
        self.dense_weights = dense  # (V, J)
        conf = np.ones(model.n_vertices)
        conf[model.part_mask("hand_l", "hand_r")] = 0.3
        self.confidence = conf
        self.faces = model.faces
        F = len(model.faces)
        self.incidence = scipy.sparse.csr_matrix(
            (np.ones(3 * F), (model.faces.T.ravel(), np.tile(np.arange(F), 3))), shape=(model.n_vertices, F)
        )  # (V, F): sums face normals onto vertices
        self.shape_dirs = model.shape_dirs  # (K, V, 3)
        self.joint_dirs = np.einsum("jv,kvc->kjc", model.mvc, model.shape_dirs)  # dJ/dbeta (K, J, 3)

    # state: betas (K,), pose (J, 3), R_g (3, 3), t (3,)
    def evaluate(self, betas, pose, Rg, t):
        m = self.m
        rest = m.shape(betas)
        Jr = m.joints(betas)
        G = m.joint_transforms(pose, Jr)
        A = m.skinning_matrices(G, Jr)
        v = m.skin(rest, A)
        vw = v @ Rg.T + t
        return {"rest": rest, "J": Jr, "G": G, "A": A, "v": v, "vw": vw}

    def vertex_normals(self, vw: np.ndarray) -> np.ndarray:
        tri = vw[self.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n = self.incidence @ fn
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def jacobian_rows(
        self, ev: dict, Rg: np.ndarray, joints, centre: np.ndarray, vid: np.ndarray, n: np.ndarray
    ) -> np.ndarray:
        """d r / d params for point-to-plane residuals r = n . (v_w[vid] - y).

        Args:
            vid: (N,) model vertex per residual.  n: (N, 3) the residual's plane normal (world).
        Returns:
            (N, P) with params [omega_g (3), t (3), beta (K), omega_j (3 per joint in ``joints``)].
        """
        m = self.m
        K, J = m.n_shape, m.n_joints
        N = len(vid)
        Wd = self.dense_weights[vid]  # (N, J) skin weights w_ik, dense
        G, A = ev["G"], ev["A"]
        Rw, c = G[:, :3, :3], G[:, :3, 3]
        jl = np.asarray(joints, dtype=np.int64)
        rows = np.empty((N, 6 + K + 3 * len(jl)))
        # global rotation about `centre`: d v = omega x (v - centre), so d r / d omega = (v - centre) x n
        rows[:, 0:3] = np.cross(ev["vw"][vid] - centre, n)
        rows[:, 3:6] = n
        # shape: v_i = sum_k w_ik (R_k (T_i - J_k) + c_k) with c_k linear in J (see the module docstring)
        dJ = self.joint_dirs  # (K, J, 3)
        dc = np.empty_like(dJ)
        for level in m._topo_levels:
            par = m.parents[level]
            if par[0] < 0:
                dc[:, level] = dJ[:, level]
            else:
                dc[:, level] = dc[:, par] + np.einsum("jab,kjb->kja", Rw[par], dJ[:, level] - dJ[:, par])
        u = dc - np.einsum("jab,kjb->kja", Rw, dJ)  # (K, J, 3)
        n_pre = n @ Rg  # R_g^T n, row-wise
        Rblend = (Wd @ Rw.reshape(J, 9)).reshape(N, 3, 3)  # sum_k w_ik R_k
        rn = np.einsum("nab,na->nb", Rblend, n_pre)  # Rblend^T n_pre
        ub = (Wd @ u.transpose(1, 0, 2).reshape(J, 3 * K)).reshape(N, K, 3)  # sum_k w_ik u_k
        rows[:, 6 : 6 + K] = np.einsum("nb,knb->nk", rn, self.shape_dirs[:, vid]) + np.einsum("nkc,nc->nk", ub, n_pre)
        if len(jl):
            # joints: omega_j (world) about c_j moves v by omega x q_ij, so d r / d omega_j = q_ij x n
            rest_h = np.c_[ev["rest"][vid], np.ones(N)]  # (N, 4)
            Av = (rest_h @ A.reshape(J * 3, 4).T).reshape(N, J, 3)  # A_k v_i for every joint k, pre-global
            WAv = (Wd[:, :, None] * Av).transpose(0, 2, 1).reshape(N * 3, J)
            Pq = (WAv @ self.anc[:, jl]).reshape(N, 3, len(jl)).transpose(0, 2, 1)  # sum_{k in sub j} w_ik A_k v_i
            W = Wd @ self.anc[:, jl]  # (N, Jo) weight of the subtree below j
            q = (Pq - W[..., None] * c[jl]) @ Rg.T  # (N, Jo, 3) world
            rows[:, 6 + K :] = np.cross(q, n[:, None, :]).reshape(N, -1)
        return rows

    def apply(self, state, delta: np.ndarray, joints, ev: dict, centre: np.ndarray):
        """Retraction: the parameter update ``delta`` (P,) applied to ``state``."""
        betas, pose, Rg, t = state
        K = self.m.n_shape
        Rd = rodrigues(delta[:3])
        Rg2 = Rd @ Rg
        t2 = Rd @ (t - centre) + centre + delta[3:6]
        betas2 = betas + delta[6 : 6 + K]
        pose2 = pose.copy()
        G = ev["G"]
        O = self.m.rest_rotations
        for n, j in enumerate(joints):
            wv = delta[6 + K + 3 * n : 9 + K + 3 * n]
            step = np.linalg.norm(wv)
            if step > _MAX_JOINT_STEP:  # a trust region per joint: one step never swings a limb far
                wv = wv * (_MAX_JOINT_STEP / step)
            p = self.m.parents[j]
            Rp = G[p, :3, :3] if p >= 0 else np.eye(3)
            a = Rp.T @ (Rg.T @ wv)  # the world increment as a rotation in the parent's frame
            pose2[j] = (Rotation.from_rotvec(O[j].T @ a) * Rotation.from_rotvec(pose[j])).as_rotvec()
        return betas2, pose2, Rg2, t2

    def pose_prior_rows(self, state, joints, ev, scale: float):
        """Residuals sqrt(lambda_j) theta_j and their approximate Jacobian d theta_j / d omega_j = O_j^T R_p^T R_g^T."""
        betas, pose, Rg, t = state
        K = self.m.n_shape
        P = 6 + K + 3 * len(joints)
        r = [np.zeros(0)]
        Jr = [np.zeros((0, P))]
        G = ev["G"]
        O = self.m.rest_rotations
        for n, j in enumerate(joints):
            lam = _POSE_PRIOR[self.m.joint_names[j]] * scale
            wdiag = np.sqrt(lam * np.array([1.0, _TWIST_FACTOR, 1.0]))
            p = self.m.parents[j]
            Rp = G[p, :3, :3] if p >= 0 else np.eye(3)
            D = O[j].T @ Rp.T @ Rg.T
            row = np.zeros((3, P))
            row[:, 6 + K + 3 * n : 9 + K + 3 * n] = wdiag[:, None] * D
            r.append(wdiag * pose[j])
            Jr.append(row)
        return np.concatenate(r), np.vstack(Jr)

    def correspondences(self, vw: np.ndarray, nv: np.ndarray, n_scan: int, n_model: int):
        """Pairs at the current model surface: (scan index, model vertex) both ways.

        Each point takes the closest of its ``_K_NEAREST`` neighbours on the other surface that faces
        the same way: where two surfaces are close (an arm against the torso, the thighs), the
        nearest point is often on the wrong one, whose normal points the other way.
        """
        s = self.s
        cos_max = np.cos(np.radians(s.max_normal_angle))

        def compatible(d, idx, n_from, n_to_all):
            ok = np.isfinite(d)
            cos = np.einsum("nc,nkc->nk", n_from, n_to_all[np.where(ok, idx, 0)])
            ok &= cos > cos_max
            first = np.argmax(ok, axis=1)
            rows = np.arange(len(idx))
            return ok[rows, first], idx[rows, first]

        sj = self.scan_order[:n_scan]
        d, vi = scipy.spatial.cKDTree(vw).query(
            self.points[sj], k=_K_NEAREST, distance_upper_bound=s.max_match, workers=2
        )
        ok1, vi = compatible(d, vi, self.normals[sj], nv)
        mi = self.model_order[:n_model]
        d, si = self.tree.query(vw[mi], k=_K_NEAREST, distance_upper_bound=s.max_match, workers=2)
        ok2, si = compatible(d, si, nv[mi], self.normals)
        return (sj[ok1], vi[ok1]), (mi[ok2], si[ok2])

    def chamfer(self, vw: np.ndarray, points: tuple[int, int], cap: float = 0.05) -> float:
        """Mean two-way point-to-point distance (each capped at ``cap``), metres."""
        sj = self.scan_order[: points[0]]
        d1, _ = scipy.spatial.cKDTree(vw).query(self.points[sj], workers=2)
        d2, _ = self.tree.query(vw[self.model_order[: points[1]]], workers=2)
        return float(np.minimum(d1, cap).mean() + np.minimum(d2, cap).mean())

    def residuals(self, vw, nv, pairs):
        (sj, vi), (mi, si) = pairs
        r1 = np.einsum("nc,nc->n", nv[vi], vw[vi] - self.points[sj])
        r2 = np.einsum("nc,nc->n", self.normals[si], vw[mi] - self.points[si])
        return r1, r2


def _within_limits(model: BodyModel, state):
    """The state with each joint of ``_JOINT_LIMITS`` rotated back to its limit where it went past it."""
    betas, pose, Rg, t = state
    for name, limit in _JOINT_LIMITS.items():
        j = model.joint_index(name)
        angle = np.linalg.norm(pose[j])
        if angle > limit:
            pose = pose.copy()
            pose[j] *= limit / angle
    return betas, pose, Rg, t


def _robust_weights(r: np.ndarray, sigma: float) -> np.ndarray:
    return (sigma**2 / (r**2 + sigma**2)) ** 2


def _gm_cost(r: np.ndarray, sigma: float) -> float:
    return float(np.sum(r**2 * sigma**2 / (r**2 + sigma**2)))


def _initial_betas(model: BodyModel, stature: float) -> np.ndarray:
    """Minimum-norm shape coefficients giving the model this stature (height is linear in beta at the crown vertex)."""
    top = int(np.argmax(model.template[:, 1]))
    g = model.shape_dirs[:, top, 1]  # d stature / d beta
    h0 = model.template[top, 1]
    b = (stature - h0) * g / (g @ g)
    return np.clip(b, -3.0, 3.0)


def _arm_raise_pose(model: BodyModel, degrees: float) -> np.ndarray:
    pose = np.zeros((model.n_joints, 3))
    z = np.array([0.0, 0.0, 1.0])
    for name, sign in (("upperarm_l", 1.0), ("upperarm_r", -1.0)):
        j = model.joint_index(name)
        pose[j] = model.rest_rotations[j].T @ (z * sign * np.radians(degrees))
    return pose


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """(N, 3) outward unit normals of a standing person's point cloud.

    The direction is the smallest principal axis of the ``k`` nearest neighbours.  Its sign:
    outward from the centre of the point's own cross-section blob (a 5 cm horizontal slice split
    into connected parts on a 2 cm grid, so an arm or a leg is its own blob, not the torso's: the
    whole slice's centre turns an arm's inner side inward); where the normal is nearly vertical
    (crown, soles, shoulders, under a T-pose arm) by local convexity, away from the neighbours'
    centroid; then two rounds of a vote of the neighbours fix isolated flips.
    """
    import scipy.ndimage

    tree = scipy.spatial.cKDTree(points)
    _, nb = tree.query(points, k=k, workers=2)
    mean = points[nb].mean(1)
    q = points[nb] - mean[:, None]
    cov = np.einsum("nkc,nkd->ncd", q, q)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    y0 = points[:, 1].min()
    ybin = np.floor((points[:, 1] - y0) / 0.05).astype(np.int64)
    cell = np.floor((points[:, [0, 2]] - points[:, [0, 2]].min(0)) / 0.02).astype(np.int64)
    grid = np.zeros((ybin.max() + 1, cell[:, 0].max() + 1, cell[:, 1].max() + 1), dtype=bool)
    grid[ybin, cell[:, 0], cell[:, 1]] = True
    # Connected within each slice only: the structure links the two horizontal axes, not Y.
    labels, count = scipy.ndimage.label(grid, structure=np.pad(np.ones((1, 3, 3), bool), ((1, 1), (0, 0), (0, 0))))
    lab = labels[ybin, cell[:, 0], cell[:, 1]]
    cx = np.bincount(lab, points[:, 0], count + 1) / np.maximum(np.bincount(lab, minlength=count + 1), 1)
    cz = np.bincount(lab, points[:, 2], count + 1) / np.maximum(np.bincount(lab, minlength=count + 1), 1)
    out = np.zeros_like(points)
    out[:, 0], out[:, 2] = points[:, 0] - cx[lab], points[:, 2] - cz[lab]
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
    d = np.einsum("nc,nc->n", n, out)
    convex = np.einsum("nc,nc->n", n, points - mean)
    sign = np.where(np.abs(d) > 0.3, np.sign(d), np.sign(convex))
    n *= np.where(sign == 0, 1.0, sign)[:, None]
    for _ in range(2):
        agree = np.einsum("nc,nkc->nk", n, n[nb[:, 1:]])
        n[np.mean(agree < 0, axis=1) > 0.5] *= -1
    return n


def _scored_starts(
    prob: _Problem, model: BodyModel, pts: np.ndarray, betas0: np.ndarray, floor: float, s: FitSettings
) -> list:
    """Starting states for stage 1a, from the scan alone.

    Placement: the model's middle over the scan's horizontal median, its soles on the scan's lowest
    points (so the pelvis may be at the origin or the feet on any floor).  Heading: the two of
    :func:`_facing_candidates` (principal axes, accurate to a few degrees on a standing person), or
    the best of 8 directions 45 degrees apart where one of them explains clearly more
    (``s.rose_margin``), refined in steps of 20, 10 and 5 degrees.  Arms: ``s.arm_elevations``
    (hanging at the sides to a T-pose).  Each combination is posed (no fitting) and scored by the
    share of the scan it explains: scan points within 4 cm of the posed model and model vertices
    within 4 cm of the scan, averaged.  Kept: the heading and its reverse (front and back explain a standing body's
    silhouette almost alike: the short fits of stage 1a tell them apart), each with the
    ``s.starts // 2`` arm elevations that explain most.

    Returns:
        [(explained share, yaw rad, arm elevation deg, state (betas, pose, R_g, t))], best first.
    """
    centre_xz = np.median(pts[:, [0, 2]], axis=0)
    model_centre = np.median(model.shape(betas0), axis=0)  # the Root (origin) is not under the body's middle
    sj = prob.scan_order[: s.points_start[0]]
    mi = prob.model_order[: s.points_start[1]]
    posed = {
        e: prob.evaluate(betas0, _arm_raise_pose(model, e), np.eye(3), np.zeros(3))["vw"] for e in s.arm_elevations
    }

    def score(yaw: float, elev: float) -> tuple:
        Rg = Rotation.from_rotvec([0.0, yaw, 0.0]).as_matrix()
        c = Rg @ model_centre
        t = np.array([centre_xz[0] - c[0], floor, centre_xz[1] - c[2]])
        vw = posed[elev] @ Rg.T + t
        d_sm, _ = scipy.spatial.cKDTree(vw[mi]).query(prob.points[sj], distance_upper_bound=0.04)
        d_ms, _ = prob.tree.query(vw[mi], distance_upper_bound=0.04)
        explained = 0.5 * (np.isfinite(d_sm).mean() + np.isfinite(d_ms).mean())
        return float(explained), float(yaw), elev, (betas0.copy(), _arm_raise_pose(model, elev), Rg, t)

    axes = max((score(yaw, e) for e in s.arm_elevations for yaw in _facing_candidates(pts)), key=lambda x: x[0])
    rose = max((score(yaw, e) for e in s.arm_elevations for yaw in np.arange(8) * np.pi / 4), key=lambda x: x[0])
    best = axes
    if rose[0] > axes[0] + s.rose_margin:
        # The principal axes misled (a body as deep as it is wide, arms held forward): refine the
        # rose's heading by the same score.
        best = rose
        for step in (20.0, 10.0, 5.0):
            best = max([best] + [score(best[1] + np.radians(d), best[2]) for d in (-step, step)], key=lambda x: x[0])
    starts = []
    for yaw in (best[1], best[1] + np.pi):
        at = sorted((score(yaw, e) for e in s.arm_elevations), key=lambda x: -x[0])
        starts += at[: max(1, s.starts // 2)]
    return sorted(starts, key=lambda x: -x[0])


def fit_body(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    model: BodyModel | None = None,
    settings: FitSettings = FitSettings(),
    progress: Progress | None = None,
    init: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> FitResult:
    """Fit M(beta, theta) to a scan (Eq. 4).

    Args:
        points: (N, 3) scan points (mesh vertices or a point cloud), metres, +Y up, feet at the
            bottom; any placement and facing on the floor plane (``prepare_scan`` converts units).
        normals: (N, 3) outward unit normals (estimated from the points when None).
        model: the body model (the committed one when None).
        settings: see :class:`FitSettings`.
        progress: ``progress(fraction, message)`` after each iteration (pipeline.progress; the
            fraction counts iterations, see :data:`ITERATION_COST`), messages "stage 1a (...): ...".
        init: (betas (K,), pose (J, 3), global_transform (4, 4)) to start from instead of the
            coarse stages (a fit of the same person moments ago).
    Returns:
        :class:`FitResult`.
    Raises:
        FitError: too few points, or residuals too large for a person (the message gives them).
    """
    # The normal equations here are small ((5000, 87) Jacobians): BLAS threads only spin and wait
    # on them, which cost 2.6x the CPU time of one thread (10.6 s against 4.0 s on a raw scan) and
    # take a core from the rest of the station.
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_body(points, normals, model, settings, progress, init)


# The time of one Levenberg-Marquardt iteration per stage, in units of a stage-1a iteration
# (1,500 points), as measured here (0.055-0.1 s each, the machine idle to busy): stage 1 (3,000
# points) 1.05-1.4 times that, stage 2 (5,000 / 6,000 points) 1.45-2.1 times; scoring the starts
# (stage 0) and the residuals at the end ("end") about ten iterations' worth each.  The fit's
# progress counts these units, so that its fraction grows evenly with time.
ITERATION_COST = {"0": 10.0, "1a": 1.0, "1": 1.2, "2": 1.7, "end": 10.0}
STAGE_NAMES = {"1a": "choosing the start", "1": "shape and major joints", "2": "all joints"}


def _planned_units(s: FitSettings, starts: int, stage1_runs: int) -> float:
    """The fit's work in iteration units (:data:`ITERATION_COST`): scoring the starts, 3
    iterations of stage 1a per start, ``stage1_runs`` runs of stage 1, stage 2 and the hands."""
    c = ITERATION_COST
    return (c["0"] + starts * 3 * c["1a"] + stage1_runs * s.stage1_iterations * c["1"]
            + (s.stage2_iterations + s.hand_iterations) * c["2"] + c["end"])  # fmt: skip


def _fit_body(points, normals, model, settings, progress, init) -> FitResult:
    t0 = (time.perf_counter(), time.process_time())
    model = model or BodyModel.load()
    s = settings
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 500:
        raise FitError(f"the scan needs at least 500 points as an (N, 3) array; got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise FitError("the scan has NaN or inf coordinates")
    warnings: list[str] = []
    if len(pts) > s.max_points:
        # The fit uses a few thousand points per term: a million-point scan costs only in the
        # normal estimate and the KD-trees, so a fixed random subset is taken.
        keep = np.random.default_rng(s.seed).choice(len(pts), s.max_points, replace=False)
        pts = pts[keep]
        normals = None if normals is None else np.asarray(normals)[keep]
        warnings.append(f"the scan has {len(points)} points: fitted to a random {s.max_points}")
    if normals is None:
        nrm = estimate_normals(pts)
        warnings.append("the scan has no normals: estimated from the points")
    else:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape:
            raise FitError(f"normals must match the points, (N, 3): got {nrm.shape} for {pts.shape}")
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    prob = _Problem(model, pts, nrm, s)
    stature = float(pts[:, 1].max() - pts[:, 1].min())
    floor = float(pts[:, 1].min())
    betas0 = _initial_betas(model, stature)
    stages: list[dict] = []
    K = model.n_shape
    major = [model.joint_index(n) for n in MAJOR_JOINTS]
    every = [model.joint_index(n) for n in ALL_JOINTS]
    no_hands = [j for j in every if model.joint_names[j] not in ("hand_l", "hand_r")]
    # At most 2 x starts // 2 starts, and stage 1 run from up to 3 of them: revised once known.
    work = Work(progress, _planned_units(s, 2 * max(1, s.starts // 2), 3))

    def run(state, joints, iterations, sigmas, stage, points, what=""):
        lam = 1e-3
        cost = np.inf
        for it in range(iterations):
            sigma = sigmas[min(it, len(sigmas) - 1)]
            ev = prob.evaluate(*state)
            nv = prob.vertex_normals(ev["vw"])
            pairs = prob.correspondences(ev["vw"], nv, *points)
            centre = ev["vw"].mean(0)
            r1, r2 = prob.residuals(ev["vw"], nv, pairs)
            (_, vi), (mi, si) = pairs
            a1 = 1.0 / max(len(r1), 1)
            a2 = 1.0 / max(len(r2), 1)
            w1 = a1 * _robust_weights(r1, sigma)
            w2 = a2 * prob.confidence[mi] * _robust_weights(r2, sigma)
            J1 = prob.jacobian_rows(ev, state[2], joints, centre, vi, nv[vi])
            J2 = prob.jacobian_rows(ev, state[2], joints, centre, mi, prob.normals[si])
            H = (J1 * w1[:, None]).T @ J1 + (J2 * w2[:, None]).T @ J2
            g = (J1 * w1[:, None]).T @ r1 + (J2 * w2[:, None]).T @ r2
            P = H.shape[0]
            # priors: lambda_beta |beta|^2 and the pose prior
            Hp = np.zeros((P, P))
            gp = np.zeros(P)
            Hp[6 : 6 + K, 6 : 6 + K] += s.shape_prior * np.eye(K)
            gp[6 : 6 + K] += s.shape_prior * state[0]
            rp, Jp = prob.pose_prior_rows(state, joints, ev, s.pose_prior)
            Hp += Jp.T @ Jp
            gp += Jp.T @ rp

            def total(st, e=None, q=None, rp2=None):
                """E(state) with this iteration's pairs and sigma (reusing what is already computed)."""
                if q is None:
                    e = prob.evaluate(*st)
                    q = prob.residuals(e["vw"], prob.vertex_normals(e["vw"]), pairs)
                    rp2, _ = prob.pose_prior_rows(st, joints, e, s.pose_prior)
                q1, q2 = q
                return (
                    a1 * _gm_cost(q1, sigma) + a2 * float(np.sum(prob.confidence[mi] * q2**2 * sigma**2 / (q2**2 + sigma**2)))
                    + s.shape_prior * float(st[0] @ st[0]) + float(rp2 @ rp2)
                )  # fmt: skip

            cost = total(state, ev, (r1, r2), rp)
            for _ in range(6):
                A = H + Hp + lam * np.diag(np.diag(H + Hp) + 1e-9)
                delta = -np.linalg.solve(A, g + gp)
                cand = _within_limits(model, prob.apply(state, delta, joints, ev, centre))
                c2 = total(cand)
                if c2 < cost:
                    state, cost = cand, c2
                    lam = max(lam / 3, 1e-6)
                    break
                lam *= 5
            work.advance(
                ITERATION_COST[stage], f"stage {stage} ({STAGE_NAMES[stage]}): {what}iteration {it + 1} of {iterations}"
            )
        return state, cost

    if init is not None:
        # A known starting point (the previous scan's fit): straight to the fine stage.
        betas_i, pose_i, T_i = init
        work.revise(work.done + s.stage2_iterations * ITERATION_COST["2"] + ITERATION_COST["end"])
        state = (
            np.asarray(betas_i, float).copy(),
            np.asarray(pose_i, float).copy(),
            np.asarray(T_i)[:3, :3].copy(),
            np.asarray(T_i)[:3, 3].copy(),
        )
        return _finish(
            run(state, every, s.stage2_iterations, [s.sigma_fine], "2", s.points_fine)[0],
            model,
            pts,
            nrm,
            s,
            stages,
            warnings,
            t0,
            work,
        )
    # Stage 0: starts from the scan itself: the floor (lowest points), the centre, the stature;
    # every heading of a compass rose and the two of the principal axes, every arm elevation,
    # scored by how much of the scan each explains, and a few kept that differ.
    t1 = time.perf_counter()
    starts = _scored_starts(prob, model, pts, betas0, floor, s)
    work.revise(_planned_units(s, len(starts), 3))
    work.advance(ITERATION_COST["0"], f"stage 1a ({STAGE_NAMES['1a']}): {len(starts)} starts scored")
    # Stage 1a: from each kept start, a short placement + shape fit (the arms stay as started: freed
    # here, a T-pose-ish arm of a leaning body folded its forearm, 0.81 -> 13.8 mm).
    trials = []
    for k, (explained, yaw, elev, st) in enumerate(starts):
        st1, _ = run(st, [], 3, [s.sigma_coarse], "1a", s.points_start, f"start {k + 1} of {len(starts)}, ")
        # Judge the starts by truncated point-to-point distances: point-to-plane pairs are blind to
        # an arm lying along the torso's side, which is exactly what a wrong start does.
        trials.append((prob.chamfer(prob.evaluate(*st1)["vw"], s.points_start), yaw, elev, explained, st1))
    trials.sort(key=lambda x: x[0])
    # A body turned back to front with its arms at its sides can explain a standing scan about as
    # well after a short fit (a fused in-sample scan chose so, 52.0 against 54.1 mm, and was
    # refused): the best start of the other facing goes through stage 1 too, the better kept.
    t2 = time.perf_counter()
    # Likewise arms hanging at the sides against an A-pose (the arms are a small part of the
    # distance): the best start with arms 30 degrees or more away goes through stage 1 as well.
    turned = lambda t: abs((t[1] - trials[0][1] + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2  # noqa: E731
    other = [
        next((t for t in trials[1:] if turned(t)), None),
        next((t for t in trials[1:] if not turned(t) and abs(t[2] - trials[0][2]) >= 30), None),
    ]
    other = [t for t in other if t is not None]
    work.revise(_planned_units(s, len(starts), 1 + len(other)))
    if other:
        finals = []
        for k, t in enumerate([trials[0], *other]):
            st2, c2 = run(t[4], major, s.stage1_iterations, [s.sigma_coarse, 0.02, 0.015], "1", s.points_coarse,
                          f"start {k + 1} of {1 + len(other)}, ")  # fmt: skip
            vw = prob.evaluate(*st2)["vw"]
            d, _ = scipy.spatial.cKDTree(vw).query(prob.points[prob.scan_order[: s.points_coarse[0]]], workers=2)
            # Kept by the share of the scan explained within 2 cm (what refuses a fit), then the distance.
            finals.append((-round(float(np.mean(d < 0.02)), 2), prob.chamfer(vw, s.points_coarse), t, st2, c2))
        finals.sort(key=lambda x: x[:2])
        finals = [f[1:] for f in finals]
        trials = [finals[0][1]] + [t for t in trials if t is not finals[0][1]]
        stage1 = (finals[0][2], finals[0][3])
    else:
        stage1 = None
    best_cost, yaw, elev, explained, state = trials[0]
    stages.append({"stage": "1a start", "starts": len(trials), "facing_deg": round(float(np.degrees(yaw)) % 360, 1),
                   "arm_elevation_deg": elev, "explained_at_start": round(explained, 3), "cost": best_cost,
                   "tried": [{"facing_deg": round(float(np.degrees(t[1])) % 360, 1), "arm_elevation_deg": t[2], "explained": round(t[3], 3),
                              "chamfer_mm": round(1000 * t[0], 1)} for t in trials],
                   "seconds": round(time.perf_counter() - t1, 2)})  # fmt: skip
    # Stage 1b: shape and major joints (already run for both facings when there were two).
    t1 = time.perf_counter()
    if stage1 is None:
        state, c = run(state, major, s.stage1_iterations, [s.sigma_coarse, 0.02, 0.015], "1", s.points_coarse)
    else:
        (state, c), t1 = stage1, t2
    stages.append({"stage": "1 shape + major joints", "iterations": s.stage1_iterations, "cost": c, "starts": 1 if stage1 is None else 1 + len(other),
                   "seconds": round(time.perf_counter() - t1, 2)})  # fmt: skip
    # Stage 2: every body joint but the hands, sigma annealed to the fine scale; then the hands,
    # whose orientation the scan pins down only once the forearms are in place.
    t1 = time.perf_counter()
    n2 = s.stage2_iterations
    sig = list(np.geomspace(0.012, s.sigma_fine, max(2, n2 // 2)))
    state, c = run(state, no_hands, n2, sig, "2", s.points_fine)
    state, c = run(state, every, s.hand_iterations, [s.sigma_fine], "2", s.points_fine, "the hands, ")
    stages.append(
        {
            "stage": "2 all joints",
            "iterations": n2 + s.hand_iterations,
            "cost": c,
            "seconds": round(time.perf_counter() - t1, 2),
        }
    )
    return _finish(state, model, pts, nrm, s, stages, warnings, t0, work)


def _finish(state, model, pts, nrm, s, stages, warnings, t0, work: Work) -> FitResult:
    betas, pose, Rg, t = state
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rg, t
    verts, joints = model.posed(betas, pose, T)
    residuals = fit_residuals(verts, model.faces, pts, nrm, s)
    per_vertex, _ = scipy.spatial.cKDTree(pts).query(verts, workers=2)
    work.advance(ITERATION_COST["end"], "the fit's residuals")
    if np.any(np.abs(betas) > 3.5):
        warnings.append(
            f"shape coefficients up to {np.abs(betas).max():.1f} sigma: an unusual body, or a scan that is not a naked person"
        )
    result = FitResult(
        betas=betas, pose=pose, global_transform=T, vertices=verts, joints=joints, residuals=residuals, stages=stages,
        warnings=warnings, seconds=time.perf_counter() - t0[0], cpu_seconds=time.process_time() - t0[1],
        vertex_residuals=per_vertex.astype(np.float32),
    )  # fmt: skip
    if residuals["scan_to_model_p90_mm"] > s.max_residual_p90_mm or residuals["scan_within_20mm"] < s.min_inliers:
        raise FitRefused(
            "the body model does not fit this scan: "
            f"90% of scan points lie within {residuals['scan_to_model_p90_mm']:.1f} mm of the fitted body "
            f"(a person fits within {s.max_residual_p90_mm:.0f} mm), only {100 * residuals['scan_within_20mm']:.1f}% within 20 mm "
            f"(a person: >= {100 * s.min_inliers:.0f}%). Is it a single standing person, in metres, +Y up?",
            result,
        )
    return result


def fit_residuals(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    settings: FitSettings = FitSettings(),
) -> dict:
    """Distances between a fitted surface and the scan, both ways (mm figures and shares).

    scan -> model uses the true closest point on the fitted triangles; model -> scan the closest
    scan point, over the model vertices that face a scan surface within ``max_match`` (the rest are
    over holes and counted in ``model_matched``).
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    rng = np.random.default_rng(1)
    sel = rng.choice(len(points), min(len(points), 20000), replace=False)
    _, d_sm, _ = trimesh.proximity.closest_point(mesh, points[sel])
    tree = scipy.spatial.cKDTree(points)
    d_ms, si = tree.query(vertices, distance_upper_bound=settings.max_match)
    ok = np.isfinite(d_ms)
    cos = np.einsum("vc,vc->v", mesh.vertex_normals[ok], normals[si[ok]])
    matched = np.flatnonzero(ok)[cos > np.cos(np.radians(settings.max_normal_angle))]
    d_ms = d_ms[matched]

    def stats(d, name):
        d = d * 1000.0
        return {f"{name}_mean_mm": float(d.mean()), f"{name}_median_mm": float(np.median(d)),
                f"{name}_p90_mm": float(np.percentile(d, 90)), f"{name}_p95_mm": float(np.percentile(d, 95))}  # fmt: skip

    out = stats(d_sm, "scan_to_model") | stats(d_ms, "model_to_scan")
    out["scan_within_10mm"] = float(np.mean(d_sm < 0.01))
    out["scan_within_20mm"] = float(np.mean(d_sm < 0.02))
    out["model_matched"] = float(len(matched) / len(vertices))
    return {k: round(v, 4) for k, v in out.items()}
