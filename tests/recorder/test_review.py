"""`orbitemu review`: figures written and not empty, metrics saved, channels exported, simulate comparison.

Truth: a synthetic two-satellite collision written with the RecordingWriter, whose restitution (0.2) and
tracking error (a constant 2 mm lag on x) are known; the metrics computed in memory from the same messages
(the route `orbitemu simulate` takes) stored as `orbitemu.simulate_metrics`; PNG pixel statistics.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from services.interfaces import messages as m
from services.recorder import metrics as mt
from services.recorder.reading import inputs_from_messages
from services.recorder.review import main as review_main
from services.recorder.writer import SIMULATE_METRICS_METADATA, RecordingWriter, attachments_for

ROOT = Path(__file__).resolve().parents[2]
E = 0.2


def synthetic_collision(dt: float = 0.01, duration: float = 4.0) -> list[tuple[str, msgspec.Struct, int]]:
    """Two 1 kg satellites at ±0.04 m/s along x, a half-sine impulse of μ(1+e)·0.08 at t = 2 s over 0.1 s;
    robots follow with x + 2 mm; robot_1 holds (stale_target) for 0.3 s at t = 3 s."""
    J, T, tc = 0.5 * (1 + E) * 0.08, 0.1, 2.0
    F0 = J * math.pi / (2 * T)
    out = []
    for k in range(int(duration / dt)):
        t = k * dt
        ns = round(t * 1e9)
        stamp = m.Time.from_ns(ns)
        f = F0 * math.sin(math.pi * (t - tc) / T) if tc <= t <= tc + T else 0.0
        Jt = 0.0 if t < tc else (J if t > tc + T else J / 2 * (1 - math.cos(math.pi * (t - tc) / T)))
        # positions: integrate the velocity exactly enough with the closed-form impulse (small dt)
        for sid, sign, rid, fid in (("sat1", 1.0, "robot_1", "ft_1"), ("sat2", -1.0, "robot_2", "ft_2")):
            v = -sign * 0.04 + sign * Jt
            x = sign * 0.2 - sign * 0.04 * t + sign * (0.0 if t < tc else J * (t - tc - T / 2) if t > tc + T else 0.0)
            pose = m.Pose(m.Vector3(x, 0.0, 0.0), m.IDENTITY_Q)
            tw = m.Twist(m.Vector3(v, 0.0, 0.0), m.ZERO3)
            wr = m.Wrench(m.Vector3(sign * f, 0.0, 0.0), m.ZERO3)
            out.append((f"emu/sat/{sid}/state", m.SatelliteState(stamp, sid, t, "running", pose, tw, wr), ns))
            out.append((f"emu/sat/{sid}/wrench", m.ContactWrench(stamp, sid, fid, wr), ns))
            hold = rid == "robot_1" and 3.0 <= t < 3.3
            tcp = m.Pose(m.Vector3(x + 0.002, 0.0, 0.0), m.IDENTITY_Q)
            rs = m.RobotState(stamp, rid, sid, [0.0] * 6, [0.0] * 6, [0.0] * 6, tcp, tcp, tw,
                              "holding" if hold else "tracking", "stale_target" if hold else "", 0.002, 0.0, k, 0,
                              latency_s=0.003)
            out.append((f"emu/robot/{rid}/state", rs, ns))
    return out


def _png_ok(path: Path) -> None:
    import matplotlib.image as mpimg

    assert path.exists() and path.stat().st_size > 10_000, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    gray = img[..., :3].mean(axis=2)
    assert gray.std() > 0.02, f"{path} looks blank"
    assert (gray < 0.5).mean() > 0.002, f"{path} has almost no dark pixels (no lines?)"


def test_review_figures_metrics_csv_and_simulate_comparison(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Truth: restitution 0.2 (closed-form impulse), position error 2 mm everywhere, one hold of robot_1 for
    0.3 s; the review's flat metrics equal the in-memory ones stored as simulate metadata; four non-blank PNGs;
    one CSV per channel whose rows equal the message count."""
    items = synthetic_collision()
    sim = mt.compute_metrics(inputs_from_messages(items, expected_restitution=E)).flat()
    path = tmp_path / "run.mcap"
    with RecordingWriter(path, attachments=attachments_for(ROOT / "scenarios/collision.toml"), environment=False) as w:
        for key, msg, ns in items:
            w.write_msg(key, msg, ns)
        w.add_metadata(SIMULATE_METRICS_METADATA, {k: repr(v) for k, v in sim.items()})
    out = tmp_path / "review"
    assert review_main([str(path), "--out", str(out), "--csv"]) == 0
    printed = capsys.readouterr().out
    assert "restitution" in printed and "DIFFERS" not in printed
    for name in ("forces", "velocity", "position", "isochronous_error"):
        _png_ok(out / f"{name}.png")
    summary = json.loads((out / "metrics.json").read_text())
    flat = summary["flat"]
    assert flat["collision0.restitution"] == pytest.approx(E, abs=0.01)
    assert flat["sat1.pos_rms_m"] == pytest.approx(0.002, abs=1e-9)
    assert flat["sat2.pos_max_m"] == pytest.approx(0.002, abs=1e-9)
    assert flat["robot_1.holds"] == 1 and flat["robot_1.hold_time_s"] == pytest.approx(0.3, abs=0.011)
    assert summary["expected_restitution"] == E
    comp = summary["simulate_comparison"]
    assert len(comp) >= len(sim) - 2 and all(v["match"] for v in comp.values())
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["metric"] for r in rows} >= {"sat1.pos_rms_m", "collision0.restitution"}
    chan = out / "channels" / "emu__sat__sat1__state.csv"
    with open(chan) as f:
        table = list(csv.DictReader(f))
    assert len(table) == 400 and "pose.position.x" in table[0]
    assert float(table[10]["pose.position.x"]) == pytest.approx(0.2 - 0.04 * 0.1, abs=1e-9)
    assert np.isfinite(float(table[-1]["t_s"]))


def test_review_of_a_simulated_collision(tmp_path: Path) -> None:
    """Truth: the scenario's coefficient of restitution (collision.toml: 0.2, ±0.05 as the issue allows), and
    the metrics `orbitemu simulate` computed itself (metadata `orbitemu.simulate_metrics`): review of its
    recording must report the same numbers."""
    sim = pytest.importorskip("services.sim")
    out = tmp_path / "collision.mcap"
    sim.simulate("collision", 6.0, out)
    from services.recorder.review import review

    summary = review(out, tmp_path / "review", quiet=True)
    flat = summary["flat"]
    assert summary["expected_restitution"] == pytest.approx(0.2)
    assert flat["collision0.restitution"] == pytest.approx(0.2, abs=0.05)
    comp = summary["simulate_comparison"]
    assert comp, "the recording carries no orbitemu.simulate_metrics"
    assert {k for k in flat if k in comp} == set(comp)
    assert all(v["match"] for v in comp.values()), {k: v for k, v in comp.items() if not v["match"]}
    assert "sat1.pos_rms_m" in comp and "collision0.restitution" in comp
    for name in ("forces", "velocity", "position", "isochronous_error"):
        _png_ok(tmp_path / "review" / f"{name}.png")
