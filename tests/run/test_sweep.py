"""`orbitemu sweep` (issue 18): grid parsing and strict keys, point scenarios, and a 3×3 collision grid of
approach speed × restitution on 2 parallel jobs, end to end through real `simulate` processes.

Truths: the scenario's own coefficient of restitution (the measured one equals each point's setting within
±0.02: at these closing speeds the contact model's restitution holds to ~0.015, the residue being the sensors'
0.05 N deadband cutting the force's tails), the approach speed set on the grid, and determinism (the same point
run again gives the same metrics, bit for bit).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgspec
import pytest

from services.interfaces.scenario import Scenario, load_scenario
from services.interfaces.tomlconfig import ConfigError
from services.sweep import main, read_table
from services.sweep_grid import base_document, build_axes, grid_points, parse_values, point_scenario


def test_values_lists_ranges_and_toml_values() -> None:
    assert parse_values("0.2,0.5,0.8") == [0.2, 0.5, 0.8]
    assert parse_values("0:1:5") == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_values("[0.1, 0, 0],[0.2,0,0]") == [[0.1, 0, 0], [0.2, 0, 0]]
    assert parse_values("ods,actual") == ["ods", "actual"]
    assert parse_values("true") == [True]
    with pytest.raises(ValueError, match="start:stop:n"):
        parse_values("0:1:x")


def test_grid_is_the_product_with_linked_keys_and_seeds() -> None:
    axes = build_axes([("set", "satellite[0].velocity_mps[0]=-0.02,-0.04"),
                       ("with", "satellite[sat2].velocity_mps[0]=0.02,0.04"),
                       ("set", "contact.restitution=0.2:0.8:3")])
    pts = grid_points(axes, seeds=2)
    assert len(pts) == 2 * 3 * 2
    assert dict(pts[0].settings) == {"satellite[0].velocity_mps[0]": -0.02, "satellite[sat2].velocity_mps[0]": 0.02,
                                     "contact.restitution": 0.2}
    assert [p.seed for p in pts[:2]] == [0, 1]
    assert dict(pts[-1].settings)["satellite[sat2].velocity_mps[0]"] == 0.04
    with pytest.raises(ValueError, match="has 3 values"):
        build_axes([("set", "contact.restitution=0.2,0.3"), ("with", "contact.exponent=1,1.5,2")])
    with pytest.raises(ValueError, match="needs a --set"):
        build_axes([("with", "contact.exponent=1")])


def test_point_scenario_without_settings_is_the_scenario_itself() -> None:
    """Writing the full document back as TOML loses nothing: it validates to an equal Scenario."""
    for name in ("collision", "free_floating"):
        path, doc = base_document(name)
        _, sc = point_scenario(doc, grid_points([])[0], str(path))
        assert msgspec.to_builtins(sc) == msgspec.to_builtins(load_scenario(name))


@pytest.mark.parametrize(("assignment", "key", "reason"), [
    ("contact.restitutio=0.3", "contact.restitutio", "unknown key"),
    ("contact.restitution=1.5", "contact.restitution", "< 1.0"),
    ("satellite[2].mass_kg=1", "satellite[2]", "out of range"),
    ("satellite[sat9].mass_kg=1", "satellite[sat9]", "no entry with id 'sat9'"),
    ("satellite[0].velocity_mps=0.1", "satellite[0].velocity_mps", "Expected `array`"),
    ("ods.loop_hz=333", "ods.loop_hz", "whole number of steps"),
    ("contact.pose_source=somewhere", "contact.pose_source", "allowed: 'actual', 'ods'"),
    ("ods.time_scale=10", "ods.time_scale", "only for contact-free scenarios"),  # the plan's decision
])
def test_bad_keys_and_values_are_refused_naming_the_dotted_key(assignment: str, key: str, reason: str) -> None:
    path, doc = base_document("collision")
    with pytest.raises(ConfigError) as err:
        point_scenario(doc, grid_points(build_axes([("set", assignment)]))[0], str(path))
    assert err.value.key == key and reason in err.value.reason, str(err.value)


def test_cli_refuses_a_bad_key_before_running_anything(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["collision", "--set", "contact.restitutio=0.2,0.3", "--jobs", "1", "--out", str(tmp_path / "s")])
    assert rc == 2
    assert "contact.restitutio: unknown key" in capsys.readouterr().err
    assert not (tmp_path / "s" / "points").exists()


SPEEDS = (0.04, 0.05, 0.06)   # each satellite's speed towards the other [m/s]: closing 0.08, 0.10, 0.12
RESTITUTIONS = (0.2, 0.5, 0.8)
DURATION_S = 3.2              # contact starts after at most 0.2 m / 0.08 m/s = 2.5 s and lasts < 0.1 s


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "grid"
    rc = main(["collision",
               "--set", "satellite[sat1].velocity_mps[0]=" + ",".join(f"{-v}" for v in SPEEDS),
               "--with", "satellite[sat2].velocity_mps[0]=" + ",".join(f"{v}" for v in SPEEDS),
               "--set", "contact.restitution=" + ",".join(map(str, RESTITUTIONS)),
               "--jobs", "2", "--duration", str(DURATION_S), "--out", str(out)])
    assert rc == 0
    return out


def test_3x3_collision_grid_measures_each_points_restitution(grid: Path) -> None:
    rows = read_table(grid / "sweep.csv")
    assert len(rows) == 9
    seen = set()
    for row in rows:
        assert row["status"] == "ok", row
        v, e = -float(row["satellite[sat1].velocity_mps[0]"]), float(row["contact.restitution"])
        seen.add((v, e))
        assert abs(float(row["restitution"]) - e) <= 0.02, row
        assert float(row["expected_restitution"]) == e
        # the ODS's approach speed is the set one (the satellites fly free until contact)
        assert float(row["approach_speed_mps"]) == pytest.approx(2 * v, rel=1e-3)
        assert float(row["peak_force_n"]) > 0 and float(row["impulse_ns"]) > 0
        assert math.isfinite(float(row["tracking_pos_rms_m"]))
        assert row["captured"] == "no"
        name = f"point_{int(row['point']):04d}_seed0"
        assert (grid / "points" / f"{name}.mcap").stat().st_size > 0
    assert seen == {(v, e) for v in SPEEDS for e in RESTITUTIONS}
    assert (grid / "restitution.png").stat().st_size > 0
    # the impulse grows with the approach speed at a fixed restitution (J = m_red (1 + e) v_closing)
    for e in RESTITUTIONS:
        j = [float(r["impulse_ns"]) for r in sorted(rows, key=lambda r: -float(r["satellite[sat1].velocity_mps[0]"]))
             if float(r["contact.restitution"]) == e]
        assert j == sorted(j)


def test_same_point_again_gives_identical_metrics(grid: Path, tmp_path: Path) -> None:
    """Point 4 (middle speed, e = 0.5) again in a sweep of its own: the same metrics, bit for bit."""
    out = tmp_path / "again"
    rc = main(["collision", "--set", f"satellite[sat1].velocity_mps[0]={-SPEEDS[1]}",
               "--with", f"satellite[sat2].velocity_mps[0]={SPEEDS[1]}", "--set", f"contact.restitution={0.5}",
               "--jobs", "1", "--duration", str(DURATION_S), "--out", str(out), "--no-record"])
    assert rc == 0
    first = json.loads((grid / "points" / "point_0004_seed0.json").read_text())
    again = json.loads((out / "points" / "point_0000_seed0.json").read_text())
    assert first["metrics"] == again["metrics"]
    assert first["messages"] == again["messages"]
    a, b = read_table(grid / "sweep.csv")[4], read_table(out / "sweep.csv")[0]
    assert {k: a[k] for k in ("restitution", "impulse_ns", "peak_force_n", "tracking_pos_rms_m")} == \
           {k: b[k] for k in ("restitution", "impulse_ns", "peak_force_n", "tracking_pos_rms_m")}
    assert isinstance(load_scenario(out / "points" / "point_0000.toml"), Scenario)


def test_sweep_of_docking_approach_speed_reports_capture(tmp_path: Path) -> None:
    """Closing at 0.02 m/s is inside the docking envelope (≤ 0.03 m/s): captured; at 0.04 m/s it is not."""
    out = tmp_path / "dock"
    rc = main(["docking", "--set", "satellite[sat1].velocity_mps[0]=-0.01,-0.02",
               "--with", "satellite[sat2].velocity_mps[0]=0.01,0.02", "--jobs", "2", "--duration", "6",
               "--out", str(out), "--no-record", "--metric", "captured"])
    assert rc == 0
    rows = read_table(out / "sweep.csv")
    assert [r["captured"] for r in rows] == ["yes", "no"]
    assert (out / "captured.png").stat().st_size > 0
