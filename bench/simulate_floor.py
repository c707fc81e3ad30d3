"""The floor under `orbitemu simulate`'s speed: what one 2 ms period costs if every line of interpreted glue
vanished and only the irreducible work were left.

Measured in a real `simulate` run (the collision scenario by default, recording on), per 2 ms period:
- the compiled kernels the nodes call (VFDM iterations and the limiter's braking solve, the joint limiter,
  the sim servo and its set-point checks, the ODS attitude RK4 and its renormalisation), each timed inside the
  run by wrapping the module-level kernel function (the wrapper's own cost measured and subtracted);
- building the period's messages: re-decoding each recorded message's JSON into its typed struct, which is
  msgspec's C constructor path — a lower bound of what building them in Python costs;
- encoding them (`services.interfaces.codec.encode`, msgspec's JSON encoder);
- for comparison, not in the floor: the hand-over to the writer process as it costs today
  (`WriterProcess.write_msg` with the flushes it makes, the encoding excluded).

The floor (kernels + building + encoding) is a lower bound of the main process's CPU per period with this
design (JSON messages for every recorded topic at the live rates, the same nodes live and simulated): 2 ms
divided by it is the highest speed any amount of compiling the glue could reach, and what is left of the
≥ 20× budget (100 µs per period) is what all the interpreted code — five node ticks, the bus, the hand-over —
would have to fit in.

Usage: python bench/simulate_floor.py [--scenario collision] [--duration 4]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import services.controller.backends.sim as sim_backend  # noqa: E402
import services.core.attitude as attitude  # noqa: E402
import services.core.ik as ik  # noqa: E402
import services.core.vfdm_kernel as vfdm_kernel  # noqa: E402
import services.recorder.writer_process as writer_process  # noqa: E402
from services.interfaces import codec  # noqa: E402
from services.sim import WARMUP_S, simulate  # noqa: E402

PERIOD_S = 0.002
KERNELS: dict[str, tuple[object, tuple[str, ...]]] = {
    "VFDM iterations + braking solve": (vfdm_kernel, ("paper_iterate", "joint_acceleration")),
    "joint limiter": (ik, ("_limit_kernel",)),
    "sim servo + set-point checks": (sim_backend, ("_servo_steps", "_check_setpoints")),
    "ODS attitude RK4": (attitude, ("_rk4", "_renormalise")),
}


def _wrap(fn: Callable[..., Any], acc: list[int]) -> Callable[..., Any]:
    def timed(*args: Any) -> Any:
        t0 = time.perf_counter_ns()
        r = fn(*args)
        acc[0] += time.perf_counter_ns() - t0
        acc[1] += 1
        return r

    return timed


def _wrapper_cost_ns() -> float:
    """ns a `_wrap` adds to a call beyond the call itself (timed on a no-op)."""
    acc = [0, 0]
    noop = _wrap(lambda *a: None, acc)
    n = 200_000
    for _ in range(n):
        noop(1, 2, 3)
    return acc[0] / n  # the timed region holds a Python call and one clock read besides the kernel's own work


def main(argv: list[str] | None = None) -> int:
    """Run the instrumented simulation and print the floor."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="collision")
    p.add_argument("--duration", type=float, default=4.0)
    args = p.parse_args(argv)

    # Compile (or load) every kernel before wrapping: a kernel compiled later would resolve the wrappers.
    vfdm_kernel.warm_cache()
    attitude.warm_cache()
    sim_backend.warm_cache()
    timers: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for label, (mod, names) in KERNELS.items():
        for name in names:
            setattr(mod, name, _wrap(getattr(mod, name), timers[label]))
    messages: list[msgspec.Struct] = []
    handoff = [0, 0]
    encode_in_handoff = [0, 0]
    real_encode = codec.encode

    def counting_encode(msg: msgspec.Struct) -> bytes:
        messages.append(msg)
        t0 = time.perf_counter_ns()
        b = real_encode(msg)
        encode_in_handoff[0] += time.perf_counter_ns() - t0
        return b

    writer_process.codec.encode = counting_encode  # type: ignore[attr-defined]  # the writer's own reference
    orig_write = writer_process.WriterProcess.write_msg  # its flushes happen inside it (the last one in close)
    writer_process.WriterProcess.write_msg = _wrap(orig_write, handoff)  # type: ignore[method-assign]
    try:
        with tempfile.TemporaryDirectory() as d:
            summary = simulate(args.scenario, args.duration, f"{d}/run.mcap", overwrite=True)
    finally:
        writer_process.codec.encode = real_encode  # type: ignore[attr-defined]
        writer_process.WriterProcess.write_msg = orig_write  # type: ignore[method-assign]
    periods = (args.duration + WARMUP_S) / PERIOD_S
    wrap_ns = _wrapper_cost_ns()

    # Build and encode, re-timed outside the run on the same messages (quiet, warm caches: a lower bound).
    encoded = [(type(m), real_encode(m)) for m in messages]
    decoders: dict[type, msgspec.json.Decoder[Any]] = {t: msgspec.json.Decoder(t) for t, _ in encoded}
    best_build = best_encode = float("inf")
    for _ in range(3):
        t0 = time.perf_counter_ns()
        for t, b in encoded:
            decoders[t].decode(b)
        best_build = min(best_build, time.perf_counter_ns() - t0)
        t0 = time.perf_counter_ns()
        for m in messages:
            real_encode(m)
        best_encode = min(best_encode, time.perf_counter_ns() - t0)

    rows: list[tuple[str, float, str]] = []
    for label, (total, calls) in timers.items():
        rows.append((label, (total - calls * wrap_ns) / periods / 1e3, f"{calls / periods:.1f} calls"))
    rows.append(("building the messages (C decode, lower bound)", best_build / periods / 1e3,
                 f"{len(messages) / periods:.1f} messages"))
    rows.append(("encoding them (msgspec JSON)", best_encode / periods / 1e3,
                 f"{sum(len(b) for _, b in encoded) / periods:.0f} bytes"))
    hand = (handoff[0] - handoff[1] * wrap_ns - encode_in_handoff[0]) / periods / 1e3
    floor_us = sum(r[1] for r in rows)
    print(f"{args.scenario}: per 2 ms period, {periods:.0f} periods ({args.duration + WARMUP_S:.1f} s simulated)")
    for label, us, extra in rows:
        print(f"  {label:55s} {us:7.1f} µs  {extra}")
    print(f"  {'floor (sum)':55s} {floor_us:7.1f} µs  -> at most {PERIOD_S * 1e6 / floor_us:.1f}x real time")
    left = PERIOD_S * 1e6 / 20 - floor_us
    print(f"  left of the 20x budget (100 µs) for all interpreted code: {left:.1f} µs; "
          f"today's hand-over to the writer alone: {hand:.1f} µs")
    print(f"  this run: {summary['speed_x']}x real time = {PERIOD_S * 1e6 / float(summary['speed_x']):.0f} µs "  # type: ignore[arg-type]
          f"per period (wrapper cost {wrap_ns:.0f} ns per timed call, subtracted)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
