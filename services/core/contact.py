"""Box–box contact for the simulated F/T sensor: separating-axis detection and Hunt–Crossley force.

What: two oriented boxes (the satellite mockups), a separating-axis test (15 axes) that returns the contact
normal, depth and point, the Hunt–Crossley force law F = k δⁿ (1 + χ δ̇), F ≥ 0, with χ set from a desired
coefficient of restitution through the *exact* Hunt–Crossley relation, and a stateful pair model that
sub-steps the contact so that it is resolved in time.

Why: the sim backend must produce the wrench a real sensor would read when the two mockups touch.
Hunt–Crossley
has a continuous force at first touch and no pull at separation (Kelvin–Voigt has both defects), and its
restitution depends only on u₀ = χ·v_in, exactly (docs/physics.md "Contact"):

    u₀ − ln(1 + u₀) = −e·u₀ − ln(1 − e·u₀)

(derived from m v dv / (1 + χ v) = −k δⁿ dδ integrated over a closed compression/restitution loop; it holds
for any k, n and mass). The popular Lankarani–Nikravesh map χ = 3(1 − e²)/(4 v_in) is only good near e ≈ 1.

Pure: stdlib, numpy and pinocchio only; no globals, no clock (time steps are passed in).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

__all__ = [
    "Box",
    "Contact",
    "ContactModel",
    "ContactParams",
    "ContactWrenches",
    "box_box_contact",
    "hunt_crossley_force",
    "hunt_crossley_u0",
    "lankarani_nikravesh_chi",
    "restitution_from_u0",
]


# ------------------------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Box:
    """An oriented box.

    Attributes:
        world_T_box: pose of the box centre and axes in the world (lab) frame.
        size_m: full edge lengths along the box's own x, y, z axes [m].
    """

    world_T_box: pin.SE3
    size_m: np.ndarray

    @property
    def half_extents(self) -> np.ndarray:
        """Half edge lengths [m]."""
        return 0.5 * np.asarray(self.size_m, dtype=float)

    def vertices(self) -> np.ndarray:
        """The 8 vertices in world coordinates, shape (8, 3) [m]."""
        h = self.half_extents
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        R = self.world_T_box.rotation
        return self.world_T_box.translation + (signs * h) @ R.T


@dataclass(frozen=True)
class Contact:
    """Result of a box–box overlap test.

    Attributes:
        normal: unit contact normal in world axes, pointing from box A towards box B.
        depth: penetration depth along the normal [m], ≥ 0.
        point: contact point in world coordinates [m], midway between the two surfaces.
        axis_kind: which SAT axis won: "face_a", "face_b" or "edge" (for debugging and tests).
    """

    normal: np.ndarray
    depth: float
    point: np.ndarray
    axis_kind: str


_PARALLEL_EPS = 1e-9
"""Cross products of edge directions with a norm below this are skipped (parallel edges) [-]."""

_FACE_BIAS = 1.0 + 1e-6
"""Edge axes must beat face axes by this relative margin to win (avoids flip-flopping on ties) [-]."""


def box_box_contact(a: Box, b: Box) -> Contact | None:
    """Separating-axis test between two oriented boxes (Gottschalk's 15 axes).

    Returns None if a separating axis exists (touching counts as separated: depth must be > 0), else the
    axis of least penetration as a `Contact` with the normal from A to B. The contact point is found by
    clipping the incident face of one box against the reference face of the other (face axes) or as the
    midpoint of the closest points of the two supporting edges (edge–edge axes).
    """
    Ta, Tb = a.world_T_box, b.world_T_box
    ha = tuple((0.5 * np.asarray(a.size_m, dtype=float)).tolist())
    hb = tuple((0.5 * np.asarray(b.size_m, dtype=float)).tolist())
    hit = _sat(tuple(Ta.rotation.reshape(9).tolist()), tuple(Ta.translation.tolist()), ha,
               tuple(Tb.rotation.reshape(9).tolist()), tuple(Tb.translation.tolist()), hb)
    if hit is None:
        return None
    return _contact_of(a, b, hit)


_SatHit = tuple[float, tuple[float, float, float], str, tuple[int, int]]
"""(depth, normal A→B, axis kind, (i, j) edge indices) of an overlapping pair."""


def _contact_of(a: Box, b: Box, hit: _SatHit) -> Contact:
    depth, normal, kind, ij = hit
    n = np.array(normal)
    if kind == "face_a":
        point = _face_contact_point(a, b, n)
    elif kind == "face_b":
        point = _face_contact_point(b, a, -n)
    else:
        point = _edge_contact_point(a, b, n, ij)
    return Contact(normal=n, depth=depth, point=point, axis_kind=kind)


def _axis(Ra: tuple[float, ...], Rb: tuple[float, ...], k: int) -> tuple[float, float, float] | None:
    """SAT axis k (unnormalised for k < 6): 0–2 A's face normals, 3–5 B's, 6–14 A edge i × B edge j (unit;
    None when the edges are parallel)."""
    if k < 3:
        return Ra[k], Ra[3 + k], Ra[6 + k]
    if k < 6:
        k -= 3
        return Rb[k], Rb[3 + k], Rb[6 + k]
    i, j = divmod(k - 6, 3)
    a0, a1, a2 = Ra[i], Ra[3 + i], Ra[6 + i]
    b0, b1, b2 = Rb[j], Rb[3 + j], Rb[6 + j]
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    norm = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    if norm < _PARALLEL_EPS:
        return None
    return c0 / norm, c1 / norm, c2 / norm


def _gap(Ra: tuple[float, ...], ha: tuple[float, ...], Rb: tuple[float, ...], hb: tuple[float, ...],
         t: tuple[float, float, float], u: tuple[float, float, float]) -> tuple[float, float]:
    """(overlap of the two projections on u, signed centre distance t·u)."""
    u0, u1, u2 = u
    ra = (ha[0] * abs(Ra[0] * u0 + Ra[3] * u1 + Ra[6] * u2) + ha[1] * abs(Ra[1] * u0 + Ra[4] * u1 + Ra[7] * u2)
          + ha[2] * abs(Ra[2] * u0 + Ra[5] * u1 + Ra[8] * u2))
    rb = (hb[0] * abs(Rb[0] * u0 + Rb[3] * u1 + Rb[6] * u2) + hb[1] * abs(Rb[1] * u0 + Rb[4] * u1 + Rb[7] * u2)
          + hb[2] * abs(Rb[2] * u0 + Rb[5] * u1 + Rb[8] * u2))
    dist = t[0] * u0 + t[1] * u1 + t[2] * u2
    return ra + rb - abs(dist), dist


def _sat(Ra: tuple[float, ...], pa: tuple[float, float, float], ha: tuple[float, ...],
         Rb: tuple[float, ...], pb: tuple[float, float, float], hb: tuple[float, ...]) -> _SatHit | None:
    """The 15-axis test on plain floats (rotations row-major 9-tuples); None if a separating axis exists."""
    t = (pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2])
    best_depth = math.inf
    best: _SatHit | None = None
    for k in range(15):
        u = _axis(Ra, Rb, k)
        if u is None:
            continue
        overlap, dist = _gap(Ra, ha, Rb, hb, t, u)
        if overlap <= 0.0:
            return None
        if overlap * (1.0 if k < 6 else _FACE_BIAS) < best_depth:
            best_depth = overlap
            kind = "face_a" if k < 3 else ("face_b" if k < 6 else "edge")
            ij = (k, -1) if k < 3 else ((-1, k - 3) if k < 6 else divmod(k - 6, 3))
            best = (overlap, u if dist >= 0.0 else (-u[0], -u[1], -u[2]), kind, ij)
    return best


def _separated(Ra: tuple[float, ...], pa: tuple[float, float, float], ha: tuple[float, ...],
               Rb: tuple[float, ...], pb: tuple[float, float, float], hb: tuple[float, ...], margin: float,
               first: int) -> int:
    """Index of a SAT axis (fixed in the world, as of now) whose gap exceeds `margin`, trying `first` first;
    -1 if none does. A gap larger than the relative motion over a step keeps the boxes apart the whole
    step (see `ContactModel.step`)."""
    t = (pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2])
    for k in (first, *range(15)):
        u = _axis(Ra, Rb, k)
        if u is None:
            continue
        if k < 6:  # face normals are unit only up to round-off: normalise for a true distance
            n = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
            u = (u[0] / n, u[1] / n, u[2] / n)
        if -_gap(Ra, ha, Rb, hb, t, u)[0] > margin:
            return k
    return -1


def _face_contact_point(ref: Box, inc: Box, n: np.ndarray) -> np.ndarray:
    """Contact point when a face of `ref` (normal n, pointing from ref to inc) is the separating axis.

    The face of `inc` most anti-parallel to n is clipped (Sutherland–Hodgman) against the side planes of the
    reference face; the clipped points below the reference face are moved half-way up to it and averaged.
    """
    Rr, Ri = ref.world_T_box.rotation, inc.world_T_box.rotation
    hr, hi = ref.half_extents, inc.half_extents
    cr, ci = ref.world_T_box.translation, inc.world_T_box.translation

    # reference face: axis k of ref with sign s so that s*Rr[:,k] ≈ n
    proj = Rr.T @ n
    k = int(np.argmax(np.abs(proj)))
    u_idx, v_idx = [m for m in range(3) if m != k]
    face_c = cr + np.sign(proj[k]) * hr[k] * Rr[:, k]
    u, v = Rr[:, u_idx], Rr[:, v_idx]

    # incident face: axis of inc most anti-parallel to n
    proj_i = Ri.T @ n
    ki = int(np.argmax(np.abs(proj_i)))
    si = -np.sign(proj_i[ki]) if proj_i[ki] != 0.0 else -1.0
    a_idx, b_idx = [m for m in range(3) if m != ki]
    inc_c = ci + si * hi[ki] * Ri[:, ki]
    ea, eb = hi[a_idx] * Ri[:, a_idx], hi[b_idx] * Ri[:, b_idx]
    poly = [inc_c + ea + eb, inc_c - ea + eb, inc_c - ea - eb, inc_c + ea - eb]

    # clip against the 4 side planes of the reference face: |(p - face_c)·u| <= hr[u], same for v
    for axis, half in ((u, hr[u_idx]), (v, hr[v_idx])):
        for sgn in (1.0, -1.0):
            poly = _clip_polygon(poly, sgn * axis, half + float(sgn * axis @ face_c))
            if not poly:
                break
        if not poly:
            break

    pts = []
    for p in poly:
        depth = float((face_c - p) @ n)
        if depth > 0.0:
            pts.append(p + 0.5 * depth * n)
    if not pts:  # numerical corner case: fall back to the deepest vertex of inc
        verts = inc.vertices()
        p = verts[int(np.argmin(verts @ n))]
        depth = float((face_c - p) @ n)
        return p + 0.5 * depth * n
    return np.mean(np.array(pts), axis=0)


def _clip_polygon(poly: list[np.ndarray], normal: np.ndarray, offset: float) -> list[np.ndarray]:
    """Keep the part of a convex polygon with normal·p <= offset (Sutherland–Hodgman, one plane)."""
    out: list[np.ndarray] = []
    m = len(poly)
    for idx in range(m):
        p, q = poly[idx], poly[(idx + 1) % m]
        dp, dq = float(normal @ p) - offset, float(normal @ q) - offset
        if dp <= 0.0:
            out.append(p)
        if (dp < 0.0 < dq) or (dq < 0.0 < dp):
            out.append(p + (q - p) * (dp / (dp - dq)))
    return out


def _edge_contact_point(a: Box, b: Box, n: np.ndarray, ij: tuple[int, int]) -> np.ndarray:
    """Contact point for an edge–edge axis: midpoint of the closest points of the two supporting edges."""
    i, j = ij
    Ra, Rb = a.world_T_box.rotation, b.world_T_box.rotation
    ha, hb = a.half_extents, b.half_extents
    pa = a.world_T_box.translation.copy()
    for m in range(3):
        if m != i:
            pa += np.sign(Ra[:, m] @ n) * ha[m] * Ra[:, m]
    pb = b.world_T_box.translation.copy()
    for m in range(3):
        if m != j:
            pb -= np.sign(Rb[:, m] @ n) * hb[m] * Rb[:, m]
    da, db = Ra[:, i], Rb[:, j]
    # closest points of lines pa + s da, pb + t db (segments clamped to the half lengths)
    r = pa - pb
    b_ = float(da @ db)
    c_ = float(da @ r)
    f_ = float(db @ r)
    denom = 1.0 - b_ * b_
    s = (b_ * f_ - c_) / denom if denom > _PARALLEL_EPS else 0.0
    s = float(np.clip(s, -ha[i], ha[i]))
    tt = float(np.clip(f_ + b_ * s, -hb[j], hb[j]))
    return 0.5 * ((pa + s * da) + (pb + tt * db))


# ------------------------------------------------------------------------------------------------------------
# Hunt–Crossley
# ------------------------------------------------------------------------------------------------------------
def _restitution_residual(u: float, e: float) -> float:
    """g(u) = [u − ln(1+u)] − [−e·u − ln(1 − e·u)]; its non-trivial root in (0, 1/e) is u₀."""
    return (u - math.log1p(u)) + (e * u + math.log1p(-e * u))


def hunt_crossley_u0(e: float, tol: float = 1e-12, max_iter: int = 200) -> float:
    """Solve u₀ − ln(1+u₀) = −e·u₀ − ln(1 − e·u₀) for u₀ = χ·v_in [-] (exact Hunt–Crossley restitution).

    Safeguarded Newton inside a bisection bracket (no scipy in the core). g(u) > 0 just above 0
    (g ≈ (1 − e²)u²/2) and g → −∞ as u → 1/e, so the root is bracketed in (0, 1/e).

    Args:
        e: coefficient of restitution, 0 < e ≤ 1 (e = 1 gives u₀ = 0: purely elastic).
        tol: absolute tolerance on u₀.
        max_iter: iteration cap.
    """
    if not 0.0 < e <= 1.0:
        raise ValueError(f"restitution e must be in (0, 1], got {e}")
    if e >= 1.0 - 1e-12:
        return 0.0
    hi = (1.0 / e) * (1.0 - 1e-15)
    # lower bracket: series root of (1−e²)u²/2 − (1+e³)u³/3 as a scale, shrunk until g > 0
    lo = min(0.5 * 1.5 * (1.0 - e * e) / (1.0 + e**3), 0.5 * hi)
    while _restitution_residual(lo, e) <= 0.0:
        lo *= 0.5
        if lo < 1e-300:
            raise ArithmeticError(f"cannot bracket u0 for e={e}")
    u = 0.5 * (lo + hi)
    for _ in range(max_iter):
        g = _restitution_residual(u, e)
        if g > 0.0:
            lo = u
        else:
            hi = u
        dg = u / (1.0 + u) + e - e / (1.0 - e * u)
        u_new = u - g / dg if dg != 0.0 else 0.5 * (lo + hi)
        if not lo < u_new < hi:
            u_new = 0.5 * (lo + hi)
        if abs(u_new - u) < tol or hi - lo < tol:
            return u_new
        u = u_new
    return u


def restitution_from_u0(u0: float, tol: float = 1e-13) -> float:
    """Inverse map: the restitution e produced by u₀ = χ·v_in ≥ 0 (bisection on e ∈ (0, 1])."""
    if u0 <= 0.0:
        return 1.0
    lo, hi = 0.0, min(1.0, 1.0 / u0)  # g(u0, e) decreases with e
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid * u0 >= 1.0:
            hi = mid
            continue
        if _restitution_residual(u0, mid) > 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo < tol:
            break
    return 0.5 * (lo + hi)


def lankarani_nikravesh_chi(e: float, v_in_mps: float) -> float:
    """The Lankarani–Nikravesh approximation χ = 3(1 − e²)/(4 v_in) [s/m]: only good near e ≈ 1 (for
    tests)."""
    return 3.0 * (1.0 - e * e) / (4.0 * v_in_mps)


def hunt_crossley_force(depth_m: float, depth_rate_mps: float, k: float, n: float, chi_spm: float) -> float:
    """Hunt–Crossley normal force F = k δⁿ (1 + χ δ̇), clipped at F ≥ 0 [N] (no pull at separation).

    Args:
        depth_m: penetration δ [m] (no force if δ ≤ 0).
        depth_rate_mps: δ̇ [m/s], > 0 while compressing.
        k: stiffness [N/mⁿ]. n: exponent (1 foam, 1.5 Hertz). chi_spm: damping factor χ [s/m].
    """
    if depth_m <= 0.0:
        return 0.0
    return max(0.0, k * depth_m**n * (1.0 + chi_spm * depth_rate_mps))


# ------------------------------------------------------------------------------------------------------------
# Stateful pair model
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ContactParams:
    """Contact material and integration parameters.

    Defaults: the paper's rigid satellite 1 against sponge satellite 2 — the sponge dominates the series
    stiffness (docs/physics.md "Contact": sponge k ~ 1e3 N/m, e 0.1–0.3, contact ~80 ms at 0.1 m/s).

    Attributes:
        stiffness: k [N/mⁿ].
        exponent: n [-] (1 foam, 1.5 Hertzian).
        restitution: desired coefficient of restitution e ∈ (0, 1].
        max_substep_s: longest internal sub-step [s]; must be ≤ contact duration / 20
            (80 ms / 20 = 4 ms for the sponge; 7 ms / 20 = 0.35 ms for the rigid pair, so pick 2e-4 there).
        min_substeps: minimum number of sub-steps per call [-].
        min_impact_speed_mps: floor on the latched impact speed v_in [m/s]: boxes that start
            overlapping at rest would otherwise get χ = u₀/0 = ∞.
    """

    stiffness: float = 1.0e3
    exponent: float = 1.0
    restitution: float = 0.2
    max_substep_s: float = 1.0e-3
    min_substeps: int = 1
    min_impact_speed_mps: float = 1.0e-3

    def __post_init__(self) -> None:
        if self.stiffness <= 0.0 or self.exponent <= 0.0:
            raise ValueError(f"stiffness and exponent must be > 0, got {self.stiffness}, {self.exponent}")
        if not 0.0 < self.restitution <= 1.0:
            raise ValueError(f"restitution must be in (0, 1], got {self.restitution}")
        if self.max_substep_s <= 0.0 or self.min_substeps < 1:
            raise ValueError("max_substep_s must be > 0 and min_substeps >= 1")


@dataclass(frozen=True)
class ContactWrenches:
    """Mean contact wrenches over one call's interval, at each body's COM, in world axes.

    Attributes:
        force_a, torque_a: on body A [N], [N·m] (torque about A's COM).
        force_b, torque_b: on body B; force_b = −force_a.
        contact: the geometric contact at the last sub-step (None if apart).
        impulse_a: ∫ force_a dt over the interval [N·s] (what the bodies exchange).
        angular_impulse_a: ∫ torque_a dt [N·m·s].
        max_force_n: largest normal force magnitude over the sub-steps [N].
        substeps: number of sub-steps used.
    """

    force_a: np.ndarray
    torque_a: np.ndarray
    force_b: np.ndarray
    torque_b: np.ndarray
    contact: Contact | None
    impulse_a: np.ndarray
    angular_impulse_a: np.ndarray
    max_force_n: float
    substeps: int


@dataclass
class ContactModel:
    """Stateful Hunt–Crossley contact between two boxes A and B.

    Call `step` once per outer step with both COM poses and twists at the interval start; the model
    extrapolates the poses with constant velocities over `substeps` sub-steps (midpoint rule), evaluates the
    force at each and returns the mean wrench over the interval (so the impulse is exact for the extrapolated
    motion). The impact speed v_in is latched at the first sub-step with overlap and χ = u₀(e)/v_in is held
    until the boxes separate.

    The boxes are centred on their COMs (the mockups); `size_a_m`/`size_b_m` are full edge lengths [m].
    """

    size_a_m: np.ndarray
    size_b_m: np.ndarray
    params: ContactParams = field(default_factory=ContactParams)
    _u0: float = field(init=False, repr=False)
    _v_in: float | None = field(init=False, default=None, repr=False)
    _chi: float = field(init=False, default=0.0, repr=False)
    _ha: tuple[float, ...] = field(init=False, repr=False)
    _hb: tuple[float, ...] = field(init=False, repr=False)
    _sum_ha: float = field(init=False, repr=False)
    _sum_hb: float = field(init=False, repr=False)
    _sep_axis: int = field(init=False, default=0, repr=False)

    def __post_init__(self) -> None:
        self.size_a_m = np.asarray(self.size_a_m, dtype=float).reshape(3)
        self.size_b_m = np.asarray(self.size_b_m, dtype=float).reshape(3)
        self._u0 = hunt_crossley_u0(self.params.restitution)
        self._ha = tuple((0.5 * self.size_a_m).tolist())
        self._hb = tuple((0.5 * self.size_b_m).tolist())
        self._sum_ha = sum(abs(x) for x in self._ha)
        self._sum_hb = sum(abs(x) for x in self._hb)
        self._sep_axis = 0  # the broad phase tries the last separating axis first

    @property
    def in_contact(self) -> bool:
        """True between first touch and separation."""
        return self._v_in is not None

    @property
    def latched_impact_speed_mps(self) -> float | None:
        """v_in latched at first touch [m/s], None when apart."""
        return self._v_in

    @property
    def chi_spm(self) -> float:
        """Current damping factor χ [s/m] (0 when apart)."""
        return self._chi

    def reset(self) -> None:
        """Forget the latched contact state."""
        self._v_in = None
        self._chi = 0.0

    def n_substeps(self, dt_s: float) -> int:
        """Sub-steps used for an interval of dt_s [s]."""
        if dt_s <= 0.0:
            return 1
        return max(self.params.min_substeps, math.ceil(dt_s / self.params.max_substep_s - 1e-9))

    def step(
        self,
        world_T_a: pin.SE3,
        twist_a: tuple[np.ndarray, np.ndarray],
        world_T_b: pin.SE3,
        twist_b: tuple[np.ndarray, np.ndarray],
        dt_s: float,
    ) -> ContactWrenches:
        """Mean contact wrenches over [t, t + dt_s] from the poses/twists at t.

        Args:
            world_T_a, world_T_b: COM poses (box centres) in the world/lab frame.
            twist_a, twist_b: (COM linear velocity [m/s], angular velocity [rad/s]), both in world axes.
            dt_s: interval [s]; 0 evaluates the instantaneous force at t (one sub-step, no impulse).
        """
        return self.step_floats(
            (tuple(world_T_a.rotation.reshape(9).tolist()), tuple(world_T_a.translation.tolist())),
            (_vec3(twist_a[0]), _vec3(twist_a[1])),
            (tuple(world_T_b.rotation.reshape(9).tolist()), tuple(world_T_b.translation.tolist())),
            (_vec3(twist_b[0]), _vec3(twist_b[1])),
            dt_s,
        )

    def step_floats(
        self,
        pose_a: tuple[tuple[float, ...], tuple[float, float, float]],
        twist_a: tuple[tuple[float, float, float], tuple[float, float, float]],
        pose_b: tuple[tuple[float, ...], tuple[float, float, float]],
        twist_b: tuple[tuple[float, float, float], tuple[float, float, float]],
        dt_s: float,
    ) -> ContactWrenches:
        """`step` on plain floats: poses as (row-major rotation 9-tuple, translation), twists as 3-tuples.

        Broad phase: if some separating axis of the boxes now has a gap larger than what the relative motion
        can close over the interval, no sub-step can touch and the sub-steps are skipped (the result is the
        same as sub-stepping). Along a fixed unit axis u the centre distance changes by at most |v_b − v_a|·s
        and each box's projected radius by at most |ω|·s·Σh (its axes turn by |ω|·s), so a gap above
        (|v_b − v_a| + |ω_a| Σh_a + |ω_b| Σh_b)·dt plus a round-off margin cannot close within the interval.
        """
        N = self.n_substeps(dt_s)
        h = dt_s / N if dt_s > 0.0 else 0.0
        (Ra, pa), (va, wa) = pose_a, twist_a
        (Rb, pb), (vb, wb) = pose_b, twist_b
        ha, hb = self._ha, self._hb
        span = max(dt_s, 0.0)
        dv = math.sqrt((vb[0] - va[0]) ** 2 + (vb[1] - va[1]) ** 2 + (vb[2] - va[2]) ** 2)
        spin = (math.sqrt(wa[0] * wa[0] + wa[1] * wa[1] + wa[2] * wa[2]) * self._sum_ha
                + math.sqrt(wb[0] * wb[0] + wb[1] * wb[1] + wb[2] * wb[2]) * self._sum_hb)
        margin = (dv + spin) * span + _BROAD_PHASE_MARGIN_M
        k = _separated(Ra, pa, ha, Rb, pb, hb, margin, self._sep_axis) if math.isfinite(margin) else -1
        if k >= 0:
            self._sep_axis = k
            self.reset()
            if N == 1 and h == 0.0:
                return ContactWrenches(np.zeros(3), np.zeros(3), -np.zeros(3), np.zeros(3), None,
                                       np.zeros(3), np.zeros(3), 0.0, 1)
            return ContactWrenches(np.zeros(3), np.zeros(3), -np.zeros(3), np.zeros(3), None,
                                   np.zeros(3), np.zeros(3), 0.0, N)

        p = self.params
        if1 = if2 = if3 = 0.0
        it1 = it2 = it3 = 0.0
        tb1 = tb2 = tb3 = 0.0
        max_f = 0.0
        contact: Contact | None = None
        for i in range(N):
            s = (i + 0.5) * h
            Ra_s, pa_s = extrapolate_pose(Ra, pa, va, wa, s)
            Rb_s, pb_s = extrapolate_pose(Rb, pb, vb, wb, s)
            hit = _sat(Ra_s, pa_s, ha, Rb_s, pb_s, hb)
            if hit is None:
                contact = None
                self.reset()
                fa = ta = tb = (0.0, 0.0, 0.0)
            else:
                contact = _contact_of(
                    Box(_se3(Ra_s, pa_s), self.size_a_m), Box(_se3(Rb_s, pb_s), self.size_b_m), hit
                )
                pt = tuple(contact.point.tolist())
                n0, n1, n2 = hit[1]
                ra = (pt[0] - pa_s[0], pt[1] - pa_s[1], pt[2] - pa_s[2])
                rb = (pt[0] - pb_s[0], pt[1] - pb_s[1], pt[2] - pb_s[2])
                ca, cb = _cross(wa, ra), _cross(wb, rb)
                depth_rate = ((va[0] + ca[0]) - (vb[0] + cb[0])) * n0 + ((va[1] + ca[1]) - (vb[1] + cb[1])) * n1 \
                    + ((va[2] + ca[2]) - (vb[2] + cb[2])) * n2
                if self._v_in is None:
                    self._v_in = max(depth_rate, p.min_impact_speed_mps)
                    self._chi = self._u0 / self._v_in
                fn = hunt_crossley_force(contact.depth, depth_rate, p.stiffness, p.exponent, self._chi)
                max_f = max(max_f, fn)
                fb = (fn * n0, fn * n1, fn * n2)
                fa = (-fb[0], -fb[1], -fb[2])
                ta = _cross(ra, fa)
                tb = _cross(rb, fb)
            if N == 1 and h == 0.0:
                return ContactWrenches(
                    np.array(fa), np.array(ta), -np.array(fa), np.array(tb), contact, np.zeros(3), np.zeros(3),
                    max_f, 1,
                )
            if1, if2, if3 = if1 + fa[0] * h, if2 + fa[1] * h, if3 + fa[2] * h
            it1, it2, it3 = it1 + ta[0] * h, it2 + ta[1] * h, it3 + ta[2] * h
            tb1, tb2, tb3 = tb1 + tb[0] * h, tb2 + tb[1] * h, tb3 + tb[2] * h
        imp_f = np.array((if1, if2, if3))
        imp_t = np.array((it1, it2, it3))
        return ContactWrenches(
            force_a=imp_f / dt_s,
            torque_a=imp_t / dt_s,
            force_b=-imp_f / dt_s,
            torque_b=np.array((tb1, tb2, tb3)) / dt_s,
            contact=contact,
            impulse_a=imp_f,
            angular_impulse_a=imp_t,
            max_force_n=max_f,
            substeps=N,
        )


_BROAD_PHASE_MARGIN_M = 1e-9
"""Extra gap the broad phase requires on top of the motion bound (covers round-off) [m]."""


def _vec3(x: object) -> tuple[float, float, float]:
    if type(x) is tuple and len(x) == 3:
        return x
    return tuple(np.asarray(x, dtype=float).reshape(3).tolist())


def _cross(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float]:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _se3(R: tuple[float, ...], p: tuple[float, float, float]) -> pin.SE3:
    return pin.SE3(np.array(R).reshape(3, 3), np.array(p))


def extrapolate_pose(R: tuple[float, ...], p: tuple[float, float, float], v: tuple[float, float, float],
                     w: tuple[float, float, float], s: float) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """Pose (row-major rotation 9-tuple, position) after s seconds at constant COM velocity v and world-axes
    angular velocity w: (exp3(w·s) R, p + v·s) in plain floats (`_extrapolate` of an SE3)."""
    if s == 0.0:
        return R, p
    p_s = (p[0] + v[0] * s, p[1] + v[1] * s, p[2] + v[2] * s)
    ws = (w[0] * s, w[1] * s, w[2] * s)
    if ws == (0.0, 0.0, 0.0):
        return R, p_s
    return tuple((pin.exp3(np.array(ws)) @ np.array(R).reshape(3, 3)).reshape(9).tolist()), p_s


def _extrapolate(world_T: pin.SE3, v: np.ndarray, w: np.ndarray, s: float) -> pin.SE3:
    """Pose after s seconds at constant COM velocity v and world-axes angular velocity w."""
    if s == 0.0:
        return world_T
    return pin.SE3(pin.exp3(w * s) @ world_T.rotation, world_T.translation + v * s)
