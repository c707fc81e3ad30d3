"""The dashboard's pure mapping (messages → scene poses, plot series, health rows), tested without a browser.

Each test names its independent truth: pinocchio's own quaternion/matrix conversions, UR's DH product, closed-form
kinematics of a constant-velocity motion, the lab file's documented axes, mesh geometry (volume, closedness).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from dashboard import mapping as mp
from services.controller.ur10e import UR10E_DH_A_M, UR10E_DH_ALPHA_RAD, UR10E_DH_D_M, dh_transform
from services.core.frames import se3
from services.interfaces.convert import pose_msg
from services.interfaces.lab import load_lab
from services.interfaces.messages import (
    ContactWrench,
    EStop,
    Pose,
    Quaternion,
    RawWrench,
    RobotState,
    SatelliteState,
    ServiceStatus,
    Time,
    Twist,
    Vector3,
    Wrench,
)
from services.interfaces.scenario import load_scenario
from services.plan import load_plan

RNG = np.random.default_rng(7)
Z3 = Vector3(0.0, 0.0, 0.0)


def random_se3() -> pin.SE3:
    """A random rigid transform (fixed seed)."""
    q = RNG.normal(size=4)
    return se3(RNG.normal(size=3), q / np.linalg.norm(q))


# ---- quaternion order at the viser boundary ------------------------------------------------------------------


def test_viser_pose_is_wxyz_of_the_same_rotation() -> None:
    """Truth: pinocchio's scalar constructor `pin.Quaternion(w, x, y, z)` is w-first (docs/stack_facts.md)."""
    for _ in range(20):
        T = random_se3()
        p, wxyz = mp.viser_pose(T)
        np.testing.assert_allclose(p, T.translation)
        R = pin.Quaternion(*wxyz).matrix()
        np.testing.assert_allclose(R, T.rotation, atol=1e-12)


def test_quaternion_order_round_trip() -> None:
    """xyzw → wxyz → xyzw is the identity and moves the scalar to the front."""
    q = np.array([0.1, 0.2, 0.3, 0.9])
    np.testing.assert_array_equal(mp.xyzw_to_wxyz(q), [0.9, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(mp.wxyz_to_xyzw(mp.xyzw_to_wxyz(q)), q)


# ---- primitive meshes ----------------------------------------------------------------------------------------


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _edges_each_shared_twice(f: np.ndarray) -> bool:
    edges: dict[tuple[int, int], int] = {}
    for tri in f:
        for i in range(3):
            e = tuple(sorted((int(tri[i]), int(tri[(i + 1) % 3]))))
            edges[e] = edges.get(e, 0) + 1  # type: ignore[index]
    return all(n == 2 for n in edges.values())


@pytest.mark.parametrize("segments", [3, 8, 32])
def test_unit_cylinder_is_closed_outward_and_has_the_polygon_volume(segments: int) -> None:
    """Truth: a regular n-gon prism of circumradius 1, height 1 has volume n/2·sin(2π/n)."""
    v, f = mp.unit_cylinder_mesh(segments)
    assert _edges_each_shared_twice(f)
    assert _signed_volume(v, f) == pytest.approx(segments / 2 * math.sin(2 * math.pi / segments))
    assert v[:, 2].min() == -0.5 and v[:, 2].max() == 0.5


def test_unit_box_is_closed_outward_with_volume_one() -> None:
    """Truth: the unit cube has volume 1; outward winding gives a positive signed volume."""
    v, f = mp.unit_box_mesh()
    assert _edges_each_shared_twice(f)
    assert _signed_volume(v, f) == pytest.approx(1.0)


def test_segment_instance_maps_the_unit_cylinder_axis_onto_the_segment() -> None:
    """Truth: scaling then rotating then translating the cylinder's axis end points gives p0 and p1."""
    for _ in range(20):
        p0, p1 = RNG.normal(size=3), RNG.normal(size=3)
        pos, wxyz, scale = mp.segment_instance(p0, p1, 0.05)
        R = pin.Quaternion(*wxyz).matrix()
        ends = [pos + R @ (scale * np.array([0, 0, s])) for s in (-0.5, 0.5)]
        np.testing.assert_allclose(ends[0], p0, atol=1e-12)
        np.testing.assert_allclose(ends[1], p1, atol=1e-12)
        np.testing.assert_allclose(scale[:2], 0.05)
    pos, wxyz, scale = mp.segment_instance(np.ones(3), np.ones(3), 0.1)
    assert scale[2] == 0.0 and np.allclose(wxyz, [1, 0, 0, 0])


# ---- arms ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def collision():
    """The collision scenario's dashboard plan and its lab file."""
    sc = load_scenario("collision")
    return load_plan("collision").dashboard, load_lab(sc.lab)


def test_arm_frames_match_the_ur_dh_product(collision) -> None:
    """Truth: UR's classic DH product Π Rz(θ)Tz(d)Tx(a)Rx(α) gives the flange in the base frame."""
    sc, lab = collision
    layout = mp.SceneLayout.from_plan(sc)
    for rid, arm in layout.arms.items():
        for _ in range(5):
            q = RNG.uniform(-math.pi, math.pi, size=6)
            M = np.eye(4)
            for i in range(6):
                M = M @ dh_transform(UR10E_DH_A_M[i], UR10E_DH_D_M[i], UR10E_DH_ALPHA_RAD[i], q[i])
            lab_T_flange = lab.lab_T_base(rid) * pin.SE3(M)
            frames = arm.frames_lab(q)
            assert len(frames) == 8
            np.testing.assert_allclose(frames[6].homogeneous, lab_T_flange.homogeneous, atol=1e-9)
            lab_T_tcp = lab_T_flange * lab.flange_T_com(rid)
            np.testing.assert_allclose(frames[7].homogeneous, lab_T_tcp.homogeneous, atol=1e-9)


def test_mockup_from_tcp_R_coincides_with_the_arm_tcp(collision) -> None:
    """Truth: a controller reports tcp_R = base_T_R⁻¹ · base_T_tcp; drawn via lab_T_R it lands on the arm's TCP."""
    sc, lab = collision
    layout = mp.SceneLayout.from_plan(sc)
    for rid, arm in layout.arms.items():
        q = np.array(lab.robot_by_id(rid).q_seed_rad)
        base_T_tcp = arm.model.tcp_pose(q)
        R_T_tcp = lab.base_T_R(rid).actInv(base_T_tcp)
        drawn = layout.lab_pose_of_R_pose(pose_msg(R_T_tcp))
        np.testing.assert_allclose(drawn.homogeneous, arm.frames_lab(q)[7].homogeneous, atol=1e-9)


def test_arm_instances_shapes_and_link_lengths(collision) -> None:
    """Truth: the upper arm and forearm cylinders are |a2| and |a3| long (UR DH table), at any joint angles."""
    sc, _lab = collision
    arm = mp.SceneLayout.from_plan(sc).arms["robot_2"]
    inst = arm.instances(RNG.uniform(-2, 2, size=6))
    n = mp.ARM_INSTANCES
    assert inst.positions.shape == (n, 3) and inst.wxyzs.shape == (n, 4) and inst.scales.shape == (n, 3)
    assert mp.ArmInstances.colours().shape == (n, 3)
    assert inst.scales[1, 2] == pytest.approx(abs(UR10E_DH_A_M[1]))
    assert inst.scales[2, 2] == pytest.approx(abs(UR10E_DH_A_M[2]))
    np.testing.assert_allclose(np.linalg.norm(inst.wxyzs, axis=1), 1.0)


def test_arm_rejects_malformed_joint_vectors(collision) -> None:
    """A wrong-length or non-finite q is refused with a message naming what is allowed."""
    sc, _lab = collision
    arm = mp.SceneLayout.from_plan(sc).arms["robot_1"]
    with pytest.raises(ValueError, match="6 finite joint angles"):
        arm.frames_lab([0.0] * 5)
    with pytest.raises(ValueError, match="finite"):
        arm.frames_lab([0.0, math.nan, 0, 0, 0, 0])


def test_layout_places_R_as_the_lab_file_says(collision) -> None:
    """Truth (deploy/labs/default.toml): R x = lab z, R y = lab x, R z = lab y, origin 1.1 m above the floor."""
    sc, _lab = collision
    layout = mp.SceneLayout.from_plan(sc)
    assert [s.sat_id for s in layout.satellites] == ["sat1", "sat2"]
    assert layout.robot_of_sat == {"sat1": "robot_1", "sat2": "robot_2"}
    pose = Pose(Vector3(0.2, 0.0, 0.0), Quaternion(0.0, 0.0, 0.0, 1.0))
    np.testing.assert_allclose(layout.lab_pose_of_R_pose(pose).translation, [0.0, 0.0, 1.3], atol=1e-12)
    np.testing.assert_allclose(layout.lab_vector_of_R(np.array([0.0, 1.0, 0.0])), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(layout.lab_vector_of_R(np.array([0.0, 0.0, 1.0])), [0, 1, 0], atol=1e-12)
    assert layout.sat_index("sat2") == 1 and layout.sat_index("nope") is None


# ---- force arrows --------------------------------------------------------------------------------------------


def test_force_arrow_direction_scale_cap_and_deadband() -> None:
    """The arrow starts at the COM, points along F, is m_per_n·|F| long up to the cap, and vanishes below noise."""
    style = mp.ArrowStyle(m_per_n=0.1, max_length_m=0.5, full_scale_n=5.0, min_force_n=0.02)
    com = np.array([1.0, 2.0, 3.0])
    seg, colour, mag = mp.force_arrow(com, np.array([0.0, 3.0, 4.0]), style)
    assert mag == pytest.approx(5.0)
    np.testing.assert_allclose(seg[0], com)
    np.testing.assert_allclose(seg[1] - com, [0.0, 0.3, 0.4])
    assert colour == (255, 0, 40)  # full scale = red
    seg, _, _ = mp.force_arrow(com, np.array([100.0, 0.0, 0.0]), style)
    assert np.linalg.norm(seg[1] - seg[0]) == pytest.approx(0.5)
    seg, colour, _ = mp.force_arrow(com, np.array([0.01, 0.0, 0.0]), style)
    np.testing.assert_allclose(seg[1], seg[0])
    assert colour == (0, 200, 40)  # zero = green
    seg, _, mag = mp.force_arrow(com, np.array([math.nan, 0.0, 0.0]), style)
    assert mag == 0.0 and np.allclose(seg[0], seg[1])


def test_force_colour_ramp_is_monotone_green_to_red() -> None:
    """Red grows then green falls as the force rises to full scale; beyond it stays red."""
    cols = [mp.force_colour(f, 4.0) for f in np.linspace(0, 6, 25)]
    reds, greens = [c[0] for c in cols], [c[1] for c in cols]
    assert reds == sorted(reds) and greens == sorted(greens, reverse=True)
    assert cols[0] == (0, 200, 40) and cols[-1] == (255, 0, 40)


# ---- histories and series ------------------------------------------------------------------------------------


def test_pose_history_interpolates_constant_velocity_and_rate_exactly() -> None:
    """Truth: p(t) = p0 + v t and a rotation about z at constant rate ω: θ(t) = ω t (slerp is exact for it)."""
    h = mp.PoseHistory()
    p0, v, w = np.array([0.1, -0.2, 0.3]), np.array([0.04, 0.01, -0.02]), 0.5
    for k in range(11):
        t = 100.0 + 0.01 * k
        q = pin.Quaternion(pin.utils.rpyToMatrix(0, 0, w * (t - 100.0))).coeffs()
        h.add(t, p0 + v * (t - 100.0), q, v)
    h.add(100.05, np.zeros(3), np.array([0, 0, 0, 1.0]), np.zeros(3))  # out of order: ignored
    for t in (100.0, 100.013, 100.0571, 100.1):
        p, q, vel = h.at(t)
        np.testing.assert_allclose(p, p0 + v * (t - 100.0), atol=1e-12)
        np.testing.assert_allclose(vel, v, atol=1e-12)
        angle = pin.log3(pin.Quaternion(q).matrix())[2]
        assert angle == pytest.approx(w * (t - 100.0), abs=1e-9)
    assert h.at(99.99) is None and h.at(100.11) is None
    assert mp.PoseHistory().at(0.0) is None


def test_rolling_series_decimates_windows_and_wraps() -> None:
    """Rows closer than 1/max_hz are dropped; `arrays` keeps only the last window_s; the ring wraps cleanly."""
    s = mp.RollingSeries(("a", "b"), window_s=1.0, max_hz=10.0)
    kept = [s.add(0.05 * k, [k, -k]) for k in range(200)]  # 20 Hz offered, 10 Hz kept
    assert sum(kept) == 100
    x, a, b = s.arrays()
    assert len(x) == len(a) == len(b)
    assert x[-1] == pytest.approx(0.05 * 198)
    assert x[-1] - x[0] <= 1.0 + 1e-9 and np.all(np.diff(x) > 0)
    np.testing.assert_allclose(b, -a)
    with pytest.raises(ValueError, match="expected 2 values"):
        s.add(100.0, [1.0])
    s.add(100.0, [math.nan, math.inf])
    assert np.all(np.isfinite(np.stack(s.arrays())))
    s.clear()
    assert len(s) == 0 and len(s.arrays()[0]) == 0


def test_trail_is_fixed_size_with_degenerate_padding() -> None:
    """A trail always has N segments; the real ones chain the kept points, the rest collapse onto the oldest."""
    tr = mp.Trail(segments=5, min_step_m=0.01)
    assert tr.segments().shape == (5, 2, 3)
    for k in range(4):
        tr.add(np.array([0.1 * k, 0.0, 0.0]))
    tr.add(np.array([0.3005, 0.0, 0.0]))  # too close: dropped
    seg = tr.segments()
    np.testing.assert_allclose(seg[:2], 0.0)  # padding on the first point
    np.testing.assert_allclose(seg[2:, 1, 0] - seg[2:, 0, 0], 0.1)
    for k in range(4, 20):
        tr.add(np.array([0.1 * k, 0.0, 0.0]))
    seg = tr.segments()
    np.testing.assert_allclose(seg[-1, 1], [1.9, 0, 0])
    np.testing.assert_allclose(seg[0, 0], [1.4, 0, 0])


# ---- per-satellite plots -------------------------------------------------------------------------------------


def _pose(p: np.ndarray, q_xyzw: np.ndarray | None = None) -> Pose:
    q = np.array([0, 0, 0, 1.0]) if q_xyzw is None else q_xyzw
    return Pose(Vector3.of(p), Quaternion.of(q))


def sat_state(t: float, p: np.ndarray, v: np.ndarray, sat: str = "sat1") -> SatelliteState:
    """A satellite state at stamp t [s]."""
    return SatelliteState(
        timestamp=Time.from_s(t), sat_id=sat, scenario_time_s=t, run_state="running", pose=_pose(p),
        twist=Twist(Vector3.of(v), Z3), applied_wrench=Wrench(Z3, Z3),
    )


def robot_state(t: float, p: np.ndarray, v: np.ndarray, mode: str = "tracking", reason: str = "",
                robot: str = "robot_1", sat: str = "sat1", q_xyzw: np.ndarray | None = None) -> RobotState:
    """A robot state at stamp t [s] with its TCP in R."""
    return RobotState(
        timestamp=Time.from_s(t), robot_id=robot, sat_id=sat, q=[0.0] * 6, dq=[0.0] * 6, q_cmd=[0.0] * 6,
        tcp_base=_pose(p), tcp_R=_pose(p, q_xyzw), tcp_twist_R=Twist(Vector3.of(v), Z3), mode=mode,
        hold_reason=reason, position_error_m=0.001, rotation_error_rad=0.002, cycle=1, overruns=3,
        latency_s=0.004,
    )


def test_isochronous_error_of_a_lagging_robot_is_speed_times_lag() -> None:
    """Truth: a robot at p(t − τ) on a constant-velocity path has isochronous error |v|·τ and equal velocities.

    Robot samples arrive *before* the ODS states that cover them (as live): they wait, then are compared at
    their own stamp with the satellite interpolated there.
    """
    t0, lag = 1000.0, 0.05
    p0, v = np.array([0.2, 0.0, 0.0]), np.array([-0.04, 0.03, 0.0])
    plots = mp.SatellitePlots("sat1", has_robot=True, t0_s=t0)
    t_sat = t0
    for k in range(1, 1001):  # robot at 500 Hz, stamps offset from the ODS grid
        t = t0 + 0.002 * k + 0.0007
        plots.on_robot_state(robot_state(t, p0 + v * (t - t0 - lag), v))
        while t_sat <= t - 0.004:  # the ODS (100 Hz) lags behind by a few ms
            plots.on_sat_state(sat_state(t_sat, p0 + v * (t_sat - t0), v))
            t_sat += 0.01
    x, e_pos_mm, e_rot = plots.error.arrays()
    assert len(x) > 40
    np.testing.assert_allclose(e_pos_mm, np.linalg.norm(v) * lag * 1e3, rtol=1e-9)
    np.testing.assert_allclose(e_rot, 0.0, atol=1e-9)
    _, *vel = plots.velocity.arrays()
    np.testing.assert_allclose(vel[:3], vel[3:], atol=1e-12)
    _, *pos = plots.position.arrays()
    np.testing.assert_allclose(np.array(pos[:3]) - np.array(pos[3:]), np.tile(v[:, None] * lag, len(x)), atol=1e-12)
    assert np.all(np.diff(x) >= 1 / plots.settings.tracking_hz - 1e-9)
    assert plots.last_position_error_m == pytest.approx(np.linalg.norm(v) * lag)


def test_isochronous_rotation_error_is_the_relative_angle() -> None:
    """Truth: a TCP rotated by 0.01 rad about x from a satellite at rest has rotation error 0.01 rad."""
    plots = mp.SatellitePlots("sat1", True, t0_s=0.0)
    q_err = pin.Quaternion(pin.utils.rpyToMatrix(0.01, 0, 0)).coeffs()
    for k in range(100):
        plots.on_sat_state(sat_state(0.01 * k, np.zeros(3), np.zeros(3)))
    for k in range(1, 90):
        plots.on_robot_state(robot_state(0.01 * k + 0.003, np.zeros(3), np.zeros(3), q_xyzw=q_err))
    _, _, e_rot = plots.error.arrays()
    np.testing.assert_allclose(e_rot, 10.0, rtol=1e-9)


def test_robot_samples_without_ods_coverage_are_dropped_after_waiting() -> None:
    """If the ODS stops publishing, queued robot samples are dropped (bounded) instead of waiting forever."""
    plots = mp.SatellitePlots("sat1", True, t0_s=0.0, settings=mp.PlotSettings(max_wait_s=0.2))
    plots.on_sat_state(sat_state(0.0, np.zeros(3), np.zeros(3)))
    for k in range(1, 100):
        plots.on_robot_state(robot_state(0.01 * k, np.zeros(3), np.zeros(3)))
    assert len(plots.error) == 0
    assert plots.dropped >= 0.7 * plots.settings.tracking_hz  # ~1 s of decimated samples, most dropped
    assert len(plots._pending) <= 0.2 * plots.settings.tracking_hz + 2


def test_forces_series_and_satellite_without_robot() -> None:
    """Contact forces are plotted with their magnitude; a robot-less satellite plots its desired state."""
    plots = mp.SatellitePlots("sat3", has_robot=False, t0_s=10.0)
    plots.on_wrench(ContactWrench(Time.from_s(10.5), "sat3", "ft_3", Wrench(Vector3(3.0, 0.0, 4.0), Z3)))
    x, fx, _fy, fz, fn = plots.forces.arrays()
    assert x[0] == pytest.approx(0.5) and (fx[0], fz[0], fn[0]) == (3.0, 4.0, 5.0)
    plots.on_sat_state(sat_state(11.0, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.0, 0.0]), "sat3"))
    _, *pos = plots.position.arrays()
    assert [p[0] for p in pos] == [1.0, 2.0, 3.0, 1.0, 2.0, 3.0]


# ---- health --------------------------------------------------------------------------------------------------


def status(service: str, ident: str, state: str = "running") -> ServiceStatus:
    """A ServiceStatus."""
    return ServiceStatus(Time.from_s(0.0), service, ident, state, loop_hz=500.0, cycles=1000, overruns=2,
                         max_lateness_s=0.003, deadline_misses=1)


def test_health_states_missing_alive_stale_gone(collision) -> None:
    """missing until the token appears; alive; stale when its messages stop; gone when the token goes."""
    sc, _ = collision
    expected = mp.expected_services(sc)
    assert expected == [("ods", "ods"), ("controller", "robot_1"), ("controller", "robot_2"), ("ftsensor", "ft_1"),
                        ("ftsensor", "ft_2"), ("recorder", "recorder"), ("dashboard", "dashboard")]
    h = mp.HealthTracker(expected, stale_after_s=2.0)
    assert {r.state for r in h.rows(0.0)} == {mp.MISSING}
    h.on_alive("controller", "robot_1", True, 1.0)
    assert h.state_of("controller", "robot_1", 1.0) == mp.ALIVE
    assert h.state_of("controller", "robot_1", 100.0) == mp.ALIVE  # never sent anything: token is all we know
    h.on_robot_state(robot_state(1.0, np.zeros(3), np.zeros(3), "holding", "estop"), 1.5)
    assert h.state_of("controller", "robot_1", 3.0) == mp.ALIVE
    assert h.state_of("controller", "robot_1", 3.6) == mp.STALE
    row = next(r for r in h.rows(3.0) if r.name == "controller/robot_1")
    assert "holding: estop" in row.summary and "overruns 3" in row.summary and "latency 4.0 ms" in row.summary
    h.on_alive("controller", "robot_1", False, 4.0)
    assert h.state_of("controller", "robot_1", 4.0) == mp.GONE
    assert h.rows(5.0)[1].colour == mp.HEALTH_COLOURS[mp.GONE] == "#c92a2a"
    assert "1.0 s ago" in h.rows(5.0)[1].summary
    h.on_alive("controller", "robot_1", True, 6.0)
    assert h.state_of("controller", "robot_1", 6.0) == mp.ALIVE
    # A token that disappears before we ever saw it appear (history race) still counts as gone.
    h.on_alive("ods", "ods", False, 7.0)
    assert h.state_of("ods", "ods", 7.0) == mp.GONE


def test_health_unexpected_peers_status_and_sensor_faults(collision) -> None:
    """Unexpected services get rows after the expected ones; status and sensor faults are summarised."""
    sc, _ = collision
    h = mp.HealthTracker(mp.expected_services(sc, with_recorder=False))
    h.on_alive("supervisor", "up", True, 0.0)
    h.on_alive("ods", "ods", True, 0.0)
    h.on_status(status("ods", "ods", "paused"), 0.5)
    h.on_alive("ftsensor", "ft_1", True, 0.0)
    h.on_raw_wrench(RawWrench(Time.from_s(0), "ft_1", "sim", Wrench(Z3, Z3), faulty=True, saturated=True,
                              status=["overload"]), 0.5)
    h.on_contact_wrench(ContactWrench(Time.from_s(0), "sat1", "ft_1", Wrench(Z3, Z3), faulty=True,
                                      fault="timeout"), 0.5)
    rows = {r.name: r for r in h.rows(1.0)}
    assert list(rows)[-1] == "supervisor/up" and not rows["supervisor/up"].expected
    assert "recorder/recorder" not in rows
    assert rows["ods/ods"].summary.startswith("paused") and "overruns 2" in rows["ods/ods"].summary
    assert "1 of 1000 since start" in rows["ods/ods"].summary
    assert "saturated" in rows["ftsensor/ft_1"].summary and "fault: timeout" in rows["ftsensor/ft_1"].summary
    assert "raw fault (overload)" in rows["ftsensor/ft_1"].summary
    h.set_expected([("ods", "ods")])
    assert next(r.name for r in h.rows(1.0)) == "ods/ods"
    assert "controller/robot_1" not in {r.name for r in h.rows(1.0)}  # never seen, no longer expected


def loop_status(t_s: float, cycles: int, misses: int, skipped: int = 0) -> ServiceStatus:
    """The status of a 500 Hz loop at its own time `t_s` with these counters."""
    return ServiceStatus(Time.from_s(t_s), "controller", "robot_1", "tracking", loop_hz=500.0, cycles=cycles,
                         deadline_misses=misses, details={"loop_skipped": skipped})


def test_miss_fraction_is_over_the_last_ten_seconds_not_since_start() -> None:
    """A loop that missed 30 % for its first 60 s and nothing since shows 0 % once 10 s have passed without a miss,
    while the count since start still says 9,000; the fraction is misses / due cycles (run + skipped) between the
    newest status and the newest one at least 10 s older (exact integer arithmetic: the expected values are the
    ratios of the counters fed in)."""
    w = mp.MissWindow()
    cycles = misses = 0
    for k in range(121):  # 2 Hz statuses over 60 s: 1,000 cycles per second, 300 of them missed
        w.add(loop_status(k * 0.5, cycles, misses))
        cycles, misses = cycles + 500, misses + 150
    frac, span = w.fraction()  # type: ignore[misc]
    assert frac == pytest.approx(0.3) and span == pytest.approx(10.0)
    for k in range(121, 121 + 19):  # the counters at 69.5 s: the window 59.5-69.5 s still holds 1 s of misses
        w.add(loop_status(k * 0.5, cycles, misses))
        cycles += 500
    frac, span = w.fraction()  # type: ignore[misc]
    assert span == pytest.approx(10.0) and frac == pytest.approx(300 / 10_000)
    for k in (140, 141):  # at 70.5 s the window 60.5-70.5 s holds none
        w.add(loop_status(k * 0.5, cycles, misses))
        cycles += 500
    frac, _ = w.fraction()  # type: ignore[misc]
    assert frac == 0.0
    summary = mp.miss_summary(w.fraction(), misses, cycles)
    assert summary == ["deadline misses 0.0 % of the last 10 s", f"{misses} of {cycles} since start"]


def test_miss_fraction_counts_skipped_slots_short_history_and_restarts() -> None:
    """Skipped slots are due cycles that missed; under 10 s of history the whole history is used (and its span
    said); a restarted service (counters back to 0) starts afresh; one sample or no due cycle gives None."""
    assert mp.windowed_miss_fraction([]) is None
    w = mp.MissWindow()
    w.add(loop_status(0.0, 1000, 10, skipped=0))
    assert w.fraction() is None
    w.add(loop_status(2.0, 1900, 210, skipped=100))  # 900 run + 100 skipped due, 200 missed (100 of them skipped)
    frac, span = w.fraction()  # type: ignore[misc]
    assert frac == pytest.approx(200 / 1000) and span == pytest.approx(2.0)
    assert mp.miss_summary((frac, span), 210, 1900)[0] == "deadline misses 20.0 % of the last 2 s"
    w.add(loop_status(3.0, 500, 0))  # restarted: counters went back
    assert w.fraction() is None
    w.add(loop_status(4.0, 500, 0))
    assert w.fraction() is None  # no due cycle between the two
    w.add(loop_status(5.0, 1000, 5))
    frac, span = w.fraction()  # type: ignore[misc]
    assert frac == pytest.approx(5 / 500) and span == pytest.approx(2.0)


def test_health_row_shows_the_recent_fraction(collision) -> None:
    """The controller's health row carries the windowed fraction from its successive statuses."""
    sc, _ = collision
    h = mp.HealthTracker(mp.expected_services(sc, with_recorder=False))
    h.on_alive("controller", "robot_1", True, 0.0)
    h.on_status(loop_status(100.0, 50_000, 1_000), 0.0)
    h.on_status(loop_status(110.0, 55_000, 1_050), 10.0)
    row = next(r for r in h.rows(10.0) if r.name == "controller/robot_1")
    assert "deadline misses 1.0 % of the last 10 s" in row.summary and "1050 of 55000 since start" in row.summary


def test_health_html_marks_every_row() -> None:
    """Each row carries data-service / data-health (what the browser test and operators' tools read)."""
    h = mp.HealthTracker([("ods", "ods"), ("controller", "r<1>")])
    h.on_alive("ods", "ods", True, 0.0)
    doc = mp.health_html(h.rows(0.0))
    assert 'data-service="ods/ods" data-health="alive"' in doc
    assert 'data-service="controller/r&lt;1&gt;" data-health="missing"' in doc
    assert mp.HEALTH_COLOURS[mp.ALIVE] in doc


def test_estop_release_is_never_followed_by_a_latched_republish() -> None:
    """The render thread re-publishes a latched e-stop while the operator releases it on another thread: after
    the release nothing engaged may reach the bus (the controllers would latch again). A publisher slower for
    the re-publishes (3 ms per put, a congested link) than for the release makes the race wide."""
    import threading
    import time

    from dashboard.estop import EStopLatch

    class SlowPublisher:
        def __init__(self) -> None:
            self.sent: list[bool] = []

        def put(self, msg: EStop) -> None:
            time.sleep(0.003 if msg.engaged else 0.0001)
            self.sent.append(msg.engaged)

    for _ in range(20):
        pub = SlowPublisher()
        latch = EStopLatch(pub)
        latch.engage()
        stop = threading.Event()

        def render_loop(latch: EStopLatch = latch, stop: threading.Event = stop) -> None:
            while not stop.is_set():
                latch.republish()

        t = threading.Thread(target=render_loop)
        t.start()
        time.sleep(0.005)
        latch.release()
        n = len(pub.sent)
        time.sleep(0.005)
        stop.set()
        t.join()
        assert pub.sent[n - 1] is False and pub.sent[n:] == [] and not latch.latched
