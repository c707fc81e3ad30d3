"""Kill schedule (issue 14, item 6): every process of a live `orbitemu up collision --headless --record` in turn.

Each service is killed with SIGKILL while the scenario runs: the surviving controllers hold within 0.5 s, the ODS
pauses (or, when the ODS is the victim, the controllers hold on the stale target), a replacement process started
by the test does not make anything run by itself, and only the operator's command runs the scenario again. The
recorder's file opens through the reading path of `orbitemu review` and has lost at most 0.1 s. With every child
it started gone, the supervisor keeps its endpoint for the replacements connected through it. The supervisor's own
SIGKILL (no child outlives it by more than 2 s, and the recorder it took along finishes a file the standard mcap
reader opens) is the second test.

Synchronised on published state and liveliness (never fixed sleeps, except the "nothing happens by itself"
window, which is the subject of the check); every process is killed in a `finally`.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path

import pytest

from services.interfaces.messages import OdsControlReply, RobotState, SatelliteState
from services.recorder.reading import load_recording
from services.recorder.recover import is_complete, scan
from services.runtime.zenoh_bus import QueryError
from tests.support import Proc, ZenohTap, child_pids, free_port, orbitemu, wait_until

pytestmark = [pytest.mark.live, pytest.mark.faults]

ROBOTS = ("robot_1", "robot_2")
HOLD_S = 0.5  # issue 14: controllers hold within 0.5 s of a fault
ORPHAN_S = 2.0  # issue 14: no child outlives the supervisor by more than 2 s
RECORDER_LOSS_S = 0.1  # issue 14: a SIGKILL of the recorder loses at most 0.1 s


def cmdline(pid: int) -> list[str]:
    return [a for a in Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0") if a]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(OSError):  # a zombie (not reaped yet) counts as gone
        if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
            return False
    return True


def ods(tap: ZenohTap, command: str) -> OdsControlReply | None:
    """One ODS command; None if no reply came in time (a busy machine: the caller retries)."""
    try:
        return tap.ods(command, timeout_s=5.0)
    except QueryError:
        return None


def run_state(tap: ZenohTap) -> str:
    m = tap.last("emu/sat/sat1/state")
    return m.run_state if isinstance(m, SatelliteState) else ""


def held_within(tap: ZenohTap, robots: tuple[str, ...], t0_ns: int) -> float:
    """Seconds from t0 until every robot in `robots` held, by the controllers' own stamps of their first holding
    state (bounded wait): the tap's receive time would add the test process's own scheduling delay."""
    def all_held() -> float | None:
        firsts = []
        for r in robots:
            t = next((m.timestamp.to_ns() for _, m in tap.of(f"emu/robot/{r}/state", t0_ns)
                      if isinstance(m, RobotState) and m.mode == "holding" and m.timestamp.to_ns() >= t0_ns), None)
            if t is None:
                return None
            firsts.append(t)
        return (max(firsts) - t0_ns) * 1e-9

    try:
        return float(wait_until(all_held, 10, f"{robots} to hold"))  # type: ignore[arg-type]
    except AssertionError as err:
        last = {r: [(round((t - t0_ns) * 1e-9, 3), m.mode, m.hold_reason) for t, m in  # type: ignore[attr-defined]
                    tap.of(f"emu/robot/{r}/state", t0_ns)][-3:] for r in robots}
        sat = tap.last("emu/sat/sat1/state")
        raise AssertionError(f"{err}: robots since the kill {last}; sat1 {getattr(sat, 'run_state', None)} "
                             f"{getattr(sat, 'scenario_time_s', None)}; ODS {ods(tap, 'status')}") from None


def timeline(tap: ZenohTap, t0_ns: int) -> dict[str, object]:
    """Where a slow hold spent its time, by each publisher's own stamps [s after t0]: the ODS's first paused
    state and its reason, each controller's first holding state and its reason, and the tap's liveliness events."""
    out: dict[str, object] = {}
    sat = next(((m.timestamp.to_ns(), m.run_state) for _, m in tap.of("emu/sat/sat1/state", t0_ns)
                if isinstance(m, SatelliteState) and m.run_state != "running"), None)
    out["ods paused"] = None if sat is None else (round((sat[0] - t0_ns) * 1e-9, 3), sat[1])
    for r in ROBOTS:
        h = next(((m.timestamp.to_ns(), m.hold_reason) for _, m in tap.of(f"emu/robot/{r}/state", t0_ns)
                  if isinstance(m, RobotState) and m.mode == "holding"), None)
        out[r] = None if h is None else (round((h[0] - t0_ns) * 1e-9, 3), h[1])
    out["liveliness"] = [(round((t - t0_ns) * 1e-9, 3), k, up) for t, k, up in tap.alive_events if t >= t0_ns]
    return out


def resume_on_command(tap: ZenohTap, command: str = "resume") -> None:
    """Nothing runs by itself for 0.5 s; then the command runs it (after the robots' re-convergence)."""
    since = time.time_ns()
    time.sleep(0.5)
    assert all(m.run_state != "running" for _, m in tap.of("emu/sat/sat1/state", since)), "ran by itself"
    replies: list[str] = []
    try:
        wait_until(lambda: (r := ods(tap, command)) is not None and (r.ok or replies.append(r.message)), 30,
                   f"the ODS to accept {command}")
    except AssertionError as err:
        raise AssertionError(f"{err}: its refusals {sorted(set(replies))}; alive {sorted(tap.alive)}") from None
    try:
        wait_until(lambda: run_state(tap) == "running", 30, "the scenario to run again")
    except AssertionError as err:
        robots = {r: (m.mode, m.hold_reason, round(m.position_error_m, 5)) for r in ROBOTS
                  if isinstance(m := tap.last(f"emu/robot/{r}/state"), RobotState)}
        raise AssertionError(f"{err}: ODS {ods(tap, 'status')}; robots {robots}") from None


@pytest.mark.timeout(600)
def test_every_service_killed_in_turn_holds_pauses_and_resumes_only_on_command(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    record = tmp_path / "run.mcap"
    up = Proc(orbitemu("up", "collision", "--headless", "--no-start", "--zenoh-port", str(port), "--quiet",
                       "--record", str(record)))
    replacements: list[Proc] = []
    tap = None
    try:
        up.wait_line(r"^zenoh: ", 60)
        tap = ZenohTap(endpoint)
        up.wait_line(r"all services alive", 120)
        pids = child_pids(up)
        tap.start()
        wait_until(lambda: run_state(tap) == "running", 10, "running")
        # children first (the ODS last: its replacement starts a new scenario), then the supervisor (below)
        for victim in ("recorder", "ftsensor/ft_2", "controller/robot_2", "ftsensor/ft_1", "controller/robot_1",
                       "ods"):
            argv = cmdline(pids[victim])
            if victim == "recorder":
                argv[argv.index("--out") + 1] = str(tmp_path / "run2.mcap")
                # the bound is on what chunking loses: kill it when it keeps up (on a starved machine it can lag
                # seconds behind, and its backlog is lost too; that is `lag_s` in its status, not chunking)
                # and when it records every key the tap receives: on a loaded machine the Zenoh links between the
                # freshly started processes form over seconds, and a recorder killed before its link to the ODS
                # has none of the ODS's keys to lose (measured once: killed 2 s after start, no ODS key yet)
                since = time.time_ns()
                wait_until(lambda since=since: any(
                    float(m.details.get("lag_s", 1.0)) <= 0.03
                    and int(m.details.get("keys", 0)) >= len(tap.received_keys())
                    for _, m in tap.of("emu/status/recorder/recorder", since)), 60,
                    "the recorder to keep up (lag <= 30 ms) with every key the tap receives")
                print(f"recorder records every key {(time.time_ns() - since) * 1e-9:.2f} s after the check began")
            t_kill = time.time_ns()
            os.kill(pids[victim], signal.SIGKILL)
            survivors = tuple(r for r in ROBOTS if victim != f"controller/{r}")
            held = held_within(tap, survivors, t_kill)
            assert held <= HOLD_S, (victim, held, timeline(tap, t_kill))
            t_paused = time.time_ns()
            if victim != "ods":
                wait_until(lambda: run_state(tap) == "paused", 5, f"the ODS to pause after {victim}")
                t_paused = time.time_ns()
                refused = ods(tap, "resume")
                # not without the lost service: refused, or, when the ODS has not seen the token go yet (its Zenoh
                # thread notices the closed link late on a loaded machine: seen once), taken only into the
                # re-convergence, which cannot end without every robot and pauses again on the lost peer
                assert refused is None or not refused.ok or refused.state == "resuming", refused
            if victim == "recorder":
                # the file up to the kill: read as `orbitemu review` reads it (recovering on the fly)
                rep = scan(record)
                assert not rep.complete and rep.messages > 0
                lost_s = t_kill * 1e-9 - rep.last_log_time_ns * 1e-9
                print(f"recorder SIGKILL: the last message kept was received {lost_s * 1e3:.1f} ms before the kill")
                assert lost_s <= RECORDER_LOSS_S, lost_s
                with pytest.warns(Warning):
                    assert load_recording(record).channels["emu/sat/sat1/state"].table()
            replacements.append(Proc(argv))
            name = {"ods": "ods/ods", "recorder": "recorder/recorder"}.get(victim, victim)
            try:
                tap.wait_alive([name], 120)
            except AssertionError as err:
                os.kill(replacements[-1].proc.pid, signal.SIGUSR1)  # its threads' stacks (the service goes on)
                time.sleep(1.0)
                raise AssertionError(f"{err}; the replacement {argv}: {replacements[-1].text()[-6000:]}") from None
            print(f"{victim}: robots held {held * 1e3:.0f} ms after the kill")
            assert all(m.run_state != "running" for _, m in tap.of("emu/sat/sat1/state", t_paused)
                       if isinstance(m, SatelliteState)), f"ran without {victim} or before its replacement was alive"
            resume_on_command(tap, "start" if victim == "ods" else "resume")
        # every child it started is gone now: the supervisor stays for the replacements, which connect through its
        # endpoint (its SIGKILL with its children alive: the test below)
        assert up.proc.poll() is None, "the supervisor exited while services were connected through its endpoint"
    finally:
        if tap is not None:
            tap.close()
        for r in replacements:
            r.stop()
        up.stop()
        for p in child_pids(up).values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p, signal.SIGKILL)


@pytest.mark.timeout(300)
def test_supervisor_killed_takes_its_services_and_the_recording_is_finished(tmp_path: Path) -> None:
    """SIGKILL of `orbitemu up`: its services get SIGTERM from the kernel (parent-death signal), stop cleanly
    within 2 s — the recorder with a complete file the standard reader opens."""
    port = free_port()
    record = tmp_path / "run.mcap"
    up = Proc(orbitemu("up", "collision", "--headless", "--zenoh-port", str(port), "--quiet", "--record",
                       str(record)))
    try:
        up.wait_line(r"scenario collision: running", 120)
        children = list(child_pids(up).values())
        assert len(children) == 6 and all(alive(p) for p in children)
        t_kill = time.monotonic()
        os.kill(up.proc.pid, signal.SIGKILL)
        wait_until(lambda: not any(alive(p) for p in children), ORPHAN_S, "the supervisor's children to exit")
        print(f"supervisor SIGKILL: every child gone {time.monotonic() - t_kill:.2f} s later")
        assert is_complete(record), "the recorder did not finish its file on SIGTERM"
        assert load_recording(record).channels["emu/robot/robot_1/state"].table()
    finally:
        up.stop()
        for p in child_pids(up).values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p, signal.SIGKILL)


@pytest.mark.timeout(300)
def test_supervisor_stays_while_a_service_started_by_hand_uses_its_endpoint(tmp_path: Path) -> None:
    """Every child of `up` killed, one replacement started by hand with its child's command line: the supervisor
    keeps its well-known endpoint (the replacement connects through it) and says so; once the replacement is gone
    too, it exits ("every service has exited"). Before, it exited with its last child and the replacement retried
    "connection refused" for good."""
    port = free_port()
    up = Proc(orbitemu("up", "collision", "--headless", "--no-start", "--zenoh-port", str(port), "--quiet"))
    spare = None
    tap = None
    try:
        up.wait_line(r"all services alive", 120)
        tap = ZenohTap(f"tcp/127.0.0.1:{port}")
        tap.wait_alive(["ftsensor/ft_1"], 60)
        pids = child_pids(up)
        argv = cmdline(pids["ftsensor/ft_1"])
        os.kill(pids.pop("ftsensor/ft_1"), signal.SIGKILL)
        token = tap.keys.alive("ftsensor", "ft_1")
        wait_until(lambda: token not in tap.alive, 30, "ft_1's token to go")
        spare = Proc(argv)
        tap.wait_alive(["ftsensor/ft_1"], 120)  # the replacement, connected through the supervisor's endpoint
        for pid in pids.values():
            os.kill(pid, signal.SIGKILL)
        up.wait_line(r"its endpoint stays up for the services still connected through it", 30)
        assert up.proc.poll() is None
        spare.stop()
        up.wait_line(r"every service has exited", 30)
        up.proc.wait(timeout=30)
        assert up.proc.returncode == 1
    finally:
        if tap is not None:
            tap.close()
        if spare is not None:
            spare.stop()
        up.stop()
        for p in child_pids(up).values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p, signal.SIGKILL)
