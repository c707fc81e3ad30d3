"""Cost of the input caps and bounds per message (issue #14): `codec.check_payload` (size and nesting depth
before parsing) and the value bounds on the message types, against a plain msgspec decode of the same bytes.

For each real message type of the 500 Hz loops (RobotState, SatelliteState, ContactWrench) and a request, it
times (best of `--repeat` runs of `--n` decodes):
  plain      msgspec.json.Decoder(T) without the caps (the decoder alone, the bounds included)
  caps       codec.check_payload(data) alone
  decode     codec.decode(data, T): caps + validated decode, what every subscription does
and the worst case of the depth scan: a payload at the size cap full of brackets (refused, never parsed).

Usage: .venv/bin/python bench/input_caps.py [--n 20000] [--repeat 5]
The machine is shared: read the numbers as orders of magnitude.
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

import msgspec

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's services, not an installed copy
from services.interfaces import codec
from services.interfaces import messages as m


def samples() -> dict[str, tuple[type[msgspec.Struct], bytes]]:
    """One realistic payload per type (the sizes the live services send)."""
    z = m.Vector3(0.0, 0.0, 0.0)
    pose = m.Pose(m.Vector3(0.512, -0.1031, 0.7334), m.Quaternion(0.0123, -0.7071, 0.0021, 0.7070))
    rs = m.RobotState(
        timestamp=m.Time(1_797_000_000, 123_456_789), robot_id="robot_1", sat_id="sat1",
        q=[0.1234567, -1.2345678, 1.5, -0.3, 1.57, 0.0001], dq=[1e-4] * 6, q_cmd=[0.1234567] * 6,
        tcp_base=pose, tcp_R=pose, tcp_twist_R=m.Twist(m.Vector3(0.001, 0.002, 0.0), z), mode="tracking",
        hold_reason="", position_error_m=1.2e-4, rotation_error_rad=3.4e-4, cycle=123456, overruns=3,
        target_stamp=m.Time(1_797_000_000, 120_000_000), latency_s=0.0021, backend="SimRobot",
    )
    ss = m.SatelliteState(
        timestamp=m.Time(1_797_000_000, 1), sat_id="sat1", scenario_time_s=12.345, run_state="running", pose=pose,
        twist=m.Twist(m.Vector3(0.01, 0.0, 0.0), z), applied_wrench=m.Wrench(z, z),
        wrench_stamp=m.Time(1_797_000_000, 1),
    )
    cw = m.ContactWrench(
        timestamp=m.Time(1_797_000_000, 1), sat_id="sat1", sensor_id="ft_1",
        wrench=m.Wrench(m.Vector3(1.5, -0.2, 0.01), m.Vector3(0.001, 0.0, 0.0)), source_stamp=m.Time(1, 2),
        apply_from_s=12.344, apply_for_s=0.002,
    )
    gr = m.GainsRequest(op="set", p_trans=20.0, iterations=5)
    return {"RobotState": (m.RobotState, codec.encode(rs)), "SatelliteState": (m.SatelliteState, codec.encode(ss)),
            "ContactWrench": (m.ContactWrench, codec.encode(cw)), "GainsRequest": (m.GainsRequest, codec.encode(gr))}


def best_us(fn: object, n: int, repeat: int) -> float:
    """Best per-call time [µs]."""
    return min(timeit.repeat(fn, number=n, repeat=repeat)) / n * 1e6  # type: ignore[arg-type]


def main() -> None:
    """Print one line per message type and the worst case of the depth scan."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=20_000)
    p.add_argument("--repeat", type=int, default=5)
    a = p.parse_args()
    print(f"{'message':<16}{'bytes':>6}{'plain µs':>10}{'caps µs':>9}{'decode µs':>11}{'caps share':>12}")
    for name, (typ, data) in samples().items():
        dec = msgspec.json.Decoder(typ)
        plain = best_us(lambda dec=dec, data=data: dec.decode(data), a.n, a.repeat)
        caps = best_us(lambda data=data: codec.check_payload(data), a.n, a.repeat)
        full = best_us(lambda typ=typ, data=data: codec.decode(data, typ), a.n, a.repeat)
        print(f"{name:<16}{len(data):>6}{plain:>10.2f}{caps:>9.2f}{full:>11.2f}{(full - plain) / full:>11.0%}")
    worst = b"[" * (codec.MAX_PAYLOAD_BYTES // 2) + b"]" * (codec.MAX_PAYLOAD_BYTES // 2)
    deep = best_us(lambda: codec.check_payload(worst), 50, a.repeat)
    print(f"worst case: {len(worst)} bytes of brackets, refused by the depth scan in {deep:.0f} µs (never parsed)")


if __name__ == "__main__":
    main()
