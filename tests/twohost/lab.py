"""The installed two-host lab as the two-host test and bench/two_host_tls.py drive it: every process started
from its installed unit (ExecStart, Environment, WorkingDirectory, scheduling) inside its machine's namespace,
the operator's `orbitemu ctl`, and the observer's records."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from services.deploy.install import UNIT_DIR
from services.deploy.units import environment, exec_start, scheduling_prefix, working_directory
from services.interfaces import codec
from services.interfaces.keys import Keys
from services.recorder.reading import raw_messages
from tests.support import ROOT, wait_until
from tests.twohost.netns import TwoHosts

K = Keys()
#: Zenoh names each message its access control refuses only at trace level (checked on this wheel), together
#: with every message it lets through: a forensic switch (docs/deploy.md), used on one process for a short time
ACL_TRACE = "warn,zenoh::net::routing::interceptor::access_control=trace"


class Observed:
    """The observer's JSON lines (tests/twohost/observer.py), read incrementally, indexed by key."""

    def __init__(self, path: Path) -> None:
        self.path, self._pos = path, 0
        self.by_key: dict[str, list[dict[str, Any]]] = {}
        self.alive: set[str] = set()

    def poll(self) -> Observed:
        if not self.path.exists():
            return self
        with open(self.path, "rb") as f:
            f.seek(self._pos)
            chunk = f.read()
        end = chunk.rfind(b"\n") + 1
        self._pos += end
        for line in chunk[:end].splitlines():
            rec = json.loads(line)
            if "alive" in rec:
                (self.alive.add if rec["up"] else self.alive.discard)(rec["alive"])
            else:
                self.by_key.setdefault(rec["k"], []).append(rec)
        return self

    def of(self, key: str, since_ns: int = 0) -> list[dict[str, Any]]:
        """Records of `key` received at or after `since_ns` (wall clock, shared by both namespaces)."""
        recs = self.poll().by_key.get(key, [])
        i = len(recs)
        while i > 0 and recs[i - 1]["t"] >= since_ns:
            i -= 1
        return recs[i:]

    def last(self, key: str) -> dict[str, Any] | None:
        recs = self.poll().by_key.get(key)
        return recs[-1] if recs else None


class Lab:
    """The installed deployment in the two namespaces and every process started from it."""

    def __init__(self, hosts: TwoHosts, prefix: Path, logs: Path, realtime: bool = False) -> None:
        self.hosts, self.prefix, self.logs, self.realtime = hosts, prefix, logs, realtime
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def ns(self, machine: str) -> str:
        return self.hosts.sim if machine == "simulator" else self.hosts.ctl

    def start_unit(self, machine: str, instance_unit: str, trace: bool = False, realtime: bool | None = None) -> None:
        """Start one unit's process in its machine's namespace: its ExecStart, Environment, WorkingDirectory (and
        its scheduling if `realtime`, default the lab's)."""
        name, _, rest = instance_unit.partition("@")
        inst = rest.removesuffix(".service")
        unit = self.prefix / UNIT_DIR / (f"{name}@.service" if rest else instance_unit)
        env = {**os.environ, **environment(unit, inst)}
        if trace:
            env["RUST_LOG"] = ACL_TRACE
        cwd = working_directory(unit, inst) or str(self.logs)
        # the unit's scheduling (SCHED_FIFO priority, nice) as systemd applies it before exec, if asked: on a
        # shared 2-core machine real-time services starve the test's own observer and everyone else's work
        rt = self.realtime if realtime is None else realtime
        argv = [*(scheduling_prefix(unit, inst) if rt else []), *exec_start(unit, inst)]
        self.spawn(instance_unit, self.hosts.run_in(self.ns(machine), argv), env, cwd)

    def restart(self, machine: str, instance_unit: str, trace: bool = False, realtime: bool | None = None) -> None:
        """What systemd's restart does: SIGTERM, wait, start again (the log goes on in the same file)."""
        p = self.procs[instance_unit]
        os.killpg(p.pid, signal.SIGTERM)
        assert p.wait(20) == 0, self.log(instance_unit)[-1500:]
        self.start_unit(machine, instance_unit, trace=trace, realtime=realtime)

    def wait_alive(self, obs: Observed, services: list[str], timeout_s: float = 120) -> None:
        """Every service's liveliness token seen by the observer (and every process still running)."""
        want = {K.alive(*s.split("/")) for s in services}

        def ok() -> bool:
            if self.crashed():
                raise AssertionError(f"crashed: {self.crashed()}: "
                                     + " | ".join(f"{n}: {self.log(n)[-800:]}" for n in self.crashed()))
            return want <= obs.poll().alive

        try:
            wait_until(ok, timeout_s, "every service of both hosts alive")
        except AssertionError as err:
            raise AssertionError(f"{err}; alive: {sorted(obs.alive)}") from None

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None, cwd: str | None = None) -> None:
        out = open(self.logs / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env or dict(os.environ),
                                            cwd=cwd or str(ROOT), start_new_session=True)
        out.close()

    def log(self, name: str) -> str:
        p = self.logs / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def run(self, machine: str, argv: list[str], timeout_s: float = 30) -> tuple[int, str]:
        r = subprocess.run(self.hosts.run_in(self.ns(machine), argv), capture_output=True, text=True,
                           timeout=timeout_s, cwd=str(ROOT), env={**os.environ, "PYTHONPATH": str(ROOT)})
        return r.returncode, r.stdout + r.stderr

    def ctl(self, *cmd: str) -> tuple[int, str]:
        """`orbitemu ctl` as the operator on the simulator computer (installed launcher, operator certificate)."""
        etc = self.prefix / "etc/orbitemu"
        return self.run("simulator", [str(self.prefix / "opt/orbitemu/bin/orbitemu"), "ctl", "--zenoh-config",
                                      str(etc / "zenoh/simulator-pc.json5"), "--tls-certificate",
                                      str(etc / "tls/operator.crt"), "--tls-key", str(etc / "tls/operator.key"),
                                      "--listen", f"tls/{self.hosts.sim_addr}:0", "--timeout", "3", *cmd])

    def ctl_ok(self, *cmd: str, timeout_s: float = 30) -> str:
        """Retry an operator command until the ODS accepts it (its view of the peers can lag ours)."""
        last = [""]

        def attempt() -> bool:
            rc, out = self.ctl(*cmd)
            last[0] = out
            return rc == 0

        try:
            wait_until(attempt, timeout_s, f"ctl {' '.join(cmd)}", poll_s=0.3)
        except AssertionError as err:
            raise AssertionError(f"{err}: {last[0][-1500:]}") from None
        return last[0]

    def crashed(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def stop_all(self) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        codes = {}
        for n, p in self.procs.items():
            try:
                codes[n] = p.wait(20)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                codes[n] = p.wait(10)
        return codes


def joints(obs: Observed, robot: str, since_ns: int) -> np.ndarray:
    return np.array([r["q"] for r in obs.of(K.robot_state(robot), since_ns)])


def recorded(path: Path, malformed: list[tuple[str, int]] | None = None) -> list[tuple[str, msgspec.Struct, int]]:
    """The recording as (key, typed message, log time) triples. The recorder keeps a sample that does not decode
    as evidence (and counts it): with a `malformed` list such samples go there as (key, log time) and are left
    out; without one they raise."""
    out = []
    for log_ns, key, payload, _ in raw_messages(path):
        typ = K.message_type(key)
        if typ is None:
            continue
        try:
            out.append((key, codec.decode(payload, typ), log_ns))
        except (msgspec.DecodeError, msgspec.ValidationError):
            if malformed is None:
                raise
            malformed.append((key, log_ns))
    return out


