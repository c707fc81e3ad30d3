"""E-stop = freeze, live (issue 14, item 1): `orbitemu up` over Zenoh on loopback, an e-stop (or an operator pause)
in the middle of the collision's contact, held past the sensors' contact hold timeout, then release and resume.

Truth: `simulate` of the same scenario without the interruption. The scenario is the collision with a soft contact
(10 N/m: 0.85 s of contact, so a command sent from here lands inside it on a busy machine), no sensor noise and no
deadband (a pause adds sensor samples, so with noise the interrupted run sees another noise sequence: 1–3 % on a
final velocity between seeds; the deadband would swallow most of the soft contact's force). Live and simulated
contacts are computed from the same ODS states in lockstep, on the same tick grid (docs/ods.md), so the live outcome
equals the simulated one (measured: 1e-15 relative, in one process and with one process per node); the bound is the
issue's 1 %.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
import zenoh

from services.interfaces import codec
from services.interfaces.messages import EStop, OdsControlReply, RobotState, SatelliteState, ServiceStatus, Time
from services.interfaces.scenario import SCENARIO_DIR
from services.plan import load_plan
from services.runtime.zenoh_bus import QueryError
from services.sim import Simulation
from tests.support import running_up, wait_until

pytestmark = pytest.mark.live

SERVICES = ["ods/ods", "controller/robot_1", "controller/robot_2", "ftsensor/ft_1", "ftsensor/ft_2"]
#: The soft contact lasts from 2.502 s to 3.348 s of scenario time; the command goes out at this one.
T_COMMAND_S = 2.65
T_END_S = 4.5
FREEZE_S = 1.0  # > the sensors' 0.5 s contact hold timeout: the case that ended in a kick


def soft_collision(tmp: Path) -> str:
    """The collision with a 10 N/m contact, no noise and no deadband (module docstring)."""
    text = (SCENARIO_DIR / "collision.toml").read_text().replace("stiffness_npm = 1.0e3", "stiffness_npm = 10.0")
    for sensor in ("ft_1", "ft_2"):
        head = f'[[sensor]]\nid = "{sensor}"\nbackend = "sim"\n'
        assert head in text
        text = text.replace(head, head + "[sensor.sim]\nnoise_force_n = 0.0\nnoise_torque_nm = 0.0\n"
                            "[sensor.processing]\ndeadband_force_n = 0.0\ndeadband_torque_nm = 0.0\n")
    assert "stiffness_npm = 10.0" in text
    path = tmp / "collision_soft.toml"
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def soft(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, float]]:
    """The scenario and its uninterrupted simulated outcome: final x velocities and the restitution."""
    path = soft_collision(tmp_path_factory.mktemp("estop_live"))
    sim = Simulation.of(path, keep_messages=True)
    sim.run(T_END_S)
    sim.close()
    return path, outcome([(k, m) for k, m, _ in sim.messages])


def velocity_x(msgs: list[tuple[str, object]], sat: str, t_scn: float) -> float:
    for k, m in msgs:
        if k == f"emu/sat/{sat}/state" and m.run_state == "running" and m.scenario_time_s >= t_scn:  # type: ignore
            return float(m.twist.linear.x)  # type: ignore[attr-defined]
    raise AssertionError(f"no running state of {sat} at {t_scn}")


def outcome(msgs: list[tuple[str, object]]) -> dict[str, float]:
    v = {s: velocity_x(msgs, s, T_END_S - 0.2) for s in ("sat1", "sat2")}
    v0 = {s: velocity_x(msgs, s, 1.0) for s in ("sat1", "sat2")}
    return {**v, "e": -(v["sat1"] - v["sat2"]) / (v0["sat1"] - v0["sat2"])}


def ods(tap: object, command: str) -> OdsControlReply:
    """An ODS command, retried while no reply comes in time (a busy machine); a refusal is returned."""
    def once() -> OdsControlReply | None:
        try:
            return tap.ods(command, timeout_s=5.0)  # type: ignore[attr-defined,no-any-return]
        except QueryError:
            return None

    return wait_until(once, 30, f"a reply to {command}")  # type: ignore[return-value]


def run_state(tap: object) -> str:
    m = tap.last("emu/sat/sat1/state")  # type: ignore[attr-defined]
    return m.run_state if m is not None else ""


def ods_status(tap: object, since_ns: int) -> str:
    """The ODS's newest status message (its pause reason) received after `since_ns`."""
    got = tap.of("emu/status/ods/ods", since_ns)  # type: ignore[attr-defined]
    return got[-1][1].message if got else ""


def scenario_time(tap: object) -> float:
    m = tap.last("emu/sat/sat1/state")  # type: ignore[attr-defined]
    return m.scenario_time_s if m is not None else -1.0


@pytest.mark.timeout(600)
@pytest.mark.parametrize("kind, mode", [
    # one process per node (the lab's deployment): the sensors' packets reach the ODS over Zenoh, late or early
    ("estop", "per-node"), ("pause", "per-node"),
    # the demo's configuration: the nodes in one `orbitemu host` process, the e-stop and pause still over Zenoh
    ("estop", "one-process"), ("pause", "one-process"),
])
def test_live_stop_in_contact_freezes_and_resumes_to_the_simulated_outcome(
    kind: str, mode: str, soft: tuple[str, dict[str, float]]
) -> None:
    """Frozen within one ODS tick of the command; nothing moves after the release; the resume re-converges the
    robots no faster than the limit, then runs on; final velocities and restitution = `simulate` within 1 %."""
    path, ref = soft
    plan = load_plan(path)
    tick_s = 1.0 / plan.ods.loop_hz
    limit = min(cp.control.reconverge_speed_mps for cp in plan.controllers.values())
    with running_up(path, *(["--one-process"] if mode == "one-process" else [])) as (up, tap, _ep):
        tap.wait_alive(SERVICES)
        estop = tap.session.declare_publisher(tap.keys.estop, congestion_control=zenoh.CongestionControl.BLOCK)

        def put(engaged: bool) -> None:
            estop.put(codec.encode(EStop(timestamp=Time.from_ns(time.time_ns()), engaged=engaged, source="test")))

        assert tap.start().ok
        wait_until(lambda: scenario_time(tap) >= T_COMMAND_S, 60, f"scenario time {T_COMMAND_S} s")
        t_cmd = time.time_ns()
        if kind == "estop":
            put(True)
        else:
            assert ods(tap, "pause").ok
        wait_until(lambda: run_state(tap) == "paused", 10, "the pause")
        time.sleep(FREEZE_S)  # the freeze itself is the subject: the scenario must stand still through it
        frozen = scenario_time(tap)
        if kind == "estop":
            refused = ods(tap, "resume")
            assert not refused.ok and "e-stop is engaged" in refused.message, refused
            put(False)
            wait_until(lambda: "resume" in ods_status(tap, t_cmd), 10, "the release at the ODS")
            t_release = time.time_ns()
            time.sleep(0.3)
            held = [m for _, m in tap.of("emu/robot/robot_1/state", t_release + int(0.1e9))]
            held += [m for _, m in tap.of("emu/robot/robot_2/state", t_release + int(0.1e9))]
            # held on the pause (or, on a starved machine, on a paused state that came late: stale) — not moving
            assert held and {m.mode for m in held} == {"holding"}, {(m.mode, m.hold_reason) for m in held}  # type: ignore
            assert {m.hold_reason for m in held} <= {"paused", "stale_target"}  # type: ignore[attr-defined]
            for rid in ("robot_1", "robot_2"):  # the set-points stand still; the servo settles below 1e-6 rad
                qs = [m.q for m in held if m.robot_id == rid]  # type: ignore[attr-defined]
                assert max(abs(a - b) for q in qs for a, b in zip(q, qs[0], strict=True)) < 1e-6, rid
        t_resume = time.time_ns()
        reply = ods(tap, "resume")
        assert reply.ok and reply.state in ("resuming", "running"), reply
        wait_until(lambda: run_state(tap) == "running", 30, "the robots to re-converge and the run on")
        t_running = time.time_ns()
        try:
            wait_until(lambda: scenario_time(tap) >= T_END_S, 60, f"scenario time {T_END_S} s")
        except AssertionError as err:
            log = [ln.strip()[:240] for ln in up.lines if "paused" in ln or "resum" in ln or "e-stop" in ln]
            raise AssertionError(f"{err}; ODS: {ods_status(tap, 0)}; log: {log[-12:]}") from None
        msgs = tap.snapshot()
    states = [(t, m) for k, m, t in msgs if isinstance(m, SatelliteState) and m.sat_id == "sat1"]
    paused = [m.scenario_time_s for t, m in states if m.run_state in ("paused", "resuming")]
    assert paused and min(paused) == max(paused) == frozen  # stood still from the pause to the run on
    assert 2.55 < frozen < 3.30, f"the command missed the contact (frozen at {frozen} s): the test proves nothing"
    if kind == "estop":
        statuses = [m for k, m, t in msgs if isinstance(m, ServiceStatus) and m.service == "ods" and t > t_cmd]
        lag = next(float(m.details["estop_freeze_lag_s"]) for m in statuses if m.details.get("estop"))
        assert lag <= tick_s + 1e-9, lag  # integrated at most one tick after the e-stop reached the ODS
        first_paused = next(t for t, m in states if t > t_cmd and m.run_state == "paused")
        print(f"e-stop → first paused state {(first_paused - t_cmd) * 1e-6:.1f} ms; freeze lag {lag * 1e3:.3f} ms")
    # the re-converging states (the controllers say so in their hold reason; selected by what they say, not by
    # when this process received them: on a busy machine the first tracking states arrive before `t_running`)
    converging = [m for k, m, t in msgs if isinstance(m, RobotState) and t >= t_resume
                  and m.hold_reason in ("reconverging", "converged")]
    speeds = [math.sqrt(m.tcp_twist_R.linear.x ** 2 + m.tcp_twist_R.linear.y ** 2 + m.tcp_twist_R.linear.z ** 2)
              for m in converging]
    assert speeds and max(speeds) <= limit, (max(speeds), limit)
    got = outcome([(k, m) for k, m, _ in msgs])
    print(f"{kind}: re-converged in {(t_running - t_resume) * 1e-9:.3f} s, TCP ≤ {max(speeds):.4f} m/s; "
          f"outcome {got} vs simulate {ref}")
    last_ods = [m for k, m, t in msgs if isinstance(m, ServiceStatus) and m.service == "ods"][-1]
    for key in ("sat1", "sat2", "e"):
        assert abs(got[key] - ref[key]) <= 0.01 * abs(ref[key]), (key, got, ref, last_ods.details)
