"""The ODS node: owns the scenario clock, integrates the satellites, publishes their states (paper Fig. 3).

Transport-agnostic: the live `ods` service ticks it on a wall-clock loop over Zenoh, `orbitemu simulate` ticks it
on a simulated clock over the in-process bus. Scenario time advances only while running; it follows the bus
clock step by step (`step_s` grid), catching up after a late tick, so live and simulated runs integrate the
same steps.

Wrenches: every satellite with a sensor takes its contact wrench from `emu/sat/{sat}/wrench` (zero-order hold,
stale after `wrench_timeout_s`, faulty or non-finite ones rejected). The external forces are a list of force
sources (`services.ods.forces`: held contact wrench, contact packets, scripted pushes). Scripted pushes are
applied here only where the run plan says so (`SatellitePlan.push_applier`: no sensor feels them); a sensor that
feels them measures them instead, so they travel the whole loop like an operator's hand.

Parameters come in as an `OdsPlan` (`services.plan`); `load` compiles the new scenario's plan through the
node's `loader` (the same lab and overrides it was started with).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from services.interfaces.convert import pose_msg_xyzw
from services.interfaces.keys import Keys
from services.interfaces.messages import (
    ODS_COMMANDS,
    ContactWrench,
    OdsControlReply,
    OdsControlRequest,
    SatelliteState,
    Time,
    Twist,
    Vector3,
    Wrench,
)
from services.interfaces.tomlconfig import ConfigError
from services.ods.docking_engine import DockingEngine, make_engine
from services.ods.engine import OdsEngine
from services.ods.forces import external_forces
from services.plan import OdsPlan, RunPlan, ScenarioVersion, load_plan
from services.reload import serve_plan
from services.runtime.bus import Bus, Inbox, Publisher
from services.runtime.service import Node, arrived_this_period

log = logging.getLogger("orbitemu.ods")

#: How long after the last non-zero wrench the ODS keeps publishing every tick (contact/push in progress) [s].
ACTIVE_WRENCH_HOLD_S = 0.2
#: While an emulated contact is in progress, the ODS waits up to this long [s, bus clock] for the impulse packet
#: of the interval it is about to integrate; the scenario clock stands still meanwhile. Longer than the 1 s
#: liveliness lease, so a sensor that is gone pauses the run as a lost peer first; a sensor alive but silent for
#: this long pauses it too ("contact packets late"). Never integrated on without the packet: the mockups would
#: interpenetrate unopposed and the next packet's force would throw them apart (measured in simulation: a 0.3 s
#: sensor stall with the former 0.2 s limit gave a restitution of 286 instead of 0.2).
PACKET_WAIT_S = 1.5
#: Largest number of integration steps one tick may do to catch up with the clock (beyond: time slips, counted).
MAX_CATCHUP_STEPS = 200


@dataclass(frozen=True)
class Peer:
    """A service the ODS depends on (its liveliness gates start and pauses the run when lost)."""

    service: str
    ident: str


class OdsNode(Node):
    """Scenario clock + CW/attitude integration + wrench inputs + state publishing."""

    service = "ods"
    ident = "ods"

    def __init__(self, bus: Bus, keys: Keys, plan: OdsPlan,
                 loader: Callable[[str], RunPlan] | None = None) -> None:
        """`plan`: what to run; `loader(name)`: the run plan of another scenario for `load` (default: that
        scenario in its own lab, run as the files say)."""
        self.bus, self.keys = bus, keys
        self.loader: Callable[[str], RunPlan] = loader or (lambda name: load_plan(name))
        self._inboxes: dict[str, Inbox[ContactWrench]] = {}
        self._all_inboxes: dict[str, Inbox[ContactWrench]] = {}
        self._pubs: dict[str, Publisher] = {}
        self.pause_reason = ""
        #: Start by itself once every peer is alive (`orbitemu ods --start`).
        self.autostart = False
        self._load(plan)
        bus.queryable(keys.ods_control, OdsControlRequest, self.control)
        serve_plan(bus, keys, self, self.loader)

    # ---- the run plan (services.reload) ----------------------------------------------------------------------
    def plan_version(self) -> ScenarioVersion:
        """The scenario version the ODS runs."""
        return self.plan.scenario

    def check_reload(self, plan: RunPlan) -> str:
        """The ODS switches scenario only while it does not integrate one."""
        return "pause or stop before loading another scenario" if self.run_state == "running" else ""

    def apply_reload(self, plan: RunPlan) -> str:
        """Load the new plan (state `loaded`, scenario time 0)."""
        self._load(plan.ods)
        return ""

    # ---- scenario -------------------------------------------------------------------------------------------
    def _load(self, plan: OdsPlan) -> None:
        self.plan = plan
        self.scenario_name = plan.scenario.name
        self.phase_s = plan.phase_s
        self.rate_hz = plan.loop_hz
        self.step_ns = round(plan.step_s * 1e9)
        self.steps_per_tick = max(1, round(1.0 / (plan.loop_hz * plan.step_s)))
        self.omega = plan.omega_radps
        self.time_scale = plan.time_scale  # scenario seconds per bus second (contact-free scenarios only)
        # docking ports: the docking engine (a capture merges two satellites into one stack)
        self.engine: OdsEngine | DockingEngine = make_engine(plan.specs, self.omega, plan.step_s, plan.dock_pairs)
        n = len(plan.satellites)
        self.forces = external_forces(plan)
        if isinstance(self.engine, DockingEngine):  # docked members: their mutual contact is internal
            self.forces.docked_with = self.engine.partner_of
        self.wrenches = self.forces.held.input
        self.packets = self.forces.packets.packets
        self.peers = [Peer(service, ident) for service, ident in plan.peers]
        notify = next((ib.notify for ib in self._inboxes.values()), None)  # the live loop's wake-up
        for s in plan.satellites:
            if s.sensor and s.id not in self._all_inboxes:
                self._all_inboxes[s.id] = self.bus.inbox(self.keys.sat_wrench(s.id), ContactWrench, maxlen=512)
                self._all_inboxes[s.id].notify = notify
        # only this plan's measured satellites are read (a reload to fewer satellites leaves the others unread)
        self._inboxes = {s.id: self._all_inboxes[s.id] for s in plan.satellites if s.sensor}
        for s in plan.satellites:
            if s.id not in self._pubs:
                self._pubs[s.id] = self.bus.publisher(self.keys.sat_state(s.id))
        self._sat_index = {s.id: i for i, s in enumerate(plan.satellites)}
        self.run_state = "loaded"
        self.pause_reason = ""
        self._steps_done = 0
        self._origin_ns: int | None = None  # bus time of scenario time 0 (shifted on resume)
        self._next_pub_ns = 0
        self._last_active_ns = -(10**18)
        self._force = np.zeros((n, 3))
        self._torque = np.zeros((n, 3))
        self._applied_f = np.zeros((n, 3))
        self._applied_t = np.zeros((n, 3))
        self._stale = np.zeros(n, bool)
        self._wrench_stamp: list[Time | None] = [None] * n
        self._in_contact = [False] * n
        self._wait_since_ns: int | None = None
        self.contact_wait_s = 0.0  # scenario-clock standstill waiting for contact packets [s]
        self.packet_timeouts = 0
        self.slipped_steps = 0
        self.lost_peer_events = 0
        log.info(
            "scenario loaded",
            extra={"scenario": plan.scenario.label(), "satellites": n, "omega_radps": self.omega,
                   "force_scale": plan.force_scale, "torque_scale": plan.torque_scale, "step_s": plan.step_s,
                   "pushes_applied_here": [s.id for s in plan.satellites if s.push_applier == "ods"]},
        )

    # ---- control (queryable; runs on the node thread) ---------------------------------------------------------
    def missing_peers(self) -> list[str]:
        """Peers the scenario needs that have no liveliness token ([] in-process)."""
        alive = self.bus.alive_peers()
        if alive is None:
            return []
        return [f"{p.service}/{p.ident}" for p in self.peers if (p.service, p.ident) not in alive]

    def _reply(self, ok: bool, message: str = "") -> OdsControlReply:
        return OdsControlReply(
            ok=ok, state=self.run_state, message=message, scenario=self.scenario_name,
            scenario_time_s=self.engine.time_s, pause_reason=self.pause_reason,
        )

    def control(self, req: OdsControlRequest) -> OdsControlReply:
        """load / start / pause / resume / reset / stop / status; replies with the state after the command."""
        cmd = req.command
        if cmd not in ODS_COMMANDS:
            return self._reply(False, f"unknown command {cmd!r} (allowed: {', '.join(ODS_COMMANDS)})")
        now = self.bus.clock.now_ns()
        if cmd == "status":
            return self._reply(True)
        if cmd == "load":
            if self.run_state == "running":
                return self._reply(False, "pause or stop before loading another scenario")
            try:
                plan = self.loader(req.scenario or self.scenario_name).ods
            except (ConfigError, ValueError, FileNotFoundError, KeyError) as err:
                return self._reply(False, str(err).strip('"'))
            self._load(plan)
            return self._reply(True, f"loaded {self.scenario_name}")
        if cmd in ("start", "resume"):
            if self.run_state == "running":
                return self._reply(True, "already running")
            if cmd == "resume" and self.run_state != "paused":
                return self._reply(False, f"resume needs a paused scenario (state is {self.run_state})")
            missing = self.missing_peers()
            if missing:
                return self._reply(False, f"cannot {cmd}: not alive: {', '.join(missing)}")
            if self.run_state == "stopped":
                self._reset()
            # scenario time continues from where it is: origin so that origin + steps·step = now
            self._origin_ns = now - self._bus_ns(self._steps_done * self.step_ns)
            self.run_state, self.pause_reason = "running", ""
            log.info("scenario %s", "started" if cmd == "start" else "resumed",
                     extra={"scenario_time_s": self.engine.time_s})
            return self._reply(True)
        if cmd == "pause":
            if self.run_state != "running":
                return self._reply(self.run_state == "paused", f"not running (state is {self.run_state})")
            self._pause(req.reason or "operator")
            return self._reply(True)
        if cmd == "reset":
            self._reset()
            return self._reply(True, "reset to the initial state")
        # stop
        self.run_state = "stopped"
        log.info("scenario stopped", extra={"scenario_time_s": self.engine.time_s})
        return self._reply(True)

    def _pause(self, reason: str) -> None:
        self.run_state, self.pause_reason = "paused", reason
        log.warning("scenario paused", extra={"reason": reason, "scenario_time_s": round(self.engine.time_s, 4)})

    def _reset(self) -> None:
        self.engine.reset()
        self.forces.reset()
        self._in_contact = [False] * len(self._in_contact)
        self._steps_done = 0
        self.run_state, self.pause_reason = "loaded", ""
        self._force[:] = 0.0
        self._torque[:] = 0.0

    # ---- the cycle ------------------------------------------------------------------------------------------
    def wake_sources(self) -> Sequence[Inbox[ContactWrench]]:
        """Live: tick as soon as every sensor's reading of this period is in (the slot is the deadline)."""
        return list(self._inboxes.values())

    def ready(self, period_start_ns: int) -> bool:
        """Every sensor has delivered a wrench stamped in this period."""
        return bool(self._inboxes) and all(
            arrived_this_period(inbox.last, period_start_ns, self.rate_hz) for inbox in self._inboxes.values()
        )

    def tick(self, now_ns: int) -> None:
        """Take wrenches, integrate up to `now`, publish states."""
        now_s = now_ns * 1e-9
        if self.autostart and self.run_state == "loaded" and not self.missing_peers():
            self.autostart = False
            self.control(OdsControlRequest(command="start"))
        if self.run_state == "running":
            missing = self.missing_peers()
            if missing and self.plan.pause_on_peer_loss:
                self.lost_peer_events += 1
                self._pause(f"lost {', '.join(missing)}")
        for sat_id, inbox in self._inboxes.items():
            i = self._sat_index[sat_id]
            for rec in inbox.drain():
                msg = rec.msg
                w = msg.wrench
                if msg.source_stamp is not None and not msg.faulty:
                    self._wrench_stamp[i] = msg.source_stamp
                f, t = w.force, w.torque
                fa, ta = np.array((f.x, f.y, f.z)), np.array((t.x, t.y, t.z))
                # a measured wrench is held; an emulated contact impulse is applied exactly once, for its interval
                routed = self.forces.route(i, rec.recv_ns * 1e-9, fa, ta, msg.faulty, msg.apply_from_s,
                                           msg.apply_for_s)
                self._in_contact[i] = routed == "packet"
        self.forces.sample(now_s)
        self._stale = self.wrenches.stale
        if self.forces.held.active():
            self._last_active_ns = now_ns
        if self.run_state == "running" and self._origin_ns is not None:
            target = self._scenario_ns(now_ns - self._origin_ns) // self.step_ns
            todo = int(target - self._steps_done)
            if todo > MAX_CATCHUP_STEPS:
                self.slipped_steps += todo - MAX_CATCHUP_STEPS
                self._origin_ns += self._bus_ns((todo - MAX_CATCHUP_STEPS) * self.step_ns)
                todo = MAX_CATCHUP_STEPS
            step_s = self.plan.step_s
            if any(self._in_contact):  # emulated contact: one tick at a time (regular 2 ms contact packets);
                todo = min(todo, self.steps_per_tick)  # scenario time catches up with the clock afterwards
            for _ in range(max(todo, 0)):
                t0 = self._steps_done * step_s
                if self._must_wait_for_packet(t0, now_ns):
                    break  # the rest of the steps are caught up on a later tick
                # held wrench + scripted pushes + contact packets due over this step (services.ods.forces)
                if self.forces.step(t0, step_s, self._applied_f, self._applied_t):
                    self._last_active_ns = now_ns
                self.engine.step(self._applied_f, self._applied_t)
                self._steps_done += 1
        active = now_ns - self._last_active_ns < ACTIVE_WRENCH_HOLD_S * 1e9
        if active or now_ns >= self._next_pub_ns:
            self._publish(now_ns)
            period = round(1e9 / self.plan.publish_hz)
            self._next_pub_ns = (now_ns // period + 1) * period

    def _scenario_ns(self, bus_ns: int) -> int:
        """Scenario time elapsed in `bus_ns` of bus time (`[ods] time_scale` k: k times as much)."""
        return bus_ns if self.time_scale == 1.0 else round(bus_ns * self.time_scale)

    def _bus_ns(self, scenario_ns: int) -> int:
        """Bus time in which `scenario_ns` of scenario time elapse (the inverse of `_scenario_ns`)."""
        return scenario_ns if self.time_scale == 1.0 else round(scenario_ns / self.time_scale)

    def _must_wait_for_packet(self, t0: float, now_ns: int) -> bool:
        """During an emulated contact, hold the integration at t0 until the next packet arrived (bounded).

        Packets of one contact are contiguous, so "in contact and nothing queued" means the next one is on its
        way; a queued packet that starts later is the gap before first touch, not a late packet. While waiting the
        scenario clock stands still (its origin is re-based on every waiting tick), so a late packet never leads to
        a catch-up jump of the satellites; past `PACKET_WAIT_S` the scenario pauses.
        """
        waiting = self.forces.awaited_packets(self._in_contact)  # a docked stack's internal contact is not awaited
        if not waiting:
            if self._wait_since_ns is not None:  # the packet came
                self.contact_wait_s += (now_ns - self._wait_since_ns) * 1e-9
                self._wait_since_ns = None
            return False
        if self._wait_since_ns is None:
            self._wait_since_ns = now_ns
        if now_ns - self._wait_since_ns <= PACKET_WAIT_S * 1e9:
            # the scenario clock stands still: scenario time "now" stays the step reached (no catch-up later)
            self._origin_ns = now_ns - self._bus_ns(self._steps_done * self.step_ns)
            return True
        self.packet_timeouts += 1
        late = [self.engine.ids[i] for i in waiting]
        self._wait_since_ns = None
        self._pause(f"contact packets late for {', '.join(late)} (waited {PACKET_WAIT_S:g} s)")
        return True

    def _publish(self, now_ns: int) -> None:
        stamp = Time.from_ns(now_ns)
        time_s = self.engine.time_s
        forces, torques = self._applied_f.tolist(), self._applied_t.tolist()
        k = self.time_scale
        partner = self.forces.docked_with  # docking: the satellite each one is latched to ("" while free)
        for i, (sat_id, (p, v, q, w)) in enumerate(zip(self.engine.ids, self.engine.rows(), strict=True)):
            if k != 1.0:  # a time-scaled run: the rates the mockups move at in the lab (per wall second)
                v, w = [x * k for x in v], [x * k for x in w]
            msg = SatelliteState(
                timestamp=stamp,
                sat_id=sat_id,
                scenario_time_s=time_s,
                run_state=self.run_state,
                pose=pose_msg_xyzw(p, q),
                twist=Twist(linear=Vector3(*v), angular=Vector3(*w)),
                applied_wrench=Wrench(force=Vector3(*forces[i]), torque=Vector3(*torques[i])),
                wrench_stale=bool(self._stale[i]),
                wrench_stamp=self._wrench_stamp[i],
                time_scale=k,
                docked_with=partner(i),
            )
            self._pubs[sat_id].put(msg)

    def status(self) -> tuple[str, str, dict[str, float | int | str | bool]]:
        """Run state, pause reason, scenario time and wrench-input counters."""
        details: dict[str, float | int | str | bool] = {
            "scenario": self.scenario_name,
            "scenario_time_s": round(self.engine.time_s, 6),
            "slipped_steps": self.slipped_steps,
            "pause_reason": self.pause_reason,
        }
        if self.time_scale != 1.0:
            details["time_scale"] = self.time_scale
        details.update({f"wrench_rejected_{k}": v for k, v in self.wrenches.rejected.items() if v})
        details["wrench_accepted"] = self.wrenches.accepted
        details["contact_packets"] = self.packets.applied
        details["contact_packet_timeouts"] = self.packet_timeouts
        details["contact_wait_s"] = round(self.contact_wait_s, 6)
        details["contact_packets_late"] = self.packets.late
        missing = self.missing_peers()
        if missing:
            details["missing"] = ", ".join(missing)
        return self.run_state, self.pause_reason, details
