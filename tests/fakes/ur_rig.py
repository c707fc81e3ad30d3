"""A whole scenario in one process against fake UR10e controllers (tests only): the live node classes (ODS,
controllers with the `ur_rtde` backend, sensors with the `ur` or `sim` backend) on a simulated clock over the
in-process bus, like `orbitemu simulate`, with one :class:`FakeUrController` per robot whose time advances by one
2 ms RTDE period at the start of every period (before the sensors read it)."""
from __future__ import annotations

from collections.abc import Iterable

import msgspec
import numpy as np
import pinocchio as pin

from services.controller.backends.ur_rtde import UrRtdeParams, UrRtdeRobot
from services.controller.node import ControllerNode
from services.core.frames import pose_of_se3
from services.ftsensor.node import FtSensorNode
from services.ftsensor.ur_backend import UrFtBackend, UrFtParams
from services.interfaces.keys import Keys
from services.interfaces.lab import Lab
from services.interfaces.messages import OdsControlReply, OdsControlRequest
from services.interfaces.scenario import Scenario
from services.ods.node import OdsNode
from services.plan import Overrides, compile_plan
from services.runtime.bus import LocalBus
from services.runtime.clock import SimClock
from tests.fakes import fake_rtde

PERIOD_NS = 2_000_000
PHASES_NS = {"robot": 0, "ftsensor": 0, "ods": 800_000, "controller": 1_600_000}


def ur_pose(T: pin.SE3) -> list[float]:
    """SE3 → UR pose [x, y, z, rx, ry, rz]."""
    return [float(x) for x in T.translation] + fake_rtde.rotvec_of_matrix(T.rotation)


def fake_for(lab: Lab, robot_id: str, q: Iterable[float], dynamics: bool = True) -> fake_rtde.FakeUrController:
    """A fake UR10e carrying the lab's tool chain: TCP = mockup COM, the identified payload, gravity in its base."""
    lr = lab.robot_by_id(robot_id)
    base_R_lab = lab.lab_T_base(robot_id).rotation.T
    cog_flange = lr.flange_T_sensor.se3().act(np.asarray(lr.payload_com_m, float))
    return fake_rtde.FakeUrController(
        q=[float(x) for x in q], tcp_offset=ur_pose(lab.flange_T_com(robot_id)), payload_mass_kg=lr.payload_mass_kg,
        payload_cog_m=[float(x) for x in cog_flange],
        gravity_base=[float(x) for x in base_R_lab @ np.array([0.0, 0.0, -lab.lab.gravity_mps2])],
        dynamics=dynamics, record_calls=False)


class UrRig:
    """See module docstring. `fakes` maps robot id → its fake controller (registered under the lab's host)."""

    def __init__(self, scenario: Scenario, lab: Lab, fakes: dict[str, fake_rtde.FakeUrController],
                 source: str = "tcp", keep: bool = True) -> None:
        # the rig's sensor source is the lab's (`ur_source`), so the plan compensates the payload accordingly
        lab = msgspec.structs.replace(lab, sensor=[msgspec.structs.replace(x, ur_source=source) for x in lab.sensor])
        # every robot is a (fake) UR10e: the plan never teleports it (start_at_target only for simulated robots)
        self.plan = compile_plan(scenario, lab, Overrides(robot_backend={r.id: "ur_rtde" for r in scenario.robot}))
        self.scenario, self.lab, self.fakes = scenario, lab, fakes
        self.clock = SimClock(0)
        self.bus = LocalBus(self.clock)
        self.keys = Keys()
        self.messages: list[tuple[str, msgspec.Struct, int]] = []
        if keep:
            self.bus.taps.append(lambda k, m, t: self.messages.append((k, m, t)))
        for rid, f in fakes.items():
            fake_rtde.CONTROLLERS[lab.robot_by_id(rid).ur_rtde.host] = f
        self.sensors: dict[str, FtSensorNode] = {}
        for sid, sp in self.plan.sensors.items():
            factory = self._ur_sensor(sp.robot_id, source) if sp.backend == "ur" else None
            self.sensors[sid] = FtSensorNode(self.bus, self.keys, sp, factory)
        self.ods = OdsNode(self.bus, self.keys, self.plan.ods)
        self.controllers = {
            rid: ControllerNode(self.bus, self.keys, cp, self._ur_robot(rid))
            for rid, cp in self.plan.controllers.items()
        }
        self._slots = ([("robot", self, 0)] + [("ftsensor", n, 0) for n in self.sensors.values()]
                       + [("ods", self.ods, 0)] + [("controller", n, 0) for n in self.controllers.values()])
        self._next = {id(n): PHASES_NS[k] for k, n, _ in self._slots}

    def now_s(self) -> float:
        """Simulated time [s] (the backends' monotonic clock)."""
        return self.clock.now_ns() * 1e-9

    def _ur_sensor(self, robot_id: str, source: str):  # type: ignore[no-untyped-def]
        lr = self.lab.robot_by_id(robot_id)
        params = UrFtParams(host=lr.ur_rtde.host, source=source, payload_mass_kg=lr.payload_mass_kg)
        return lambda _sim: UrFtBackend(params, pose_of_se3(lr.sensor_T_com.se3()),
                                        pose_of_se3(lr.flange_T_sensor.se3()), fake_rtde.RTDEReceiveInterface,
                                        clock=self.now_s)

    def _ur_robot(self, robot_id: str):  # type: ignore[no-untyped-def]
        cfg = self.lab.robot_by_id(robot_id).ur_rtde
        params = UrRtdeParams(host=cfg.host, lookahead_time_s=cfg.servo_lookahead_s, gain=cfg.servo_gain)
        return lambda _model, _q0: UrRtdeRobot(params, fake_rtde.RTDEControlInterface,
                                               fake_rtde.RTDEReceiveInterface, clock=self.now_s)

    def tick(self, now_ns: int) -> None:
        """The robots' clock: one RTDE period."""
        for f in self.fakes.values():
            f.advance(PERIOD_NS * 1e-9)

    def advance_s(self, dt_s: float) -> None:
        """Run every node for `dt_s` of simulated time, in phase order."""
        until = self.clock.now_ns() + round(dt_s * 1e9)
        while True:
            t = min(self._next.values())
            if t > until:
                break
            self.clock.advance_to(t)
            for _, n, _ in self._slots:
                if self._next[id(n)] == t:
                    n.tick(t)  # type: ignore[attr-defined]
                    self._next[id(n)] += PERIOD_NS
        self.clock.advance_to(until)

    def control(self, command: str) -> OdsControlReply:
        """An ODS control command."""
        return self.ods.control(OdsControlRequest(command=command))

    def of(self, key: str) -> list[msgspec.Struct]:
        """Messages on one key, in order."""
        return [m for k, m, _ in self.messages if k == key]

    def close(self) -> None:
        """Release the nodes and unregister the fakes."""
        for n in [*self.sensors.values(), *self.controllers.values()]:
            n.close()
        fake_rtde.CONTROLLERS.clear()
