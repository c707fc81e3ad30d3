"""The shared layer: messages, key registry, JSON Schemas, strict TOML loading, the pure-core import rule.

Truths: round trips (decode(encode(x)) == x), JSON Schema validation of real encoded messages (jsonschema),
Foxglove's published field names, and a table of bad scenario files each failing with its own message.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import jsonschema
import msgspec
import pytest

from services.interfaces import codec
from services.interfaces import messages as m
from services.interfaces.keys import Keys, check_id
from services.interfaces.lab import load_lab
from services.interfaces.scenario import list_scenarios, load_scenario
from services.interfaces.tomlconfig import ConfigError, loads
from services.runtime.bus import key_matches

ROOT = Path(__file__).resolve().parents[2]


def sample(typ: type[msgspec.Struct]) -> msgspec.Struct:
    """A fully populated instance of a message type (every field non-default where it can be)."""
    t = m.Time(sec=5, nsec=7)
    v = m.Vector3(1.0, -2.0, 3.5)
    q = m.Quaternion(0.0, 0.0, 0.70710678, 0.70710678)
    pose = m.Pose(position=v, orientation=q)
    tw = m.Twist(linear=v, angular=v)
    w = m.Wrench(force=v, torque=v)
    return {
        m.SatelliteState: lambda: m.SatelliteState(timestamp=t, sat_id="sat1", scenario_time_s=1.5,
                                                   run_state="running", pose=pose, twist=tw, applied_wrench=w,
                                                   wrench_stale=True, wrench_stamp=t),
        m.Thrust: lambda: m.Thrust(timestamp=t, sat_id="chaser", target_id="target", scenario_time_s=10.1,
                                   period_s=0.1, phase="approach", force=v, force_body=v, commanded_impulse=v,
                                   delta_v_used_mps=0.05, reference_error=v, arrival_error=v),
        m.ContactWrench: lambda: m.ContactWrench(timestamp=t, sat_id="s", sensor_id="f", wrench=w, faulty=True,
                                                 fault="x", source_stamp=t),
        m.RawWrench: lambda: m.RawWrench(timestamp=t, sensor_id="f", backend="can", wrench=w, status_word=3,
                                         status=["watchdog_reset"], faulty=True, saturated=True, frame_id="sensor/f"),
        m.RobotState: lambda: m.RobotState(timestamp=t, robot_id="r", sat_id="s", q=[0.1] * 6, dq=[0.2] * 6,
                                           q_cmd=[0.3] * 6, tcp_base=pose, tcp_R=pose, tcp_twist_R=tw,
                                           mode="holding", hold_reason="estop", position_error_m=0.1,
                                           rotation_error_rad=0.2, cycle=4, overruns=1, target_stamp=t,
                                           latency_s=0.003),
        m.RobotTarget: lambda: m.RobotTarget(timestamp=t, robot_id="r", pose=pose, twist=tw, source_stamp=t),
        m.EStop: lambda: m.EStop(timestamp=t, engaged=True, source="dashboard", reason="test"),
        m.ServiceStatus: lambda: m.ServiceStatus(timestamp=t, service="ods", id="ods", state="running",
                                                 details={"a": 1, "b": "x", "c": True, "d": 0.5}),
        m.FrameTransform: lambda: m.FrameTransform(timestamp=t, parent_frame_id="R", child_frame_id="sat/s",
                                                   translation=v, rotation=q),
        m.OdsControlRequest: lambda: m.OdsControlRequest(command="load", scenario="collision"),
        m.OdsControlReply: lambda: m.OdsControlReply(ok=True, state="loaded", message="m", scenario="c"),
        m.GainsRequest: lambda: m.GainsRequest(op="set", p_trans=2.0, iterations=3),
        m.GainsReply: lambda: m.GainsReply(ok=True, gains=m.Gains(1, 2, 3, 4, 5, 6)),
        m.SensorCommandRequest: lambda: m.SensorCommandRequest(command="push", magnitude_n=1.0, duration_s=0.2),
        m.SensorCommandReply: lambda: m.SensorCommandReply(ok=False, message="no"),
        m.PlanRequest: lambda: m.PlanRequest(op="load", scenario="collision"),
        m.PlanReply: lambda: m.PlanReply(ok=True, service="ods", id="ods", scenario="c", scenario_hash="0123"),
        m.ApproachRequest: lambda: m.ApproachRequest(op="start", speed_fraction=0.2),
        m.ApproachReply: lambda: m.ApproachReply(ok=True, state="approaching", message="m", progress=0.5,
                                                 duration_s=4.0, distance_m=0.1),
    }[typ]()


@pytest.mark.parametrize("typ", m.ALL_MESSAGES, ids=lambda t: t.__name__)
def test_every_message_round_trips_and_matches_its_schema(typ: type[msgspec.Struct]) -> None:
    """decode(encode(x)) == x, and the encoded JSON validates against the exported JSON Schema."""
    x = sample(typ)
    data = codec.encode(x)
    assert codec.decode(data, typ) == x
    schema = codec.json_schema(typ)
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(json.loads(data), schema)
    assert schema["title"] == typ.SCHEMA  # type: ignore[attr-defined]
    if "timestamp" in schema.get("required", []):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**json.loads(data), "timestamp": "yesterday"}, schema)


def test_foxglove_field_names() -> None:
    """Poses use Foxglove's names (position {x,y,z}, orientation {x,y,z,w}); FrameTransform is Foxglove's."""
    s = json.loads(codec.encode(sample(m.FrameTransform)))
    assert set(s) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert set(s["rotation"]) == {"x", "y", "z", "w"} and set(s["timestamp"]) == {"sec", "nsec"}
    assert m.FrameTransform.SCHEMA == "foxglove.FrameTransform"
    p = json.loads(codec.encode(sample(m.SatelliteState)))["pose"]
    assert set(p) == {"position", "orientation"} and set(p["orientation"]) == {"x", "y", "z", "w"}


def test_malformed_payloads_are_rejected() -> None:
    """Wrong types, missing fields and non-JSON raise DecodeError (a ValueError), never reach the node."""
    for bad in (b"{", b'{"command": 3}', b"[]", b'{"sat_id": "x"}'):
        with pytest.raises(ValueError):
            codec.decode(bad, m.OdsControlRequest if b"command" in bad else m.SatelliteState)


def test_key_registry() -> None:
    """Every key of the architecture table, the message type behind each channel, liveliness parsing."""
    k = Keys("lab7/emu")
    assert k.sat_state("sat1") == "lab7/emu/sat/sat1/state"
    assert k.robot_gains("r") == "lab7/emu/robot/r/gains" and k.ods_control == "lab7/emu/ods/control"
    assert k.message_type("lab7/emu/sat/a/wrench") is m.ContactWrench
    assert k.message_type("lab7/emu/robot/a/target") is m.RobotTarget
    assert k.message_type("lab7/emu/ft/a/raw") is m.RawWrench
    assert k.sat_thrust("c") == "lab7/emu/sat/c/thrust" and k.message_type(k.sat_thrust("c")) is m.Thrust
    assert k.message_type("lab7/emu/ods/control") is None and k.message_type("other/sat/a/state") is None
    assert k.parse_alive("lab7/emu/alive/controller/robot_1") == ("controller", "robot_1")
    assert k.parse_alive("lab7/emu/status/controller/robot_1") is None
    with pytest.raises(ValueError, match="Zenoh key chunk"):
        check_id("sat/1")
    with pytest.raises(ValueError):
        Keys("emu/*")


def test_key_matching_follows_zenoh() -> None:
    """`*` is one chunk, `**` any number of chunks (the in-process bus must route like Zenoh)."""
    assert key_matches("emu/**", "emu/sat/a/state")
    assert key_matches("emu/sat/*/state", "emu/sat/a/state")
    assert not key_matches("emu/sat/*/state", "emu/sat/a/b/state")
    assert key_matches("emu/**/state", "emu/sat/a/state") and key_matches("emu/estop", "emu/estop")
    assert not key_matches("emu/sat/a/state", "emu/sat/a/wrench")


def test_shipped_scenarios_and_lab_load() -> None:
    """The shipped files are valid and say what the paper says (Table 1, 1/2000 torque scale, 800 km)."""
    assert {"free_floating", "collision"} <= set(list_scenarios())
    for name in ("free_floating", "collision"):
        sc = load_scenario(name)
        assert sc.orbit.altitude_m == 800e3 and sc.ods.torque_scale == 0.0005
        from services.plan import load_plan

        for cp in load_plan(name).controllers.values():  # the gains in force: file values over core defaults
            g, vm = cp.solver.gains, cp.solver.vfdm.virtual
            assert (g.p_translation, g.p_rotation, g.d_translation, g.d_rotation) == (10.0, 1.0, 0.0, 0.0)
            assert (vm.end_effector_mass_kg, vm.link_mass_kg, vm.link_inertia_ratio) == (1.0, 0.01, 1e-6)
        load_lab(sc.lab)
    assert len(load_scenario("collision").satellite) == 2


GOOD = """
[[satellite]]
id = "sat1"
robot = "r1"
sensor = "f1"
[[robot]]
id = "r1"
[[sensor]]
id = "f1"
"""

BAD_SCENARIOS = [
    ("unknown top-level key", '[orbt]\naltitude_m = 1.0\n' + GOOD, "orbt", "unknown key"),
    ("unknown nested key", GOOD + '[ods]\nstep = 0.001\n', "ods.step", "unknown key"),
    ("wrong type", '[orbit]\naltitude_m = "high"\n' + GOOD, "orbit.altitude_m", "Expected `float`"),
    ("negative mass", GOOD.replace('id = "sat1"', 'id = "sat1"\nmass_kg = -1.0'), "satellite[0].mass_kg", "> 0"),
    ("non-unit quaternion", GOOD.replace('id = "sat1"', 'id = "sat1"\norientation_xyzw = [0.0, 0.0, 0.0, 2.0]'),
     "satellite[0].orientation_xyzw", "unit quaternion"),
    ("short vector", GOOD.replace('id = "sat1"', 'id = "sat1"\nposition_m = [1.0, 2.0]'),
     "satellite[0].position_m", "length 3"),
    ("non-finite velocity", GOOD.replace('id = "sat1"', 'id = "sat1"\nvelocity_mps = [nan, 0.0, 0.0]'),
     "satellite[0].velocity_mps", "finite"),
    ("negative push duration", GOOD + '[[satellite.push]]\nt_s = 1.0\nduration_s = -0.5\n',
     "satellite[0].push[0].duration_s", "> 0"),
    ("unknown robot", GOOD.replace('robot = "r1"', 'robot = "r9"'), "satellite", "is not a [[robot]] id"),
    ("duplicate ids", GOOD + '[[satellite]]\nid = "sat1"\n', "satellite", "duplicate"),
    ("bad id", GOOD.replace('id = "sat1"', 'id = "sat 1"'), "satellite[0].id", "Zenoh key chunk"),
    ("no satellite", "[orbit]\naltitude_m = 800e3\n", "satellite", "at least one"),
    ("bad variant", GOOD + '[robot.gains]\nvariant = "fast"\n', "robot[0].gains.variant",
     "allowed: 'paper', 'accumulating'"),
    ("restitution > 1", GOOD + '[contact]\nrestitution = 1.5\n', "contact.restitution", "< 1.0"),
    ("loop/step mismatch", GOOD + '[ods]\nstep_s = 0.0007\n', "ods.loop_hz", "whole number"),
    ("workspace box inverted", GOOD + '[robot.safety]\nworkspace_min_m = [1.0, 0.0, 0.0]\n'
     'workspace_max_m = [0.0, 1.0, 1.0]\n', "robot[0].safety.workspace_max_m", "must exceed"),
    ("not TOML", "[[satellite]\nid=", "", "not valid TOML"),
]


@pytest.mark.parametrize(("case", "text", "key", "reason"), BAD_SCENARIOS, ids=[c[0] for c in BAD_SCENARIOS])
def test_bad_scenario_files_fail_with_their_own_message(case: str, text: str, key: str, reason: str) -> None:
    """Each bad file fails naming the file, the dotted key and what is allowed."""
    from services.interfaces.scenario import Scenario

    with pytest.raises(ConfigError) as exc:
        loads(text, Scenario, file=f"bad/{case}.toml")
    err = exc.value
    assert err.file == f"bad/{case}.toml"
    assert err.key == key, str(err)
    assert reason in err.reason, str(err)
    assert str(err).startswith(f"bad/{case}.toml: ")


def test_good_minimal_scenario_takes_the_paper_defaults() -> None:
    from services.interfaces.scenario import Scenario

    sc = loads(GOOD, Scenario)
    assert sc.satellite[0].size_m == (0.2, 0.2, 0.1) and sc.ods.publish_hz == 100.0


ALLOWED_IN_CORE = {"numpy", "pinocchio", "numba", "services"}


def test_pure_cores_import_no_io() -> None:
    """services/core imports only the standard library, numpy, pinocchio, numba (compiled kernels) and other core
    modules."""
    import sys

    stdlib = set(sys.stdlib_module_names)
    for path in sorted((ROOT / "services" / "core").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                assert top in stdlib or top in ALLOWED_IN_CORE, f"{path.name} imports {name}"
                if top == "services":
                    assert name.startswith("services.core"), f"{path.name} imports {name} (not a core module)"
                assert top not in {"socket", "subprocess", "threading", "asyncio"}, f"{path.name}: {name} is I/O"
