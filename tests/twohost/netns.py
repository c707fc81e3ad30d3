"""Two network namespaces joined by a veth pair with private addresses: the lab's two computers in one test.

Names carry the test's pid (unique per run); `TwoHosts.close()` deletes both namespaces (which deletes the
veth pair) and is called from a `finally`, failures included. Nothing is ever addressed outside them.
"""

from __future__ import annotations

import os
import shutil
import subprocess


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def namespaces_unavailable() -> str:
    """Why namespaces cannot be made here ("" if they can): the test then skips with this reason."""
    if os.geteuid() != 0:
        return "the two-host test makes network namespaces: it needs root"
    if shutil.which("ip") is None:
        return "the two-host test needs iproute2 (`ip`)"
    probe = f"oe-probe-{os.getpid()}"
    try:
        _ip("netns", "add", probe)
    except RuntimeError as err:
        return f"network namespaces not permitted here: {err}"
    _ip("netns", "del", probe)
    return ""


class TwoHosts:
    """`sim` and `ctl` namespaces, 10.213.X.1 and .2/24 on a veth pair (X from the pid)."""

    def __init__(self) -> None:
        pid = os.getpid()
        self.sim, self.ctl = f"oe-sim-{pid}", f"oe-ctl-{pid}"
        self.veth_sim, self.veth_ctl = f"oes{pid % 10**7}", f"oec{pid % 10**7}"
        net = pid % 250 + 1
        self.sim_addr, self.ctl_addr = f"10.213.{net}.1", f"10.213.{net}.2"
        self._made: list[str] = []
        try:
            for ns in (self.sim, self.ctl):
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", self.sim, "link", "add", self.veth_sim, "type", "veth", "peer", "name", self.veth_ctl,
                "netns", self.ctl)
            _ip("-n", self.sim, "addr", "add", f"{self.sim_addr}/24", "dev", self.veth_sim)
            _ip("-n", self.ctl, "addr", "add", f"{self.ctl_addr}/24", "dev", self.veth_ctl)
            _ip("-n", self.sim, "link", "set", self.veth_sim, "up")
            _ip("-n", self.ctl, "link", "set", self.veth_ctl, "up")
        except Exception:
            self.close()
            raise

    def run_in(self, ns: str, argv: list[str]) -> list[str]:
        """`argv` executed inside namespace `ns`."""
        return ["ip", "netns", "exec", ns, *argv]

    def link(self, up: bool) -> None:
        """Cut (down) or restore (up) the link between the two hosts."""
        _ip("-n", self.ctl, "link", "set", self.veth_ctl, "up" if up else "down")

    def close(self) -> None:
        """Delete both namespaces (and with them the veth pair). Safe to call twice."""
        for ns in self._made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        self._made.clear()
