"""The ODS node: owns the scenario clock, integrates the satellites, publishes their states (paper Fig. 3).

Transport-agnostic: the live `ods` service ticks it on a wall-clock loop over Zenoh, `orbitemu simulate` ticks it
on a simulated clock over the in-process bus. Scenario time advances only while running; it follows the bus
clock step by step (`step_s` grid), catching up after a late tick, so live and simulated runs integrate the
same steps.

Wrenches: every satellite with a sensor takes its contact wrench from `emu/sat/{sat}/wrench` (zero-order hold,
stale after `wrench_timeout_s`, faulty or non-finite ones rejected). Scripted pushes are applied here only for
satellites whose sensor is not simulated; a simulated sensor "feels" them instead, so they travel the whole
loop like an operator's hand.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from services.core.attitude import box_inertia
from services.core.orbit import mean_motion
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
from services.interfaces.scenario import Scenario, load_scenario
from services.ods.docking_engine import make_engine
from services.ods.engine import SatelliteSpec
from services.ods.wrench_input import ContactPackets, Push, PushSchedule, WrenchInput
from services.runtime.bus import Bus, Inbox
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


def satellite_specs(scenario: Scenario) -> list[SatelliteSpec]:
    """Engine specs from the scenario's [[satellite]] tables (inertia from the box if not given)."""
    specs = []
    for s in scenario.satellite:
        inertia = np.asarray(s.inertia_kgm2, float) if s.inertia_kgm2 else box_inertia(s.mass_kg, s.size_m)
        specs.append(
            SatelliteSpec(
                id=s.id,
                mass_kg=s.mass_kg,
                inertia_kgm2=np.asarray(inertia, float),
                position_m=np.asarray(s.position_m, float),
                velocity_mps=np.asarray(s.velocity_mps, float),
                orientation_xyzw=np.asarray(s.orientation_xyzw, float),
                angular_velocity_radps=np.asarray(s.angular_velocity_radps, float),
            )
        )
    return specs


@dataclass(frozen=True)
class Peer:
    """A service the ODS depends on (its liveliness gates start and pauses the run when lost)."""

    service: str
    ident: str


class OdsNode(Node):
    """Scenario clock + CW/attitude integration + wrench inputs + state publishing."""

    service = "ods"
    ident = "ods"

    def __init__(self, bus: Bus, keys: Keys, scenario: Scenario, scenario_name: str = "", phase_s: float = 0.0008):
        self.bus, self.keys = bus, keys
        self.phase_s = phase_s
        self._inboxes: dict[str, Inbox[ContactWrench]] = {}
        self._pubs: dict[str, object] = {}
        self.pause_reason = ""
        #: Start by itself once every peer is alive (`orbitemu ods --start`).
        self.autostart = False
        self._load(scenario, scenario_name)
        bus.queryable(keys.ods_control, OdsControlRequest, self.control)

    # ---- scenario -------------------------------------------------------------------------------------------
    def _load(self, scenario: Scenario, name: str) -> None:
        self.scenario, self.scenario_name = scenario, name or scenario.scenario.name
        ods = scenario.ods
        self.rate_hz = ods.loop_hz
        self.step_ns = round(ods.step_s * 1e9)
        self.steps_per_tick = max(1, round(1.0 / (ods.loop_hz * ods.step_s)))
        self.omega = mean_motion(scenario.orbit.altitude_m)
        self.time_scale = float(ods.time_scale)  # scenario seconds per bus second (contact-free scenarios only)
        self.engine = make_engine(scenario, satellite_specs(scenario), self.omega, ods.step_s)  # docking: a stack
        n = len(scenario.satellite)
        self.wrenches = WrenchInput(n, ods.wrench_timeout_s, ods.force_scale, ods.torque_scale)
        self.packets = ContactPackets(n, ods.force_scale, ods.torque_scale)
        sensors = {x.id: x for x in scenario.sensor}
        self._direct_push = [not (s.sensor and sensors[s.sensor].backend == "sim") for s in scenario.satellite]
        self.pushes = PushSchedule(
            [
                [Push(p.t_s, p.duration_s, np.asarray(p.force_n), np.asarray(p.torque_nm)) for p in s.push]
                if direct
                else []
                for s, direct in zip(scenario.satellite, self._direct_push, strict=True)
            ]
        )
        self.peers = [Peer("controller", s.robot) for s in scenario.satellite if s.robot] + [
            Peer("ftsensor", s.sensor) for s in scenario.satellite if s.sensor
        ]
        for i, s in enumerate(scenario.satellite):
            if s.sensor and s.id not in self._inboxes:
                self._inboxes[s.id] = self.bus.inbox(self.keys.sat_wrench(s.id), ContactWrench, maxlen=512)
            if s.id not in self._pubs:
                self._pubs[s.id] = self.bus.publisher(self.keys.sat_state(s.id))
            del i
        self._sat_index = {s.id: i for i, s in enumerate(scenario.satellite)}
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
            extra={"scenario": self.scenario_name, "satellites": n, "omega_radps": self.omega,
                   "force_scale": ods.force_scale, "torque_scale": ods.torque_scale, "step_s": ods.step_s},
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
                sc = load_scenario(req.scenario or self.scenario_name)
            except (ValueError, FileNotFoundError) as err:
                return self._reply(False, str(err))
            self._load(sc, req.scenario or self.scenario_name)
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
        self.wrenches.clear()
        self.packets.clear()
        self._in_contact = [False] * len(self._in_contact)
        self._steps_done = 0
        self.run_state, self.pause_reason = "loaded", ""
        self._force[:] = 0.0
        self._torque[:] = 0.0

    # ---- the cycle ------------------------------------------------------------------------------------------
    def wake_sources(self) -> list[Inbox[ContactWrench]]:  # type: ignore[override]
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
            if missing and self.scenario.ods.pause_on_peer_loss:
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
                if msg.apply_from_s is None:  # a measured wrench: zero-order hold with staleness
                    self.wrenches.submit(i, rec.recv_ns * 1e-9, fa, ta, msg.faulty)
                    self._in_contact[i] = False
                elif not msg.faulty:  # an emulated contact impulse: applied exactly once, for its interval
                    self.packets.add(i, msg.apply_from_s, msg.apply_for_s, fa, ta)
                    self._in_contact[i] = True
                else:
                    self._in_contact[i] = False
        force, torque = self.wrenches.current(now_s)
        self._stale = self.wrenches.stale
        if np.count_nonzero(force) or np.count_nonzero(torque):  # = .any(), without its Python wrapper
            self._last_active_ns = now_ns
        if self.run_state == "running" and self._origin_ns is not None:
            target = self._scenario_ns(now_ns - self._origin_ns) // self.step_ns
            todo = int(target - self._steps_done)
            if todo > MAX_CATCHUP_STEPS:
                self.slipped_steps += todo - MAX_CATCHUP_STEPS
                self._origin_ns += self._bus_ns((todo - MAX_CATCHUP_STEPS) * self.step_ns)
                todo = MAX_CATCHUP_STEPS
            step_s = self.scenario.ods.step_s
            n_sats = len(self._applied_f)
            if any(self._in_contact):  # emulated contact: one tick at a time (regular 2 ms contact packets);
                todo = min(todo, self.steps_per_tick)  # scenario time catches up with the clock afterwards
            for _ in range(max(todo, 0)):
                t0 = self._steps_done * step_s
                if self._must_wait_for_packet(t0, now_ns):
                    break  # the rest of the steps are caught up on a later tick
                pf, pt = self.pushes.mean_wrench(t0, t0 + step_s)
                np.add(force, pf, out=self._applied_f)
                np.add(torque, pt, out=self._applied_t)
                if self.packets.pending():  # emulated contact impulses due now
                    for i in range(n_sats):
                        pk = self.packets.take(i, t0, step_s)
                        if pk is not None:
                            self._applied_f[i] += pk[0]
                            self._applied_t[i] += pk[1]
                            self._last_active_ns = now_ns
                if np.count_nonzero(pf):
                    self._last_active_ns = now_ns
                self.engine.step(self._applied_f, self._applied_t)
                self._steps_done += 1
        active = now_ns - self._last_active_ns < ACTIVE_WRENCH_HOLD_S * 1e9
        if active or now_ns >= self._next_pub_ns:
            self._publish(now_ns)
            period = round(1e9 / self.scenario.ods.publish_hz)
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
        partner = getattr(self.engine, "partner_of", None)  # docked members: their mutual contact is internal
        waiting = [i for i, c in enumerate(self._in_contact)
                   if c and not self.packets.queued(i) and not (partner is not None and partner(i))]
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
        partner = getattr(self.engine, "partner_of", None)  # docking: the satellite each one is latched to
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
                docked_with=partner(i) if partner is not None else "",
            )
            self._pubs[sat_id].put(msg)  # type: ignore[attr-defined]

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
