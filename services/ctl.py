"""`orbitemu ctl`: operate a running scenario from a terminal (what the dashboard buttons do).

    orbitemu ctl --connect tcp/127.0.0.1:7447 start|pause|resume|reset|stop|status
    orbitemu ctl --connect ... load collision
    orbitemu ctl --connect ... estop [--reason TEXT] | release
    orbitemu ctl --connect ... gains robot_1 [--set p_trans=20 --set iterations=5]
    orbitemu ctl --connect ... push ft_1 --direction 0 1 0 --magnitude 0.2 --duration 0.5
    orbitemu ctl --connect ... tare ft_1 | clear-fault ft_1
    orbitemu ctl --connect ... approach robot_1 [--abort | --status] [--speed-fraction 0.1]
    orbitemu ctl --connect ... alive
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import msgspec
import zenoh

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import (
    ApproachReply,
    ApproachRequest,
    EStop,
    GainsReply,
    GainsRequest,
    OdsControlReply,
    OdsControlRequest,
    SensorCommandReply,
    SensorCommandRequest,
    Time,
)
from services.runtime.zenoh_bus import QueryError, ZenohOptions, add_zenoh_args, make_config, options_from_args, query

GAIN_FIELDS = ("p_trans", "p_rot", "d_trans", "d_rot", "error_scale", "iterations")


def _print(reply: msgspec.Struct) -> None:
    print(json.dumps(msgspec.to_builtins(reply), indent=2))


def _gains_request(sets: list[str]) -> GainsRequest:
    if not sets:
        return GainsRequest(op="get")
    changes: dict[str, float | int] = {}
    for item in sets:
        name, _, value = item.partition("=")
        if name not in GAIN_FIELDS or not value:
            raise ValueError(f"--set {item!r}: use NAME=VALUE with NAME one of {', '.join(GAIN_FIELDS)}")
        changes[name] = int(value) if name == "iterations" else float(value)
    return GainsRequest(op="set", **changes)  # type: ignore[arg-type]


def _load_everywhere(session: Any, keys: Keys, scenario: str, timeout_s: float) -> int:
    """`ctl load SCENARIO`: into every live service (ODS, controllers, sensors) or none (`services.reload`)."""
    from services.reload import load_everywhere

    class Queries:
        def query(self, key: str, req: Any, reply_type: Any, t: float) -> Any:
            return query(session, key, req, reply_type, t)

    peers = []
    for r in session.liveliness().get(keys.alive_all, timeout=timeout_s):
        if r.ok is not None:
            parsed = keys.parse_alive(str(r.ok.key_expr))
            if parsed:
                peers.append(parsed)
    res = load_everywhere(Queries(), keys, peers, scenario, timeout_s)
    print(("OK" if res.ok else "FAILED") + f" · {res.message}")
    for rep in res.replies:
        print(f"  {rep.service}/{rep.id}: {rep.scenario}@{rep.scenario_hash}" + (f" ({rep.message})" if rep.message
                                                                               else ""))
    return 0 if res.ok else 1


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(prog="orbitemu ctl", description="Operate a running scenario.",
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("command", choices=["start", "pause", "resume", "reset", "stop", "status", "load", "estop",
                                       "release", "gains", "push", "tare", "clear-fault", "alive", "approach"])
    p.add_argument("target", nargs="?", default="", help="scenario (load), robot (gains) or sensor (push, tare)")
    p.add_argument("--key-prefix", default="emu")
    p.add_argument("--timeout", type=float, default=2.0, help="reply timeout [s]")
    p.add_argument("--reason", default="", help="reason (pause, estop)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="gain to set (repeatable)")
    p.add_argument("--direction", type=float, nargs=3, default=[1.0, 0.0, 0.0], help="push direction in R")
    p.add_argument("--magnitude", type=float, default=0.1, help="push force [N]")
    p.add_argument("--duration", type=float, default=0.5, help="push duration [s]")
    p.add_argument("--abort", action="store_true", help="approach: abort a running approach")
    p.add_argument("--status", action="store_true", help="approach: report only")
    p.add_argument("--speed-fraction", type=float, default=None,
                   help="approach: fraction of the joint speed limits (default: the scenario's, 0.1)")
    add_zenoh_args(p)
    args = p.parse_args(argv)
    keys = Keys(args.key_prefix)
    opts = options_from_args(args, ZenohOptions(listen=("tcp/127.0.0.1:0",)))
    try:
        with zenoh.open(make_config(opts)) as session:
            time.sleep(0.3)  # let the links come up and the remote declarations arrive (docs/stack_facts.md)
            cmd = args.command
            if cmd == "load" and args.target:
                return _load_everywhere(session, keys, args.target, args.timeout)
            if cmd in ("start", "pause", "resume", "reset", "stop", "status", "load"):
                req = OdsControlRequest(command=cmd, scenario=args.target, reason=args.reason)
                reply = query(session, keys.ods_control, req, OdsControlReply, args.timeout)[0]
                _print(reply)
                return 0 if reply.ok else 1
            if cmd in ("estop", "release"):
                msg = EStop(timestamp=Time.from_ns(time.time_ns()), engaged=(cmd == "estop"), source="ctl",
                            reason=args.reason)
                pub = session.declare_publisher(keys.estop, congestion_control=zenoh.CongestionControl.BLOCK)
                for _ in range(3):  # latched by the receivers; repeated against the declaration race
                    pub.put(codec.encode(msg))
                    time.sleep(0.05)
                print(f"{cmd} sent")
                return 0
            if cmd == "gains":
                if not args.target:
                    raise ValueError("gains needs a robot id")
                greply = query(session, keys.robot_gains(args.target), _gains_request(args.set), GainsReply,
                               args.timeout)[0]
                _print(greply)
                return 0 if greply.ok else 1
            if cmd in ("push", "tare", "clear-fault"):
                if not args.target:
                    raise ValueError(f"{cmd} needs a sensor id")
                sreq = SensorCommandRequest(command=cmd.replace("-", "_"), direction=list(args.direction),
                                            magnitude_n=args.magnitude, duration_s=args.duration)
                sreply = query(session, keys.ft_command(args.target), sreq, SensorCommandReply, args.timeout)[0]
                _print(sreply)
                return 0 if sreply.ok else 1
            if cmd == "approach":
                if not args.target:
                    raise ValueError("approach needs a robot id")
                op = "abort" if args.abort else "status" if args.status else "start"
                areq = ApproachRequest(op=op, speed_fraction=args.speed_fraction)
                areply = query(session, keys.robot_approach(args.target), areq, ApproachReply, args.timeout)[0]
                _print(areply)
                return 0 if areply.ok else 1
            # alive
            for r in session.liveliness().get(keys.alive_all, timeout=args.timeout):
                if r.ok is not None:
                    print(str(r.ok.key_expr))
            return 0
    except (QueryError, ValueError) as err:
        print(f"orbitemu ctl: {err}", file=sys.stderr)
        return 1
