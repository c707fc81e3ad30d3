"""`orbitemu review RUN --against TWIN` and the attitude metrics of review.

Truth: two synthetic recordings written with the project's RecordingWriter whose differences are known in
closed form — the run's satellites are displaced by 3 mm along y and turned by 0.02 rad about z, its robots lag
3 mm (twin: 2 mm) and 0.08 s of rotation (twin: 0.05 s) behind, their angular velocity reads 3 mrad/s high
(twin: 1), its contact forces are 1.25× the twin's; the run starts 1000 s later on the wall clock and pauses for
0.5 s (alignment by scenario time). Every state is sampled at the same scenario times in both, so interpolation
is exact and the table must report the offsets to rounding (1e-9). Then two `simulate` runs of one scenario:
deterministic, so every difference is 0.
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
from services.recorder import attitude_metrics as am
from services.recorder.review import main as review_main
from services.recorder.review import review
from services.recorder.writer import RecordingWriter, attachments_for

ROOT = Path(__file__).resolve().parents[2]
W = 0.1  # satellite spin about z [rad/s]


def _qz(angle: float) -> m.Quaternion:
    return m.Quaternion(0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2))


def collision(e: float = 0.2, dy: float = 0.0, rot: float = 0.0, robot_dx: float = 0.002, robot_lag_s: float = 0.05,
              w_bias: float = 0.001, force_scale: float = 1.0, t_shift: float = 0.0, pause_at: float | None = None,
              pause_s: float = 0.0, dt: float = 0.01, duration: float = 4.0) -> list[tuple[str, msgspec.Struct, int]]:
    """Two 1 kg satellites at ±0.04 m/s along x, spinning at ±W about z; a half-sine impulse μ(1+e)·0.08 at
    t = 2 s over 0.1 s; robots at x + robot_dx, rotation lagging robot_lag_s, angular velocity W + w_bias."""
    J, T, tc = 0.5 * (1 + e) * 0.08, 0.1, 2.0
    F0 = J * math.pi / (2 * T)
    out: list[tuple[str, msgspec.Struct, int]] = []

    def emit(t: float, stamp_s: float, run_state: str, k: int) -> None:
        ns = round(stamp_s * 1e9)
        stamp = m.Time.from_ns(ns)
        f = F0 * math.sin(math.pi * (t - tc) / T) if tc <= t <= tc + T else 0.0
        Jt = 0.0 if t < tc else (J if t > tc + T else J / 2 * (1 - math.cos(math.pi * (t - tc) / T)))
        for sid, sign, rid, fid in (("sat1", 1.0, "robot_1", "ft_1"), ("sat2", -1.0, "robot_2", "ft_2")):
            v = -sign * 0.04 + sign * Jt
            x = sign * 0.2 - sign * 0.04 * t + sign * (0.0 if t < tc else J * (t - tc - T / 2) if t > tc + T else 0.0)
            q = _qz(rot + sign * W * t)
            pose = m.Pose(m.Vector3(x, dy, 0.0), q)
            tw = m.Twist(m.Vector3(v, 0.0, 0.0), m.Vector3(0.0, 0.0, sign * W))
            wr = m.Wrench(m.Vector3(sign * f * force_scale, 0.0, 0.0), m.ZERO3)
            out.append((f"emu/sat/{sid}/state", m.SatelliteState(stamp, sid, t, run_state, pose, tw, wr), ns))
            out.append((f"emu/sat/{sid}/wrench", m.ContactWrench(stamp, sid, fid, wr), ns))
            tcp = m.Pose(m.Vector3(x + robot_dx, dy, 0.0), _qz(rot + sign * W * (t - robot_lag_s)))
            rtw = m.Twist(tw.linear, m.Vector3(0.0, 0.0, sign * W + w_bias))
            mode = "tracking" if run_state == "running" else "holding"
            rs = m.RobotState(stamp, rid, sid, [0.0] * 6, [0.0] * 6, [0.0] * 6, tcp, tcp, rtw, mode,
                              "" if mode == "tracking" else "paused", robot_dx, 0.0, k, 0, latency_s=0.003)
            out.append((f"emu/robot/{rid}/state", rs, ns))

    k = 0
    for i in range(int(duration / dt)):
        t = i * dt
        late = pause_s if pause_at is not None and t > pause_at + 1e-9 else 0.0
        emit(t, t + t_shift + late, "running", k)
        k += 1
        if pause_at is not None and abs(t - pause_at) < 1e-9:
            for j in range(1, round(pause_s / dt)):
                emit(t, t + t_shift + j * dt, "paused", k)
                k += 1
    return out


def _write(path: Path, items: list[tuple[str, msgspec.Struct, int]]) -> Path:
    with RecordingWriter(path, attachments=attachments_for(ROOT / "scenarios/collision.toml"), environment=False) as w:
        for key, msg, ns in items:
            w.write_msg(key, msg, ns)
    return path


def test_quaternion_helpers_against_pinocchio() -> None:
    """Truth: pinocchio's exp3/log3 and quaternion product; slerp at the midpoint of a 0.4 rad turn is 0.2 rad."""
    import pinocchio as pin

    rng = np.random.default_rng(3)
    r = rng.normal(size=(20, 3))
    q = am.quat_exp(r)
    for k in range(20):
        R = pin.exp3(r[k])
        assert np.allclose(pin.Quaternion(q[k][3], *q[k][:3]).matrix(), R, atol=1e-12)
        assert np.allclose(am.quat_log(q[k:k + 1])[0], pin.log3(R), atol=1e-9)
    ab = am.quat_mul(q[:10], q[10:])
    for k in range(10):
        Rab = pin.exp3(r[k]) @ pin.exp3(r[10 + k])
        assert np.allclose(am.quat_log(ab[k:k + 1])[0], pin.log3(Rab), atol=1e-9)
    qz = np.array([_qz(0.0).to_list(), _qz(0.4).to_list()])
    mid = am.slerp(np.array([0.5]), np.array([0.0, 1.0]), qz)
    assert am.quat_log(mid)[0] == pytest.approx([0.0, 0.0, 0.2], abs=1e-12)


def test_against_reports_known_offsets(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The difference table reports exactly the offsets built into the run (module docstring)."""
    twin = _write(tmp_path / "twin.mcap", collision())
    run = _write(tmp_path / "run.mcap", collision(dy=0.003, rot=0.02, robot_dx=0.003, robot_lag_s=0.08, w_bias=0.003,
                                                  force_scale=1.25, t_shift=1000.0, pause_at=1.0, pause_s=0.5))
    out = tmp_path / "review"
    assert review_main([str(run), "--against", str(twin), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "against" in printed and "sat1.desired_position_diff_m_max" in printed
    rows = json.loads((out / "metrics.json").read_text())["against"]["rows"]
    tol = 1e-9  # float rounding of positions ~0.2 m and of quaternion arithmetic

    def diff(k: str) -> float:
        return rows[k]["difference"]

    for sat, spin in (("sat1", 1.0), ("sat2", -1.0)):
        for stat in ("rms", "max"):
            assert diff(f"{sat}.desired_position_diff_m_{stat}") == pytest.approx(0.003, abs=tol)
            assert diff(f"{sat}.desired_velocity_diff_mps_{stat}") == pytest.approx(0.0, abs=tol)
            assert diff(f"{sat}.desired_rotation_diff_rad_{stat}") == pytest.approx(0.02, abs=tol)
            assert diff(f"{sat}.desired_angvel_diff_radps_{stat}") == pytest.approx(0.0, abs=tol)
            assert diff(f"{sat}.actual_tcp_position_diff_m_{stat}") == pytest.approx(math.hypot(0.001, 0.003), abs=tol)
            # run: +0.02 rad about z, and 0.03 s more lag of a spin of ±W about z
            assert diff(f"{sat}.actual_tcp_rotation_diff_rad_{stat}") == pytest.approx(0.02 - spin * W * 0.03,
                                                                                        abs=tol)
        assert rows[f"{sat}.pos_rms_m"]["run"] == pytest.approx(0.003, abs=tol)
        assert diff(f"{sat}.pos_rms_m") == pytest.approx(0.001, abs=tol)
        assert diff(f"{sat}.vel_max_mps") == pytest.approx(0.0, abs=tol)
        assert rows[f"{sat}.rot_rms_rad"]["twin"] == pytest.approx(W * 0.05, abs=tol)
        assert diff(f"{sat}.rot_max_rad") == pytest.approx(W * 0.03, abs=tol)
        assert diff(f"{sat}.angvel_rms_radps") == pytest.approx(0.002, abs=tol)
        # impulse of forces 1.25x: the sampled half-sine integrated by the same rule in both runs
        assert diff(f"{sat}.impulse_ns") == pytest.approx(0.25 * rows[f"{sat}.impulse_ns"]["twin"], rel=1e-9)
    assert rows["collision0.restitution"]["twin"] == pytest.approx(0.2, abs=0.01)
    assert diff("collision0.restitution") == pytest.approx(0.0, abs=tol)
    with open(out / "against.csv") as f:
        table = {r["quantity"]: r for r in csv.DictReader(f)}
    assert float(table["sat1.desired_position_diff_m_max"]["difference"]) == pytest.approx(0.003, abs=tol)
    for name in ("forces", "position", "velocity", "isochronous_error", "attitude"):
        p = out / f"against_{name}.png"
        assert p.exists() and p.stat().st_size > 10_000, p
    assert (out / "attitude.png").stat().st_size > 10_000


def test_against_refuses_a_missing_twin(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A twin that does not exist: exit 2 with the path, nothing written."""
    run = _write(tmp_path / "run.mcap", collision(duration=0.5))
    assert review_main([str(run), "--against", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.mcap: no such recording" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_simulate_against_simulate_is_zero(tmp_path: Path) -> None:
    """Two simulations of one scenario are bit-identical: every difference of the table is 0 — exactly, except
    the angle between two equal orientations, which is the rounding of q ⊗ q⁻¹ (≈ 1e-22 rad; bound 1e-12)."""
    sim = pytest.importorskip("services.sim")
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    sim.simulate("collision", 2.0, a)
    sim.simulate("collision", 2.0, b)
    summary = review(a, tmp_path / "review", quiet=True, against=b)
    rows = summary["against"]["rows"]
    assert "sat1.desired_position_diff_m_max" in rows and "sat2.actual_tcp_rotation_diff_rad_max" in rows
    assert "sat1.rot_rms_rad" in rows and "sat1.pos_rms_m" in rows
    for k, r in rows.items():
        if r["difference"] is not None:
            assert abs(r["difference"]) <= (1e-12 if "rotation_diff" in k else 0.0), (k, r)
