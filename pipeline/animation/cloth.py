"""Cloth simulation of every garment layer in Warp kernels (CPU here, CUDA where present, same code).

Method: extended position-based dynamics (XPBD, Macklin et al. 2016) with small substeps, over one
particle system holding every layer (innermost first).  Per frame of 1/fps seconds, S substeps of
h = 1 / (fps S):

1. predict:  v <- (v + g h) max(0, 1 - k_d h),   x_prev <- x,   x <- x + h v        (gravity g,
   damping k_d per layer);
2. stretch and bending, n iterations of Gauss-Seidel over distance constraints
       C(x_a, x_b) = |x_a - x_b| - l_0,
       dlambda = (-C - alpha~ lambda) / (w_a + w_b + alpha~),  alpha~ = alpha / h^2,
       x_a += w_a dlambda n,  x_b -= w_b dlambda n,  n = (x_a - x_b) / |x_a - x_b|,
   with w = 1/m the inverse masses (m = density x one third of the adjacent triangle areas) and
   alpha the compliance (m/N): stretch constraints on every edge (alpha_s), bending constraints
   between the two vertices opposite each interior edge (alpha_b, softer); a garment that hangs
   free (``ClothParams.extra_iterations``: skirts, dresses) gets that many more sweeps of its own
   constraints; then the tethers (long-range attachments, Kim, Chentanez and Mueller 2012): a
   particle i farther from its driven anchor a(i) than the rest path length g_i between them
   (:func:`tethers`) moves back onto that sphere,
       |x_i - x_a| > g_i (1 + ``SimSettings.tether_slack``):  x_i <- x_a + g_i (x_i - x_a) / |x_i - x_a|,
   so cloth hung from a waistband cannot sag past its length however far the sweeps are from
   converged;
3. collisions, inner layers first, each vertex against the moving body and against every lower
   layer: with the contact point p on the closest triangle and that triangle's current normal n,
       d = (x - p) . n;   if d < tau:  x <- x + (tau - d) n
   (tau the layer's thickness: the clearance it keeps, as in Eq. 7), then Coulomb friction on the
   displacement relative to the surface, dt = tangential part of (x - x_prev) - (p - p_prev):
       |dt| <= mu (tau - d):  x <- x - dt  (sticks)   else  x <- x - mu (tau - d) dt / |dt|;
4. v <- (x - x_prev) / h, clamped to ``max_speed``.

The body moves linearly from its frame f-1 to its frame f pose over the substeps.  Contacts (the
closest triangle on the body and on each lower layer within tau + ``contact_margin``, BVH queries
on ``wp.Mesh``) are found every ``detect_every`` substeps, for where each particle will be at the
end of that interval if it moved as skinning moves it (the frame's targets) against where the body
(and each lower layer) will be then, so a limb swinging into a skirt is found before it arrives;
in between, the same triangles give the contact planes at their current positions.  A closest
point on a lower layer's hem is no contact (the vertex is past that garment's edge, not over it).

Driven particles: inverse mass 0, moved along their skinned path (``LayerSpec.pinned``, and the
``waistband`` of trousers, shorts and skirts: a belt or an elastic band is what holds them on the
hips, where gravity gives friction no normal force to work with).  A driven particle over a lower
layer holds that layer in: its contact moves the lower triangle's corners instead of the particle
(by (tau - d) b_j w_j / sum_k b_k w_k along the triangle's normal, b the barycentric weights, w the
inverse masses), so a shirt tucked into trousers stays under their waistband.

Clean-up (:meth:`ClothSim.project`, used after blending with skinning), one layer at a time from
the innermost out, each against the body and the finished layers below it: a push-out from the
surfaces where they now are (closest points searched again, not contact planes kept from a step),
a few under-relaxed sweeps of the layer's stretch constraints with frictionless collisions, and the
push-out again where those sweeps may have undone it.  The push-out moves a particle x with
closest point p on a surface to p + tau g when its signed distance d = s |x - p| is below tau, with
g = s (x - p) / |x - p| the distance's gradient (the bisector in a crease) and s the side of the
surface x is on, from the angle-weighted pseudonormal at p (Baerentzen and Aanaes 2005: a face's
normal inside it, the sum of the two faces' normals on an edge, the angle-weighted normal at a
vertex; the face normal alone puts a point in front of a sharp fold behind it); the body, then each
lower layer, repeated while anything still moves, each repeat asking for half the clearance of the
last (a particle caught in a crease narrower than 2 tau settles between its sides, in front of
both, instead of being thrown from one to the other).

Gauss-Seidel in parallel: the constraints are graph-coloured (no two in a colour share a vertex),
sorted by layer and by colour within a layer, and solved one colour of one layer per launch on
CUDA.  Warp runs a CPU launch's threads one after another in index order, so on the CPU the whole
sorted list goes in one launch: the same updates in the same order as colour by colour, with one
launch instead of one per colour.  (``colour_launches=True`` forces the per-colour path anywhere;
the tests compare both.)  A CPU launch runs on one core, so on a CPU with more than one the layers
are swept in two groups on two threads (layers share no particles: each layer's sweeps are the same
in the same order), and the clean-up's push-out, where every particle touches only itself, is dealt
out over the threads (``SimSettings.threads``); the result is the same to the bit.

Units: metres, seconds, kilograms; +Y up.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from pipeline.layering import boundary_loops

GRAVITY = (0.0, -9.81, 0.0)
MIN_SPLIT = 512  # particles: a range smaller than this is not worth handing to another thread
SIDE_SLACK = (
    0.01  # metres: how far past a lower layer's plane a particle found in front of it may get before the next search
)
PUSH_REACH = (
    0.03  # metres beyond its thickness within which the clean-up looks for a surface a particle is inside or behind
)


@dataclasses.dataclass(frozen=True)
class ClothParams:
    """Cloth parameters of one layer (a preset per garment type, see :data:`PRESETS`).

    Attributes:
        density: areal density, kg/m^2.
        stretch_compliance: XPBD compliance alpha_s of the edge constraints, m/N (0 = inextensible).
        bend_compliance: alpha_b of the bending constraints, m/N.
        damping: k_d, velocity damping, 1/s.
        friction: mu, Coulomb coefficient against the body and lower layers.
        waistband: width (metres) of a waistband held on the body: the vertices that close to the
            garment's top hem move with the body (skinned, kinematic in the simulation), as a belt
            or an elastic band holds trousers and skirts up on the near-vertical hips, where
            friction alone has no normal force to work with.  0 = none (everything simulated).
        thickness: tau override, metres (None: the layer's own).
        extra_iterations: sweeps of this layer's constraints per substep on top of
            ``SimSettings.iterations``: a garment hanging free over many rows of cloth (a skirt,
            a dress) converges more slowly than one lying on the body, and pushed by the legs it
            stretches where the sweeps leave the error; its own constraints are a small share of
            the character's, so its extra sweeps cost little.
    """

    density: float = 0.20
    stretch_compliance: float = 1e-6
    bend_compliance: float = 0.5
    damping: float = 1.0
    friction: float = 0.5
    waistband: float = 0.0
    thickness: float | None = None
    extra_iterations: int = 0

    def __post_init__(self) -> None:
        for name in (
            "density",
            "stretch_compliance",
            "bend_compliance",
            "damping",
            "friction",
            "waistband",
            "extra_iterations",
        ):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"cloth parameter {name} must be finite and >= 0, got {val}")
        if self.density <= 0:
            raise ValueError(f"cloth density must be > 0 kg/m^2, got {self.density}")
        if self.waistband > 0.2:
            raise ValueError(f"waistband is a width in metres (at most 0.2), got {self.waistband}")
        if self.extra_iterations != int(self.extra_iterations) or self.extra_iterations > 32:
            raise ValueError(
                f"extra_iterations must be a whole number of sweeps, at most 32, got {self.extra_iterations}"
            )
        if self.thickness is not None and not (0 <= self.thickness < 0.05):
            raise ValueError(f"cloth thickness must be in [0, 0.05) m, got {self.thickness}")


EXTRA_FREE = 4  # extra constraint sweeps per substep for the free-hanging garments (skirt, dress)
PRESETS: dict[str, ClothParams] = {
    "tshirt": ClothParams(density=0.15, bend_compliance=2.0, damping=1.0, friction=0.5),
    "longsleeve": ClothParams(density=0.18, bend_compliance=2.0, damping=1.0, friction=0.5),
    "shorts": ClothParams(density=0.30, bend_compliance=0.5, damping=1.0, friction=0.6, waistband=0.03),
    "trousers": ClothParams(density=0.30, bend_compliance=0.5, damping=1.0, friction=0.6, waistband=0.03),
    "skirt": ClothParams(
        density=0.20, bend_compliance=1.0, damping=0.8, friction=0.5, waistband=0.03, extra_iterations=EXTRA_FREE
    ),
    "dress": ClothParams(density=0.18, bend_compliance=1.5, damping=0.8, friction=0.4, extra_iterations=EXTRA_FREE),
    "coat": ClothParams(density=0.45, bend_compliance=0.1, damping=1.5, friction=0.5),
    "other": ClothParams(),
}


def cloth_params(garment_type: str, overrides: dict | None = None) -> ClothParams:
    """The preset of a garment type (``other`` for unknown types) with ``overrides`` applied.

    Raises:
        ValueError: an unknown parameter name or a bad value.
    """
    base = PRESETS.get(garment_type, PRESETS["other"])
    overrides = dict(overrides or {})
    known = {f.name for f in dataclasses.fields(ClothParams)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown cloth parameter(s) {unknown}; known: {', '.join(sorted(known))}")
    return dataclasses.replace(base, **{k: (None if v is None else float(v)) for k, v in overrides.items()})


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """Time stepping and collision settings shared by all layers.

    Attributes:
        fps: frames per second of the animation (one :meth:`ClothSim.step` per frame).
        substeps: S per frame.  iterations: constraint sweeps per substep.
        contact_margin: contacts are looked for within tau + this, metres.
        detect_every: substeps between contact searches.
        max_speed: particle speed clamp, m/s.
        gravity: (3,) m/s^2.
        colour_launches: one launch per constraint colour even on the CPU.
        tether_slack: how far past its rest path length a tether lets a particle get from its
            driven anchor, as a fraction (None: no tethers).
        threads: CPU threads for the work that splits without changing the result (the layers'
            constraint sweeps in two groups, the clean-up's push-out particle by particle); 0: one
            per core this process may run on.  (Warp runs a CPU launch on one thread and releases
            Python's interpreter lock while it runs, so launches from two threads run on two
            cores.)  Results do not depend on it.
    """

    fps: float = 30.0
    substeps: int = 10
    iterations: int = 2
    contact_margin: float = 0.02
    detect_every: int = 10
    max_speed: float = 12.0
    gravity: tuple = GRAVITY
    colour_launches: bool = False
    tether_slack: float | None = 0.0
    threads: int = 0

    def __post_init__(self) -> None:
        if not (
            self.fps > 0
            and self.substeps >= 1
            and self.iterations >= 1
            and self.detect_every >= 1
            and self.threads >= 0
        ):
            raise ValueError(f"bad simulation settings: {self}")
        if self.tether_slack is not None and not (np.isfinite(self.tether_slack) and self.tether_slack >= 0):
            raise ValueError(
                f"tether_slack must be None (no tethers) or a finite fraction >= 0, got {self.tether_slack}"
            )


# ---- kernels ------------------------------------------------------------------------------------
@wp.kernel
def _predict(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), x_prev: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=float),
             damping: wp.array(dtype=float), gravity: wp.vec3, h: float):  # fmt: skip
    i = wp.tid()
    x_prev[i] = x[i]
    if inv_mass[i] == 0.0:
        return
    vi = (v[i] + gravity * h) * wp.max(0.0, 1.0 - damping[i] * h)
    v[i] = vi
    x[i] = x[i] + vi * h


@wp.func
def _correct_pair(
    x: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    a: int,
    b: int,
    rest: float,
    at: float,
    lam: float,
    omega: float,
):
    """Move particles a and b towards ``rest`` apart, split by inverse mass w:
    dl = omega (rest - l - at lam) / (w_a + w_b + at), XPBD's update with at = compliance / h^2
    and lam its multiplier (at = lam = 0: a plain projection, under-relaxed by omega).
    Returns dl (0 when neither moves)."""
    wa = inv_mass[a]
    wb = inv_mass[b]
    d = x[a] - x[b]
    length = wp.length(d)
    if wa + wb == 0.0 or length < 1.0e-9:
        return 0.0
    dl = omega * (rest - length - at * lam) / (wa + wb + at)
    n = d / length
    x[a] = x[a] + (wa * dl) * n
    x[b] = x[b] - (wb * dl) * n
    return dl


@wp.kernel
def _solve_distance(x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=float), pairs: wp.array(dtype=wp.vec2i), rest: wp.array(dtype=float),
                    compliance: wp.array(dtype=float), lam: wp.array(dtype=float), inv_h2: float, offset: int):  # fmt: skip
    k = wp.tid() + offset
    lam[k] = lam[k] + _correct_pair(x, inv_mass, pairs[k][0], pairs[k][1], rest[k], compliance[k] * inv_h2, lam[k], 1.0)


@wp.kernel
def _lerp_points(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), t: float, out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = a[i] * (1.0 - t) + b[i] * t


@wp.kernel
def _drive_pinned(
    x: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    t: float,
):
    i = wp.tid()
    if inv_mass[i] == 0.0:
        x[i] = a[i] * (1.0 - t) + b[i] * t


@wp.kernel
def _copy_range(src: wp.array(dtype=wp.vec3), start: int, dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = src[start + i]


@wp.kernel
def _lookahead(
    x: wp.array(dtype=wp.vec3),
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    s: float,
    out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    out[i] = x[i] + (b[i] - a[i]) * s


@wp.kernel
def _detect_body(mesh: wp.uint64, x: wp.array(dtype=wp.vec3), radius: wp.array(dtype=float), margin: float,
                 face: wp.array(dtype=int), bary: wp.array(dtype=wp.vec3)):  # fmt: skip
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, x[i], radius[i] + margin)
    if q.result:
        face[i] = q.face
        bary[i] = wp.vec3(q.u, q.v, 1.0 - q.u - q.v)
    else:
        face[i] = -1


@wp.kernel
def _detect_layer(mesh: wp.uint64, face_offset: int, hem: wp.array(dtype=int), points: wp.array(dtype=wp.vec3), indices: wp.array(dtype=int),
                  x: wp.array(dtype=wp.vec3), first: int, radius: wp.array(dtype=float), margin: float, slot: int, slots: int,
                  slack: float, max_depth: float, face: wp.array(dtype=int), bary: wp.array(dtype=wp.vec3), depth: wp.array(dtype=float)):  # fmt: skip
    """Closest triangle of one lower layer for particles first + tid (one contact slot each), and
    how deep behind its plane the particle may be found and still be pushed out (``depth``): as
    deep as it is now (when it is behind) plus ``slack``.  A particle found in front of a lower
    layer can only cross it by what it moves before the next search, so a contact plane that
    later claims it is far behind (the lower triangle folded over or turned round meanwhile) is
    no contact, not a reason to throw the particle through the layer."""
    i = wp.tid() + first
    s = i * slots + slot
    face[s] = -1
    q = wp.mesh_query_point_no_sign(mesh, x[i], radius[i] + margin)
    if not q.result:
        return
    # A closest point on a hem edge: the particle is past that garment's edge, not over it.
    w0 = q.u
    w1 = q.v
    w2 = 1.0 - q.u - q.v
    m = hem[q.face]
    eps = 1.0e-3
    if ((m & 1) != 0 and w2 < eps) or ((m & 2) != 0 and w0 < eps) or ((m & 4) != 0 and w1 < eps):
        return
    p0 = points[indices[3 * q.face + 0]]
    p1 = points[indices[3 * q.face + 1]]
    p2 = points[indices[3 * q.face + 2]]
    n = wp.cross(p1 - p0, p2 - p0)
    nl = wp.length(n)
    if nl < 1.0e-12:
        return
    n = n / nl
    p = p0 * w0 + p1 * w1 + p2 * w2
    dv = x[i] - p
    dl = wp.length(dv)
    # Only where the particle is over the triangle (along its normal), not off to a side.
    if dl > 1.0e-3 and wp.abs(wp.dot(dv, n)) < 0.5 * dl:
        return
    face[s] = q.face + face_offset
    bary[s] = wp.vec3(w0, w1, w2)
    depth[s] = wp.min(wp.max(0.0, -wp.dot(dv, n)) + slack, max_depth)


@wp.func
def _contact(xi: wp.vec3, xp: wp.vec3, p0: wp.vec3, p1: wp.vec3, p2: wp.vec3, q0: wp.vec3, q1: wp.vec3, q2: wp.vec3,
             bc: wp.vec3, r: float, mu: float, max_depth: float):  # fmt: skip
    """Push xi out of the plane of triangle (p0, p1, p2) to clearance r, with friction against the
    triangle's motion since (q0, q1, q2); xp is xi at the start of the substep."""
    n = wp.cross(p1 - p0, p2 - p0)
    nl = wp.length(n)
    if nl < 1.0e-12:
        return xi
    n = n / nl
    p = p0 * bc[0] + p1 * bc[1] + p2 * bc[2]
    d = wp.dot(xi - p, n)
    if d >= r or d < -max_depth:
        return xi
    pen = r - d
    out = xi + pen * n
    pq = q0 * bc[0] + q1 * bc[1] + q2 * bc[2]
    rel = (out - xp) - (p - pq)
    t = rel - wp.dot(rel, n) * n
    tl = wp.length(t)
    lim = mu * pen
    if tl <= lim:
        out = out - t
    else:
        out = out - t * (lim / tl)
    return out


@wp.kernel
def _collide_body(x: wp.array(dtype=wp.vec3), x_prev: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=float),
                  body_a: wp.array(dtype=wp.vec3), body_b: wp.array(dtype=wp.vec3), t0: float, t1: float, body_faces: wp.array(dtype=int),
                  face: wp.array(dtype=int), bary: wp.array(dtype=wp.vec3), radius: wp.array(dtype=float), friction: wp.array(dtype=float),
                  max_depth: float, first: int):  # fmt: skip
    i = wp.tid() + first
    f = face[i]
    if f < 0 or inv_mass[i] == 0.0:
        return
    i0 = body_faces[3 * f + 0]
    i1 = body_faces[3 * f + 1]
    i2 = body_faces[3 * f + 2]
    p0 = body_a[i0] * (1.0 - t1) + body_b[i0] * t1
    p1 = body_a[i1] * (1.0 - t1) + body_b[i1] * t1
    p2 = body_a[i2] * (1.0 - t1) + body_b[i2] * t1
    q0 = body_a[i0] * (1.0 - t0) + body_b[i0] * t0
    q1 = body_a[i1] * (1.0 - t0) + body_b[i1] * t0
    q2 = body_a[i2] * (1.0 - t0) + body_b[i2] * t0
    x[i] = _contact(x[i], x_prev[i], p0, p1, p2, q0, q1, q2, bary[i], radius[i], friction[i], max_depth)


@wp.kernel
def _collide_layers(x: wp.array(dtype=wp.vec3), x_prev: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=float), faces: wp.array(dtype=int),
                    face: wp.array(dtype=int), bary: wp.array(dtype=wp.vec3), slots: int, radius: wp.array(dtype=float),
                    friction: wp.array(dtype=float), depth: wp.array(dtype=float), first: int):  # fmt: skip
    """Each particle (first + tid) against its contact triangle on every lower layer; a driven
    particle (inverse mass 0) moves the triangle's corners in instead (the lower layer is held under it)."""
    i = wp.tid() + first
    xi = x[i]
    driven = inv_mass[i] == 0.0
    for s in range(slots):
        f = face[i * slots + s]
        if f >= 0:
            a = faces[3 * f + 0]
            b = faces[3 * f + 1]
            c = faces[3 * f + 2]
            bc = bary[i * slots + s]
            if not driven:
                xi = _contact(
                    xi,
                    x_prev[i],
                    x[a],
                    x[b],
                    x[c],
                    x_prev[a],
                    x_prev[b],
                    x_prev[c],
                    bc,
                    radius[i],
                    friction[i],
                    depth[i * slots + s],
                )
                continue
            p0 = x[a]
            p1 = x[b]
            p2 = x[c]
            n = wp.cross(p1 - p0, p2 - p0)
            nl = wp.length(n)
            if nl < 1.0e-12:
                continue
            n = n / nl
            d = wp.dot(xi - (p0 * bc[0] + p1 * bc[1] + p2 * bc[2]), n)
            if d >= radius[i] or d < -depth[i * slots + s]:
                continue
            wa = inv_mass[a] * bc[0]
            wb = inv_mass[b] * bc[1]
            wc = inv_mass[c] * bc[2]
            den = wa + wb + wc
            if den <= 0.0:
                continue
            # each corner moves its share of the shortfall, never more than all of it (the
            # exact split, b_j w_j / sum b_k^2 w_k, throws a corner with a tiny share far away
            # when the triangle's other corners are driven too: a skirt's band on the trousers')
            k = (radius[i] - d) / den
            x[a] = p0 - (k * wa) * n
            x[b] = p1 - (k * wb) * n
            x[c] = p2 - (k * wc) * n
    if not driven:
        x[i] = xi


@wp.func
def _on_hem(mask: int, w0: float, w1: float, w2: float) -> bool:
    """A closest point on a boundary edge of its triangle (bit 0: edge v0-v1, 1: v1-v2, 2: v2-v0)."""
    eps = 1.0e-3
    return ((mask & 1) != 0 and w2 < eps) or ((mask & 2) != 0 and w0 < eps) or ((mask & 4) != 0 and w1 < eps)


@wp.func
def _push_from(
    mesh: wp.uint64, xi: wp.vec3, r: float, reach: float, max_depth: float, hems: wp.array(dtype=int), hem_offset: int
):
    """One push of xi out of a surface to clearance r (see the module docstring).  Returns (new
    position, signed distance d before the push, face or -1, barycentric weights, distance to the
    surface): no face when nothing is within r + reach, the closest point is on the hem
    (``hem_offset`` >= 0: a layer with hems) or the particle is more than ``max_depth`` behind."""
    q = wp.mesh_query_point_sign_normal(mesh, xi, r + reach)
    if not q.result:
        return xi, 1.0e6, -1, wp.vec3(), r + reach
    w = wp.vec3(q.u, q.v, 1.0 - q.u - q.v)
    p = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
    dv = xi - p
    dl = wp.length(dv)
    if hem_offset >= 0:
        if _on_hem(hems[hem_offset + q.face], w[0], w[1], w[2]):
            return xi, 1.0e6, -1, w, dl
    d = q.sign * dl
    if d < -max_depth:
        return xi, d, -1, w, dl
    if d < r:
        # the gradient's direction, but the face normal where the particle is (within float
        # precision) on the surface and x - p is rounding noise
        g = wp.mesh_eval_face_normal(mesh, q.face)
        if dl > 1.0e-5:
            g = dv * (q.sign / dl)
        xi = p + r * g
    return xi, d, q.face, w, wp.max(dl, r)


@wp.kernel
def _push_out(x: wp.array(dtype=wp.vec3), first: int, layer: int, body: wp.uint64, meshes: wp.array(dtype=wp.uint64), hems: wp.array(dtype=int),
              face_offsets: wp.array(dtype=int), radius: wp.array(dtype=float), reach: float, max_depth: float, margin: float, slack: float,
              rounds: int, skip: float, slots: int, checked_at: wp.array(dtype=wp.vec3), gap: wp.array(dtype=float),
              body_face: wp.array(dtype=int), body_bary: wp.array(dtype=wp.vec3), layer_face: wp.array(dtype=int),
              layer_bary: wp.array(dtype=wp.vec3), layer_depth: wp.array(dtype=float), stride: int):  # fmt: skip
    """Push-out of the particles of layer ``layer`` (first + stride tid) from the body and then from each
    lower layer 0..layer-1, the whole sequence up to ``rounds`` times (a push out of one surface,
    or of one side of a crease, can leave the particle behind another); contacts within ``margin``
    are kept for the next step.  A particle that was ``skip`` clear of every surface (hems
    included) at its last check, less how far it moved since, is left alone."""
    i = first + stride * wp.tid()
    xi = x[i]
    if gap[i] - wp.length(xi - checked_at[i]) > skip:
        return
    r0 = radius[i]
    r = r0
    g = float(reach)
    for k in range(rounds):
        pushed = False
        g = float(reach)
        xn, d, f, w, dist = _push_from(body, xi, r, reach, max_depth, hems, -1)
        body_face[i] = -1
        if f >= 0 and wp.max(d, r) < r + margin:
            body_face[i] = f
            body_bary[i] = w
        g = wp.min(g, dist - r0)
        pushed = pushed or (f >= 0 and d < r)
        xi = xn
        for l in range(layer):
            s = i * slots + l
            xn, d, f, w, dist = _push_from(meshes[l], xi, r, reach, max_depth, hems, face_offsets[l])
            layer_face[s] = -1
            if f >= 0 and wp.max(d, r) < r + margin:
                layer_face[s] = f + face_offsets[l]
                layer_bary[s] = w
                layer_depth[s] = slack
            g = wp.min(g, dist - r0)
            pushed = pushed or (f >= 0 and d < r)
            xi = xn
        if not pushed:
            break
        # Still pushing after a round: caught between surfaces nearer each other than 2 r (a
        # crease).  Each further round asks for half the clearance, so the particle settles
        # between them, in front of both, instead of being thrown from one to the other.
        r = 0.5 * r
    x[i] = xi
    checked_at[i] = xi
    gap[i] = g


@wp.kernel
def _relax_stretch(x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=float), pairs: wp.array(dtype=wp.vec2i), rest: wp.array(dtype=float),
                   stretch: wp.array(dtype=int), omega: float, offset: int):  # fmt: skip
    """One under-relaxed Gauss-Seidel sweep of the stretch (edge) constraints offset + tid: each
    edge moves a fraction ``omega`` of the way back to its rest length, split by inverse mass."""
    k = wp.tid() + offset
    if stretch[k] == 0:
        return
    _correct_pair(x, inv_mass, pairs[k][0], pairs[k][1], rest[k], 0.0, 0.0, omega)


@wp.kernel
def _tether(
    x: wp.array(dtype=wp.vec3),
    anchor: wp.array(dtype=int),
    length: wp.array(dtype=float),
    particle: wp.array(dtype=int),
):
    """Long-range attachment of particle[tid] to its driven anchor: if |x_i - x_a| > g, x_i moves
    onto the sphere of radius g about x_a (the anchor does not move: inverse mass 0)."""
    t = wp.tid()
    i = particle[t]
    a = anchor[t]
    d = x[i] - x[a]
    dl = wp.length(d)
    g = length[t]
    if dl > g:
        x[i] = x[a] + d * (g / dl)


@wp.kernel
def _update_velocity(
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    inv_h: float,
    max_speed: float,
):
    i = wp.tid()
    vi = (x[i] - x_prev[i]) * inv_h
    s = wp.length(vi)
    if s > max_speed:
        vi = vi * (max_speed / s)
    v[i] = vi


# ---- the static model ---------------------------------------------------------------------------
def _vertex_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    out = np.zeros(len(v))
    for c in range(3):
        np.add.at(out, f[:, c], area / 3.0)
    return out


def _edges_and_bends(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique edges (E, 2), bending pairs (B, 2) (the two vertices opposite each interior edge) and
    the per-face hem mask (bit 0: edge v0-v1 is on the boundary, bit 1: v1-v2, bit 2: v2-v0)."""
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3F, 2), edge k of face i at row k*F + i
    opp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    key = np.sort(half, axis=1)
    uniq, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    first = np.searchsorted(inv[order], np.arange(len(uniq)))
    interior = np.flatnonzero(count == 2)
    a = opp[order[first[interior]]]
    b = opp[order[first[interior] + 1]]
    bends = np.stack([a, b], 1)
    bends = bends[a != b]
    on_hem = (count[inv] == 1).reshape(3, -1)  # (3, F)
    hem = (on_hem[0] * 1 + on_hem[1] * 2 + on_hem[2] * 4).astype(np.int32)
    return uniq, bends, hem


def waistband(vertices: np.ndarray, faces: np.ndarray, width: float) -> np.ndarray:
    """(N,) bool: vertices within ``width`` metres of the garment's top hem (its highest boundary loop)."""
    loops = boundary_loops(faces)
    band = np.zeros(len(vertices), bool)
    if not loops:
        return band
    top = max(loops, key=lambda lp: vertices[lp, 1].mean())
    import scipy.spatial

    d, _ = scipy.spatial.cKDTree(vertices[top]).query(vertices)
    band[d <= width] = True
    return band


def tethers(vertices: np.ndarray, edges: np.ndarray, driven: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Long-range attachments (Kim, Chentanez and Mueller 2012) of a layer's free particles to its
    driven ones: for each particle i reachable over the rest mesh from a driven particle, the
    nearest driven particle a(i) along the mesh's edges and that path's rest length g_i (the
    shortest-path distance over edges weighted by their rest lengths, Dijkstra from every driven
    particle at once).  The unilateral constraint C_i = |x_i - x_a(i)| - g_i <= 0 keeps cloth
    hanging from a waistband from sagging past its rest length, however far the Gauss-Seidel
    sweeps of the edge constraints are from converged: an error in the edges accumulates from the
    band to the hem, a tether bounds it in one step.

    Args:
        vertices: (N, 3) rest positions.  edges: (E, 2) int.  driven: (N,) bool.
    Returns:
        particles (T,) int64, anchors (T,) int64, lengths (T,) float64 metres (T = the undriven
        particles connected to a driven one; none when nothing is driven).
    """
    import scipy.sparse
    import scipy.sparse.csgraph

    v = np.asarray(vertices, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int64)
    driven = np.asarray(driven, dtype=bool)
    if len(driven) != len(v):
        raise ValueError(f"driven must be ({len(v)},) bool, got {driven.shape}")
    empty = np.zeros(0, np.int64)
    if not driven.any() or len(e) == 0:
        return empty, empty, np.zeros(0)
    w = np.maximum(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1), 1e-9)
    G = scipy.sparse.coo_matrix(
        (np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(len(v), len(v))
    ).tocsr()
    dist, _, source = scipy.sparse.csgraph.dijkstra(
        G, directed=False, indices=np.flatnonzero(driven), min_only=True, return_predecessors=True
    )
    sel = np.flatnonzero(~driven & np.isfinite(dist) & (source >= 0))
    return sel, source[sel].astype(np.int64), dist[sel]


def colour_constraints(pairs: np.ndarray, n_vertices: int) -> np.ndarray:
    """Greedy graph colouring: (C,) int colour per constraint, no two constraints of a colour
    sharing a vertex."""
    used = [0] * n_vertices  # bitmask of colours at each vertex
    colours = np.empty(len(pairs), dtype=np.int64)
    for k, (a, b) in enumerate(pairs.tolist()):
        m = used[a] | used[b]
        c = (~m & (m + 1)).bit_length() - 1  # lowest clear bit
        colours[k] = c
        bit = 1 << c
        used[a] |= bit
        used[b] |= bit
    return colours


@dataclasses.dataclass
class LayerSpec:
    """What the simulator needs of one layer: rest mesh (N, 3), (M, 3), thickness, parameters, and
    optionally (N,) bool vertices that are driven (kinematic) rather than simulated."""

    vertices: np.ndarray
    faces: np.ndarray
    thickness: float
    params: ClothParams
    pinned: np.ndarray | None = None


class ClothSim:
    """The garment layers of one character as one particle system (see the module docstring).

    Args:
        layers: innermost first.  Their rest vertices give the rest lengths and masses.
        body_faces: (F, 3) triangles of the body (the collider), outward.
        body_vertices: (V, 3) the body where the simulation starts.
        settings: :class:`SimSettings`.
        device: Warp device (default: CUDA if present, else the CPU).
    """

    def __init__(self, layers: list[LayerSpec], body_faces: np.ndarray, body_vertices: np.ndarray,
                 settings: SimSettings = SimSettings(), device: str | None = None):  # fmt: skip
        if not layers:
            raise ValueError("ClothSim needs at least one layer")
        wp.init()
        self.device = wp.get_device(device)
        self.settings = settings
        dev = self.device
        self.n_layers = len(layers)
        sizes = [len(L.vertices) for L in layers]
        self.starts = np.r_[0, np.cumsum(sizes)].astype(np.int64)
        self.n = int(self.starts[-1])
        X = np.concatenate([np.asarray(L.vertices, dtype=np.float64) for L in layers])
        pairs, rest, comp, kind, faces, hems, face_offsets = [], [], [], [], [], [], [0]
        tether_i, tether_a, tether_l = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0)]
        inv_mass = np.empty(self.n)
        radius = np.empty(self.n)
        friction = np.empty(self.n)
        damping = np.empty(self.n)
        for k, L in enumerate(layers):
            f = np.asarray(L.faces, dtype=np.int64)
            v = np.asarray(L.vertices, dtype=np.float64)
            s0, s1 = self.starts[k], self.starts[k + 1]
            area = _vertex_areas(v, f)
            mass = L.params.density * np.maximum(area, 1e-6)
            inv_mass[s0:s1] = 1.0 / mass
            radius[s0:s1] = L.thickness if L.params.thickness is None else L.params.thickness
            friction[s0:s1] = L.params.friction
            damping[s0:s1] = L.params.damping
            e, b, hem = _edges_and_bends(f)
            pinned = waistband(v, f, L.params.waistband) if L.params.waistband > 0 else np.zeros(len(v), bool)
            if L.pinned is not None:
                pinned |= np.asarray(L.pinned, dtype=bool)
            inv_mass[s0:s1][pinned] = 0.0
            if settings.tether_slack is not None:
                ti, ta, tl = tethers(v, e, pinned)
                tether_i.append(ti + s0)
                tether_a.append(ta + s0)
                tether_l.append(tl * (1.0 + settings.tether_slack))
            for p, a, stretch in ((e, L.params.stretch_compliance, 1), (b, L.params.bend_compliance, 0)):
                pairs.append(p + s0)
                rest.append(np.linalg.norm(v[p[:, 0]] - v[p[:, 1]], axis=1))
                comp.append(np.full(len(p), a))
                kind.append(np.full(len(p), stretch, dtype=np.int32))
            faces.append(f + s0)
            hems.append(hem)
            face_offsets.append(face_offsets[-1] + len(f))
        pairs = np.concatenate(pairs)
        rest = np.concatenate(rest)
        comp = np.concatenate(comp)
        kind = np.concatenate(kind)
        colours = colour_constraints(pairs, self.n)
        # Layers share no vertices: constraints go layer by layer (each layer's a contiguous range,
        # for the clean-up's relaxation of one layer at a time), by colour within a layer.
        owner = np.searchsorted(self.starts, pairs[:, 0], side="right") - 1
        order = np.lexsort((colours, owner))
        pairs, rest, comp, kind, colours, owner = (
            pairs[order],
            rest[order],
            comp[order],
            kind[order],
            colours[order],
            owner[order],
        )
        chunk = owner * (int(colours.max()) + 1) + colours
        cuts = np.r_[0, np.flatnonzero(np.diff(chunk)) + 1, len(chunk)]
        self.colour_ranges = [(int(a), int(b - a)) for a, b in zip(cuts[:-1], cuts[1:])]
        layer_cuts = np.searchsorted(owner, np.arange(self.n_layers + 1))
        self.layer_constraints = [
            (int(layer_cuts[k]), int(layer_cuts[k + 1] - layer_cuts[k])) for k in range(self.n_layers)
        ]
        self.n_constraints = len(pairs)
        self.extra_iterations = [int(L.params.extra_iterations) for L in layers]
        self.rest_lengths = rest
        self.pairs = pairs
        self.layer_faces = [np.asarray(L.faces, dtype=np.int64) for L in layers]

        vec3 = wp.vec3
        self.x = wp.array(X.astype(np.float32), dtype=vec3, device=dev)
        self.v = wp.zeros(self.n, dtype=vec3, device=dev)
        self.x_prev = wp.array(X.astype(np.float32), dtype=vec3, device=dev)
        self.inv_mass = wp.array(inv_mass.astype(np.float32), dtype=float, device=dev)
        self.pinned = inv_mass == 0.0
        self.target_a = wp.array(X.astype(np.float32), dtype=vec3, device=dev)
        self.target_b = wp.array(X.astype(np.float32), dtype=vec3, device=dev)
        self.radius = wp.array(radius.astype(np.float32), dtype=float, device=dev)
        self.friction = wp.array(friction.astype(np.float32), dtype=float, device=dev)
        self.no_friction = wp.zeros(self.n, dtype=float, device=dev)
        self.damping = wp.array(damping.astype(np.float32), dtype=float, device=dev)
        self.pairs_wp = wp.array(pairs.astype(np.int32), dtype=wp.vec2i, device=dev)
        self.rest_wp = wp.array(rest.astype(np.float32), dtype=float, device=dev)
        self.comp_wp = wp.array(comp.astype(np.float32), dtype=float, device=dev)
        self.lam = wp.zeros(len(pairs), dtype=float, device=dev)
        self.stretch_wp = wp.array(kind, dtype=int, device=dev)
        self.faces_wp = wp.array(np.concatenate(faces).astype(np.int32).ravel(), dtype=int, device=dev)
        self.tether_particles = np.concatenate(tether_i)
        self.tether_anchors = np.concatenate(tether_a)
        self.tether_lengths = np.concatenate(tether_l)
        self.tether_i_wp = wp.array(self.tether_particles.astype(np.int32), dtype=int, device=dev)
        self.tether_a_wp = wp.array(self.tether_anchors.astype(np.int32), dtype=int, device=dev)
        self.tether_l_wp = wp.array(self.tether_lengths.astype(np.float32), dtype=float, device=dev)

        # body collider
        bf = np.asarray(body_faces, dtype=np.int32)
        bv = np.asarray(body_vertices, dtype=np.float32)
        self.body_faces_wp = wp.array(bf.ravel(), dtype=int, device=dev)
        self.body_a = wp.array(bv, dtype=vec3, device=dev)
        self.body_b = wp.array(bv, dtype=vec3, device=dev)
        self.body_points = wp.array(bv, dtype=vec3, device=dev)
        self.body_mesh = wp.Mesh(points=self.body_points, indices=self.body_faces_wp)
        self.body_face = wp.full(self.n, -1, dtype=int, device=dev)
        self.body_bary = wp.zeros(self.n, dtype=vec3, device=dev)
        self.x_query = wp.zeros(self.n, dtype=vec3, device=dev)

        # lower-layer colliders: one mesh per layer (all but the outermost) over a copy of its points
        self.slots = max(1, self.n_layers - 1)
        self.layer_meshes, self.layer_points, self.layer_hems, self.layer_local_faces = [], [], [], []
        for k in range(self.n_layers - 1):
            pts = wp.array(X[self.starts[k] : self.starts[k + 1]].astype(np.float32), dtype=vec3, device=dev)
            idx = wp.array(self.layer_faces[k].astype(np.int32).ravel(), dtype=int, device=dev)
            self.layer_points.append(pts)
            self.layer_local_faces.append(idx)
            self.layer_meshes.append(wp.Mesh(points=pts, indices=idx))
            self.layer_hems.append(wp.array(hems[k], dtype=int, device=dev))
        self.face_offsets = face_offsets
        # the clean-up's push-out: every lower layer's mesh, hem masks (by global face index), and
        # per particle where it was last checked and how far it then was from every surface
        self.layer_mesh_ids = wp.array(
            np.array([m.id for m in self.layer_meshes] + [0], dtype=np.uint64), dtype=wp.uint64, device=dev
        )
        self.hems_wp = wp.array(np.concatenate(hems).astype(np.int32), dtype=int, device=dev)
        self.face_offsets_wp = wp.array(np.asarray(face_offsets, dtype=np.int32), dtype=int, device=dev)
        self.checked_at = wp.zeros(self.n, dtype=vec3, device=dev)
        self.gap = wp.zeros(self.n, dtype=float, device=dev)
        self.layer_face = wp.full(self.n * self.slots, -1, dtype=int, device=dev)
        self.layer_bary = wp.zeros(self.n * self.slots, dtype=vec3, device=dev)
        self.layer_depth = wp.zeros(self.n * self.slots, dtype=float, device=dev)
        self.max_depth = 0.05
        self._commands: dict = {}
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        self.threads = settings.threads or cores
        self._pool = None
        if self.device.is_cpu and self.threads > 1:
            # loaded here, not by the first split launch's threads at once
            wp.load_module(sys.modules[__name__], device=dev)
            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="cloth")
        # where the layers split into two groups of about equal sweeping work (constraints x sweeps)
        self.split_layer = None
        if self._pool is not None and self.n_layers > 1 and not settings.colour_launches:
            work = np.array(
                [n * (settings.iterations + e) for (_, n), e in zip(self.layer_constraints, self.extra_iterations)],
                dtype=float,
            )
            below = np.cumsum(work)[:-1]
            self.split_layer = int(np.argmin(np.maximum(below, work.sum() - below))) + 1

    def close(self) -> None:
        """Let the CPU worker threads go now (else they go when the simulation is garbage-collected)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
            self.split_layer = None

    def _launch(self, kernel, dim: int, inputs: list) -> None:
        """``wp.launch`` on this simulation's device, recorded the first time for these inputs and
        replayed after: a frame makes some 300 launches of the same few kernels on the same
        arrays, and a launch's Python side (about 60 us here, 7 us replayed) outweighs many of the
        kernels."""
        key = (kernel.key, dim) + tuple(
            id(a) if isinstance(a, wp.array) else (tuple(a) if hasattr(a, "__len__") else a) for a in inputs
        )
        entry = self._commands.get(key)
        if entry is None:
            # the inputs stay referenced with the record, so no array's id is reused while it lives
            entry = self._commands[key] = (
                wp.launch(kernel, dim, inputs=inputs, device=self.device, record_cmd=True),
                list(inputs),
            )
        entry[0].launch()

    def _per_particle(self, kernel, first: int, count: int, inputs) -> None:
        """Launch ``kernel`` over particles first .. first + count - 1 whose threads touch only
        their own particle's state; ``inputs(start, stride)`` its inputs for the particles start,
        start + stride, ...  On the CPU these are dealt out over ``self.threads`` threads, every
        n-th particle to one thread (neighbouring particles cost about the same: in contact or not)."""
        n = 1 if self._pool is None else min(self.threads, count // MIN_SPLIT)
        if n <= 1:
            self._launch(kernel, count, inputs(first, 1))
            return
        jobs = [
            self._pool.submit(self._launch, kernel, len(range(t, count, n)), inputs(first + t, n)) for t in range(1, n)
        ]
        self._launch(kernel, len(range(0, count, n)), inputs(first, n))
        for job in jobs:
            job.result()

    # ---- state ------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        """(N, 3) float64 current particle positions, all layers (innermost first)."""
        return self.x.numpy().astype(np.float64)

    def velocities(self) -> np.ndarray:
        return self.v.numpy().astype(np.float64)

    def layer_slice(self, k: int) -> slice:
        return slice(int(self.starts[k]), int(self.starts[k + 1]))

    def set_state(self, x: np.ndarray, v: np.ndarray | None = None) -> None:
        """Overwrite positions (N, 3) and velocities (N, 3) (zero when None)."""
        x = np.asarray(x, dtype=np.float32)
        if x.shape != (self.n, 3) or not np.all(np.isfinite(x)):
            raise ValueError(f"state must be finite ({self.n}, 3), got {x.shape}")
        self.x.assign(x)
        self.v.assign(np.zeros_like(x) if v is None else np.asarray(v, dtype=np.float32))

    def set_targets(self, targets: np.ndarray) -> None:
        """Where the driven (pinned) particles are now, (N, 3) (only their rows matter)."""
        t = np.asarray(targets, dtype=np.float32)
        self.target_a.assign(t)
        self.target_b.assign(t)

    def set_body(self, body_vertices: np.ndarray) -> None:
        """Place the body (V, 3) without moving it through the substeps (start of a sequence)."""
        bv = np.asarray(body_vertices, dtype=np.float32)
        self.body_a.assign(bv)
        self.body_b.assign(bv)

    # ---- one frame ----------------------------------------------------------------------------
    def _detect(self, t: float, lookahead: float, margin: float | None = None) -> None:
        """Contacts for the coming interval: each particle moved on by ``lookahead`` (a fraction of
        the frame) of its skinned motion over the frame (targets), against the body at time t of the
        frame (0..1) and the lower layers moved on the same way, so that colliders approaching within
        the interval are found.  (The simulated velocity would do too, were it not for the spikes a
        collision push leaves in it.)"""
        s = self.settings
        margin = s.contact_margin if margin is None else margin
        wp.launch(
            _lookahead,
            self.n,
            inputs=[self.x, self.target_a, self.target_b, lookahead, self.x_query],
            device=self.device,
        )
        wp.launch(
            _lerp_points,
            len(self.body_points),
            inputs=[self.body_a, self.body_b, t, self.body_points],
            device=self.device,
        )
        self.body_mesh.refit()
        wp.launch(
            _detect_body,
            self.n,
            inputs=[self.body_mesh.id, self.x_query, self.radius, margin, self.body_face, self.body_bary],
            device=self.device,
        )
        for k, mesh in enumerate(self.layer_meshes):
            wp.launch(
                _copy_range,
                len(self.layer_points[k]),
                inputs=[self.x_query, int(self.starts[k]), self.layer_points[k]],
                device=self.device,
            )
            mesh.refit()
        # slot l of particle i: its contact on layer l (particles of layers above l only)
        self.layer_face.fill_(-1)
        for l, mesh in enumerate(self.layer_meshes):
            first = int(self.starts[l + 1])
            count = self.n - first
            wp.launch(_detect_layer, count, inputs=[mesh.id, self.face_offsets[l], self.layer_hems[l], self.layer_points[l], self.layer_local_faces[l],
                                                    self.x_query, first, self.radius, margin, l, self.slots, SIDE_SLACK, self.max_depth,
                                                    self.layer_face, self.layer_bary, self.layer_depth],
                      device=self.device)  # fmt: skip

    def _solve_constraints(self, inv_h2: float, k0: int = 0, k1: int | None = None) -> None:
        """One sweep of the constraints of layers k0 .. k1 - 1 (default: every layer); a layer's
        constraints, and so a run of layers', are one contiguous range."""
        k1 = self.n_layers if k1 is None else k1
        first = self.layer_constraints[k0][0]
        count = sum(n for _, n in self.layer_constraints[k0:k1])
        if count == 0:
            return
        args = [self.x, self.inv_mass, self.pairs_wp, self.rest_wp, self.comp_wp, self.lam, inv_h2]
        if self.device.is_cpu and not self.settings.colour_launches:
            self._launch(_solve_distance, count, args + [first])
        else:
            for start, n in self.colour_ranges:
                if first <= start < first + count:
                    self._launch(_solve_distance, n, args + [start])

    def _solve_layers(self, inv_h2: float) -> None:
        """The substep's constraint sweeps: ``iterations`` of every constraint, then each layer's
        extra sweeps of its own.  Layers share no particles, so on the CPU the layers below
        ``self.split_layer`` are swept on another thread while this one sweeps the rest: each
        layer's sweeps in the same order as in one launch, so the same result."""
        c = self.split_layer
        if self._pool is None or c is None:
            self._solve_range(inv_h2, 0, self.n_layers)
            return
        job = self._pool.submit(self._solve_range, inv_h2, 0, c)
        self._solve_range(inv_h2, c, self.n_layers)
        job.result()

    def _solve_range(self, inv_h2: float, k0: int, k1: int) -> None:
        """The substep's sweeps of layers k0 .. k1 - 1: ``iterations`` of them all, then each one's extra sweeps."""
        for _ in range(self.settings.iterations):
            self._solve_constraints(inv_h2, k0, k1)
        for k in range(k0, k1):
            for _ in range(self.extra_iterations[k]):
                self._solve_constraints(inv_h2, k, k + 1)

    def _tether(self) -> None:
        """The long-range attachments (:func:`tethers`): particles past their tether's length
        pulled back onto it."""
        if len(self.tether_particles):
            self._launch(
                _tether, len(self.tether_particles), [self.x, self.tether_a_wp, self.tether_l_wp, self.tether_i_wp]
            )

    def _collide(self, t0: float, t1: float, friction=None, layer: int | None = None) -> None:
        """Collisions with the current contacts of every particle (or of layer ``layer``'s)."""
        mu = self.friction if friction is None else friction
        first, count = (
            (0, self.n)
            if layer is None
            else (int(self.starts[layer]), int(self.starts[layer + 1] - self.starts[layer]))
        )
        self._launch(_collide_body, count, [self.x, self.x_prev, self.inv_mass, self.body_a, self.body_b, t0, t1, self.body_faces_wp,
                                            self.body_face, self.body_bary, self.radius, mu, self.max_depth, first])  # fmt: skip
        if self.layer_meshes and layer != 0:
            self._launch(_collide_layers, count, [self.x, self.x_prev, self.inv_mass, self.faces_wp, self.layer_face, self.layer_bary,
                                                  self.slots, self.radius, mu, self.layer_depth, first])  # fmt: skip

    def step(self, body_next: np.ndarray, targets_next: np.ndarray | None = None, detect_first: bool = True) -> None:
        """Advance one frame (1/fps s) while the body moves from its last pose to ``body_next`` (V, 3).

        ``targets_next`` (N, 3): where skinning puts every particle at the end of the frame; the
        driven (pinned) particles move there linearly from their last targets, and contact search
        looks ahead along this motion.  None: nothing driven, no look-ahead.  ``detect_first``
        False keeps the contacts of the last :meth:`project` for the first interval (they were
        found where the particles and the body are now)."""
        s = self.settings
        self.body_a.assign(self.body_b)
        self.body_b.assign(np.asarray(body_next, dtype=np.float32))
        if targets_next is not None:
            self.target_a.assign(self.target_b)
            self.target_b.assign(np.asarray(targets_next, dtype=np.float32))
        else:
            self.target_a.assign(self.target_b)
        drive = targets_next is not None and self.pinned.any()
        h = 1.0 / (s.fps * s.substeps)
        g = wp.vec3(*[float(c) for c in s.gravity])
        for k in range(s.substeps):
            t0, t1 = k / s.substeps, (k + 1) / s.substeps
            if k % s.detect_every == 0 and (k > 0 or detect_first):
                t_next = min(1.0, (k + s.detect_every) / s.substeps)
                self._detect(t_next, t_next - t0)
            self._launch(_predict, self.n, [self.x, self.v, self.x_prev, self.inv_mass, self.damping, g, h])
            if drive:
                self._launch(_drive_pinned, self.n, [self.x, self.inv_mass, self.target_a, self.target_b, t1])
            self.lam.zero_()
            self._solve_layers(1.0 / (h * h))
            self._tether()
            self._collide(t0, t1)
            self._launch(_update_velocity, self.n, [self.x, self.x_prev, self.v, 1.0 / h, s.max_speed])

    def _push_out(self, k: int, reach: float, rounds: int, skip: float) -> None:
        """Push-out (module docstring) of layer k's particles from the body and from layers 0..k-1
        where they now are.  ``skip``: particles that were that far clear of everything at their
        last check, less how far they moved since, are not checked again."""
        s = self.settings
        s0, s1 = int(self.starts[k]), int(self.starts[k + 1])
        self._per_particle(_push_out, s0, s1 - s0, lambda start, stride: [self.x, start, k, self.body_mesh.id, self.layer_mesh_ids, self.hems_wp,
                                                                  self.face_offsets_wp, self.radius, reach, self.max_depth, s.contact_margin,
                                                                  SIDE_SLACK, rounds, skip, self.slots, self.checked_at, self.gap,
                                                                  self.body_face, self.body_bary, self.layer_face, self.layer_bary,
                                                                  self.layer_depth, stride])  # fmt: skip

    def project(
        self,
        x: np.ndarray,
        relax: int = 8,
        omega: float = 0.5,
        reach: float = PUSH_REACH,
        rounds: int = 3,
        skip: float = 0.0,
    ) -> np.ndarray:
        """Clean-up of given positions (N, 3) against the body at its current pose (the end of the
        last :meth:`step`, or :meth:`set_body`) and against each other, without friction, one layer
        at a time from the innermost out, each against the finished layers below it:

        1. push-out of the layer's particles (module docstring) from the body and every lower
           layer within their thickness plus ``reach`` (metres), the body then each lower layer,
           up to ``rounds`` times (each asking half the clearance of the last);
        2. ``relax`` sweeps of the layer's stretch constraints, each moving every edge ``omega`` of
           the way back to its rest length (skinning stretches and squeezes cloth at bending
           joints), each followed by collisions with the contacts 1. found;
        3. push-out again of the particles that 2. may have brought back: all but those still
           ``skip`` metres clear of everything, less how far they moved (the surfaces below do not
           move any more, so ``skip`` = 0 misses none);

        then the layer's collision mesh is refitted for the layers above.  Driven particles are
        pushed out too (a belt is not inside the body) but not relaxed.  The contacts of the
        push-out stay for the next :meth:`step` (``detect_first=False``).  Used on the blended mesh
        (Eq. 8): a blend of two meshes can cross the body and the lower layers wherever either of
        them does, or where they differ.
        Returns (N, 3) float64.
        """
        if relax < 0 or not 0 <= omega <= 1 or reach <= 0 or rounds < 1 or skip < 0:
            raise ValueError(
                f"bad clean-up settings: relax {relax}, omega {omega}, reach {reach}, rounds {rounds}, skip {skip}"
            )
        self.x.assign(np.asarray(x, dtype=np.float32))
        wp.launch(
            _lerp_points,
            len(self.body_points),
            inputs=[self.body_a, self.body_b, 1.0, self.body_points],
            device=self.device,
        )
        self.body_mesh.refit()
        for k in range(self.n_layers):
            self._push_out(k, reach, rounds, np.inf)
            if relax:
                offset, count = self.layer_constraints[k]
                # a layer given extra sweeps in the step gets as many times more in the clean-up
                for _ in range(relax + (relax * self.extra_iterations[k]) // self.settings.iterations):
                    wp.copy(self.x_prev, self.x)
                    self._launch(
                        _relax_stretch,
                        count,
                        [self.x, self.inv_mass, self.pairs_wp, self.rest_wp, self.stretch_wp, omega, offset],
                    )
                    self._collide(1.0, 1.0, self.no_friction, layer=k)
                self._push_out(k, reach, rounds, skip)
            if k < self.n_layers - 1:
                s0, s1 = int(self.starts[k]), int(self.starts[k + 1])
                self._launch(_copy_range, s1 - s0, [self.x, s0, self.layer_points[k]])
                self.layer_meshes[k].refit()
        return self.positions()
