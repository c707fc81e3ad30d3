"""Fault injection: a fuzz corpus generated from the message schemas, thrown at a live `up collision --headless`
(real processes, Zenoh on loopback), on every key of the registry and every queryable (issue #14, item 6).

Asserted: no crash (every liveliness token stays, `up` exits cleanly), no robot motion (joints move < 1e-6 rad
while the scenario is loaded but not started; the sim robots publish their measured joints), and every refused
payload counted in the status messages: each queryable's owner counts every malformed request once, every
service that decodes a key counts every malformed payload on it, and the controllers count the far-future /
far-past stamps of genuine satellite states. Bounded: at most `PER_KEY`
payloads per key (≥ 1,000 in total), every wait bounded, about 30–60 s on a busy 2-core machine.
"""

from __future__ import annotations

import time
from collections import Counter

import msgspec
import numpy as np
import pytest
import zenoh

from services.interfaces import codec
from services.interfaces import messages as m
from services.interfaces.keys import Keys
from services.interfaces.scenario import load_scenario
from tests.faults.corpus import Payload, corpus
from tests.support import running_up, wait_until

pytestmark = [pytest.mark.faults, pytest.mark.live]

#: Payloads per key and queryable (stratified over the mutation kinds).
PER_KEY = 60
#: Noise floor of "no motion" [rad]: the issue's acceptance bound (the sim robots hold exactly still).
MOTION_RAD = 1e-6
REPLY: dict[type, type[msgspec.Struct]] = {m.OdsControlRequest: m.OdsControlReply, m.GainsRequest: m.GainsReply,
                                          m.SensorCommandRequest: m.SensorCommandReply, m.PlanRequest: m.PlanReply}
SERVICES = ["ods/ods", "controller/robot_1", "controller/robot_2", "ftsensor/ft_1", "ftsensor/ft_2", "supervisor/up"]


def registry_keys(keys: Keys) -> tuple[list[tuple[str, type[msgspec.Struct]]], list[tuple[str, type]]]:
    """Every published key of the collision scenario (checked against the key registry) and every queryable."""
    sc = load_scenario("collision")
    streams = [keys.sat_state(s.id) for s in sc.satellite] + [keys.sat_wrench(s.id) for s in sc.satellite]
    streams += [keys.robot_state(r.id) for r in sc.robot] + [keys.robot_target(r.id) for r in sc.robot]
    streams += [keys.ft_raw(s.id) for s in sc.sensor] + [keys.estop]
    streams += [keys.status(*s.split("/")) for s in SERVICES]
    typed = []
    for k in streams:
        typ = keys.message_type(k)
        assert typ is not None, k  # the registry knows every key we throw at
        typed.append((k, typ))
    queries = [(keys.ods_control, m.OdsControlRequest)]
    queries += [(keys.robot_gains(r.id), m.GainsRequest) for r in sc.robot]
    queries += [(keys.ft_command(s.id), m.SensorCommandRequest) for s in sc.sensor]
    # the run plan's reload protocol (services.reload) on every service that holds a plan
    queries += [(keys.plan(*s.split("/")), m.PlanRequest) for s in SERVICES if not s.startswith("supervisor/")]
    return typed, queries


def decoders(key: str) -> list[str]:
    """The services of `up collision --headless` that decode `key`: each satellite's state by its controller and
    both sensors (the emulated contact, `pose_source = "ods"`), its wrench by the ODS, each robot's state by its
    own sensor, the e-stop by the controllers. Nobody decodes targets, raw wrenches and statuses headless (the
    dashboard and the recorder would; their counting is tested offline in tests/run/test_input_totality.py)."""
    sc = load_scenario("collision")
    keys = Keys()
    out: list[str] = []
    for s in sc.satellite:
        if key == keys.sat_state(s.id):
            out += [f"controller/{s.robot}", *(f"ftsensor/{x.sensor}" for x in sc.satellite if x.sensor)]
        elif key == keys.sat_wrench(s.id):
            out.append("ods/ods")
        elif key == keys.robot_state(s.robot) and s.sensor:
            out.append(f"ftsensor/{s.sensor}")
    if key == keys.estop:
        out += [f"controller/{r.id}" for r in sc.robot]
    return out


def rejected(tap: object, service: str, key: str) -> int:
    """`rejected:<key>` of a service's newest status (0 if none yet)."""
    st = tap.last(f"emu/status/{service}")  # type: ignore[attr-defined]
    return int(st.details.get(f"rejected:{key}", 0)) if st is not None else 0  # type: ignore[attr-defined]


def joints(tap: object, robot: str, since_ns: int = 0) -> np.ndarray:
    """Measured joints of every robot state received after `since_ns` (rows)."""
    rows = [msg.q for _, msg in tap.of(f"emu/robot/{robot}/state", since_ns)]  # type: ignore[attr-defined]
    return np.array(rows, float)


def timing_mutations(tap: object, keys_: list[str]) -> list[Payload]:
    """Genuine messages captured from the bus, re-sent with far-future and far-past stamps, replayed as they
    were, and delivered newest first (out of order)."""
    out: list[Payload] = []
    for key in keys_:
        got = tap.of(key)  # type: ignore[attr-defined]
        if len(got) < 2:
            continue
        (_, older), (_, newer) = got[-2], got[-1]
        for name, stamp in (("far_future", m.Time(9_999_999_999, 0)), ("far_past", m.Time(1, 0))):
            out.append(Payload(key, codec.encode(msgspec.structs.replace(newer, timestamp=stamp)), name, "$.timestamp"))
        out.append(Payload(key, codec.encode(older), "replayed", "$"))
        out += [Payload(key, codec.encode(newer), "out_of_order", "$"), Payload(key, codec.encode(older),
                                                                                "out_of_order", "$")]
    return out


@pytest.mark.parametrize("mode", [
    # one process per node (the lab's deployment): isolation between the services under hostile input
    "per-node",
    # the demo's configuration: the nodes in one `orbitemu host` process must each refuse and count alike
    "one-process",
])
def test_fuzz_live_up_no_crash_no_motion_every_rejection_counted(mode: str) -> None:
    keys = Keys()
    streams, queries = registry_keys(keys)
    stream_corpus, accepted_s = corpus(streams, PER_KEY)
    query_corpus, accepted_q = corpus([(k, t) for k, t in queries], PER_KEY)
    # an empty query payload is the default request ("get", "status": the bus reads it as {}): not hostile
    query_corpus = [p for p in query_corpus if p.data.strip()]
    assert len(stream_corpus) + len(query_corpus) >= 1000
    assert {p.key for p in stream_corpus} == {k for k, _ in streams}
    assert {p.key for p in query_corpus} == {k for k, _ in queries}
    t_start = time.monotonic()
    with running_up("collision", *(["--one-process"] if mode == "one-process" else [])) as (up, tap, _ep):
        tap.wait_alive(SERVICES, 60)
        # peers do not forward for each other: our samples reach a process only over a direct link to it, so
        # first a probe on every key and queryable, until every decoder has counted it (the links are up)
        pubs = {k: tap.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k, _ in streams}
        probes: Counter[tuple[str, str]] = Counter()

        def probed() -> bool:
            for k, _ in streams:
                pubs[k].put(b"probe")
                for svc in decoders(k):
                    probes[(svc, k)] += 1
            return all(rejected(tap, s, k) >= 1 for s, k in probes) and bool(probes)

        try:
            wait_until(probed, 60, "every decoder reached by a probe", poll_s=0.5)
        except AssertionError:
            unreached = sorted({s for s, k in probes if rejected(tap, s, k) < 1})
            raise AssertionError(f"not reached: {unreached}; Zenoh peers of the test: "
                                 f"{len(list(tap.session.info.peers_zid()))}\n{up.text()[-3000:]}") from None
        query_probes: Counter[str] = Counter()
        for k, _ in queries:
            def answered(k: str = k) -> bool:
                query_probes[k] += 1
                return bool(list(tap.session.get(k, payload=b"probe", timeout=2.0)))

            wait_until(answered, 60, f"a reply from {k}")
        down_before = sum(1 for _, _, alive in tap.alive_events if not alive)
        for r in ("robot_1", "robot_2"):
            wait_until(lambda r=r: len(joints(tap, r)) >= 20, 20, f"{r} publishing its joints")
        t_fuzz = time.time_ns()
        q0 = {r: joints(tap, r)[-1] for r in ("robot_1", "robot_2")}
        # ---- published keys: every payload through a blocking publisher (none lost in our own queue)
        for p in stream_corpus:
            pubs[p.key].put(p.data)
        timing = timing_mutations(tap, [k for k, _ in streams if k != keys.estop])
        for p in timing:
            pubs[p.key].put(p.data)
        # ---- queryables: every request answered (typed "not applied" or an error reply), in batches
        replies: Counter[str] = Counter()
        for i in range(0, len(query_corpus), 16):
            batch = [(p, tap.session.get(p.key, payload=p.data, timeout=10.0)) for p in query_corpus[i:i + 16]]
            for p, handler in batch:
                got = list(handler)
                assert len(got) == 1, (p.key, p.kind, p.path, got, list(tap.session.info.peers_zid()),
                                       tap.last("emu/status/ods/ods"), up.text()[-3000:])
                r = got[0]
                if r.ok is not None:
                    rep = codec.decode(r.ok.payload.to_bytes(), REPLY[dict(queries)[p.key]])
                    assert not rep.ok, (p.key, p.kind, p.path, rep)  # never applied
                    replies["typed_refusal"] += 1
                else:
                    replies["error_reply"] += 1
        # ---- every refusal counted, in the services' own status messages
        expected: dict[tuple[str, str], int] = Counter(probes)
        for p in stream_corpus:
            for svc in decoders(p.key):
                expected[(svc, p.key)] += 1
        far = Counter(p.key for p in timing if p.kind in ("far_future", "far_past") and "/sat/" in p.key
                      and p.key.endswith("/state"))
        for key, n in far.items():
            expected[("controller/robot_1" if "sat1" in key else "controller/robot_2", key)] += n
        owner = {keys.ods_control: "ods/ods", keys.robot_gains("robot_1"): "controller/robot_1",
                 keys.robot_gains("robot_2"): "controller/robot_2", keys.ft_command("ft_1"): "ftsensor/ft_1",
                 keys.ft_command("ft_2"): "ftsensor/ft_2"}
        owner.update({keys.plan(*s.split("/")): s for s in SERVICES if not s.startswith("supervisor/")})
        # each malformed request counted exactly once by its owner (+ the probes: answered ones at least)
        exact = Counter((owner[p.key], p.key) for p in query_corpus)

        def all_counted() -> bool:
            return (all(rejected(tap, s, k) >= n for (s, k), n in expected.items())
                    and all(n + 1 <= rejected(tap, s, k) <= n + query_probes[k] for (s, k), n in exact.items()))

        try:
            wait_until(all_counted, 30, "every rejection counted in the status messages")
        except AssertionError:
            missing = {f"{s} {k}": (rejected(tap, s, k), n) for (s, k), n in [*expected.items(), *exact.items()]
                       if rejected(tap, s, k) < n or (k in query_probes and rejected(tap, s, k) > n + query_probes[k])}
            raise AssertionError(f"not counted (got, expected): {missing}") from None
        t_done = time.time_ns()
        # a last look: fresh states of both robots after the fuzz
        for r in ("robot_1", "robot_2"):
            wait_until(lambda r=r: len(joints(tap, r, t_done)) >= 10, 10, f"{r} still publishing")
        # ---- no crash: every token stayed, every process still runs
        down = [(k, t) for t, k, alive in tap.alive_events if not alive]
        assert len(down) == down_before, (down, up.text()[-4000:])
        assert SERVICES and all(tap.keys.alive(*s.split("/")) in tap.alive for s in SERVICES)
        assert up.proc.poll() is None
        # ---- no motion
        motion = max(float(np.max(np.abs(joints(tap, r, t_fuzz) - q0[r]))) for r in ("robot_1", "robot_2"))
        assert motion < MOTION_RAD, motion
        ods = tap.last("emu/status/ods/ods")
        assert ods is not None and ods.state == "loaded"  # type: ignore[attr-defined]
        total_counted = sum(int(v) for s in SERVICES if (st := tap.last(f"emu/status/{s}")) is not None
                            for k, v in st.details.items() if k.startswith("rejected:"))  # type: ignore[attr-defined]
    elapsed = time.monotonic() - t_start
    n_payloads = len(stream_corpus) + len(query_corpus) + len(timing)
    kinds = Counter(p.kind for p in [*stream_corpus, *query_corpus, *timing])
    print(f"\nfuzz: {n_payloads} payloads ({len(stream_corpus)} published, {len(query_corpus)} queries, "
          f"{len(timing)} timing) on {len(streams)} keys + {len(queries)} queryables in {elapsed:.1f} s; "
          f"kinds {dict(kinds)}; replies {dict(replies)}; rejections counted {total_counted}; "
          f"max joint motion {motion:.3g} rad; accepted by the types (not sent) {accepted_s | accepted_q}")
