"""`orbitemu replay RUN.mcap`: republish a recording onto Zenoh with its original timing, or re-simulate it.

Republishing: every recorded key (not the recording-only `tf/` channels) is put again with the recorded
payload bytes, at the recorded log-time deltas divided by `--speed`, so a dashboard shows the run as if it were
live. Safety: replaying satellite states onto a bus with running controllers would move robots, so replay
refuses when a controller's liveliness token is present (unless `--force`), and never republishes `estop`
unless `--with-estop`. `--restamp` shifts every time stamp in the payloads to the replay's wall clock.

Re-simulation (`--resimulate`): the recording's contact wrenches (`ContactWrench`) are fed back through the
ODS engine with the ODS's own force sources (`services.ods.forces`: measured wrenches held and
staleness-checked, emulated contact packets applied once over their intervals, the scripted pushes the plan
gives the ODS), the run plan compiled from the recording's attachments (or `--scenario`); the new satellite
trajectories are compared with the recorded ones at each recorded scenario time: max and RMS position and
velocity deviation per satellite.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from services.interfaces import messages as m
from services.interfaces.keys import Keys
from services.plan import RunPlan, load_plan
from services.recorder.reading import Recording, RecordingTruncatedWarning, load_recording, raw_messages
from services.runtime.bus import key_matches

log = logging.getLogger("orbitemu.replay")

#: Default wait between declaring the publishers and the first message [s] (declarations must reach peers).
START_DELAY_S = 1.0
#: Sleep until this long before a message is due, then spin [s] (timing precision vs CPU).
SPIN_S = 0.001


# ---------------------------------------------------------------------------------------------------------------
# Republishing
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayStats:
    """What a replay did: messages sent, recorded and wall duration [s], worst lateness [s]."""

    messages: int
    recorded_s: float
    wall_s: float
    max_lateness_s: float


def _shift_stamps(obj: Any, offset_ns: int) -> Any:
    """Shift every `{sec, nsec}` object in decoded JSON by `offset_ns`."""
    if isinstance(obj, dict):
        if set(obj) == {"sec", "nsec"} and all(isinstance(v, int) for v in obj.values()):
            sec, nsec = divmod(obj["sec"] * 1_000_000_000 + obj["nsec"] + offset_ns, 1_000_000_000)
            return {"sec": sec, "nsec": nsec}
        return {k: _shift_stamps(v, offset_ns) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_shift_stamps(v, offset_ns) for v in obj]
    return obj


def live_controllers(session: Any, keys: Keys, timeout_s: float = 0.5) -> list[str]:
    """Ids of controllers whose liveliness token is present on the bus."""
    found = []
    for reply in session.liveliness().get(f"{keys.prefix}/alive/controller/*", timeout=timeout_s):
        if reply.ok is not None:
            parsed = keys.parse_alive(str(reply.ok.key_expr))
            if parsed:
                found.append(parsed[1])
    return found


def replay(
    path: str | Path,
    session: Any,
    speed: float = 1.0,
    include: list[str] | None = None,
    exclude: list[str] | None = None,
    with_estop: bool = False,
    restamp: bool = False,
    start_delay_s: float = START_DELAY_S,
    stop: Any = None,
) -> ReplayStats:
    """Republish a recording on an open Zenoh session; returns timing statistics."""
    import zenoh

    if not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    msgs = raw_messages(path)
    prefix = _prefix_of(path)
    keys = Keys(prefix)
    excl = list(exclude or [])
    if not with_estop:
        excl.append(keys.estop)
    msgs = [x for x in msgs if (not include or any(key_matches(p, x[1]) for p in include))
            and not any(key_matches(p, x[1]) for p in excl)]
    if not msgs:
        return ReplayStats(0, 0.0, 0.0, 0.0)
    pubs = {key: session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
            for key in dict.fromkeys(x[1] for x in msgs)}
    time.sleep(start_delay_s)
    log0 = msgs[0][0]
    offset_ns = time.time_ns() - log0 if restamp else 0
    t0 = time.perf_counter()
    worst = 0.0
    try:
        for log_ns, key, data, _pub in msgs:
            if stop is not None and stop.is_set():
                break
            due = t0 + (log_ns - log0) * 1e-9 / speed
            now = time.perf_counter()
            if due - now > SPIN_S:
                time.sleep(due - now - SPIN_S)
            while time.perf_counter() < due:
                pass
            worst = max(worst, time.perf_counter() - due)
            payload = data
            if restamp:
                payload = msgspec.json.encode(_shift_stamps(msgspec.json.decode(data), offset_ns))
            pubs[key].put(payload)
    finally:
        for p in pubs.values():
            p.undeclare()
    return ReplayStats(len(msgs), (msgs[-1][0] - log0) * 1e-9, time.perf_counter() - t0, worst)


def _prefix_of(path: str | Path) -> str:
    from mcap.records import Message, Metadata

    from services.recorder.recover import iter_records
    from services.recorder.writer import RECORDING_METADATA, recording_parts

    for r in iter_records(recording_parts(path)[0]):  # the writer puts metadata before the first chunk
        if isinstance(r, Metadata) and r.name == RECORDING_METADATA:
            return r.metadata.get("key_prefix", "emu")
        if isinstance(r, Message):
            break
    return "emu"


# ---------------------------------------------------------------------------------------------------------------
# Re-simulation
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Deviation:
    """Re-simulated − recorded, per satellite: max and RMS position [m] and velocity [m/s] deviation."""

    sat_id: str
    samples: int
    pos_max_m: float
    pos_rms_m: float
    vel_max_mps: float
    vel_rms_mps: float


def resimulate(rec: Recording, plan: RunPlan | None = None) -> dict[str, Deviation]:
    """Feed the recorded contact wrenches through the ODS engine and its force sources, compare with the recorded
    states. `plan`: the run plan (default: compiled from the recording's scenario and lab attachments)."""
    from services.ods.docking_engine import DockingEngine, make_engine
    from services.ods.forces import external_forces

    rp = plan or rec.plan()
    if rp is None:
        raise ValueError("the recording has no scenario attachment: pass --scenario")
    ods = rp.ods
    engine = make_engine(ods.specs, ods.omega_radps, ods.step_s, ods.dock_pairs)  # as the ODS: docking too
    ids = list(engine.ids)
    n = len(ids)
    forces = external_forces(ods)
    if isinstance(engine, DockingEngine):
        forces.docked_with = engine.partner_of
    forces.bind_state(engine.rows)  # a chaser's guidance flies it again from the re-simulated states
    applied_f, applied_t = np.zeros((n, 3)), np.zeros((n, 3))
    t0 = rec.t0_ns
    # recorded running states: scenario time ↔ wall stamp, and the values to compare with
    states = {k: c for k, c in rec.of_type(m.SatelliteState).items()}
    rows: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {sid: [] for sid in ids}
    sc_t: list[float] = []
    wall_t: list[float] = []
    for c in states.values():
        for x in c.messages:
            if x.run_state == "running" and x.sat_id in rows:
                p, v = x.pose.position, x.twist.linear
                k = x.time_scale or 1.0  # a time-scaled run publishes lab rates (scenario rate × k)
                rows[x.sat_id].append((x.scenario_time_s, np.array([p.x, p.y, p.z]),
                                       np.array([v.x, v.y, v.z]) / k))
                sc_t.append(x.scenario_time_s)
                wall_t.append((x.timestamp.to_ns() - t0) * 1e-9)
    if not sc_t:
        raise ValueError("the recording has no running satellite states to compare with")
    order = np.argsort(sc_t, kind="stable")
    sc_arr, wall_arr = np.asarray(sc_t)[order], np.asarray(wall_t)[order]
    # the ODS tick grid (states are stamped at tick times): period 1/loop_hz, phase from the stamps
    period = 1.0 / ods.loop_hz
    ang = 2 * np.pi * np.mod(wall_arr, period) / period  # circular mean: robust to the wrap at 0 / period
    phase = float(np.mod(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean()) / (2 * np.pi) * period, period))
    # wrench samples (measured wrenches and contact packets) in receive (log) order, as the ODS took them
    wrenches: list[tuple[float, int, np.ndarray, np.ndarray, bool, float | None, float]] = []
    for c in rec.of_type(m.ContactWrench).values():
        for x, ln in zip(c.messages, c.log_ns, strict=True):
            if x.sat_id in ids:
                f, q = x.wrench.force, x.wrench.torque
                wrenches.append(((int(ln) - t0) * 1e-9, ids.index(x.sat_id), np.array([f.x, f.y, f.z]),
                                 np.array([q.x, q.y, q.z]), x.faulty, x.apply_from_s, x.apply_for_s))
    wrenches.sort(key=lambda w: w[0])
    k_w = 0
    samples = sorted((t, i, p, v) for i, sid in enumerate(ids) for (t, p, v) in rows[sid])
    dev_p: dict[str, list[float]] = {sid: [] for sid in ids}
    dev_v: dict[str, list[float]] = {sid: [] for sid in ids}
    step_s = ods.step_s
    for tau, i, p_rec, v_rec in samples:
        target = round(tau / step_s)
        while engine.steps < target:
            t_sc = engine.steps * step_s
            # the ODS ran step k in its first tick at or after origin + (k+1)·step, with the wrench it held then
            due = float(np.interp(t_sc + step_s, sc_arr, wall_arr))
            wall = phase + math.ceil((due - phase) / period - 1e-6) * period
            while k_w < len(wrenches) and wrenches[k_w][0] <= wall:
                t_recv, j, f, q, faulty, apply_from, apply_for = wrenches[k_w]
                forces.route(j, t_recv, f, q, faulty, apply_from, apply_for)
                k_w += 1
            forces.sample(wall)
            forces.step(t_sc, step_s, applied_f, applied_t)
            engine.step(applied_f, applied_t)
        snap = engine.snapshot()
        dev_p[ids[i]].append(float(np.linalg.norm(snap.position[i] - p_rec)))
        dev_v[ids[i]].append(float(np.linalg.norm(snap.velocity[i] - v_rec)))
    out = {}
    for sid in ids:
        dp, dv = np.asarray(dev_p[sid]), np.asarray(dev_v[sid])
        if dp.size == 0:
            continue
        out[sid] = Deviation(sid, int(dp.size), float(dp.max()), float(np.sqrt(np.mean(dp**2))),
                             float(dv.max()), float(np.sqrt(np.mean(dv**2))))
    return out


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """`orbitemu replay RUN.mcap [--speed X] [--connect E] ...` or `orbitemu replay RUN.mcap --resimulate`."""
    from services.runtime.zenoh_bus import ZenohOptions, add_zenoh_args, make_config

    p = argparse.ArgumentParser(prog="orbitemu replay", description="republish a recording onto Zenoh, or "
                                "re-simulate it from its measured wrenches")
    p.add_argument("recording", help="RUN.mcap (split parts are read too)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--include", action="append", default=None, metavar="PATTERN", help="replay only these keys")
    p.add_argument("--exclude", action="append", default=None, metavar="PATTERN", help="do not replay these keys")
    p.add_argument("--with-estop", action="store_true", help="also replay recorded e-stop messages")
    p.add_argument("--restamp", action="store_true", help="shift payload time stamps to the replay's wall clock")
    p.add_argument("--force", action="store_true", help="replay even if controllers are running on the bus")
    p.add_argument("--start-delay", type=float, default=START_DELAY_S,
                   help=f"wait after declaring publishers [s] (default {START_DELAY_S})")
    p.add_argument("--resimulate", action="store_true",
                   help="feed the recorded wrenches through the ODS engine and compare trajectories (no Zenoh)")
    p.add_argument("--scenario", default="", help="scenario for --resimulate (default: the attached one)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="1-99",
                   help="replay with SCHED_FIFO at this priority: original timing on a loaded machine (root)")
    add_zenoh_args(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.resimulate:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RecordingTruncatedWarning)
                rec = load_recording(args.recording)
            res = resimulate(rec, load_plan(args.scenario) if args.scenario else None)
        except (OSError, ValueError, KeyError) as err:
            print(f"orbitemu replay: {err}", file=sys.stderr)
            return 2
        print(f"{'satellite':<10} {'samples':>8} {'pos max [m]':>12} {'pos RMS [m]':>12} {'vel max [m/s]':>14} "
              f"{'vel RMS [m/s]':>14}")
        for d in res.values():
            print(f"{d.sat_id:<10} {d.samples:>8} {d.pos_max_m:12.3e} {d.pos_rms_m:12.3e} {d.vel_max_mps:14.3e} "
                  f"{d.vel_rms_mps:14.3e}")
        return 0
    import zenoh

    opts = ZenohOptions(listen=tuple(args.listen or ("tcp/127.0.0.1:0",)), connect=tuple(args.connect or ()),
                        config_file=args.zenoh_config)
    try:
        session = zenoh.open(make_config(opts))
    except Exception as err:  # zenoh raises its own error type
        print(f"orbitemu replay: cannot open the Zenoh session: {err}", file=sys.stderr)
        return 3
    try:
        prefix = _prefix_of(args.recording)
        running = live_controllers(session, Keys(prefix))
        if running and not args.force:
            print(f"orbitemu replay: controllers {', '.join(running)} are running on this bus; replaying satellite "
                  "states would move their robots (use --force, or a different --key-prefix on the live system)",
                  file=sys.stderr)
            return 2
        from services.runtime.service import set_realtime

        problem = set_realtime(args.rt_priority)  # after the session opened: its threads are included
        if problem:
            print(f"orbitemu replay: {problem}", file=sys.stderr)
        stats = replay(args.recording, session, speed=args.speed, include=args.include, exclude=args.exclude,
                       with_estop=args.with_estop, restamp=args.restamp, start_delay_s=args.start_delay)
    except (OSError, ValueError) as err:
        print(f"orbitemu replay: {err}", file=sys.stderr)
        return 2
    finally:
        session.close()
    lat = stats.max_lateness_s * 1e3 if math.isfinite(stats.max_lateness_s) else float("nan")
    print(f"replayed {stats.messages} messages: {stats.recorded_s:.3f} s recorded in {stats.wall_s:.3f} s "
          f"(speed {args.speed:g}), worst lateness {lat:.2f} ms")
    return 0
