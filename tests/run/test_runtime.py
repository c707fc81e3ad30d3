"""Runtime pieces: the fixed-rate loop's overrun accounting and phase grid, the in-process bus, the service shape."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.interfaces import codec
from services.interfaces.messages import EStop, Time
from services.interfaces.tomlconfig import ConfigError, loads
from services.runtime.bus import LocalBus
from services.runtime.clock import SimClock
from services.runtime.loop import FixedRateLoop
from services.runtime.service import LogfmtFormatter, ServiceConfig


def test_loop_counts_an_overrun_and_skips_instead_of_bursting() -> None:
    """A 40 ms stall in a 200 Hz loop: the missed slots skipped, no burst of catch-up ticks afterwards (the ticks
    after the stall stay a period apart, to the loop's own measured lateness)."""
    loop = FixedRateLoop(200.0)
    stop = threading.Event()
    ticks: list[int] = []

    def tick(now: int) -> None:
        ticks.append(now)
        if len(ticks) == 10:
            time.sleep(0.040)
        if len(ticks) >= 40:
            stop.set()

    t = threading.Thread(target=loop.run, args=(tick, stop))
    t.start()
    t.join(10)
    assert not t.is_alive()
    assert loop.stats.cycles == 40
    assert loop.stats.skipped >= 5  # 40 ms = 8 periods of 5 ms
    assert loop.stats.max_tick_s >= 0.039
    after = [b - a for a, b in itertools.pairwise(ticks[10:21])]
    # A burst would run the ~8 missed ticks back to back (µs apart): the 10 intervals after the stall would span
    # ≈ 2 periods. Without one they span 10 periods, give or take the lateness of their first and last tick
    # (scheduling jitter on a busy machine, as the loop itself measured it; capped at 2 periods, which still
    # separates the two cases) and 0.2 ms of timer granularity. Single intervals are not bounded: one tick 2.8 ms
    # late followed by one on time is 2.2 ms apart, with no burst (CI).
    jitter = min(loop.stats.max_lateness_s * 1e9, 2 * loop.period_ns)
    assert ticks[20] - ticks[10] >= 10 * loop.period_ns - jitter - 0.2e6, (after, loop.stats)


def test_loop_phase_sits_on_the_wall_clock_grid() -> None:
    """With a phase, the first slot is at k·period + phase on the wall clock (shared by all processes)."""
    loop = FixedRateLoop(500.0, phase_s=0.0007)
    offset = time.time_ns() - time.monotonic_ns()
    slot = loop.first_slot() + offset
    assert abs((slot % loop.period_ns) - 700_000) < 50_000


def _run_event_driven(rate_hz: float, phase_s: float, producer, ready, cycles: int):  # type: ignore[no-untyped-def]
    """Run an event-driven loop for `cycles` ticks with `producer(wake)` feeding it from another thread; returns
    (loop, [(tick monotonic ns, period start monotonic ns)])."""
    loop = FixedRateLoop(rate_hz, phase_s=phase_s)
    stop, wake = threading.Event(), threading.Event()
    ticks: list[tuple[int, int]] = []
    offset = time.time_ns() - time.monotonic_ns()
    period = loop.period_ns

    def tick(now: int) -> None:
        ticks.append((now, ((now + offset) // period) * period - offset))
        if len(ticks) >= cycles:
            stop.set()

    feeder = threading.Thread(target=producer, args=(wake, stop), daemon=True)
    feeder.start()
    t = threading.Thread(target=loop.run, args=(tick, stop, wake, ready))
    t.start()
    t.join(20)
    stop.set()
    feeder.join(5)
    assert not t.is_alive()
    return loop, ticks


def test_event_driven_loop_ticks_when_the_data_of_the_period_is_in() -> None:
    """Data published 2 ms into each 20 ms period wakes the loop (deadline 15 ms into the period): every tick
    comes within a few ms of the data, long before the slot, one tick per period, all counted as triggered."""
    period_ns = 20_000_000
    stamps: list[int] = []

    def producer(wake: threading.Event, stop: threading.Event) -> None:
        while not stop.is_set():
            now = time.time_ns()
            start = (now // period_ns) * period_ns
            target = start + 2_000_000 if now < start + 2_000_000 else start + period_ns + 2_000_000
            time.sleep((target - now) / 1e9)
            stamps.append(time.time_ns())
            wake.set()

    def ready(period_start_wall_ns: int) -> bool:
        return bool(stamps) and stamps[-1] >= period_start_wall_ns

    loop, ticks = _run_event_driven(50.0, 0.015, producer, ready, 15)
    offsets_ms = [(now - start) / 1e6 for now, start in ticks[2:]]
    assert all(1.9 < x < 12.0 for x in offsets_ms), offsets_ms  # after the data, well before the 15 ms slot
    assert len({start for _, start in ticks}) == len(ticks)  # one tick per period
    assert loop.stats.triggered >= len(ticks) - 2
    assert loop.stats.deadline_misses == 0


def test_event_driven_loop_falls_back_to_its_slot_without_data() -> None:
    """Nothing arrives: the loop ticks at its slot (the deadline), never early, and counts no trigger."""

    def producer(wake: threading.Event, stop: threading.Event) -> None:
        while not stop.wait(0.003):
            wake.set()  # deliveries that never make the period ready

    loop, ticks = _run_event_driven(50.0, 0.010, producer, lambda _start: False, 8)
    offsets_ms = [(now - start) / 1e6 for now, start in ticks]
    assert all(9.9 < x < 18.0 for x in offsets_ms), offsets_ms
    assert loop.stats.triggered == 0


def test_deadline_miss_is_a_cycle_not_done_within_a_period_of_its_slot() -> None:
    """A tick of 1.5 periods misses its deadline (slot + period) once; short ticks around it do not."""
    loop = FixedRateLoop(100.0)
    stop = threading.Event()
    n = [0]

    def tick(_now: int) -> None:
        n[0] += 1
        if n[0] == 5:
            time.sleep(0.015)
        if n[0] >= 12:
            stop.set()

    t = threading.Thread(target=loop.run, args=(tick, stop))
    t.start()
    t.join(10)
    assert not t.is_alive()
    assert loop.stats.deadline_misses == 1 + loop.stats.skipped, loop.stats


def test_local_publisher_matching_follows_subscriptions_and_taps() -> None:
    """`matching` is False with nobody listening, True once a subscription or a tap exists."""
    bus = LocalBus(SimClock(0))
    pub = bus.publisher("emu/estop")
    assert not pub.matching
    bus.latest("emu/*", EStop)
    assert pub.matching
    other = LocalBus(SimClock(0))
    p2 = other.publisher("emu/x")
    other.taps.append(lambda k, m, t: None)
    assert p2.matching


def test_local_bus_delivers_in_order_to_matching_holders_and_taps() -> None:
    """Latest keeps the newest, Inbox keeps all in order, wildcards match like Zenoh, taps see everything."""
    clock = SimClock(1000)
    bus = LocalBus(clock)
    latest = bus.latest("emu/estop", EStop)
    inbox = bus.inbox("emu/**", EStop)
    seen: list[str] = []
    bus.taps.append(lambda k, m, t: seen.append(k))
    pub = bus.publisher("emu/estop")
    for i in range(3):
        pub.put(EStop(timestamp=Time(i, 0), engaged=bool(i % 2)))
    rec = latest.get()
    assert rec is not None and rec.msg.timestamp.sec == 2 and rec.recv_ns == 1000
    assert latest.take_new() is not None and latest.take_new() is None
    assert [r.msg.timestamp.sec for r in inbox.drain()] == [0, 1, 2] and inbox.drain() == []
    assert seen == ["emu/estop"] * 3


def test_latest_counts_malformed_payloads() -> None:
    """A malformed payload is rejected and counted; the last good value stays."""
    from services.runtime.bus import Latest

    h = Latest(EStop)
    h.offer("k", codec.encode(EStop(timestamp=Time(1, 0), engaged=True)), 5)
    h.offer("k", b'{"engaged": "yes"}', 6)
    h.offer("k", b"garbage", 7)
    assert h.rejected == 2 and h.count == 1 and h.get().msg.engaged is True  # type: ignore[union-attr]


def test_service_config_is_strict() -> None:
    """A service config with a typo fails with the key."""
    with pytest.raises(ConfigError, match=r"zenoh\.lisen"):
        loads('[zenoh]\nlisen = ["tcp/127.0.0.1:0"]\n', ServiceConfig, "svc.toml")
    cfg = loads('scenario = "collision"\n[zenoh]\nconnect = ["tcp/127.0.0.1:7447"]\n', ServiceConfig)
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447"] and cfg.zenoh.lease_ms == 1000


def test_logfmt_lines_carry_fields() -> None:
    """One event a line, greppable key=value pairs with the service id and extras."""
    import logging

    rec = logging.LogRecord("orbitemu.ods", logging.WARNING, __file__, 1, "scenario paused", None, None)
    rec.reason = "lost controller/robot_1"
    line = LogfmtFormatter("ods", "ods").format(rec)
    assert "level=warning" in line and 'msg="scenario paused"' in line and 'reason="lost controller/robot_1"' in line


@pytest.mark.parametrize("cmd", ["up", "simulate", "ods", "controller", "ftsensor", "recorder", "review",
                                 "replay", "dashboard", "track", "ctl"])
def test_every_command_has_help(cmd: str) -> None:
    """`orbitemu CMD --help` works for every subcommand."""
    out = subprocess.run([sys.executable, "-m", "services.cli", cmd, "--help"], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout


def test_service_refuses_a_bad_config_file(tmp_path: Path) -> None:
    """A typo in a service config stops the service with the file and key (exit code 2), no traceback."""
    bad = tmp_path / "ctl.toml"
    bad.write_text('scenario = "collision"\nid = "robot_1"\nlog_levle = "debug"\n')
    out = subprocess.run([sys.executable, "-m", "services.cli", "controller", "--config", str(bad)],
                         capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 2 and "log_levle" in out.stderr and "ctl.toml" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_zenoh_publisher_skips_encoding_while_nobody_subscribes() -> None:
    """Real sessions over loopback: with no subscriber a put is skipped (counted); once a subscriber has
    declared itself (Zenoh's matching status), puts are encoded and delivered; after it leaves, skipped again."""
    from services.interfaces.keys import Keys
    from services.runtime.zenoh_bus import ZenohBus, ZenohOptions
    from tests.support import free_port, wait_until

    port = free_port()
    keys = Keys()
    a = ZenohBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys, "test", "a", watch_liveliness=False)
    b: ZenohBus | None = ZenohBus(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), keys, "test", "b",
                                  watch_liveliness=False)
    try:
        pub = a.publisher(keys.estop)
        msg = EStop(timestamp=Time(1, 0), engaged=True)
        pub.put(msg)
        assert not pub.matching and pub.skipped == 1
        inbox = b.inbox(keys.estop, EStop)  # type: ignore[union-attr]
        wait_until(lambda: pub.matching, 5.0, "matching status after the subscription")

        def delivered() -> bool:
            pub.put(msg)  # the declaration race (docs/stack_facts.md): the first puts after matching may be lost
            return bool(inbox.drain())

        wait_until(delivered, 5.0, "a delivered message")
        skipped = pub.skipped
        b.close()
        b = None
        wait_until(lambda: not pub.matching, 5.0, "no match after the subscriber left")
        pub.put(msg)
        assert pub.skipped == skipped + 1
    finally:
        if b is not None:
            b.close()
        a.close()


def test_realtime_puts_every_thread_under_fifo_and_locks_memory() -> None:
    """In a child process (the test process must not be locked): after set_realtime every thread, one started
    before included, runs SCHED_FIFO at the priority and the memory is locked (VmLck > 0). Root only; without
    the privilege the call reports why instead of raising."""
    code = (
        "import os, threading, time\n"
        "from services.runtime.service import set_realtime\n"
        "t = threading.Thread(target=time.sleep, args=(2,), daemon=True); t.start()\n"
        "problem = set_realtime(7)\n"
        "pols = {int(x): (os.sched_getscheduler(int(x)), os.sched_getparam(int(x)).sched_priority)\n"
        "        for x in os.listdir('/proc/self/task')}\n"
        "lck = [l for l in open('/proc/self/status') if l.startswith('VmLck')][0].split()[1]\n"
        "print(repr(problem), len(pols), all(p == (os.SCHED_FIFO, 7) for p in pols.values()), int(lck) > 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0, out.stderr
    problem, threads, all_fifo, locked = out.stdout.split()
    if os.geteuid() != 0:
        assert problem != "''"  # says why (no permission), does not raise
        return
    assert problem == "''" and int(threads) >= 2 and all_fifo == "True" and locked == "True", out.stdout
