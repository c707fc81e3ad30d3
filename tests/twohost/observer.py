"""An observer on one host of the two-host test: a Zenoh session with its own certificate (identity
`observer`, not in the access-control rules: it may only subscribe) that writes every sample and liveliness
change it receives as a compact JSON line: receive time, key, the message's own stamp, and for robot and
satellite states the fields the test reads (mode, hold reason, joints; run state, scenario time). SIGTERM stops.

    python -m tests.twohost.observer --zenoh-config F --tls-certificate C --tls-key K --listen EP --out FILE
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time

import msgspec
import zenoh

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import RobotState, SatelliteState
from services.runtime.zenoh_bus import add_zenoh_args, make_config, options_from_args


def main() -> int:
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    p.add_argument("--out", required=True)
    p.add_argument("--key", action="append", default=None, help="key expression to observe (default emu/**)")
    p.add_argument("--downsample-hz", type=float, default=0.0,
                   help="Zenoh's own ingress downsampling of every observed key (0 = none): a light observer")
    args = p.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    lock = threading.Lock()
    lines: list[str] = []

    keys = Keys()

    def on_sample(s: zenoh.Sample) -> None:
        t, key = time.time_ns(), str(s.key_expr)
        typ = keys.message_type(key)
        if typ is None:
            return
        try:
            m = codec.decode(s.payload.to_bytes(), typ)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return
        rec: dict[str, object] = {"t": t, "k": key, "ts": m.timestamp.to_ns()}  # type: ignore[attr-defined]
        if isinstance(m, RobotState):
            rec.update(mode=m.mode, hold=m.hold_reason, q=m.q)
        elif isinstance(m, SatelliteState):
            p = m.pose.position
            rec.update(run=m.run_state, st=m.scenario_time_s, p=[p.x, p.y, p.z])
        with lock:
            lines.append(json.dumps(rec))

    def on_alive(s: zenoh.Sample) -> None:
        rec = {"t": time.time_ns(), "alive": str(s.key_expr), "up": s.kind == zenoh.SampleKind.PUT}
        with lock:
            lines.append(json.dumps(rec))

    opts = options_from_args(args)
    if args.downsample_hz > 0:
        rules = [{"key_expr": k, "freq": args.downsample_hz} for k in args.key or ["emu/**"]]
        opts = dataclasses.replace(opts, extra={"downsampling": json.dumps(
            [{"id": "observer", "flows": ["ingress"], "messages": ["put"], "rules": rules}])})
    with zenoh.open(make_config(opts)) as session, open(args.out, "a") as out:
        for key in args.key or ["emu/**"]:
            session.declare_subscriber(key, on_sample)
        session.liveliness().declare_subscriber("emu/alive/**", on_alive, history=True)
        print("observer ready", flush=True)
        while not stop.wait(0.05):
            with lock:
                batch, lines[:] = list(lines), []
            if batch:
                out.write("\n".join(batch) + "\n")
                out.flush()
        with lock:
            if lines:
                out.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
