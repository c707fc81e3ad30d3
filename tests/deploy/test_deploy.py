"""The shipped deployment does what docs/deploy.md says, as installed by `orbitemu deploy install` (issue 15).

Each test guards one defect a new user hit: a Zenoh file whose endpoints the code threw away (recorder and
dashboard sat alone), a lab file named by path that was never read, a well-known endpoint nobody listened on,
no authentication or access control, units systemd would not accept — and, live, the recorder started by its
unit's own command line records the ODS over mutual TLS.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import pytest
import zenoh

from services.deploy import certs
from services.deploy.acl import lab_acl
from services.deploy.install import (
    DEPLOY,
    MACHINES,
    ONE_PROCESS,
    UNIT_DIR,
    Report,
    check,
    install,
    prefixed,
    verify_units,
)
from services.deploy.units import environment, exec_start, parse_unit, working_directory
from services.interfaces.lab import load_lab
from services.interfaces.tomlconfig import ConfigError, load
from services.recorder.reading import raw_messages
from services.runtime.bus import key_matches
from services.runtime.service import ServiceConfig, base_parser, resolve_config, zenoh_options
from services.runtime.zenoh_bus import DEFAULT_LISTEN, ZenohOptions, config_endpoints, make_config
from tests.support import ROOT, wait_until

SIM, CTL = "10.99.0.1", "10.99.0.2"  # only written into files here; nothing is sent to them


@pytest.fixture(scope="module")
def cert_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    certs.make_lab_certs(d, certs.lab_identities(["robot_1", "robot_2"], ["ft_1", "ft_2"], SIM, CTL))
    return d


def _install(prefix: Path, cert_dir: Path, sim: str = SIM, ctl: str = CTL) -> Report:
    report = Report()
    for machine in MACHINES:
        install(machine, prefix, sim, ctl, cert_dir, str(ROOT / ".venv/bin/python"), ROOT, "default", report,
                warm=False)  # the numba warm-up is the two-host test's (it runs the services)
    return report


@pytest.fixture(scope="module")
def prefix(tmp_path_factory: pytest.TempPathFactory, cert_dir: Path) -> Path:
    p = tmp_path_factory.mktemp("prefix")
    assert not _install(p, cert_dir).failed
    return p


def unit_of(prefix: Path, instance_unit: str) -> tuple[Path, str]:
    """(unit file, instance) for `orbitemu-controller@robot_1.service` or `orbitemu-ods.service`."""
    name, _, rest = instance_unit.partition("@")
    if rest:
        inst = rest.removesuffix(".service")
        return prefix / UNIT_DIR / f"{name}@.service", inst
    return prefix / UNIT_DIR / instance_unit, ""


def service_zenoh(argv: list[str]) -> dict[str, object]:
    """What Zenoh config the service started by `argv` (a unit's ExecStart) opens: its flags and config file
    resolved exactly as `run_node_service` does."""
    sub = argv[1]
    parser = base_parser(f"orbitemu {sub}", "", needs_id=sub in ("controller", "ftsensor"))
    args, _ = parser.parse_known_args(argv[2:])
    cfg = resolve_config(args)
    return config_endpoints(make_config(zenoh_options(args, cfg)))


# ---- configuration that means what it says ---------------------------------------------------------------------


def test_zenoh_file_is_used_as_written(tmp_path: Path) -> None:
    """The file's endpoints, lease and TLS survive; only multicast is forced off; flags replace endpoints; what
    the file leaves out gets our safe defaults (the old make_config replaced connect with [] and listen with
    loopback: the recorder and dashboard units sat alone)."""
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } },'
                 ' listen: { endpoints: ["tcp/10.99.0.1:7447"] }, connect: { endpoints: ["tcp/10.99.0.2:7447"] },'
                 ' transport: { link: { tx: { lease: 700 } } } }')
    conf = make_config(ZenohOptions(config_file=str(f)))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.99.0.2:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/10.99.0.1:7447"]
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 700
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    conf = make_config(ZenohOptions(config_file=str(f), listen=("tcp/127.0.0.1:0",), connect=("tcp/127.0.0.1:1",)))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    # a file that says nothing: loopback only, 1 s lease, quick reconnects (never Zenoh's tcp/[::]:0)
    empty = tmp_path / "e.json5"
    empty.write_text("{}")
    for c in (make_config(ZenohOptions(config_file=str(empty))), make_config(ZenohOptions())):
        assert json.loads(c.get_json("listen/endpoints")) == list(DEFAULT_LISTEN)
        assert json.loads(c.get_json("connect/endpoints")) == []
        assert json.loads(c.get_json("transport/link/tx/lease")) == 1000
        assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def test_every_installed_service_gets_its_endpoints_and_someone_listens_on_each(prefix: Path) -> None:
    """Each unit's own command line yields a mutually authenticated, access-controlled session listening on its
    machine's address and connecting to well-known endpoints that another service of the deployment listens on
    (the control computer's had no listener; recorder and dashboard connected nowhere)."""
    listens: dict[str, str] = {}
    connects: dict[str, list[str]] = {}
    for machine, m in MACHINES.items():
        own = SIM if machine == "simulator" else CTL
        for inst in m.instances:
            unit, i = unit_of(prefix, inst)
            argv = exec_start(unit, i)
            z = service_zenoh(argv)
            assert z["mtls"] and z["access_control"], (inst, z)
            assert str(z["identity"]).endswith(".crt") and Path(str(z["identity"])).exists(), (inst, z)
            for ep in z["listen"]:  # type: ignore[attr-defined]
                assert ep.startswith(f"tls/{own}:"), (inst, ep)
                listens[ep] = inst
            connects[inst] = list(z["connect"])  # type: ignore[arg-type]
            assert connects[inst], f"{inst} connects nowhere"
    for inst, eps in connects.items():
        for ep in eps:
            assert ep in listens, f"{inst} connects to {ep}, which no service listens on"
            assert listens[ep] != inst, f"{inst} connects to itself"
    for inst in ("orbitemu-recorder.service", "orbitemu-dashboard.service"):
        assert sorted(connects[inst]) == sorted([f"tls/{SIM}:7447", f"tls/{CTL}:7447"]), connects[inst]


def test_lab_file_named_by_path_is_the_one_read(prefix: Path, tmp_path: Path) -> None:
    """The configs name /etc/orbitemu/lab.toml; an edit there is what the controller loads (it used to load
    deploy/labs/default.toml whatever the user edited); a name still resolves in deploy/labs/."""
    cfg = load(prefix / "etc/orbitemu/controller_robot_1.toml", ServiceConfig)
    assert cfg.lab == str(prefix / "etc/orbitemu/lab.toml")
    lab_file = Path(cfg.lab)
    original = lab_file.read_text()
    try:
        lab_file.write_text(original.replace("payload_mass_kg = 1.2", "payload_mass_kg = 1.35"))
        assert load_lab(cfg.lab).robot_by_id("robot_1").payload_mass_kg == 1.35
    finally:
        lab_file.write_text(original)
    assert load_lab("default").robot_by_id("robot_1").payload_mass_kg == 1.2
    with pytest.raises(FileNotFoundError, match=r"nowhere\.toml"):
        load_lab(str(tmp_path / "nowhere.toml"))


def test_service_configs_are_strict_and_name_existing_things(prefix: Path) -> None:
    """Every installed service config is strict-valid, its scenario/lab/id exist, its certificate and key too."""
    for f in sorted((prefix / "etc/orbitemu").glob("*.toml")):
        if f.name == "lab.toml":
            continue
        cfg = load(f, ServiceConfig)
        assert Path(cfg.zenoh.config).exists() and Path(cfg.zenoh.certificate).exists(), f
        assert Path(cfg.zenoh.private_key).exists(), f
        lab = load_lab(cfg.lab)
        if f.stem.startswith("controller_"):
            lab.robot_by_id(cfg.id)
        if f.stem.startswith("ftsensor_"):
            lab.sensor_by_id(cfg.id)
    bad = prefix / "bad.toml"
    bad.write_text('[zenoh]\ncertficate = "x"\n')
    with pytest.raises(ConfigError, match="certficate"):
        load(bad, ServiceConfig)


def test_access_control_is_the_lab_rule_set_everywhere() -> None:
    """Both machines' Zenoh files carry exactly `lab_acl` for the shipped lab (default deny), mutual TLS and
    tls endpoints only (there was no authentication and no access control)."""
    want = zenoh.Config()
    want.insert_json5("access_control", json.dumps(lab_acl([("robot_1", "sat1", "ft_1"), ("robot_2", "sat2", "ft_2")])))
    for f in sorted((DEPLOY / "zenoh").glob("*.json5")):
        conf = zenoh.Config.from_file(str(f))
        assert json.loads(conf.get_json("access_control")) == json.loads(want.get_json("access_control")), f
        acl = json.loads(conf.get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True and tls["root_ca_certificate"], f
        assert all(ep.startswith("tls/") for ep in json.loads(conf.get_json("connect/endpoints"))), f
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, f


def test_acl_grants_exactly_the_issue_rules() -> None:
    """Who may put what, read from the rule set: sat states and thrusts only ods; robot R only controller-R;
    sensor S's raw and processed wrench only ftsensor-S; each node its own scenario queryable; the e-stop latch
    the nodes that follow the e-stop; e-stop and the command queries only operators."""
    acl = lab_acl([("robot_1", "sat1", "ft_1"), ("robot_2", "sat2", "ft_2")])
    rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[union-attr,index]
    grants: dict[str, set[tuple[str, str]]] = {}
    for pol in acl["policies"]:  # type: ignore[union-attr]
        for subj in pol["subjects"]:  # type: ignore[index]
            for rid in pol["rules"]:  # type: ignore[index]
                r = rules[rid]
                if r["flows"] == ["ingress"]:
                    grants.setdefault(subj, set()).update((msg, k) for msg in r["messages"] for k in r["key_exprs"])

    def who(msg: str, key: str) -> set[str]:
        """The identities a rule lets send `msg` on `key` (a concrete key, or a rule's own pattern)."""
        return {s for s, g in grants.items() if any(m == msg and (k == key or key_matches(k, key)) for m, k in g)}

    assert who("put", "emu/sat/sat1/state") == who("put", "emu/sat/sat2/thrust") == {"ods"}
    assert who("put", "emu/sat/chaser/state") == who("put", "emu/sat/chaser/thrust") == {"ods"}  # (rendezvous)
    assert who("declare_queryable", "emu/ods/control") == {"ods"}
    # every node answers its own scenario queryable; robot R's approach only its controller
    assert who("declare_queryable", "emu/plan/ods/ods") == {"ods"}
    assert who("declare_queryable", "emu/plan/controller/robot_1") == {"controller-robot_1", "control-host"}
    assert who("declare_queryable", "emu/plan/ftsensor/ft_2") == {"ftsensor-ft_2", "control-host"}
    assert who("declare_queryable", "emu/robot/robot_2/approach") == {"controller-robot_2", "control-host"}
    # the e-stop followers answer the latch and ask it when they start; nobody else does either
    followers = {"ods", "controller-robot_1", "controller-robot_2", "control-host"}
    assert who("declare_queryable", "emu/estop/latched") == who("query", "emu/estop/latched") == followers
    # (control-host: the control computer's four nodes in one process, one session = one identity)
    assert who("put", "emu/robot/robot_2/target") == {"controller-robot_2", "control-host"}
    assert who("put", "emu/robot/robot_1/state") == {"controller-robot_1", "control-host"}
    assert who("put", "emu/ft/ft_1/raw") == who("put", "emu/sat/sat1/wrench") == {"ftsensor-ft_1", "control-host"}
    hosted = {g for name, gs in grants.items() if name.startswith(("controller-", "ftsensor-")) for g in gs}
    assert grants["control-host"] == hosted  # exactly the union of the four: no sat state, no e-stop, no control
    assert who("put", "emu/estop") == {"operators"}
    assert who("query", "emu/ods/control") == who("query", "emu/robot/*/gains") == {"operators"}
    assert who("query", "emu/robot/*/approach") == who("query", "emu/plan/*/*") == {"operators"}
    assert who("declare_subscriber", "emu/**") == {"anyone"}
    subjects = {s["id"]: s for s in acl["subjects"]}  # type: ignore[union-attr,index]
    assert subjects["operators"]["cert_common_names"] == ["dashboard", "operator"]


# ---- systemd -----------------------------------------------------------------------------------------------------


NO_SYSTEMD = "systemd-analyze not installed (.ci/run installs systemd)"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason=NO_SYSTEMD)
def test_units_pass_systemd_analyze_verify(prefix: Path, tmp_path: Path) -> None:
    """Every installed unit verifies clean; a unit with a mistake does not (the check can fail)."""
    units = sorted((prefix / UNIT_DIR).iterdir())
    clean, out = verify_units(units)
    assert clean, out
    broken = tmp_path / "orbitemu-broken.service"
    broken.write_text((prefix / UNIT_DIR / "orbitemu-ods.service").read_text().replace("Type=notify", "Type=notfy"))
    clean, out = verify_units([broken])
    assert not clean and "notfy" in out, out


def test_units_are_hardened_notify_services(prefix: Path) -> None:
    """Type=notify with a watchdog, restart on failure, an unprivileged user, no new privileges, a read-only
    system with only the state and cache directories writable, no capabilities; per-machine targets want every
    instance; the installed command line is the shipped one with the prefix moved."""
    for machine, m in MACHINES.items():
        target = next(u for u in m.units if u.endswith(".target"))
        assert target == f"orbitemu-{machine}.target"
        wants = " ".join(parse_unit(prefix / UNIT_DIR / target)["Unit.Wants"]).split()
        assert sorted(wants) == sorted(m.instances)
        for inst in m.instances:
            unit, i = unit_of(prefix, inst)
            u = parse_unit(unit)
            svc = {k.split(".", 1)[1]: v[-1] for k, v in u.items() if k.startswith("Service.")}
            assert svc["Type"] == "notify" and float(svc["WatchdogSec"]) > 0, inst
            assert svc["Restart"] == "on-failure" and svc["KillSignal"] == "SIGTERM", inst
            assert svc["User"] not in ("", "root", "0") and svc["NoNewPrivileges"] == "yes", inst
            assert svc["ProtectSystem"] == "strict" and svc["CapabilityBoundingSet"] == "", inst
            assert "orbitemu" in u["Service.StateDirectory"] and svc["CacheDirectory"] == "orbitemu", inst
            assert u["Unit.PartOf"] == [target], inst
            shipped = DEPLOY / "systemd" / unit.name
            assert exec_start(unit, i) == exec_start_prefixed(shipped, prefix, i), inst
            argv = exec_start(unit, i)
            assert argv[0] == str(prefix / "opt/orbitemu/bin/orbitemu") and os.access(argv[0], os.X_OK)
            assert argv[1] == unit.name.split("-", 1)[1].split("@")[0].split(".")[0], inst
            if "controller" in inst or "ods" in inst or "ftsensor" in inst:
                assert svc["CPUSchedulingPolicy"] == "fifo", inst
            if svc.get("CPUSchedulingPolicy") == "fifo":  # a real-time service locks its memory (the recorder too)
                assert svc["LimitMEMLOCK"] == "infinity", inst


@pytest.fixture(scope="module")
def one_process_prefix(tmp_path_factory: pytest.TempPathFactory, cert_dir: Path) -> Path:
    """The control computer installed with `--one-process`."""
    p = tmp_path_factory.mktemp("one_process")
    report = Report()
    install("control", p, SIM, CTL, cert_dir, str(ROOT / ".venv/bin/python"), ROOT, "default", report, warm=False,
            one_process=True)
    assert not report.failed
    return p


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason=NO_SYSTEMD)
def test_one_process_unit_verifies_and_hosts_the_control_computers_nodes(one_process_prefix: Path) -> None:
    """`install --machine control --one-process`: one hardened notify unit, clean under systemd-analyze verify,
    whose command line runs `orbitemu host` on exactly the control computer's nodes (both controllers, both
    sensors of the shipped scenario, no ODS) with the `control-host` identity over mutual TLS; `check` passes."""
    from services.host import Selection, parser
    from services.plan import load_plan

    m = ONE_PROCESS["control"]
    unit = one_process_prefix / UNIT_DIR / "orbitemu-control-host.service"
    assert [p.name for p in (one_process_prefix / UNIT_DIR).iterdir()] == list(m.units)
    clean, out = verify_units([unit])
    assert clean, out
    u = parse_unit(unit)
    svc = {k.split(".", 1)[1]: v[-1] for k, v in u.items() if k.startswith("Service.")}
    assert svc["Type"] == "notify" and float(svc["WatchdogSec"]) > 0 and svc["Restart"] == "on-failure"
    assert svc["User"] == "orbitemu" and svc["NoNewPrivileges"] == "yes" and svc["CapabilityBoundingSet"] == ""
    assert svc["CPUSchedulingPolicy"] == "fifo" and svc["LimitMEMLOCK"] == "infinity"
    assert "AF_CAN" in svc["RestrictAddressFamilies"]  # the sensors' SocketCAN
    argv = exec_start(unit)
    assert argv[0] == str(one_process_prefix / "opt/orbitemu/bin/orbitemu") and argv[1] == "host"
    args = parser().parse_args(argv[2:])
    cfg = load(Path(args.config), ServiceConfig)
    plan = load_plan(cfg.scenario, cfg.lab)
    assert Selection(tuple(args.only)).pick(plan.children()) == [
        ("ftsensor", "ft_1"), ("ftsensor", "ft_2"), ("controller", "robot_1"), ("controller", "robot_2")]
    eps = config_endpoints(make_config(zenoh_options(args, cfg)))
    assert eps["mtls"] and eps["access_control"] and eps["identity"].endswith("tls/control-host.crt"), eps
    assert eps["listen"] == [f"tls/{CTL}:7447"] and eps["connect"] == [f"tls/{SIM}:7447"], eps
    report = Report()
    check("control", one_process_prefix, report, reach=False, one_process=True)
    assert not [t for lv, t in report.lines if lv == "FAIL" and "not an address of this machine" not in t], report
    with pytest.raises(ValueError, match="no nodes to combine"):
        install("simulator", one_process_prefix, SIM, CTL, None, "python", ROOT, "default", Report(), warm=False,
                one_process=True)


def exec_start_prefixed(shipped: Path, prefix: Path, instance: str) -> list[str]:
    """The shipped unit's ExecStart with the install prefix substituted (what the two-host test runs)."""
    tmp = prefix / ".shipped.service"
    tmp.write_text(prefixed(prefix, shipped.read_text()))
    try:
        return exec_start(tmp, instance)
    finally:
        tmp.unlink()


# ---- install and check -------------------------------------------------------------------------------------------


def test_install_is_idempotent_and_keeps_the_users_edits(tmp_path: Path, cert_dir: Path) -> None:
    """A second install changes nothing; an edited config is kept (shipped version beside it as .new); the lab
    calibration is never overwritten; the configs are 0640 (at / owned by root:orbitemu)."""
    p = tmp_path / "root"
    _install(p, cert_dir)
    # the services' configs are their group's only (the dashboard's holds its password hash)
    modes = {f.name: f.stat().st_mode & 0o777 for f in (p / "etc/orbitemu").glob("*.toml")}
    assert modes.pop("lab.toml") == 0o644 and modes and set(modes.values()) == {0o640}, modes
    again = _install(p, cert_dir)
    # (but where this machine's interpreter lives: a pyenv build under /root here, named as the services' problem)
    changed = [x for x in again.lines if x[0] != "ok" and "ProtectHome" not in x[1]]
    assert not changed, changed
    cfg = p / "etc/orbitemu/ods.toml"
    cfg.write_text(cfg.read_text().replace(f"tls/{SIM}:7447", f"tls/{SIM}:7500"))
    lab = p / "etc/orbitemu/lab.toml"
    lab.write_text(lab.read_text() + "\n# calibrated 2026-12-17\n")
    third = _install(p, cert_dir)
    assert ("kept", f"{cfg} (edited here; the shipped version is ods.toml.new)") in third.lines
    assert "7500" in cfg.read_text() and "calibrated" in lab.read_text()
    assert (p / "etc/orbitemu/ods.toml.new").exists()


def test_check_names_an_interpreter_or_checkout_the_units_cannot_see(tmp_path: Path) -> None:
    """The units run with ProtectHome=yes and PrivateTmp=yes: a venv made from a Python under /root or /home (pyenv),
    a venv or a checkout there or in /tmp, would start no service. `deploy check` looks at each path as the launcher
    writes it and with its symlinks followed, and names it (FAIL when installed at /). Here `home` stands for the
    hidden directories (the test cannot write to /home)."""
    from services.deploy.install import HIDDEN_FROM_UNITS, _protect_home_hint, launcher_text

    assert {Path("/home"), Path("/root"), Path("/run/user"), Path("/tmp")} <= set(HIDDEN_FROM_UNITS)
    home, opt = tmp_path / "home", tmp_path / "opt"
    (home / "u/.pyenv/bin").mkdir(parents=True)
    (opt / "venv/bin").mkdir(parents=True)
    (home / "u/.pyenv/bin/python3.11").touch()
    (opt / "venv/bin/python").symlink_to(home / "u/.pyenv/bin/python3.11")  # a venv made from a pyenv build
    (opt / "venv/bin/system").symlink_to("/usr/bin/python3")
    (home / "u/venv").symlink_to(opt / "venv")  # a venv reached through a path under home
    launcher = tmp_path / "orbitemu"
    cases = ((opt / "venv/bin/system", opt / "src", "ok"), (opt / "venv/bin/python", opt / "src", "warn"),
             (home / "u/venv/bin/system", opt / "src", "warn"), (opt / "venv/bin/system", home / "u/src", "warn"))
    for python, source, level in cases:
        launcher.write_text(launcher_text(str(python), source))
        got, text = _protect_home_hint(launcher, installed_at_root=False, hidden_dirs=(home,))
        assert got == level, (python, source, text)
        if level != "ok":
            assert "ProtectHome=yes" in text and "/opt/orbitemu/src" in text, text
    assert _protect_home_hint(launcher, installed_at_root=True, hidden_dirs=(home,))[0] == "FAIL"
    launcher.unlink()
    launcher.mkdir()  # not a launcher at all: named, the check goes on
    assert _protect_home_hint(launcher, installed_at_root=True)[0] == "warn"


def test_check_names_what_the_dashboard_and_a_can_sensor_would_stop_on(tmp_path: Path, cert_dir: Path) -> None:
    """Two things a service finds only once systemd starts it: the dashboard on a lab address without a password
    (it refuses to start), and a real sensor's CAN link (missing, not CAN, down, at another bit rate than the lab
    file's: the unprivileged service cannot bring it up, and SocketCAN ignores `can_bitrate`)."""
    from services.deploy.install import _can_link_hint
    from services.interfaces.lab import LabSensor

    p = tmp_path / "root"
    _install(p, cert_dir, "127.0.0.2", "127.0.0.3")
    dash = p / "etc/orbitemu/dashboard.toml"
    dash.write_text(dash.read_text() + '\n[options]\nhost = "192.0.2.10"\n')  # (only written: nothing binds it)
    r = Report()
    check("simulator", p, r, reach=False)
    fails = " | ".join(t for lv, t in r.lines if lv == "FAIL")
    assert "dashboard.toml" in fails and "needs a password" in fails, fails

    # a scenario reading sensor ft_1 over CAN (the lab file puts it on can0, which this machine lacks)
    real = tmp_path / "real_ft1.toml"
    text = (ROOT / "scenarios/collision.toml").read_text()
    sim_ft1 = '[[sensor]]\nid = "ft_1"\nbackend = "sim"'
    assert sim_ft1 in text
    real.write_text(text.replace(sim_ft1, sim_ft1.replace('"sim"', '"can"')))
    ft1 = p / "etc/orbitemu/ftsensor_ft_1.toml"
    ft1.write_text(ft1.read_text().replace('scenario = "collision"', f'scenario = "{real}"'))
    r = Report()
    check("control", p, r, reach=False)
    assert any(lv == "FAIL" and "sensor ft_1: no CAN link can0" in t for lv, t in r.lines), r.lines

    lab = LabSensor(id="ft_1", robot="robot_1", can_channel="can7", can_bitrate=1_000_000)
    assert _can_link_hint("ft_1", None)[0] == "FAIL"
    assert _can_link_hint("ft_1", LabSensor(id="ft_1", robot="robot_1", can_interface="slcan"))[0] == "warn"
    # the machine's own links, read with iproute2: none called orbnocan7, and lo is no CAN link
    level, text = _can_link_hint("ft_1", LabSensor(id="ft_1", robot="robot_1", can_channel="orbnocan7"))
    assert level == "FAIL" and "no CAN link orbnocan7" in text and "80-orbitemu-can.network" in text, text
    level, text = _can_link_hint("ft_1", LabSensor(id="ft_1", robot="robot_1", can_channel="lo"))
    assert level == "FAIL" and "loopback link, not CAN" in text, text

    # a CAN link as `ip -d -j link show` reports one (iproute2's JSON; no CAN adapter or vcan module here)
    def link(flags: list[str], bitrate: int) -> dict[str, object]:
        timing = {"bitrate": bitrate, "sample_point": "0.875"}
        return {"ifname": "can7", "flags": flags, "link_type": "can",
                "linkinfo": {"info_kind": "can", "info_data": {"state": "ERROR-ACTIVE", "bittiming": timing}}}

    assert _can_link_hint("ft_1", lab, lambda _n: link(["NOARP", "UP", "LOWER_UP", "ECHO"], 1_000_000))[0] == "ok"
    assert _can_link_hint("ft_1", lab, lambda _n: link(["NOARP", "ECHO"], 1_000_000))[0] == "FAIL"
    level, text = _can_link_hint("ft_1", lab, lambda _n: link(["NOARP", "UP", "LOWER_UP", "ECHO"], 500_000))
    assert level == "warn" and "500000 bit/s" in text, text


def test_allows_reads_a_rule_set_as_zenoh_does() -> None:
    """`acl.allows`, which `deploy check` uses: access control off lets everything through, a deny beats an allow,
    a rule without flows applies to ingress too, the default permission decides when nothing matches."""
    import copy

    from services.deploy.acl import allows

    acl = lab_acl([("robot_1", "sat1", "ft_1"), ("robot_2", "sat2", "ft_2")])
    assert allows(acl, "ods", "put", "emu/sat/chaser/state") and not allows(acl, "ftsensor-ft_1", "put", "emu/estop")
    assert not allows(acl, "ftsensor-ft_1", "put", "emu/sat/sat2/wrench")
    assert allows(acl, "anyone-at-all", "declare_subscriber", "emu/robot/robot_1/state")
    off = copy.deepcopy(acl)
    off["enabled"] = False
    assert allows(off, "ftsensor-ft_1", "put", "emu/estop")
    deny = copy.deepcopy(acl)
    deny["rules"].append({"id": "no", "permission": "deny", "flows": None, "messages": ["put"],  # type: ignore[attr-defined]
                          "key_exprs": ["emu/sat/sat1/state"]})
    deny["policies"].append({"id": "p", "rules": ["no"], "subjects": ["anyone"]})  # type: ignore[attr-defined]
    assert not allows(deny, "ods", "put", "emu/sat/sat1/state") and allows(deny, "ods", "put", "emu/sat/sat2/state")
    lax = copy.deepcopy(acl)
    lax["default_permission"] = "allow"
    assert allows(lax, "ftsensor-ft_1", "put", "emu/anything")


def test_check_passes_on_a_good_install_and_names_each_problem(tmp_path: Path, cert_dir: Path) -> None:
    """`deploy check` is clean on a fresh install (addresses on loopback so the listeners are local) and fails
    naming the file when a certificate is missing, has another identity's name, or a unit is missing."""
    p = tmp_path / "root"
    _install(p, cert_dir, "127.0.0.2", "127.0.0.3")
    for machine in MACHINES:
        r = Report()
        check(machine, p, r, reach=False)
        assert not r.failed, [x for x in r.lines if x[0] == "FAIL"]
        assert any(lv == "ok" and "access control is this version's lab rules" in t for lv, t in r.lines), r.lines
        assert any(lv == "ok" and "every sensor's wrench of" in t for lv, t in r.lines), r.lines
    # a scenario mounting sensor ft_1 on a satellite the rules do not name for it: its contact would be refused
    renamed = tmp_path / "client.toml"
    renamed.write_text((ROOT / "scenarios/collision.toml").read_text().replace('id = "sat1"', 'id = "client"'))
    ft1 = p / "etc/orbitemu/ftsensor_ft_1.toml"
    ft1.write_text(ft1.read_text().replace('scenario = "collision"', f'scenario = "{renamed}"'))
    r = Report()
    check("control", p, r, reach=False)
    assert any(lv == "warn" and "client: ftsensor-ft_1 on emu/sat/client/wrench" in t for lv, t in r.lines), r.lines
    # rules of an older version kept in an edited file: named (they refused the approach and the e-stop recall)
    zen = p / "etc/orbitemu/zenoh/simulator-pc.json5"
    zen.write_text(zen.read_text().replace('"emu/robot/robot_1/approach",', "", 1))
    r = Report()
    check("simulator", p, r, reach=False)
    assert any(lv == "warn" and "access control differs" in t for lv, t in r.lines), r.lines
    tls = p / "etc/orbitemu/tls"
    shutil.copyfile(tls / "ods.crt", tls / "recorder.crt")
    (tls / "dashboard.key").unlink()
    (p / UNIT_DIR / "orbitemu-ods.service").unlink()
    r = Report()
    check("simulator", p, r, reach=False)
    fails = " | ".join(t for lv, t in r.lines if lv == "FAIL")
    assert "recorder.crt: common name 'ods', expected 'recorder'" in fails, fails
    assert "dashboard.crt or its key missing" in fails and "orbitemu-ods.service missing" in fails, fails


# ---- live: the recorder's unit records the ODS over mutual TLS ---------------------------------------------------


@pytest.mark.live
def test_recorder_started_by_its_unit_records_the_ods(tmp_path: Path) -> None:
    """ODS and recorder started with exactly their installed units' command lines (addresses 127.0.0.2/3 on
    loopback, mutual TLS, access control): the recorder connects through the files as shipped and its recording
    holds the ODS's status and satellite states (it used to record nothing)."""
    sim, ctl = "127.0.0.2", "127.0.0.3"
    cdir = tmp_path / "certs"
    certs.make_lab_certs(cdir, certs.lab_identities(["robot_1", "robot_2"], ["ft_1", "ft_2"], sim, ctl))
    p = tmp_path / "root"
    _install(p, cdir, sim, ctl)
    procs: list[subprocess.Popen[bytes]] = []
    logs: dict[str, Path] = {}
    try:
        for inst in ("orbitemu-recorder.service", "orbitemu-ods.service"):
            unit, i = unit_of(p, inst)
            logs[inst] = tmp_path / f"{inst}.log"
            env = {**os.environ, **environment(unit, i)}
            with open(logs[inst], "wb") as out:
                procs.append(subprocess.Popen(exec_start(unit, i), stdout=out, stderr=subprocess.STDOUT, env=env,
                                              cwd=working_directory(unit, i) or None, start_new_session=True))
        wait_until(lambda: "peer_identity=ods" in logs["orbitemu-recorder.service"].read_text(), 120,
                   "the recorder's mutually authenticated link to the ods")
        # watch as the operator (the recorder's own status says how much it wrote): 500 messages written after
        # the first satellite state seen
        etc = p / "etc/orbitemu"
        seen: dict[str, int] = {}

        def on_sample(x: zenoh.Sample) -> None:
            k = str(x.key_expr)
            if k == "emu/sat/sat1/state":
                seen.setdefault("sat", 1)
            elif k == "emu/status/recorder/recorder":
                written = int(json.loads(x.payload.to_bytes())["details"]["written"])
                if "sat" in seen:
                    seen.setdefault("base", written)
                    seen["written"] = written - seen["base"]

        with zenoh.open(make_config(ZenohOptions(
                config_file=str(etc / "zenoh/simulator-pc.json5"), listen=(f"tls/{sim}:0",),
                tls_certificate=str(etc / "tls/operator.crt"), tls_private_key=str(etc / "tls/operator.key")))) as s:
            s.declare_subscriber("emu/**", on_sample)
            wait_until(lambda: seen.get("written", 0) >= 500, 120, "the recorder writing the ODS's messages")
    finally:
        for pr in procs:
            if pr.poll() is None:
                os.killpg(pr.pid, signal.SIGTERM)
        for pr in procs:
            try:
                pr.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(pr.pid, signal.SIGKILL)
                pr.wait(5)
    runs = list((p / "var/lib/orbitemu/runs").glob("run-*.mcap"))
    assert len(runs) == 1, (runs, logs["orbitemu-recorder.service"].read_text()[-2000:])
    keys = {k for _, k, _, _ in raw_messages(runs[0])}
    assert "emu/status/ods/ods" in keys and "emu/sat/sat1/state" in keys, keys
    assert "access_control=True" in logs["orbitemu-ods.service"].read_text()
