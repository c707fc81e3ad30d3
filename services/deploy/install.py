"""`orbitemu deploy certs|install|check`: put the shipped deployment (`deploy/`) on a lab computer, and say what
is wrong with it.

The shipped files name absolute paths (/opt/orbitemu, /etc/orbitemu, /var/lib/orbitemu, /var/cache/orbitemu)
and example addresses (192.168.10.1 = simulator computer, 192.168.10.2 = control computer). `install` copies
them under `--prefix` (default /) with those paths and addresses replaced, idempotently: units and the launcher
are ours and always refreshed; a config file the user edited is kept (the shipped version is written beside it
as `.new`); the lab calibration is never overwritten. A user edits only addresses, the lab calibration and the
robot/sensor hardware fields.
"""

from __future__ import annotations

import argparse
import datetime as dt
import filecmp
import ipaddress
import os
import re
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.deploy import certs as certs_mod

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
SHIPPED_SIMULATOR, SHIPPED_CONTROL = "192.168.10.1", "192.168.10.2"
#: absolute paths in the shipped files that move under --prefix
PATH_ROOTS = ("/opt/orbitemu", "/etc/orbitemu", "/var/lib/orbitemu", "/var/cache/orbitemu")
UNIT_DIR = "etc/systemd/system"


@dataclass(frozen=True)
class Machine:
    """What one lab computer runs: units, service configs, its Zenoh file, its certificate identities."""

    units: tuple[str, ...]
    configs: tuple[str, ...]
    zenoh: str
    identities: tuple[str, ...]
    #: unit instances started by the machine's target (template@instance)
    instances: tuple[str, ...] = ()


MACHINES: dict[str, Machine] = {
    "simulator": Machine(
        units=("orbitemu-ods.service", "orbitemu-recorder.service", "orbitemu-dashboard.service",
               "orbitemu-simulator.target"),
        configs=("ods", "recorder", "dashboard"),
        zenoh="simulator-pc.json5",
        identities=("ods", "recorder", "dashboard", "operator"),
        instances=("orbitemu-ods.service", "orbitemu-recorder.service", "orbitemu-dashboard.service"),
    ),
    "control": Machine(
        units=("orbitemu-controller@.service", "orbitemu-ftsensor@.service", "orbitemu-control.target"),
        configs=("controller_robot_1", "controller_robot_2", "ftsensor_ft_1", "ftsensor_ft_2"),
        zenoh="control-pc.json5",
        identities=("controller-robot_1", "controller-robot_2", "ftsensor-ft_1", "ftsensor-ft_2", "operator"),
        instances=("orbitemu-controller@robot_1.service", "orbitemu-controller@robot_2.service",
                   "orbitemu-ftsensor@ft_1.service", "orbitemu-ftsensor@ft_2.service"),
    ),
}


#: `install --one-process`: a machine's nodes in one `orbitemu host` process, one unit (only the control computer
#: has several: the simulator computer's ODS is its one node, the recorder and dashboard stay their own).
ONE_PROCESS: dict[str, Machine] = {
    "control": Machine(
        units=("orbitemu-control-host.service",),
        configs=("control_host",),
        zenoh="control-pc.json5",
        identities=("control-host", "operator"),
        instances=("orbitemu-control-host.service",),
    ),
}


def machine_spec(machine: str, one_process: bool = False) -> Machine:
    """What `machine` runs, per service or (`one_process`) in one process; ValueError for a machine without a
    one-process variant."""
    if not one_process:
        return MACHINES[machine]
    if machine not in ONE_PROCESS:
        raise ValueError(f"--one-process: the {machine} computer has no nodes to combine (its ODS is one node; the "
                         f"recorder and the dashboard stay processes of their own); it exists for: "
                         f"{', '.join(ONE_PROCESS)}")
    return ONE_PROCESS[machine]


def prefixed(prefix: Path, text: str) -> str:
    """`text` with the shipped absolute paths moved under `prefix` (unchanged for /)."""
    root = str(prefix.resolve()).rstrip("/")
    if not root:
        return text
    return re.sub("|".join(re.escape(p) for p in PATH_ROOTS), lambda m: root + m.group(0), text)


def addressed(text: str, simulator: str, control: str) -> str:
    """`text` with the example addresses replaced by the lab's."""
    for a in (simulator, control):
        ipaddress.ip_address(a)
    return re.sub(r"192\.168\.10\.([12])\b", lambda m: simulator if m.group(1) == "1" else control, text)


@dataclass
class Report:
    """What an install or check did or found, one line each."""

    lines: list[tuple[str, str]] = field(default_factory=list)

    def add(self, level: str, text: str) -> None:
        """Record (and print) one line: ok, new, updated, kept, warn, FAIL."""
        self.lines.append((level, text))
        print(f"{level:>8}  {text}", flush=True)

    @property
    def failed(self) -> bool:
        """Any FAIL line."""
        return any(lv == "FAIL" for lv, _ in self.lines)


def _write(path: Path, text: str, report: Report, mode: int = 0o644, keep_edits: bool = False) -> None:
    """Write `text` to `path` unless it already says exactly that; with `keep_edits`, an existing different
    file is the user's: kept, the shipped version goes to `<path>.new`."""
    if path.exists():
        old = path.read_text()
        if old == text:
            report.add("ok", f"{path} unchanged")
            return
        if keep_edits:
            path.with_name(path.name + ".new").write_text(text)
            report.add("kept", f"{path} (edited here; the shipped version is {path.name}.new)")
            return
        path.write_text(text)
        path.chmod(mode)
        report.add("updated", str(path))
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    path.chmod(mode)
    report.add("new", str(path))


def launcher_text(python: str, source: Path) -> str:
    """The `orbitemu` launcher: this checkout's code with its virtual environment's interpreter."""
    return (
        "#!/bin/sh\n"
        "# orbitemu launcher, written by `orbitemu deploy install`: the checkout's code, its venv's interpreter.\n"
        f"export PYTHONPATH={source}\n"
        f'exec {python} -m services.cli "$@"\n'
    )


def install(machine: str, prefix: Path, simulator: str, control: str, certs_dir: Path | None,
            python: str, source: Path, lab: str, report: Report, warm: bool = True, one_process: bool = False) -> None:
    """Install `machine`'s part of the deployment under `prefix` (idempotent); `one_process`: its nodes in one
    `orbitemu host` unit instead of a unit each."""
    m = machine_spec(machine, one_process)
    if one_process:
        stale = [u for u in MACHINES[machine].units if (prefix / UNIT_DIR / u).exists()]
        if stale:
            report.add("warn", f"per-service units installed too ({', '.join(stale)}): run either "
                               f"orbitemu-{machine}.target or {m.instances[0]}, never both")
    etc = prefix / "etc/orbitemu"
    for d in (etc / "zenoh", etc / "tls", prefix / UNIT_DIR, prefix / "opt/orbitemu/bin",
              prefix / "var/lib/orbitemu/runs", prefix / "var/cache/orbitemu"):
        d.mkdir(parents=True, exist_ok=True)
    launcher = prefix / "opt/orbitemu/bin/orbitemu"
    _write(launcher, launcher_text(python, source), report, 0o755)
    report.add(*_protect_home_hint(launcher, installed_at_root=prefix.resolve() == Path("/")))
    for unit in m.units:
        _write(prefix / UNIT_DIR / unit, prefixed(prefix, (DEPLOY / "systemd" / unit).read_text()), report)
    for name in m.configs:
        text = addressed(prefixed(prefix, (DEPLOY / "config" / f"{name}.toml").read_text()), simulator, control)
        # readable by the service user's group only (the dashboard's holds its password hash; `_system_setup`)
        _write(etc / f"{name}.toml", text, report, mode=0o640, keep_edits=True)
    zen = addressed(prefixed(prefix, (DEPLOY / "zenoh" / m.zenoh).read_text()), simulator, control)
    _write(etc / "zenoh" / m.zenoh, zen, report, keep_edits=True)
    lab_dst = etc / "lab.toml"
    if lab_dst.exists():
        report.add("ok", f"{lab_dst} kept (the lab's calibration is never overwritten)")
    else:
        from services.interfaces.lab import resolve_lab_path

        shutil.copyfile(resolve_lab_path(lab), lab_dst)
        report.add("new", f"{lab_dst} (from {lab}: edit it with the lab's calibration)")
    tls = etc / "tls"
    if certs_dir is not None:
        for name in ("ca", *m.identities):
            for ext in ((".crt",) if name == "ca" else (".crt", ".key")):
                src, dst = certs_dir / f"{name}{ext}", tls / f"{name}{ext}"
                if not src.exists():
                    report.add("FAIL", f"{src} missing (run `orbitemu deploy certs --out {certs_dir}` first)")
                    continue
                if dst.exists() and filecmp.cmp(src, dst, shallow=False):
                    report.add("ok", f"{dst} unchanged")
                    continue
                state = "updated" if dst.exists() else "new"
                shutil.copyfile(src, dst)
                dst.chmod(0o640 if ext == ".key" else 0o644)
                report.add(state, str(dst))
    elif not (tls / "ca.crt").exists():
        report.add("warn", f"no certificates in {tls}: run `orbitemu deploy certs` and install with --certs DIR")
    if warm:
        warm_numba_cache(python, source, prefix / "var/cache/orbitemu/numba", report)
    if prefix.resolve() == Path("/"):
        _system_setup(tls, report)


WARM = ("from services.core import attitude, vfdm_kernel; vfdm_kernel.warm_cache(); attitude.warm_cache(); "
        "from services.controller.backends import sim; sim.warm_cache(); "
        "from services.controller.ur10e import build_ur10e; from services.core.vfdm import VfdmSolver; "
        "r = build_ur10e(); VfdmSolver(r.model, r.tcp_frame_id, r.limits)")


def warm_numba_cache(python: str, source: Path, cache: Path, report: Report) -> None:
    """Compile the numba kernels into the units' cache directory (NUMBA_CACHE_DIR) now, so the first start of a
    controller or sensor does not compile them (seconds, or a minute on a busy machine, before READY=1)."""
    cache.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(source)}
    r = subprocess.run([python, "-c", WARM], env=env, capture_output=True, text=True, timeout=600)
    report.add("ok" if r.returncode == 0 else "warn",
               f"numba kernels compiled into {cache}" if r.returncode == 0 else
               f"numba warm-up failed: {r.stderr[-300:]}")


def _system_setup(tls: Path, report: Report) -> None:
    """On the real machine: the service user, key ownership, systemd's view of the new units."""
    if subprocess.run(["id", "orbitemu"], capture_output=True).returncode != 0:
        r = subprocess.run(["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", "orbitemu"],
                           capture_output=True, text=True)
        report.add("new" if r.returncode == 0 else "FAIL", f"user orbitemu {r.stderr.strip()}")
    for key in tls.glob("*.key"):
        shutil.chown(key, "root", "orbitemu")
    for cfg in tls.parent.glob("*.toml"):  # the services' configs (an older install wrote them 0644)
        if cfg.name != "lab.toml":
            shutil.chown(cfg, "root", "orbitemu")
            cfg.chmod(0o640)
    for d in (Path("/var/cache/orbitemu"), Path("/var/lib/orbitemu")):
        for sub in (d, *d.rglob("*")):
            shutil.chown(sub, "orbitemu", "orbitemu")
    if Path("/run/systemd/system").exists():
        subprocess.run(["systemctl", "daemon-reload"], check=False)
        report.add("ok", "systemctl daemon-reload")


# ---------------------------------------------------------------------------------------------------------------
# check
# ---------------------------------------------------------------------------------------------------------------


def verify_units(paths: list[Path]) -> tuple[bool, str]:
    """`systemd-analyze verify` of unit files: (clean, its output)."""
    exe = shutil.which("systemd-analyze")
    if exe is None:
        return False, "systemd-analyze not found (apt-get install systemd)"
    env = dict(os.environ, SYSTEMD_LOG_LEVEL="notice")
    r = subprocess.run([exe, "verify", "--man=no", *map(str, paths)], capture_output=True, text=True,
                       timeout=60, env=env, cwd=paths[0].parent if paths else None)
    out = (r.stdout + r.stderr).strip()
    return r.returncode == 0 and not out, out


def _local_address(host: str) -> bool:
    try:
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(fam, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
        return True
    except OSError:
        return False


def _reachable(host: str, port: int, timeout_s: float = 1.0) -> str:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return ""
    except OSError as err:
        return str(err)


def _split_endpoint(ep: str) -> tuple[str, str, int] | None:
    m = re.match(r"^(tcp|tls|udp|quic)/\[?([^\]]+?)\]?:(\d+)(#.*)?$", ep)
    return (m.group(1), m.group(2), int(m.group(3))) if m else None


def check(machine: str, prefix: Path, report: Report, reach: bool = True, one_process: bool = False) -> None:
    """What is wrong with `machine`'s installation under `prefix` (`one_process`: the one-process variant's)."""
    import json

    from services.interfaces.tomlconfig import ConfigError, load
    from services.plan import load_plan
    from services.runtime.service import ServiceConfig
    from services.runtime.zenoh_bus import ZenohOptions, config_endpoints, make_config

    m = machine_spec(machine, one_process)
    scenarios: list[tuple[str, str]] = []  # (scenario, lab) the services are configured with
    units = [prefix / UNIT_DIR / u for u in m.units]
    missing = [u for u in units if not u.exists()]
    for u in missing:
        report.add("FAIL", f"{u} missing (run `orbitemu deploy install --machine {machine}`)")
    if not missing:
        clean, out = verify_units(units)
        report.add("ok" if clean else "FAIL", "systemd-analyze verify: " + ("clean" if clean else out))
    launcher = prefix / "opt/orbitemu/bin/orbitemu"
    report.add("ok" if os.access(launcher, os.X_OK) else "FAIL", f"{launcher} executable")
    if launcher.exists():
        report.add(*_protect_home_hint(launcher, installed_at_root=prefix.resolve() == Path("/")))
    tls = prefix / "etc/orbitemu/tls"
    ca = tls / "ca.crt"
    if not ca.exists():
        report.add("FAIL", f"{ca} missing (orbitemu deploy certs; install --certs DIR)")
    for name in m.identities:
        crt = tls / f"{name}.crt"
        if not crt.exists() or not (tls / f"{name}.key").exists():
            report.add("FAIL", f"{crt} or its key missing")
            continue
        if not ca.exists():
            continue
        info = certs_mod.inspect(crt, ca)
        days = (info.not_after - dt.datetime.now(dt.UTC)).days
        if info.problem or info.common_name != name:
            report.add("FAIL", f"{crt}: {info.problem or f'common name {info.common_name!r}, expected {name!r}'}")
        elif days < 30:
            report.add("warn", f"{crt} expires in {days} days (orbitemu deploy certs --force, then install)")
        else:
            report.add("ok", f"{crt} CN={name}, signed by the lab CA, valid {days} more days")
    for name in m.configs:
        path = prefix / "etc/orbitemu" / f"{name}.toml"
        try:
            cfg = load(path, ServiceConfig)
            plan = load_plan(cfg.scenario, cfg.lab)  # the scenario and the lab as the service will compile them
            scenarios.append((str(cfg.scenario), str(cfg.lab)))
            if name == "dashboard":  # what the dashboard refuses at start (a lab address without a password)
                from dashboard.app import build_parser, exposure, options_from

                dargs = build_parser().parse_args(["--config", str(path)])
                exposure(dargs, cfg.options, options_from(dargs))
            for sp in plan.sensors.values():  # a real sensor on CAN this process reads: its link
                if sp.backend == "can" and name in ("control_host", f"ftsensor_{sp.sensor_id}"):
                    report.add(*_can_link_hint(sp.sensor_id, sp.can))
            opts = ZenohOptions(listen=tuple(cfg.zenoh.listen), connect=tuple(cfg.zenoh.connect),
                                config_file=cfg.zenoh.config, tls_certificate=cfg.zenoh.certificate,
                                tls_private_key=cfg.zenoh.private_key)
            conf = make_config(opts)
            eps = config_endpoints(conf)
        except (ConfigError, FileNotFoundError, KeyError, ValueError, Exception) as err:  # zenoh's own error too
            report.add("FAIL", f"{path}: {err}")
            continue
        problems = []
        if json.loads(conf.get_json("scouting/multicast/enabled")):
            problems.append("multicast scouting on")
        if not eps["mtls"]:
            problems.append("mutual TLS off")
        if not eps["access_control"]:
            problems.append("access control off")
        for ep in [*eps["listen"], *eps["connect"]]:
            parts = _split_endpoint(ep)
            if parts is None or parts[0] != "tls":
                problems.append(f"endpoint {ep} is not tls/<address>:<port>")
        for ep in eps["listen"]:
            parts = _split_endpoint(ep)
            if parts and not _local_address(parts[1]):
                problems.append(f"listen {ep}: {parts[1]} is not an address of this machine")
        report.add("FAIL" if problems else "ok", f"{path}: " + ("; ".join(problems) if problems else
                   f"listen {','.join(eps['listen'])} connect {','.join(eps['connect'])}, mTLS, access control"))
        if reach:
            for ep in eps["connect"]:
                parts = _split_endpoint(ep)
                if parts and not _local_address(parts[1]):
                    why = _reachable(parts[1], parts[2])
                    report.add("warn" if why else "ok", f"{name}: {ep} " + (
                        f"unreachable ({why}): is the other computer up and its target started?" if why else
                        "reachable"))
    zen = prefix / "etc/orbitemu/zenoh" / m.zenoh
    report.add(*_access_control_hint(zen, DEPLOY / "zenoh" / m.zenoh))
    report.add(*_scenario_wrench_hint(zen, prefix / "etc/orbitemu/lab.toml", scenarios))
    report.add(*_clock_hint())


def _scenario_wrench_hint(installed: Path, lab: Path, configured: list[tuple[str, str]]) -> tuple[str, str]:
    """Do the rules let each sensor put the wrench of the satellite every scenario mounts on it? The rules name
    one satellite per sensor (`lab_acl`), a scenario may name another: its contact would never reach the ODS.
    The scenarios: those the services are configured with (with their lab) and every shipped one (with the
    configured lab, else the installed lab file), each compiled once."""
    import json

    import zenoh

    from services.deploy.acl import allows
    from services.interfaces.keys import Keys
    from services.interfaces.scenario import SCENARIO_DIR, resolve_scenario_path
    from services.plan import load_plan

    try:
        acl = json.loads(zenoh.Config.from_file(str(installed)).get_json("access_control"))
    except Exception as err:  # zenoh's own parse error, named by the checks above
        return "warn", f"scenario wrenches not compared ({err})"
    labs = [lb for _, lb in configured if lb] or [str(lab)]
    runs: dict[Path, str] = {}
    for sc, lb in [*configured, *((str(f), labs[0]) for f in sorted(SCENARIO_DIR.glob("*.toml")))]:
        try:
            runs.setdefault(resolve_scenario_path(sc).resolve(), lb)
        except (FileNotFoundError, ValueError):  # a configured scenario that is not there: the config check says so
            continue
    keys, gaps, seen, broken = Keys(), [], 0, []
    for sc_path, lb in runs.items():
        try:
            plan = load_plan(sc_path, lb)
        except Exception as err:  # a scenario this lab cannot run: nothing it could send
            broken.append(f"{sc_path.stem} ({str(err).splitlines()[0][:80]})")
            continue
        seen += 1
        for sensor in plan.sensors.values():
            key = keys.sat_wrench(sensor.sat_id)
            if not allows(acl, f"ftsensor-{sensor.sensor_id}", "put", key):
                gaps.append(f"{sc_path.stem}: ftsensor-{sensor.sensor_id} on {key}")
    if gaps:
        return "warn", (f"{installed}: the access control refuses these scenarios' contact wrenches (the ODS would "
                        f"never see the contact): {'; '.join(gaps)} — add each key to the sensor's `-put` rule on "
                        "both computers")
    if not seen:
        return "warn", f"no scenario compiled against the lab to compare its sensor wrenches: {'; '.join(broken)}"
    return "ok", f"every sensor's wrench of {seen} scenarios is granted by the access control"


def _ip_link(name: str) -> dict[str, Any] | None:
    """`ip -details -json link show dev NAME` (iproute2): the link, None if there is none."""
    import json

    r = subprocess.run(["ip", "-d", "-j", "link", "show", "dev", name], capture_output=True, text=True)
    if r.returncode != 0:
        return None
    links = json.loads(r.stdout or "[]")
    return links[0] if links else None


def _can_link_hint(sensor: str, lab: Any, ip_link: Callable[[str], dict[str, Any] | None] = _ip_link
                   ) -> tuple[str, str]:
    """Is the CAN link of a real sensor there, up and at the lab file's bit rate? The service cannot bring it up
    (no capabilities), and python-can's SocketCAN bus takes the link's bit rate, not `can_bitrate`."""
    if lab is None:
        return "FAIL", f"sensor {sensor}: backend can, but the lab file gives it no CAN address ([[sensor]] can_*)"
    if lab.can_interface != "socketcan":
        return "warn", (f"sensor {sensor}: CAN interface {lab.can_interface!r}: the units' PrivateDevices=yes hides "
                        "/dev, so under them only SocketCAN (a network link such as can0) works")
    bring_up = (f"install deploy/systemd/80-orbitemu-can.network into /etc/systemd/network/ (it brings can* up at "
                f"{lab.can_bitrate} bit/s) and restart systemd-networkd")
    try:
        link = ip_link(lab.can_channel)
    except (OSError, ValueError) as err:  # no iproute2, or output it cannot read
        return "warn", f"sensor {sensor}: CAN link {lab.can_channel} not checked ({err})"
    if link is None:
        return "FAIL", f"sensor {sensor}: no CAN link {lab.can_channel} (is the adapter's driver loaded?); {bring_up}"
    if link.get("link_type") != "can":
        return "FAIL", f"sensor {sensor}: {lab.can_channel} is a {link.get('link_type')} link, not CAN"
    if "UP" not in link.get("flags", []):
        return "FAIL", (f"sensor {sensor}: CAN link {lab.can_channel} is down (the service cannot bring it up); "
                        f"{bring_up}")
    bitrate = ((link.get("linkinfo") or {}).get("info_data") or {}).get("bittiming", {}).get("bitrate")
    if bitrate is not None and int(bitrate) != lab.can_bitrate:
        return "warn", (f"sensor {sensor}: CAN link {lab.can_channel} runs at {bitrate} bit/s, the lab file says "
                        f"can_bitrate = {lab.can_bitrate}: the sensor talks at the link's rate (set it in the "
                        ".network file)")
    return "ok", f"sensor {sensor}: CAN link {lab.can_channel} up" + (f" at {bitrate} bit/s" if bitrate else "")


#: what the units hide from the services: `ProtectHome=yes` these, `PrivateTmp=yes` the machine's /tmp
HIDDEN_FROM_UNITS = (Path("/home"), Path("/root"), Path("/run/user"), Path("/tmp"), Path("/var/tmp"))


def _protect_home_hint(launcher: Path, installed_at_root: bool,
                       hidden_dirs: tuple[Path, ...] = HIDDEN_FROM_UNITS) -> tuple[str, str]:
    """Can the services, run by systemd with `ProtectHome=yes` and `PrivateTmp=yes`, see the launcher's interpreter
    and the checkout, both as written and with every symlink followed? A venv made from a Python under /root or /home
    (pyenv, a user's build), a venv or checkout there or in /tmp, starts no service."""
    try:
        text = launcher.read_text()
    except (OSError, UnicodeError) as err:
        return "warn", f"{launcher}: not readable as the launcher install writes ({err}): run the install again"
    found = re.search(r"^export PYTHONPATH=(.+)$", text, re.M), re.search(r"^exec (\S+) -m services\.cli", text, re.M)
    if not all(found):
        return "warn", f"{launcher}: not written by this version's install (run it again)"
    source, python = (Path(m.group(1)) for m in found if m)

    def under(path: Path) -> bool:
        return any(path == h or h in path.parents for h in hidden_dirs)

    hidden = []
    for what, path in (("the interpreter", python), ("the checkout", source)):
        real = Path(os.path.realpath(path))
        if under(path) or under(real):
            hidden.append(f"{what} {path}" + (f" (really {real})" if real != path else ""))
    shown = ", ".join(str(h) for h in hidden_dirs)
    if not hidden:
        return "ok", f"interpreter {python} and checkout {source} visible to the services (outside {shown})"
    why = (f"{' and '.join(hidden)} under {shown}, which the units hide (ProtectHome=yes, PrivateTmp=yes): no "
           "service would start. Clone to /opt/orbitemu/src and bootstrap it with a Python outside those "
           "(PYTHON=/usr/bin/python3.11 ./scripts/bootstrap, or one installed under /opt or /usr/local)")
    return ("FAIL" if installed_at_root else "warn"), why + ("" if installed_at_root else " (when installed at /)")


def _access_control_hint(installed: Path, shipped: Path) -> tuple[str, str]:
    """Does the machine's Zenoh file carry the access control this version ships? An install keeps a Zenoh file
    edited here, rules included, and rules of an older version refuse queries the services make now (before the
    rules named them, a real arm's approach, scenario loads and a restarted node's e-stop recall were refused)."""
    import json

    import zenoh

    try:
        mine = json.loads(zenoh.Config.from_file(str(installed)).get_json("access_control"))
        ours = json.loads(zenoh.Config.from_file(str(shipped)).get_json("access_control"))
    except Exception as err:  # zenoh's own parse error; the endpoint check above names the file's problem
        return "warn", f"{installed}: access control not compared ({err})"
    if mine == ours:
        return "ok", f"{installed}: access control is this version's lab rules"
    return "warn", (f"{installed}: access control differs from this version's rules ({shipped.name}, "
                    f"installed beside it as {installed.name}.new when the file was edited here): queries the "
                    "services make may be refused; merge them (services/deploy/acl.py names who may do what)")


def _clock_hint() -> tuple[str, str]:
    """Both computers' clocks must agree (staleness and latency use message stamps): is NTP/PTP synchronised?"""
    exe = shutil.which("timedatectl")
    if exe:
        r = subprocess.run([exe, "show", "-p", "NTPSynchronized", "--value"], capture_output=True, text=True)
        if r.stdout.strip() == "yes":
            return "ok", "clock synchronised (timedatectl NTPSynchronized=yes)"
    return "warn", ("clock synchronisation not confirmed: run chrony or PTP (ptp4l + phc2sys) against the other "
                    "computer; `chronyc tracking` should show an offset well under 1 ms")


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """`orbitemu deploy certs|install|check`."""
    p = argparse.ArgumentParser(prog="orbitemu deploy", description="Install and check the lab deployment.")
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("certs", help="make the lab CA and one certificate per identity (openssl)")
    c.add_argument("--out", required=True, type=Path, help="directory for ca.key, ca.crt and <identity>.crt/.key")
    c.add_argument("--days", type=int, default=825, help="validity of the identity certificates [days]")
    c.add_argument("--force", action="store_true", help="renew existing identity certificates (same CA)")
    for q in (c, sub.add_parser("install", help="install this machine's units, configs, certificates, launcher"),
              sub.add_parser("check", help="say what is wrong with this machine's installation")):
        q.add_argument("--simulator-address", default=SHIPPED_SIMULATOR, help="the simulator computer's lab address")
        q.add_argument("--control-address", default=SHIPPED_CONTROL, help="the control computer's lab address")
        if q is not c:
            q.add_argument("--machine", required=True, choices=sorted(MACHINES))
            q.add_argument("--prefix", type=Path, default=Path("/"), help="install root (default /)")
            q.add_argument("--one-process", action="store_true",
                           help="the machine's nodes in one process and one unit (control: "
                                "orbitemu-control-host.service instead of orbitemu-control.target)")
    inst = sub.choices["install"]
    inst.add_argument("--certs", type=Path, default=None, help="directory made by `orbitemu deploy certs`")
    inst.add_argument("--python", default=sys.executable, help="interpreter of the orbitemu venv (default: this)")
    inst.add_argument("--lab", default="default", help="lab file to start from (name in deploy/labs/ or path)")
    inst.add_argument("--no-warm", action="store_true", help="do not compile the numba kernels into the cache now")
    sub.choices["check"].add_argument("--no-reach", action="store_true", help="do not try the other machine")
    pw = sub.add_parser("dashboard-password", help="hash a dashboard password for dashboard.toml [options]")
    pw.add_argument("--stdin", action="store_true", help="read the password from stdin instead of prompting")
    args = p.parse_args(argv)
    if args.what == "dashboard-password":
        import getpass

        from dashboard.access import hash_password

        password = sys.stdin.readline().rstrip("\n") if args.stdin else getpass.getpass("dashboard password: ")
        try:
            print(f'password_hash = "{hash_password(password)}"')
        except ValueError as err:
            print(f"orbitemu deploy dashboard-password: {err}", file=sys.stderr)
            return 2
        return 0
    report = Report()
    try:
        if args.what == "certs":
            idents = certs_mod.lab_identities(["robot_1", "robot_2"], ["ft_1", "ft_2"], args.simulator_address,
                                              args.control_address)
            for crt in certs_mod.make_lab_certs(args.out, idents, args.days, args.force):
                report.add("ok", str(crt))
            report.add("ok", f"{args.out}/ca.key is the lab CA's key: keep it off the lab computers")
        elif args.what == "install":
            install(args.machine, args.prefix, args.simulator_address, args.control_address, args.certs,
                    args.python, ROOT, args.lab, report, warm=not args.no_warm, one_process=args.one_process)
        else:
            check(args.machine, args.prefix, report, reach=not args.no_reach, one_process=args.one_process)
    except (OSError, RuntimeError, ValueError) as err:
        print(f"orbitemu deploy {args.what}: {err}", file=sys.stderr)
        return 2
    return 1 if report.failed else 0
