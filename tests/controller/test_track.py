"""`orbitemu track` tests.

Independent truths: the trajectory written by the test itself (the actual TCP must end on its last pose), the CSV
contract of the issue (columns, xyzw quaternions, q0 from option or header), argparse's exit codes.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from services.controller.track import read_trajectory, track_main
from services.controller.ur10e import build_ur10e

Q0 = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])


def _write(path: Path, q0_header: bool = True, rows: list[str] | None = None) -> Path:
    T = build_ur10e().tcp_pose(Q0)
    lines = [f"# q0: {','.join(map(str, Q0))}"] if q0_header else []
    lines.append("t,x,y,z,qx,qy,qz,qw")
    if rows is None:
        for k in range(16):
            t = 0.02 * k
            p = T.translation + np.array([0.02 * min(t / 0.3, 1.0), 0.0, 0.0])
            lines.append(",".join(map(str, [t, *pin.SE3ToXYZQUAT(pin.SE3(T.rotation, p))])))
    else:
        lines += rows
    path.write_text("\n".join(lines) + "\n")
    return path


def test_tracks_and_writes_result(tmp_path: Path) -> None:
    """Happy path: exit 0, one row per 2 ms cycle, the actual TCP ends within 0.5 mm of the last waypoint."""
    traj, out = _write(tmp_path / "traj.csv"), tmp_path / "res.csv"
    assert track_main([str(traj), "--solver", "vfdm", "--out", str(out), "--settle-s", "0.4"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == round((0.3 + 0.4) / 0.002)
    last = read_trajectory(traj).poses[-1].translation
    act = np.array([float(rows[-1][f"act_{c}"]) for c in "xyz"])
    assert np.linalg.norm(act - last) < 5e-4
    assert {"q_cmd1", "q_act6", "cmd_qw", "ref_x", "position_error_m"} <= set(rows[0])


def test_q0_option_and_other_solvers(tmp_path: Path) -> None:
    """--q0 replaces the header; pinv/dls/transpose run through the same command."""
    traj = _write(tmp_path / "traj.csv", q0_header=False)
    for solver in ("pinv", "dls", "transpose"):
        out = tmp_path / f"{solver}.csv"
        code = track_main([str(traj), "--solver", solver, "--out", str(out), "--q0", ",".join(map(str, Q0)),
                           "--settle-s", "0.0"])
        assert code in (0, 1) and out.exists()


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (["0,1,2,3,0,0,0"], "fields"),
        (["0,1,2,x,0,0,0,1"], "not a number"),
        (["0,1,2,3,0,0,0,2"], "quaternion"),
        (["0,1,2,3,0,0,0,1", "0,1,2,3,0,0,0,1"], "increase"),
    ],
)
def test_malformed_csv_clear_errors(tmp_path: Path, capsys, rows, message) -> None:
    """Malformed rows → exit 2 with a message naming the problem."""
    traj = _write(tmp_path / "bad.csv", rows=rows)
    with pytest.raises(SystemExit) as exc:
        track_main([str(traj), "--out", str(tmp_path / "o.csv")])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_missing_column_q0_and_overwrite(tmp_path: Path, capsys) -> None:
    """Missing column, missing q0 and an existing --out (without --force) are refused with exit 2."""
    bad = tmp_path / "cols.csv"
    bad.write_text("# q0: 0,0,0,0,0,0\nt,x,y,z,qx,qy,qz\n0,1,2,3,0,0,0\n")
    with pytest.raises(SystemExit) as exc:
        track_main([str(bad), "--out", str(tmp_path / "o.csv")])
    assert exc.value.code == 2 and "qw" in capsys.readouterr().err
    noq0 = _write(tmp_path / "noq0.csv", q0_header=False)
    with pytest.raises(SystemExit):
        track_main([str(noq0), "--out", str(tmp_path / "o.csv")])
    assert "q0" in capsys.readouterr().err
    existing = tmp_path / "exists.csv"
    existing.write_text("x")
    with pytest.raises(SystemExit):
        track_main([str(_write(tmp_path / "t.csv")), "--out", str(existing)])
    assert "--force" in capsys.readouterr().err


def test_help(capsys) -> None:
    """--help exits 0 and documents the CSV columns."""
    with pytest.raises(SystemExit) as exc:
        track_main(["--help"])
    assert exc.value.code == 0 and "t,x,y,z,qx,qy,qz,qw" in capsys.readouterr().out
