"""The gravity-gradient scenario over one full orbit as a user runs it (`orbitemu simulate gravity_gradient
--out RUN.mcap`), then its libration period read back from the recording against theory.

Theory (docs/scenarios.md): ω_p = Ω√(3(I_y − I_x)/I_z) linearised; exact for a planar libration of amplitude θ₀:
T = 4K(sin²θ₀)/ω_p (φ = 2θ is a pendulum); the dumbbell limit √3·Ω.

Usage: .venv/bin/python bench/gravity_gradient_orbit.py [--out gg.mcap]
Prints wall time, the measured period and its relative differences. The machine may be shared.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.special import ellipk

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.core.orbit import mean_motion  # noqa: E402
from services.interfaces.scenario import load_scenario  # noqa: E402
from services.recorder.reading import load_recording  # noqa: E402
from services.sim import simulate  # noqa: E402


def main() -> None:
    """Run, read back, compare."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="")
    a = p.parse_args()
    sc = load_scenario("gravity_gradient")
    with tempfile.TemporaryDirectory(prefix="orbitemu_gg_") as d:
        out = Path(a.out or Path(d) / "gg.mcap")
        t0 = time.perf_counter()
        summary = simulate("gravity_gradient", None, out, overwrite=True)
        wall = time.perf_counter() - t0
        tab = load_recording(out).channels["emu/sat/sat1/state"].table()
    run = np.asarray(tab["run_state"]) == "running"
    t = np.asarray(tab["scenario_time_s"], float)[run]
    th = 2 * np.arctan2(np.asarray(tab["pose.orientation.z"], float), np.asarray(tab["pose.orientation.w"], float))[run]
    i = np.nonzero((th[:-1] > 0) & (th[1:] <= 0))[0]
    down = t[i] + (t[i + 1] - t[i]) * th[i] / (th[i] - th[i + 1])
    omega = mean_motion(sc.orbit.altitude_m)
    ix, iy, iz = sc.satellite[0].inertia_kgm2  # type: ignore[misc]
    w_p = omega * math.sqrt(3 * (iy - ix) / iz)
    th0 = 2 * math.atan2(sc.satellite[0].orientation_xyzw[2], sc.satellite[0].orientation_xyzw[3])
    period = float(down[1] - down[0])
    exact = 4 * ellipk(math.sin(th0) ** 2) / w_p
    print(f"simulated {t[-1]:.1f} s of scenario (one orbit = {2 * math.pi / omega:.1f} s) in {wall:.1f} s wall "
          f"(speed {summary['speed_x']}x); robot tracking rms "
          f"{summary['metrics']['tracking']['sat1']['position_m']['rms']:.2e} m")  # type: ignore[index]
    print(f"pitch period {period:.3f} s; amplitude {math.degrees(float(np.max(np.abs(th)))):.4f} deg")
    for name, ref in (("exact (amplitude 5 deg)", exact), ("linearised", 2 * math.pi / w_p),
                      ("sqrt(3)*Omega", 2 * math.pi / (math.sqrt(3) * omega))):
        print(f"  vs {name:<24} {ref:10.3f} s   relative {period / ref - 1:+.2e}")


if __name__ == "__main__":
    main()
