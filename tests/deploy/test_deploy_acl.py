"""The shipped access control, enforced by Zenoh itself over mutual TLS (issue 15), in seconds on loopback:
real sessions with the installed machine files and real lab certificates. A receiver (controller robot_1's
identity) hears the ODS's satellite state and the operator's e-stop, and nothing of the same keys from a valid
certificate of another identity (sensor ft_1's); only the operator's scenario query is answered; a session
without a certificate does not connect at all. Every queryable the services declare answers the identities
that use it — the operator's approach and scenario-load queries, the nodes' e-stop latch recall — and nobody
else. The full two-computer version is tests/deploy/test_two_host.py."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from services.deploy import certs
from services.deploy.acl import allows
from services.deploy.install import MACHINES, Report, install
from services.interfaces import codec
from services.interfaces.messages import OdsControlReply, OdsControlRequest
from services.runtime.zenoh_bus import ZenohOptions, make_config
from tests.support import ROOT, free_port, wait_until

pytestmark = pytest.mark.live
SIM, CTL = "127.0.0.2", "127.0.0.3"


Session = Callable[[str, str, str], zenoh.Session]


@pytest.fixture
def lab(tmp_path: Path) -> tuple[Session, str, Path]:
    """Both machines installed with the lab's certificates; a session factory (identity, machine, listen) whose
    sessions all connect to one hub endpoint (returned too: the first session listens on it), and /etc/orbitemu."""
    cdir = tmp_path / "certs"
    certs.make_lab_certs(cdir, certs.lab_identities(["robot_1", "robot_2"], ["ft_1", "ft_2"], SIM, CTL))
    prefix = tmp_path / "root"
    for machine in MACHINES:
        install(machine, prefix, SIM, CTL, cdir, str(ROOT / ".venv/bin/python"), ROOT, "default", Report(),
                warm=False)
    etc = prefix / "etc/orbitemu"
    hub = f"tls/{CTL}:{free_port()}"

    def session(identity: str, machine: str, listen: str) -> zenoh.Session:
        f = etc / "zenoh" / ("control-pc.json5" if machine == "control" else "simulator-pc.json5")
        return zenoh.open(make_config(ZenohOptions(
            config_file=str(f), listen=(listen,), connect=(hub,) if listen != hub else (f"tls/{SIM}:{free_port()}",),
            tls_certificate=str(etc / f"tls/{identity}.crt"), tls_private_key=str(etc / f"tls/{identity}.key"))))

    return session, hub, etc


def test_zenoh_enforces_the_lab_rules(lab: tuple[Session, str, Path]) -> None:
    session, hub, _etc = lab
    port = int(hub.rsplit(":", 1)[1])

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


def test_every_queryable_answers_who_uses_it_and_nobody_else(lab: tuple[Session, str, Path]) -> None:
    """The services' own queries under the shipped rules (they were refused: the operator's approach of a real arm,
    the scenario load on every node, a restarted node's e-stop recall; the ODS's thrusts were dropped). Each
    answer names who gave it; sensor ft_1's valid certificate declares the same queryables and asks the same."""
    session, hub, etc = lab
    sessions: list[zenoh.Session] = []
    try:
        ctl1 = session("controller-robot_1", "control", hub)
        sessions.append(ctl1)
        ods = session("ods", "simulator", f"tls/{SIM}:0")
        ctl2 = session("controller-robot_2", "control", f"tls/{CTL}:0")
        sensor = session("ftsensor-ft_1", "control", f"tls/{CTL}:0")
        dash = session("dashboard", "simulator", f"tls/{SIM}:0")
        sessions += [ods, ctl2, sensor, dash]
        heard: list[tuple[str, bytes]] = []
        dash.declare_subscriber("emu/sat/**", lambda s: heard.append((str(s.key_expr), s.payload.to_bytes())))

        def answers(name: str) -> Callable[[zenoh.Query], None]:
            return lambda q: q.reply(q.key_expr, name.encode())

        served = {ctl1: ("controller-robot_1", ["emu/robot/robot_1/approach", "emu/plan/controller/robot_1",
                                                 "emu/estop/latched"]),
                  ods: ("ods", ["emu/plan/ods/ods", "emu/estop/latched"]),
                  sensor: ("ftsensor-ft_1", ["emu/plan/ftsensor/ft_1", "emu/robot/robot_1/approach",
                                             "emu/plan/controller/robot_1", "emu/estop/latched"])}
        for s, (name, keys) in served.items():
            for k in keys:
                s.declare_queryable(k, answers(name))
        wait_until(lambda: all(len(list(s.info.peers_zid())) >= 4 for s in sessions), 20, "the full mesh")

        def ask(s: zenoh.Session, key: str) -> list[bytes]:
            """Who answers: every matching queryable of another session (as the e-stop recall asks)."""
            return sorted(r.ok.payload.to_bytes() for r in s.get(
                key, timeout=1.5, target=zenoh.QueryTarget.ALL, allowed_destination=zenoh.Locality.REMOTE,
                consolidation=zenoh.ConsolidationMode.NONE)
                if r.ok is not None)

        def answered(s: zenoh.Session, key: str, want: list[bytes], what: str) -> None:
            """Wait until exactly `want` answer (declarations reach every peer in flight)."""
            wait_until(lambda: ask(s, key) == want, 10, f"{what}: {want}, got {ask(s, key)}")

        def refused(s: zenoh.Session, key: str) -> None:
            """`s` sees a permitted queryable on `key` (its declaration arrived), and its query gets no answer."""
            q = s.declare_querier(key, target=zenoh.QueryTarget.ALL, allowed_destination=zenoh.Locality.REMOTE)
            try:
                wait_until(lambda: q.matching_status.matching, 10, f"a queryable on {key} seen by the asker")
            finally:
                q.undeclare()
            assert ask(s, key) == [], key

        # the permitted answers, from exactly their owners: the sensor's queryables on the same keys never answer
        answered(dash, "emu/robot/robot_1/approach", [b"controller-robot_1"], "the operator's approach query")
        answered(dash, "emu/plan/controller/robot_1", [b"controller-robot_1"], "the operator's scenario query")
        answered(dash, "emu/plan/ods/ods", [b"ods"], "the operator's scenario query")
        answered(dash, "emu/plan/ftsensor/ft_1", [b"ftsensor-ft_1"], "the operator's scenario query")
        # a node (re)starting asks every peer for the latch: the ODS's and the controller's answers, not the sensor's
        answered(ctl2, "emu/estop/latched", [b"controller-robot_1", b"ods"], "controller robot_2's latch recall")
        answered(ods, "emu/estop/latched", [b"controller-robot_1"], "the ODS's latch recall")
        # a non-operator's queries reach no one, a non-follower's latch question neither
        refused(sensor, "emu/estop/latched")
        refused(sensor, "emu/robot/robot_1/approach")
        refused(ctl2, "emu/plan/controller/robot_1")
        refused(ctl2, "emu/robot/robot_1/approach")
        # the ODS's states and thrusts of satellites a scenario names as it likes (rendezvous: chaser, target)
        # reach the dashboard, a sensor's puts on the same keys do not
        keys = ("emu/sat/chaser/thrust", "emu/sat/chaser/state", "emu/sat/target/state")
        pubs = {(n, k): s.declare_publisher(k) for n, s in (("ods", ods), ("ftsensor-ft_1", sensor)) for k in keys}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 10, "the dashboard's subscription")
        for _ in range(20):
            for (n, _k), p in pubs.items():
                p.put(n.encode())
            time.sleep(0.02)
        wait_until(lambda: all((k, b"ods") in heard for k in keys), 10, "the ODS's satellite states and thrust")
        time.sleep(0.2)
        assert not [k for k, who in heard if who != b"ods"], heard
        # `deploy check` reads the installed rules with `acl.allows`: it agrees with what Zenoh did here
        rules = json.loads(zenoh.Config.from_file(str(etc / "zenoh/simulator-pc.json5")).get_json("access_control"))
        seen = [("dashboard", "query", "emu/robot/robot_1/approach", True),
                ("dashboard", "query", "emu/plan/ods/ods", True),
                ("controller-robot_2", "query", "emu/estop/latched", True), ("ods", "query", "emu/estop/latched", True),
                ("ftsensor-ft_1", "query", "emu/estop/latched", False),
                ("ftsensor-ft_1", "query", "emu/robot/robot_1/approach", False),
                ("controller-robot_2", "query", "emu/plan/controller/robot_1", False),
                ("controller-robot_1", "declare_queryable", "emu/robot/robot_1/approach", True),
                ("ftsensor-ft_1", "declare_queryable", "emu/robot/robot_1/approach", False),
                ("ftsensor-ft_1", "declare_queryable", "emu/estop/latched", False),
                *((who, "put", k, who == "ods") for k in keys for who in ("ods", "ftsensor-ft_1"))]
        assert [x for x in seen if allows(rules, x[0], x[1], x[2]) != x[3]] == []
    finally:
        for s in sessions:
            s.close()
