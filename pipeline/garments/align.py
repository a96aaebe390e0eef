"""Articulated ICP with the body kept inside the new scan (Hu et al. 2017, Sec. 6.1, Eq. 5-6).

After garment k is put on, the character dressed up to layer k-1 -- the previous scan, skinned to
the fitted skeleton (:class:`pipeline.garments.skinned.SkinnedSurface`) -- is posed to fit scan
k.  Shape is fixed; the unknowns are the joint angles theta and a small rigid correction of the
placement T (between scans the person breathes, shifts and turns a little):

    Eq. 5   (theta_k, T_k) = argmin  E_data + lambda_in E_inside + E_prior
    Eq. 6   subject to   d(v_i(theta, T)) <= 0   for every vertex v_i of the character,

with, here (symbols -> names):

- v_i(theta, T) = sum_k w_ik H_k(theta, T) H_k(theta_s, T_s)^-1 x_i, the previous surface x
  (``previous.vertices``, captured at placement (theta_s, T_s)) re-posed (``character.py``);
- d(v) the signed distance of v to the new scan surface Y, positive outside, with its unit
  gradient n(v) (:meth:`pipeline.layering.Surface.clearance`: the outward normal at the closest
  point, the bisector in a crease);
- E_data = 1/|D| sum_{i in D} rho(d(v_i)), D = the data vertices (``data_mask``): the parts the new
  garment does not cover (its template says OUT), where the previous surface *is* the new scan,
  matched when within ``max_match`` and facing the same way; rho = Geman-McClure with scale sigma
  annealed coarse to fine;
- E_inside = 1/|I| sum_{i in I} max(0, d(v_i) - delta)^2, the one-sided penalty of Eq. 6 over a
  sample I of all vertices; delta = ``inside_tolerance`` lets the scans' noise be (a penalty on
  every noisy millimetre pulls the whole body in and tilts the pose);
- E_prior = lambda_theta sum_j |theta_j - theta_s,j|^2 (a small posture change between scans).

Minimised by Levenberg-Marquardt.  Both terms are residuals r = d(v_i) (- delta), whose
derivatives are those of the skinned vertex along n = grad d (the same algebra as
``pipeline/body/fit.py``, for skinning relative to a captured pose):

- global rotation omega_g about the centroid c:  d r / d omega_g = (v_i - c) x n,  d r / d t = n;
- joint j turned by a world rotation omega_j about its centre c_j moves v_i by omega_j x q_ij,
  q_ij = sum_{k in sub(j)} w_ik S_k x_i - W_ij c_j (W_ij the weight of the subtree below j), so
  d r / d omega_j = q_ij x n.

What no joint angle can explain (scan noise, breathing, skinning in an armpit) leaves some vertices
outside by a millimetre or more.  Eq. 6 is then enforced exactly by projecting each such vertex
onto the constraint set along n:  v_i <- v_i - (d(v_i) + epsilon) n(v_i)  (at most
``max_projection``); the figures report the violation before and after this projection.
"Outside" takes the closest-point sign and the ray parity together (:func:`outside_mask`).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c
from scipy.spatial.transform import Rotation

from pipeline.body.fit import ALL_JOINTS
from pipeline.geometry import rodrigues, vertex_normals
from pipeline.body.model import BodyModel, skin_vertices
from pipeline.garments.skinned import SkinnedSurface, joint_world_transforms, relative_skinning
from pipeline.layering import Surface
from pipeline.progress import Progress, silent

_MAX_JOINT_STEP = 0.15  # radians per LM step and joint


class AlignError(ValueError):
    """The scan cannot be aligned with the character: not the same person, or not a scan of one."""


@dataclasses.dataclass(frozen=True)
class AlignSettings:
    """How the articulated ICP runs.

    Attributes:
        data_points, inside_points: vertices sampled for E_data (from the data mask) and E_inside.
        rigid_iterations, iterations: LM steps with the placement only, then with every joint.
        sigmas: Geman-McClure scale per iteration (the last repeats), metres.
        max_match: data pairs farther apart than this are ignored, metres.
        max_normal_angle: ... or whose normals differ by more, degrees.
        inside_weight: lambda_in, relative to the data term.
        inside_tolerance: E_inside penalises only violations beyond this (the scans' noise), metres.
        inside_margin: epsilon of the final projection, metres.
        pose_prior: lambda_theta, m^2 per rad^2.
        max_projection: the final projection moves a vertex at most this far, metres.
        person_p90_mm: refuse when the 90th percentile of |d| over the check vertices (head, hands,
            feet) is larger (a different person: the shape no longer fits where no garment is).
        person_within_10mm: ... or when fewer of them lie within 10 mm.  Both over the check
            vertices the new scan has surface beside (closest point not on its boundary).
        person_min_seen: refuse when fewer of the check vertices than this have scan surface
            beside them (the scan does not show enough of the person to tell).
        seed: the vertex samples.
    """

    data_points: int = 3000
    inside_points: int = 5000
    rigid_iterations: int = 4
    iterations: int = 12
    sigmas: tuple[float, ...] = (0.02, 0.012, 0.008, 0.005, 0.004)
    max_match: float = 0.05
    max_normal_angle: float = 60.0
    inside_weight: float = 5.0
    inside_tolerance: float = 0.0015
    inside_margin: float = 0.0005
    pose_prior: float = 2e-5
    max_projection: float = 0.02
    person_p90_mm: float = 12.0
    person_within_10mm: float = 0.8
    person_min_seen: float = 0.5
    seed: int = 0


@dataclasses.dataclass
class Alignment:
    """The character posed inside scan k.

    Attributes:
        pose: (J, 3) theta_k.  transform: (4, 4) T_k.
        surface: (N, 3) the previous surface re-posed to (theta_k, T_k), before the projection.
        surface_inside: (N, 3) the same after the projection of Eq. 6 (nothing outside).
        body_vertices: (V, 3) the body model M(beta, theta_k) placed by T_k (model topology).
        figures: data residuals (mm), share matched, violation of Eq. 6 before and after the
            projection, iterations, seconds.
    """

    pose: np.ndarray
    transform: np.ndarray
    surface: np.ndarray
    surface_inside: np.ndarray
    body_vertices: np.ndarray
    figures: dict


def _dense(indices: np.ndarray, weights: np.ndarray, n_joints: int) -> np.ndarray:
    """(N, J) dense skin weights from sparse (N, I) indices and weights."""
    W = np.zeros((len(indices), n_joints))
    np.add.at(W, (np.arange(len(indices))[:, None], indices), weights)
    return W


class _Articulated:
    """Re-posing of a vertex subset and its derivatives (see the module docstring)."""

    def __init__(
        self, model: BodyModel, betas: np.ndarray, surface: SkinnedSurface, vid: np.ndarray, joints: list[int]
    ):
        self.m = model
        self.betas = betas
        self.x = surface.vertices[vid]
        self.idx = surface.skin_indices[vid]
        self.w = surface.skin_weights[vid]
        self.Wd = _dense(self.idx, self.w, model.n_joints)  # (N, J)
        self.H_from = joint_world_transforms(model, betas, surface.pose, surface.transform)
        self.joints = np.asarray(joints, dtype=np.int64)
        J = model.n_joints
        anc = np.zeros((J, J))
        for k in range(J):
            j = k
            while j >= 0:
                anc[k, j] = 1.0
                j = model.parents[j]
        self.sub = anc[:, self.joints]  # (J, Jo): k in the subtree of j

    def H(self, pose, T):
        return joint_world_transforms(self.m, self.betas, pose, T)

    def vertices(self, H):
        return skin_vertices(self.x, self.idx, self.w, relative_skinning(H, self.H_from))

    def rows(self, H, v, n, centre):
        """(N, 6 + 3 Jo) d r / d [omega_g, t, omega_j...] for residuals r = d(v) with gradient n."""
        S = relative_skinning(H, self.H_from)  # (J, 3, 4)
        N = len(v)
        out = np.empty((N, 6 + 3 * len(self.joints)))
        out[:, 0:3] = np.cross(v - centre, n)
        out[:, 3:6] = n
        J, Jo = len(S), len(self.joints)
        Sx = (np.c_[self.x, np.ones(N)] @ S.reshape(J * 3, 4).T).reshape(N, J, 3)  # S_k x_i for every joint k
        WSx = (self.Wd[:, :, None] * Sx).transpose(0, 2, 1).reshape(N * 3, J)
        P = (WSx @ self.sub).reshape(N, 3, Jo).transpose(0, 2, 1)  # sum over the subtree below j
        Wsub = self.Wd @ self.sub  # (N, Jo)
        q = P - Wsub[..., None] * H[self.joints, :3, 3][None]
        out[:, 6:] = np.cross(q, n[:, None, :]).reshape(N, -1)
        return out

    def _parent_rotations(self, H, T):
        par = self.m.parents[self.joints]
        return np.where((par >= 0)[:, None, None], H[np.maximum(par, 0), :3, :3], T[:3, :3])  # (Jo, 3, 3) world

    def retract(self, pose, T, delta, H, centre):
        """The update ``delta`` applied to (pose, T): global rotation about ``centre``, then each joint's world rotation."""
        Rd = rodrigues(delta[:3])
        T2 = np.eye(4)
        T2[:3, :3] = Rd
        T2[:3, 3] = centre - Rd @ centre + delta[3:6]
        T2 = T2 @ T
        wv = delta[6:].reshape(-1, 3)
        step = np.linalg.norm(wv, axis=1, keepdims=True)
        wv = wv * np.minimum(1.0, _MAX_JOINT_STEP / np.maximum(step, 1e-12))  # a trust region per joint
        O = self.m.rest_rotations[self.joints]
        a = np.einsum("jba,jb->ja", self._parent_rotations(H, T), wv)  # the world increment in the parent's frame
        local = np.einsum("jba,jb->ja", O, a)  # ... in the joint's rest bone frame
        pose2 = pose.copy()
        pose2[self.joints] = Rotation.from_matrix(rodrigues(local) @ rodrigues(pose[self.joints])).as_rotvec()
        return pose2, T2

    def prior_rows(self, pose, pose0, H, T, lam):
        """sqrt(lambda) log(R(theta_j) R(theta0_j)^T) and its derivative in omega_j, ~ sqrt(lambda) O_j^T Rp^T."""
        Jo = len(self.joints)
        s = np.sqrt(lam)
        r = (
            s
            * Rotation.from_matrix(
                rodrigues(pose[self.joints]) @ np.swapaxes(rodrigues(pose0[self.joints]), -1, -2)
            ).as_rotvec()
        )
        D = np.swapaxes(self._parent_rotations(H, T) @ self.m.rest_rotations[self.joints], -1, -2)  # (Rp O_j)^T
        rows = np.zeros((3 * Jo, 6 + 3 * Jo))
        for n in range(Jo):
            rows[3 * n : 3 * n + 3, 6 + 3 * n : 9 + 3 * n] = s * D[n]
        return r.ravel(), rows


def _gm_weights(r, sigma):
    return (sigma**2 / (r**2 + sigma**2)) ** 2


def _gm(r, sigma):
    return r**2 * sigma**2 / (r**2 + sigma**2)


# An iteration with every joint free takes about 3 times one with the placement only (0.7
# against 0.23 s on a FAST scan here): the progress counts them so.
JOINT_ITERATION_COST = 3.0


def align_to_scan(
    model: BodyModel,
    betas: np.ndarray,
    previous: SkinnedSurface,
    body: SkinnedSurface,
    scan: Surface,
    data_mask: np.ndarray,
    settings: AlignSettings = AlignSettings(),
    init: tuple[np.ndarray, np.ndarray] | None = None,
    check_mask: np.ndarray | None = None,
    progress: Progress | None = None,
) -> Alignment:
    """Pose the character dressed up to layer k-1 inside scan k (Eq. 5-6).

    Args:
        model: the body model.  betas: (K,) the fitted shape.
        previous: the previous scan (k-1; the naked scan for k = 1), skinned, as captured.
        body: the rigged naked scan as a skinned surface (for the Eq. 6 figures on the body).
        scan: the new scan k as a :class:`pipeline.layering.Surface` (its closest-point queries).
        data_mask: (N_prev,) bool, previous-surface vertices the new garment does not cover.
        init: (pose (J, 3), transform (4, 4)) to start from; default the previous scan's placement.
        check_mask: (N_prev,) bool, the vertices the same-person check looks at: parts no garment
            covers (head, hands, feet), so that a wrong garment type does not look like a
            different person; default ``data_mask``.
        progress: ``progress(fraction, message)`` after each iteration (pipeline.progress;
            :data:`JOINT_ITERATION_COST`); the figures and the projection after them are 2 %.
    Returns:
        :class:`Alignment`.
    Raises:
        AlignError: the uncovered parts do not fit the new scan (a different person, or not a scan
            of this one).
    """
    t0 = time.perf_counter()
    s = settings
    betas = np.asarray(betas, dtype=np.float64)
    data_mask = np.asarray(data_mask, dtype=bool)
    if data_mask.shape != (len(previous.vertices),):
        raise ValueError(f"data_mask must be ({len(previous.vertices)},) bool, got {data_mask.shape}")
    pose0, T0 = (previous.pose, previous.transform) if init is None else init
    pose, T = np.array(pose0, dtype=np.float64), np.array(T0, dtype=np.float64)
    rng = np.random.default_rng(s.seed)
    data_ids = np.flatnonzero(data_mask)
    if len(data_ids) < 200:  # the new garment covers nearly everything: fit where the scan is
        data_ids = np.arange(len(previous.vertices))
    data_ids = rng.choice(data_ids, min(s.data_points, len(data_ids)), replace=False)
    inside_ids = rng.choice(len(previous.vertices), min(s.inside_points, len(previous.vertices)), replace=False)
    vid = np.concatenate([data_ids, inside_ids])
    nd = len(data_ids)
    joints = [model.joint_index(n) for n in ALL_JOINTS]
    art = _Articulated(model, betas, previous, vid, joints)
    prev_normals = vertex_normals(previous.posed(model, betas, pose, T), previous.faces)[data_ids]
    cos_max = np.cos(np.radians(s.max_normal_angle))
    lam_in = s.inside_weight / len(inside_ids)

    def planes(H):
        """Closest points p and gradients n on the scan for the sampled vertices, and which data pairs count."""
        v = art.vertices(H)
        c = scan.clearance(v)
        d = np.nan_to_num(c.distance, nan=np.inf)
        # No closest point (NaN normal) for a vertex off the scan: a zero plane keeps its rows out
        # of the normal equations (0 weight times NaN would still be NaN).
        n = np.where(np.isfinite(d)[:, None] & np.isfinite(c.normal), c.normal, 0.0)
        p = v - np.where(np.isfinite(d), d, 0.0)[:, None] * n
        dd = d[:nd]
        # Data pairs: near, over the scan, facing the same way (the previous surface's normals as
        # posed at the start: they turn little).
        gate = (np.abs(dd) < s.max_match) & (np.einsum("ij,ij->i", prev_normals, n[:nd]) > cos_max)
        over = np.isfinite(d)
        return v, p, n, gate, over

    def residuals(v, p, n, gate, over):
        """Point-to-plane residuals on the frozen planes: data (nd,) and inside (ni,) (zero where inactive)."""
        r = np.einsum("ij,ij->i", n, v - p)
        rd = np.where(gate, r[:nd], 0.0)
        ri = np.where(over[nd:], np.maximum(r[nd:] - s.inside_tolerance, 0.0), 0.0)
        return rd, ri

    def cost(rd, ri, gate, sigma):
        return float(_gm(rd[gate], sigma).sum()) / max(gate.sum(), 1) + lam_in * float(ri @ ri)

    history = []
    report = progress or silent
    n_it = s.rigid_iterations + s.iterations
    units, done = s.rigid_iterations + JOINT_ITERATION_COST * s.iterations, 0.0
    lam = 1e-3
    for it in range(n_it):
        rigid = it < s.rigid_iterations
        sigma = s.sigmas[min(it, len(s.sigmas) - 1)]
        H = art.H(pose, T)
        v, p, n, gate, over = planes(H)
        rd, ri = residuals(v, p, n, gate, over)
        centre = v.mean(0)
        rows = art.rows(H, v, n, centre)
        if rigid:
            rows = rows[:, :6]
        wd = _gm_weights(rd, sigma) * gate / max(gate.sum(), 1)
        wi = lam_in * (ri > 0)
        w = np.concatenate([wd, wi])
        r = np.concatenate([rd, ri])
        # A degenerate scan triangle or a vertex with no closest point must not poison the normal
        # equations (0 * NaN is NaN): such rows drop out.
        bad = ~(np.isfinite(rows).all(axis=1) & np.isfinite(r))
        if bad.any():
            rows, r, w = np.where(bad[:, None], 0.0, rows), np.where(bad, 0.0, r), np.where(bad, 0.0, w)
        A = (rows * w[:, None]).T @ rows
        g = (rows * w[:, None]).T @ r
        rp, Jp = art.prior_rows(pose, pose0, H, T, s.pose_prior)
        if rigid:
            Jp = Jp[:, :6]
        A += Jp.T @ Jp
        g += Jp.T @ rp

        def total(p_, T_):
            H_ = art.H(p_, T_)
            rd_, ri_ = residuals(art.vertices(H_), p, n, gate, over)
            rp_, _ = art.prior_rows(p_, pose0, H_, T_, s.pose_prior)
            return cost(rd_, ri_, gate, sigma) + float(rp_ @ rp_)

        current = cost(rd, ri, gate, sigma) + float(rp @ rp)
        accepted = False
        for _ in range(5):
            try:
                step = np.linalg.lstsq(A + lam * np.diag(np.diag(A) + 1e-12), -g, rcond=None)[0]
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(step)):
                break
            delta = np.zeros(6 + 3 * len(joints))
            delta[: len(step)] = step
            p2, T2 = art.retract(pose, T, delta, H, centre)
            c2 = total(p2, T2)
            if c2 < current:
                pose, T, current = p2, T2, c2
                lam = max(lam / 3, 1e-7)
                accepted = True
                break
            lam *= 5
        history.append({"iteration": it + 1, "rigid": rigid, "cost": current, "accepted": accepted})
        done += 1.0 if rigid else JOINT_ITERATION_COST
        report(
            0.98 * done / units,
            f"aligning the body inside the scan: {'placement' if rigid else 'every joint'}, iteration {it + 1} of {n_it}",
        )

    # Figures, and the projection that enforces Eq. 6 exactly.
    surface = previous.posed(model, betas, pose, T)

    def residual_figures(dd, name):
        ok = np.isfinite(dd) & (np.abs(np.nan_to_num(dd, nan=1.0)) < s.max_match)
        ad = np.abs(dd[ok]) * 1000.0
        return {
            f"{name}_vertices": int(len(dd)),
            f"{name}_matched": round(float(ok.mean()), 4),
            f"{name}_mean_mm": round(float(ad.mean()), 3) if ok.any() else None,
            f"{name}_p90_mm": round(float(np.percentile(ad, 90)), 3) if ok.any() else None,
            f"{name}_within_10mm": round(float((np.abs(np.nan_to_num(dd, nan=1.0)) < 0.01).mean()), 4),
        }

    figures = residual_figures(scan.clearance(surface[data_ids]).distance, "data")
    check_ids = data_ids
    if check_mask is not None and np.count_nonzero(check_mask) >= 100:
        check_ids = np.flatnonzero(check_mask)
        check_ids = rng.choice(check_ids, min(3000, len(check_ids)), replace=False)
    dc = scan.clearance(surface[check_ids]).distance
    figures |= residual_figures(dc, "check")
    # The same-person check counts only where the new scan has surface to compare with: a check
    # vertex whose closest point is on the scan's boundary lies past where the scan ends (a hand
    # the capture cylinder cut off, or that fusion lost; the soles at the floor), which says
    # nothing about who it is.  Counted as misfits, a scan missing one hand came out "80% within
    # 10 mm" with every compared vertex within 1 mm (a full bench run refused such a scan).
    seen = np.isfinite(dc)
    ac = np.abs(dc[seen]) * 1000.0
    figures |= {
        "check_seen": round(float(seen.mean()), 4),
        "check_seen_p90_mm": round(float(np.percentile(ac, 90)), 3) if seen.any() else None,
        "check_seen_within_10mm": round(float((ac < 10.0).mean()), 4) if seen.any() else 0.0,
    }
    occupancy = scan_occupancy(scan)
    surface_inside, fig_s = project_inside(surface, scan, s.inside_margin, s.max_projection, occupancy)
    if body.vertices is previous.vertices or (
        body.vertices.shape == previous.vertices.shape and np.array_equal(body.vertices, previous.vertices)
    ):
        fig_b = fig_s  # the first garment: the character dressed up to layer 0 is the body
    else:
        _, fig_b = project_inside(body.posed(model, betas, pose, T), scan, s.inside_margin, s.max_projection, occupancy)
    figures |= {f"surface_{k}": v for k, v in fig_s.items()} | {f"body_{k}": v for k, v in fig_b.items()}
    figures["iterations"] = n_it
    figures["final_cost"] = history[-1]["cost"]
    figures["seconds"] = round(time.perf_counter() - t0, 3)
    if figures["check_seen"] < s.person_min_seen:
        raise AlignError(
            f"this scan does not show the parts no garment covers: only {100 * figures['check_seen']:.0f}% of the character's "
            f"head, hands and feet have scan surface beside them (at least {100 * s.person_min_seen:.0f}% to tell the same "
            "person). Scan the whole person, centred on the platter"
        )
    p90, within = figures["check_seen_p90_mm"], figures["check_seen_within_10mm"]
    if p90 is None or p90 > s.person_p90_mm or within < s.person_within_10mm:
        raise AlignError(
            "this scan does not match the person of the body scan: where no garment covers them, "
            f"only {100 * within:.0f}% of the character's surface lies within 10 mm of the new scan "
            f"(the same person: >= {100 * s.person_within_10mm:.0f}%), 90% within {p90 or float('nan'):.1f} mm "
            f"(the same person: <= {s.person_p90_mm:.0f} mm). Scan the same person, or fit a new body for this one"
        )
    body_vertices, _ = model.posed(betas, pose, T)
    return Alignment(
        pose=pose,
        transform=T,
        surface=surface,
        surface_inside=surface_inside,
        body_vertices=body_vertices,
        figures=figures,
    )


def outside_mask(points: np.ndarray, scan: Surface, occupancy) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which points lie outside the scan, with their signed distance d and its gradient n.

    Outside = d > 0 *and* rays from the point cross the scan an even number of times (the majority
    over several directions, ``open3d`` occupancy): the closest-point sign alone flips at sharp
    convex edges such as a sleeve's rim, and the ray parity alone at the scan's open holes (the
    soles).
    """
    c = scan.clearance(points)
    d = np.nan_to_num(c.distance, nan=-1.0)
    out = d > 0
    if out.any():  # the rays only where the closest-point sign says outside
        pts = np.asarray(points, dtype=np.float32)[out]
        out[out] = occupancy.compute_occupancy(o3c.Tensor(pts), nsamples=5).numpy() < 0.5
    return out, d, c.normal


def scan_occupancy(scan: Surface):
    """A ray-casting scene of the scan for :func:`outside_mask`."""
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3c.Tensor(scan.vertices)
    mesh.triangle.indices = o3c.Tensor(scan.faces)
    scene.add_triangles(mesh)
    return scene


def project_inside(
    vertices: np.ndarray, scan: Surface, margin: float, max_move: float, occupancy=None
) -> tuple[np.ndarray, dict]:
    """Enforce Eq. 6 on a vertex set: each vertex outside the scan moves to ``margin`` inside along n.

    Args:
        vertices: (N, 3).  scan: the new scan.  margin: epsilon, metres.  max_move: metres.
        occupancy: :func:`scan_occupancy` of ``scan`` (built when None).
    Returns:
        (N, 3) projected vertices, and figures: how many were outside by more than 0 and 1 mm, and
        the largest violation (mm), before and after.
    """
    occupancy = occupancy if occupancy is not None else scan_occupancy(scan)
    out_mask, d, n = outside_mask(vertices, scan, occupancy)
    dv = np.where(out_mask, d, 0.0)
    move = out_mask & (d < max_move)
    out = np.array(vertices, dtype=np.float64, copy=True)
    out[move] -= (d[move] + margin)[:, None] * n[move]
    # Only the moved vertices can have changed side.
    da = dv.copy()
    if move.any():
        after_mask, d_moved, _ = outside_mask(out[move], scan, occupancy)
        da[move] = np.where(after_mask, d_moved, 0.0)
    return out, {
        "outside_before": int(out_mask.sum()),
        "outside_1mm_before": int((dv > 0.001).sum()),
        "max_outside_mm_before": round(float(dv.max() * 1000), 3),
        "outside_1mm_after": int((da > 0.001).sum()),
        "max_outside_mm_after": round(float(da.max() * 1000), 3),
        "projected": int(move.sum()),
        "vertices": int(len(d)),
    }
