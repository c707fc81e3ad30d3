"""Docking with capture: port geometry, the capture envelope, and the momentum-conserving rigid merge of two
bodies into one stack — pure (numpy only, no I/O, no clock).

Frames (docs/ods.md): states in R (CW: x radial, y along-track, z orbit normal); a body's orientation is
ℂ = R_R_body; its rate ω_rel is relative to R (R axes here). A port is a frame on a body: a point
`position_body` and an outward axis `axis_body` (unit). Two ports *meet* when the axial gap
g = (p_B − p_A)·n_A falls to `capture_distance_m`; at that instant the envelope is checked once:

- relative speed ‖v_B(p_B) − v_A(p_A)‖ (each port point's velocity, rotation included) ≤ max_relative_speed_mps;
- lateral misalignment ‖(p_B − p_A) − g n_A‖ ≤ max_lateral_m;
- angle between n_A and −n_B ≤ max_angle_rad.

Inside it the latch closes: `merge` replaces the two bodies by one rigid stack with the combined mass, COM and
inertia, whose velocity and rate conserve the linear momentum and the angular momentum about the combined COM
exactly (to round-off): v_c = (m_A v_A + m_B v_B)/M, ω = I_c⁻¹ Σ(I_i ω_i + m_i (r_i − c) × (v_i − v_c)).
Conserving them with rates relative to R is the same as conserving the inertial ones of an instantaneously
coincident inertial frame: the frame's own rate Ωẑ adds I_c Ωẑ to both sides (parallel-axis theorem) and Ωẑ × r
to every velocity, which the COM carries alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Envelope:
    """Capture envelope of a port pair (the stricter of the two ports' limits)."""

    capture_distance_m: float
    max_relative_speed_mps: float
    max_lateral_m: float
    max_angle_rad: float


@dataclass(frozen=True)
class Port:
    """A docking port on a body: point and outward unit axis in body axes."""

    position_body: np.ndarray
    axis_body: np.ndarray


@dataclass(frozen=True)
class BodyState:
    """One rigid body at an instant, in R: COM position and velocity, R_R_body, rate relative to R (R axes),
    mass and body-frame inertia tensor (3×3)."""

    position: np.ndarray
    velocity: np.ndarray
    rotation: np.ndarray
    rate_R: np.ndarray
    mass: float
    inertia_body: np.ndarray

    @property
    def inertia_R(self) -> np.ndarray:
        """Inertia tensor about the COM in R axes, ℂ I ℂᵀ."""
        return self.rotation @ self.inertia_body @ self.rotation.T


@dataclass(frozen=True)
class PortCheck:
    """The port pair's geometry and the envelope verdict at one instant."""

    gap_m: float
    lateral_m: float
    angle_rad: float
    relative_speed_mps: float
    inside: bool
    failed: tuple[str, ...]


def port_point(body: BodyState, port: Port) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A port's point, outward axis and point velocity, in R."""
    arm = body.rotation @ port.position_body
    return body.position + arm, body.rotation @ port.axis_body, body.velocity + np.cross(body.rate_R, arm)


def check_ports(a: BodyState, pa: Port, b: BodyState, pb: Port, env: Envelope) -> PortCheck:
    """Axial gap, lateral misalignment, angle and relative speed of two ports, and whether they are inside the
    envelope (`failed` names the limits exceeded)."""
    xa, na, va = port_point(a, pa)
    xb, nb, vb = port_point(b, pb)
    d = xb - xa
    gap = float(d @ na)
    lateral = float(np.linalg.norm(d - gap * na))
    angle = math.acos(max(-1.0, min(1.0, float(-(na @ nb)))))
    speed = float(np.linalg.norm(vb - va))
    failed = tuple(name for name, bad in (
        ("relative speed", speed > env.max_relative_speed_mps),
        ("lateral misalignment", lateral > env.max_lateral_m),
        ("angle", angle > env.max_angle_rad),
    ) if bad)
    return PortCheck(gap, lateral, angle, speed, not failed, failed)


@dataclass(frozen=True)
class Stack:
    """Two bodies latched into one: its mass, COM state, principal frame and inertias, rate, and where each
    member sits in it (pose of the member body in the stack's principal frame)."""

    mass: float
    position: np.ndarray
    velocity: np.ndarray
    rotation: np.ndarray  # R_R_stack: principal axes of the combined inertia
    principal_inertia: np.ndarray  # (3,) about the COM, stack axes
    rate_R: np.ndarray  # relative to R, R axes
    member_rotation: tuple[np.ndarray, np.ndarray]  # stack_R_member
    member_offset: tuple[np.ndarray, np.ndarray]  # member COM in stack axes, from the stack COM

    def member(self, k: int, position: np.ndarray, velocity: np.ndarray, rotation: np.ndarray,
               rate_R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Member k's COM position, velocity and R_R_member on a stack at (position, velocity, rotation, rate)."""
        arm = rotation @ self.member_offset[k]
        return position + arm, velocity + np.cross(rate_R, arm), rotation @ self.member_rotation[k]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def merge(a: BodyState, b: BodyState) -> Stack:
    """The rigid stack of two bodies, conserving linear momentum and angular momentum about the combined COM.

    The stack frame is the principal frame of the combined inertia (right-handed, eigenvalues ascending, each
    axis's sign chosen to point like member A's nearest axis so that aligned bodies keep aligned axes)."""
    m = a.mass + b.mass
    c = (a.mass * a.position + b.mass * b.position) / m
    v = (a.mass * a.velocity + b.mass * b.velocity) / m
    inertia = np.zeros((3, 3))
    ang = np.zeros(3)
    for body in (a, b):
        r = body.position - c
        inertia += body.inertia_R - body.mass * _skew(r) @ _skew(r)
        ang += body.inertia_R @ body.rate_R + body.mass * np.cross(r, body.velocity - v)
    rate = np.linalg.solve(inertia, ang)
    vals, vecs = np.linalg.eigh(0.5 * (inertia + inertia.T))
    ra = a.rotation
    for j in range(3):  # axis sign: like member A's axis it is nearest to
        k = int(np.argmax(np.abs(ra.T @ vecs[:, j])))
        if ra[:, k] @ vecs[:, j] < 0:
            vecs[:, j] = -vecs[:, j]
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] = -vecs[:, 2]
    rot = vecs
    members_r = (rot.T @ a.rotation, rot.T @ b.rotation)
    members_o = (rot.T @ (a.position - c), rot.T @ (b.position - c))
    return Stack(m, c, v, rot, vals, rate, members_r, members_o)


def linear_momentum(bodies: list[BodyState]) -> np.ndarray:
    """Σ m v (R, relative velocities) [kg·m/s]."""
    return np.sum([x.mass * x.velocity for x in bodies], axis=0)


def angular_momentum(bodies: list[BodyState], about: np.ndarray) -> np.ndarray:
    """Σ (I ω + m (r − about) × v) [kg·m²/s] (R axes, rates and velocities relative to R)."""
    return np.sum([x.inertia_R @ x.rate_R + x.mass * np.cross(x.position - about, x.velocity) for x in bodies],
                  axis=0)
