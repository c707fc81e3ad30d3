"""The intruders of the two-host test. Every attempt prints one `intruder:` line saying what it tried and how
it was refused (queries: no reply; puts: sent — the receivers' Zenoh logs name the refusal).

    python -m tests.twohost.intruder nocert --address HOST --port PORT --ca CA.crt
    python -m tests.twohost.intruder act --zenoh-config F --tls-certificate C --tls-key K --listen EP \
        [--peers N] ACTION...

ACTION: estop-release, gains, start, sat-state, target.
"""

from __future__ import annotations

import argparse
import socket
import ssl
import sys
import time

import msgspec
import zenoh

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import (
    EStop,
    GainsRequest,
    OdsControlRequest,
    Pose,
    RobotTarget,
    SatelliteState,
    Time,
    Twist,
    Vector3,
)
from services.runtime.zenoh_bus import ZenohOptions, make_config

K = Keys()


def say(text: str) -> None:
    print(f"intruder: {text}", flush=True)


def nocert(address: str, port: int, ca: str) -> int:
    """A session without a certificate: plain TCP Zenoh, then a TLS client with no client certificate."""
    conf = make_config(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/{address}:{port}",)))
    with zenoh.open(conf) as s:
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not list(s.info.peers_zid()):
            time.sleep(0.1)
        n = len(list(s.info.peers_zid()))
        say(f"no certificate, plain tcp/{address}:{port}: {'REFUSED, 0 peers' if n == 0 else f'CONNECTED to {n}'}")
    ctx = ssl.create_default_context(cafile=ca)
    ctx.check_hostname = False
    try:
        with socket.create_connection((address, port), timeout=3) as raw, ctx.wrap_socket(raw) as t:
            t.sendall(b"\x00" * 16)
            t.recv(16)
        say(f"no client certificate, TLS to {address}:{port}: CONNECTED")
    except (ssl.SSLError, OSError) as err:
        say(f"no client certificate, TLS to {address}:{port}: REFUSED ({err})")
    return 0


def _wait_matching(pub: zenoh.Publisher, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pub.matching_status.matching:
            return True
        time.sleep(0.05)
    return False


def _put(s: zenoh.Session, key: str, make: object, n: int = 50, period_s: float = 0.02) -> None:
    pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    matching = _wait_matching(pub)
    for _ in range(n):
        pub.put(codec.encode(make()))  # type: ignore[operator]
        time.sleep(period_s)
    say(f"put {key} x{n} sent (subscribers matching: {matching}); the receivers' access control decides")
    pub.undeclare()


def _query(s: zenoh.Session, key: str, req: msgspec.Struct) -> None:
    replies = list(s.get(key, payload=codec.encode(req), timeout=1.5))
    oks = [r for r in replies if r.ok is not None]
    if oks:
        say(f"query {key} {msgspec.json.encode(req).decode()}: ANSWERED {oks[0].ok.payload.to_bytes()[:200]!r}")
    else:
        say(f"query {key} {msgspec.json.encode(req).decode()}: REFUSED (no reply, {len(replies)} error replies)")


def _displaced(base: SatelliteState) -> SatelliteState:
    """The ODS's last state, 0.3 m away along R x, running, stamped now: what a robot would chase."""
    p = base.pose.position
    return msgspec.structs.replace(base, timestamp=Time.from_ns(time.time_ns()), run_state="running",
                                   pose=Pose(position=Vector3(x=p.x + 0.3, y=p.y, z=p.z),
                                             orientation=base.pose.orientation))


def act(opts: ZenohOptions, actions: list[str], peers: int = 6) -> int:
    """A valid lab certificate of a non-operator identity tries what only operators (or the ODS) may do, once it
    sees the ODS's states and `peers` peers (or after 10 s)."""
    latest: dict[str, bytes] = {}
    with zenoh.open(make_config(opts)) as s:
        s.declare_subscriber(K.sat_state("sat1"), lambda x: latest.__setitem__("sat1", x.payload.to_bytes()))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and ("sat1" not in latest or len(list(s.info.peers_zid())) < peers):
            time.sleep(0.05)
        say(f"connected to {len(list(s.info.peers_zid()))} peers")
        now = lambda: Time.from_ns(time.time_ns())  # noqa: E731
        for a in actions:
            if a == "estop-release":
                _put(s, K.estop, lambda: EStop(timestamp=now(), engaged=False, source="intruder"), n=10, period_s=0.05)
            elif a == "gains":
                _query(s, K.robot_gains("robot_1"), GainsRequest(op="set", p_trans=0.5))
            elif a == "start":
                _query(s, K.ods_control, OdsControlRequest(command="start"))
                _query(s, K.ods_control, OdsControlRequest(command="resume"))
            elif a == "sat-state":
                _put(s, K.sat_state("sat1"), lambda: _displaced(codec.decode(latest["sat1"], SatelliteState)))
            elif a == "target":
                def tgt() -> RobotTarget:
                    z = Vector3(x=0.0, y=0.0, z=0.0)
                    return RobotTarget(timestamp=now(), robot_id="robot_1", frame_id="intruder",
                                       pose=codec.decode(latest["sat1"], SatelliteState).pose,
                                       twist=Twist(linear=z, angular=z))

                _put(s, K.robot_target("robot_1"), tgt)
            else:
                raise ValueError(a)
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="what", required=True)
    n = sub.add_parser("nocert")
    n.add_argument("--address", required=True)
    n.add_argument("--port", type=int, required=True)
    n.add_argument("--ca", required=True)
    a = sub.add_parser("act")
    a.add_argument("--zenoh-config", required=True)
    a.add_argument("--tls-certificate", required=True)
    a.add_argument("--tls-key", required=True)
    a.add_argument("--listen", required=True)
    a.add_argument("--peers", type=int, default=6, help="wait (up to 10 s) until connected to this many peers")
    a.add_argument("actions", nargs="+")
    args = p.parse_args()
    if args.what == "nocert":
        return nocert(args.address, args.port, args.ca)
    # an intruder keeps no access control of its own
    opts = ZenohOptions(listen=(args.listen,), config_file=args.zenoh_config, tls_certificate=args.tls_certificate,
                        tls_private_key=args.tls_key, extra={"access_control/enabled": "false"})
    return act(opts, args.actions, args.peers)


if __name__ == "__main__":
    sys.exit(main())
