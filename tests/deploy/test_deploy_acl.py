"""The shipped access control, enforced by Zenoh itself over mutual TLS (issue 15), in seconds on loopback:
real sessions with the installed machine files and real lab certificates. A receiver (controller robot_1's
identity) hears the ODS's satellite state and the operator's e-stop, and nothing of the same keys from a valid
certificate of another identity (sensor ft_1's); only the operator's scenario query is answered; a session
without a certificate does not connect at all. The full two-computer version is tests/deploy/test_two_host.py."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from services.deploy import certs
from services.deploy.install import MACHINES, Report, install
from services.interfaces import codec
from services.interfaces.messages import OdsControlReply, OdsControlRequest
from services.runtime.zenoh_bus import ZenohOptions, make_config
from tests.support import ROOT, free_port, wait_until

pytestmark = pytest.mark.live
SIM, CTL = "127.0.0.2", "127.0.0.3"


def test_zenoh_enforces_the_lab_rules(tmp_path: Path) -> None:
    cdir = tmp_path / "certs"
    certs.make_lab_certs(cdir, certs.lab_identities(["robot_1", "robot_2"], ["ft_1", "ft_2"], SIM, CTL))
    prefix = tmp_path / "root"
    for machine in MACHINES:
        install(machine, prefix, SIM, CTL, cdir, str(ROOT / ".venv/bin/python"), ROOT, "default", Report(),
                warm=False)
    etc = prefix / "etc/orbitemu"
    port = free_port()
    hub = f"tls/{CTL}:{port}"

    def session(identity: str, machine: str, listen: str) -> zenoh.Session:
        f = etc / "zenoh" / ("control-pc.json5" if machine == "control" else "simulator-pc.json5")
        return zenoh.open(make_config(ZenohOptions(
            config_file=str(f), listen=(listen,), connect=(hub,) if listen != hub else (f"tls/{SIM}:{free_port()}",),
            tls_certificate=str(etc / f"tls/{identity}.crt"), tls_private_key=str(etc / f"tls/{identity}.key"))))

    got: list[tuple[str, bytes]] = []
    sessions: list[zenoh.Session] = []
    try:
        receiver = session("controller-robot_1", "control", hub)
        sessions.append(receiver)
        receiver.declare_subscriber("emu/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
        ods = session("ods", "simulator", f"tls/{SIM}:0")
        intruder = session("ftsensor-ft_1", "control", f"tls/{CTL}:0")
        operator = session("operator", "simulator", f"tls/{SIM}:0")
        sessions += [ods, intruder, operator]

        def answer(q: zenoh.Query) -> None:
            q.reply(q.key_expr, codec.encode(OdsControlReply(ok=True, state="running", message="started")))

        ods.declare_queryable("emu/ods/control", answer)
        wait_until(lambda: len(list(intruder.info.peers_zid())) >= 3 and len(list(operator.info.peers_zid())) >= 3,
                   20, "the full mesh over mutual TLS")
        who = (("ods", ods), ("intruder", intruder), ("operator", operator))
        pubs = {(n, k): s.declare_publisher(k) for n, s in who for k in ("emu/sat/sat1/state", "emu/estop")}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 10, "the receiver's subscription")
        for _ in range(20):  # repeated: a few ms after matching, declarations may still be in flight
            for (n, _k), p in pubs.items():
                p.put(f"{n}".encode())
            time.sleep(0.02)
        wait_until(lambda: (("emu/estop", b"operator") in got and ("emu/sat/sat1/state", b"ods") in got), 10,
                   "the permitted puts")
        time.sleep(0.2)
        heard = {(k, p) for k, p in got}
        assert ("emu/sat/sat1/state", b"intruder") not in heard and ("emu/estop", b"intruder") not in heard, heard
        assert ("emu/sat/sat1/state", b"operator") not in heard and ("emu/estop", b"ods") not in heard, heard

        def ask(s: zenoh.Session) -> list[zenoh.Reply]:
            return [r for r in s.get("emu/ods/control", payload=codec.encode(OdsControlRequest(command="start")),
                                     timeout=2.0) if r.ok is not None]

        assert len(wait_until(lambda: ask(operator), 10, "the operator's query answered")) == 1  # type: ignore[arg-type]
        assert ask(intruder) == []
        # no certificate: a plain TCP session to the TLS listener never becomes a peer
        with zenoh.open(make_config(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/{CTL}:{port}",)))) as x:
            time.sleep(1.0)  # no event marks a refusal on the refused side: give it a second to (not) connect
            assert list(x.info.peers_zid()) == []
    finally:
        for s in sessions:
            s.close()
