"""Collision scenario: isochronous tracking error through the ur_rtde backend against the fake UR10e (its servo
dynamics on, tests/fakes/fake_rtde.py) vs the sim robot, same nodes, simulated clock (issue 16's acceptance: within
10 %). `python bench/ur_tracking.py [--duration 6] [--servo-law velocity|acceleration]`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.recorder.metrics import compute_metrics
from services.sim import Simulation
from tests.ftsensor.test_ur_hardware_path import rig_for, ur_scenario


def main() -> int:
    """Print the RMS and max position error per satellite for both robot backends."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--servo-law", default="velocity", choices=["velocity", "acceleration"])
    a = p.parse_args()
    sim = Simulation.of("collision", "default", keep_messages=True)
    sim.run(a.duration)
    ref = compute_metrics(sim.messages).tracking
    sim.close()
    rig = rig_for(ur_scenario("collision", sensors="as_shipped"))
    for f in rig.fakes.values():
        f.servo_law = a.servo_law
    rig.advance_s(0.5)
    assert rig.control("start").ok
    rig.advance_s(a.duration)
    got = compute_metrics(rig.messages).tracking
    rig.close()
    print(f"collision, {a.duration:g} s, fake servo law {a.servo_law}: position error [mm]")
    for sat in sorted(ref):
        r, g = ref[sat].position_m, got[sat].position_m
        print(f"  {sat}: sim RMS {r.rms * 1e3:.3f} max {r.max * 1e3:.2f} | ur_rtde RMS {g.rms * 1e3:.3f} "
              f"max {g.max * 1e3:.2f} | ratio RMS {g.rms / r.rms:.3f} max {g.max / r.max:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
