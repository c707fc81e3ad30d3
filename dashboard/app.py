"""`orbitemu dashboard`: the operator's web page (viser) — one more Zenoh participant, with no control logic.

What it shows: the lab in 3D (lab and R frames, both UR10e arms posed from their joint states, the mockups at
the actual TCP poses, the ODS target poses as ghosts, trails, contact-force arrows), live plots of the paper's
Figs. 6/8–11, and a health row per service. What it sends: ODS scenario commands, the latched e-stop, VFDM
gains, operator pushes and tares — each only when its target service is alive, with the reply (or the
timeout) shown next to the control.

Threads (callbacks never block, they hand data over):
* high-rate streams (robot states, ODS states, wrenches, raw readings) land in per-key Rust-side rings
  (`Sampler`, no Python callback per sample); low-rate ones (status, e-stop) decode in their callback into a
  bounded inbox or latest-value holder;
* one render thread at `--render-hz` drains them into the pure mapping (`dashboard.mapping`), then updates the
  scene poses in one `server.atomic()` batch, the plots at `--plot-hz`, health and status at 2 Hz;
* viser GUI callbacks (a thread pool, possibly concurrent) only send short queries (bounded timeouts) and
  touch shared state under `Dashboard.lock`.
The scene is built once per scenario; per frame only poses, arrow end points and trail points change.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import viser
import zenoh

from dashboard import mapping as mp
from dashboard.access import AuthProxy, check_hash, connected_text, is_loopback
from dashboard.estop import EStopLatch
from services.core.frames import se3
from services.interfaces import codec
from services.interfaces.convert import gains_msg, gains_request, vec
from services.interfaces.keys import Keys
from services.interfaces.messages import (
    ApproachReply,
    ApproachRequest,
    ContactWrench,
    EStop,
    Gains,
    GainsReply,
    GainsRequest,
    OdsCommand,
    OdsControlReply,
    OdsControlRequest,
    PlanReply,
    PlanRequest,
    RawWrench,
    RobotState,
    SatelliteState,
    SensorCommand,
    SensorCommandReply,
    SensorCommandRequest,
    ServiceStatus,
    Thrust,
    Time,
)
from services.interfaces.scenario import SCENARIO_DIR, list_scenarios
from services.interfaces.tomlconfig import ConfigError
from services.plan import DashboardPlan, load_plan
from services.reload import PLAN_SERVICES, load_everywhere
from services.runtime.fair_share import DASHBOARD_NICE
from services.runtime.sdnotify import SdNotify
from services.runtime.service import (
    base_parser,
    install_stop_signals,
    normal_share,
    resolve_config,
    setup_logging,
    zenoh_options,
)
from services.runtime.zenoh_bus import QueryError, ZenohBus
from services.runtime.zenoh_log import init_zenoh_log, log_session

log = logging.getLogger("orbitemu.dashboard")

SERVICE, IDENT = "dashboard", "dashboard"
#: Period of the health panel, status message and e-stop re-publication [s].
HOUSEKEEPING_PERIOD_S = 0.5
#: Period of asking every service which scenario version it runs [s].
VERSIONS_PERIOD_S = 2.0
#: A contact wrench older than this is not drawn [s].
WRENCH_DISPLAY_TIMEOUT_S = 0.5
#: A chaser's thrust older than this [s] is not drawn (the guidance publishes one per period, 10 Hz).
THRUST_DISPLAY_TIMEOUT_S = 0.5
#: Trail length (segments per satellite) and minimum spacing [m].
TRAIL_SEGMENTS, TRAIL_STEP_M = 300, 0.003
#: Rust-side ring depths per key: robot states (newest only), ODS states (100 Hz: ~0.3 s), wrenches (500 Hz: ~0.25 s).
ROBOT_RING, SAT_RING, WRENCH_RING = 1, 32, 128
#: Joint-angle change [rad] below which an arm is not re-sent.
SCENE_EPS = 1e-6
AXIS_COLOURS = ("#e03131", "#2f9e44", "#1971c2")

#: Gain sliders: field → (label, min, max, step). Ranges cover Table 1 (P 10 / 1, D 0) with head room.
GAIN_SLIDERS: dict[str, tuple[str, float, float, float]] = {
    "p_trans": ("P trans", 0.0, 50.0, 0.5),
    "p_rot": ("P rot", 0.0, 10.0, 0.1),
    "d_trans": ("D trans", 0.0, 10.0, 0.1),
    "d_rot": ("D rot", 0.0, 10.0, 0.1),
    "error_scale": ("error scale", 0.0, 2.0, 0.05),
}
ITERATIONS_RANGE = (1, 100)


@dataclass(frozen=True)
class Options:
    """Dashboard options (flags)."""

    host: str = "127.0.0.1"
    port: int = 8080
    render_hz: float = 30.0
    plot_hz: float = 4.0
    window_s: float = 20.0
    query_timeout_s: float = 1.0
    env_map: bool = True
    expect_recorder: bool = False
    stale_after_s: float = 2.0


def approach_text(m: Any) -> str:
    """What the approach panel shows for a robot's latest state: the robot's mode, and the approach."""
    if m is None:
        return "Arm: —"
    mode = "" if m.robot_mode == "normal" else f" · robot **{m.robot_mode}** (release to resume)"
    if m.hold_reason == "approaching":
        return f"Arm: **approaching** the start pose · {max(0.0, m.approach_progress):.0%}{mode}"
    if m.hold_reason == "approach_required":
        return f"Arm: **away from the start pose** · approach on command{mode}"
    return f"Arm: {m.mode}{' (' + m.hold_reason + ')' if m.hold_reason else ''}{mode}"


def _now_s() -> float:
    return time.time()


def _clicked(action: Callable[[str], object], arg: str) -> Callable[[Any], None]:
    """A click callback running `action(arg)` (its reply text is shown by the action itself; viser's callbacks
    return None)."""

    def on_click(_event: Any) -> None:
        action(arg)

    return on_click


def _fmt_reply(ok: bool, text: str) -> str:
    return f"{'OK' if ok else 'FAILED'} · {text}" if text else ("OK" if ok else "FAILED")


# ---------------------------------------------------------------------------------------------------------------
# High-rate subscriptions without a Python callback per sample
# ---------------------------------------------------------------------------------------------------------------


class Sampler:
    """One Zenoh subscriber per concrete key, each with a bounded Rust-side ring (`RingChannel(depth)`).

    Nothing runs in Python per received sample: the render thread `drain`s the rings once per frame and decodes
    what it takes (depth 1 = the newest only). At 2 × 500 Hz robot states this costs a few dozen decodes per
    frame instead of a thousand Python callbacks per second. Malformed payloads are counted, never raised.
    """

    def __init__(self, session: Any, keys: list[str], typ: type[Any], depth: int) -> None:
        self.typ = typ
        self.rejected = 0
        self._subs = {k: session.declare_subscriber(k, zenoh.handlers.RingChannel(depth)) for k in keys}

    def drain(self) -> list[Any]:
        """Every sample held since the last drain, decoded (per key, oldest first)."""
        out = []
        for sub in self._subs.values():
            while (sample := sub.try_recv()) is not None:
                try:
                    out.append(codec.decode(sample.payload.to_bytes(), self.typ))
                except Exception:  # any failure of one sample is counted, none reaches the render thread
                    self.rejected += 1
        return out

    def close(self) -> None:
        """Undeclare every subscriber."""
        for sub in self._subs.values():
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()


# ---------------------------------------------------------------------------------------------------------------
# 3D scene
# ---------------------------------------------------------------------------------------------------------------


class SceneView:
    """The scene handles of one scenario: built once, then only poses change (`update`)."""

    def __init__(self, server: viser.ViserServer, layout: mp.SceneLayout, plan: DashboardPlan) -> None:
        self.server = server
        self.layout = layout
        sc = server.scene
        self.handles: list[Any] = []
        self.handles.append(sc.add_grid("/floor", width=4.0, height=4.0, cell_size=0.25, section_size=1.0))
        self.handles.append(sc.add_frame("/lab", axes_length=0.3, axes_radius=0.008))
        self.handles.append(sc.add_label("/lab/label", "lab", position=(0.0, 0.0, 0.32)))
        p, wxyz = mp.viser_pose(layout.lab_T_R)
        self.handles.append(sc.add_frame("/R", axes_length=0.25, axes_radius=0.006, position=p, wxyz=wxyz))
        self.handles.append(sc.add_label("/R/label", "R (CW frame)", position=(0.27, 0.0, 0.0)))

        # Arms: one batched mesh of unit cylinders for both robots (one message per frame).
        self.robot_ids = list(layout.arms)
        self._arm_pos = np.zeros((mp.ARM_INSTANCES * len(self.robot_ids), 3))
        self._arm_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (len(self._arm_pos), 1))
        self._arm_scale = np.zeros((len(self._arm_pos), 3))
        for i, rid in enumerate(self.robot_ids):
            robot = next(r for r in plan.robots if r.robot_id == rid)
            pb, wb = mp.viser_pose(robot.lab_T_base)
            self.handles.append(sc.add_frame(f"/base/{rid}", axes_length=0.15, axes_radius=0.005, position=pb, wxyz=wb))
            self.handles.append(sc.add_label(f"/base/{rid}/label", rid, position=(0.0, 0.0, -0.05)))
            self._set_arm(i, robot.q_seed_rad)
        self.arms = None
        if self.robot_ids:
            verts, faces = mp.unit_cylinder_mesh(20)
            self.arms = sc.add_batched_meshes_simple(
                "/arms", verts, faces, self._arm_wxyz, self._arm_pos, batched_scales=self._arm_scale,
                batched_colors=np.tile(mp.ArmInstances.colours(), (len(self.robot_ids), 1)), lod="off",
                cast_shadow=False, receive_shadow=False,
            )
            self.handles.append(self.arms)

        # Mockups (actual TCP), ghosts (ODS target), trails, force arrows.
        sats = layout.satellites
        init = {s.sat_id: s for s in plan.satellites}
        self.mockups = []
        ghost_pos, ghost_wxyz = [], []
        for s in sats:
            T = layout.lab_T_R * se3(init[s.sat_id].initial_position_m, init[s.sat_id].initial_orientation_xyzw)
            pos, wxyz = mp.viser_pose(T)
            ghost_pos.append(pos)
            ghost_wxyz.append(wxyz)
            frame = sc.add_frame(f"/sat/{s.sat_id}", axes_length=0.12, axes_radius=0.004, position=pos, wxyz=wxyz)
            self.handles.append(frame)
            self.handles.append(sc.add_box(f"/sat/{s.sat_id}/box", color=s.colour, dimensions=s.size_m,
                                           cast_shadow=False, receive_shadow=False))
            self.handles.append(sc.add_label(f"/sat/{s.sat_id}/label", s.sat_id,
                                             position=(0.0, 0.0, max(s.size_m) * 0.8)))
            self.mockups.append(frame)
        self.ghost_axes = self.ghost_boxes = self.trails = self.arrows = None
        if sats:
            gp, gw = np.array(ghost_pos), np.array(ghost_wxyz)
            self.ghost_axes = sc.add_batched_axes("/ghosts/axes", gw, gp, axes_length=0.15, axes_radius=0.004)
            bv, bf = mp.unit_box_mesh()
            self.ghost_boxes = sc.add_batched_meshes_simple(
                "/ghosts/boxes", bv, bf, gw, gp, batched_scales=np.array([s.size_m for s in sats]),
                batched_colors=np.array([s.colour for s in sats]), opacity=0.25, lod="off",
                cast_shadow=False, receive_shadow=False,
            )
            colours = np.repeat(np.array([s.colour for s in sats], dtype=np.uint8), TRAIL_SEGMENTS, axis=0)
            self.trails = sc.add_line_segments(
                "/trails", np.zeros((len(sats) * TRAIL_SEGMENTS, 2, 3)), np.repeat(colours[:, None, :], 2, axis=1),
                thickness=0.004,
            )
            self.arrows = sc.add_arrows(
                "/forces", np.repeat(gp[:, None, :], 2, axis=1), np.array([(40, 200, 40)] * len(sats)),
                shaft_radius=0.008, head_radius=0.02, head_length=0.04,
            )
            self.handles += [self.ghost_axes, self.ghost_boxes, self.trails, self.arrows]

    def _set_arm(self, i: int, q: object) -> None:
        inst = self.layout.arms[self.robot_ids[i]].instances(q)  # type: ignore[arg-type]
        sl = slice(i * mp.ARM_INSTANCES, (i + 1) * mp.ARM_INSTANCES)
        self._arm_pos[sl], self._arm_wxyz[sl], self._arm_scale[sl] = inst.positions, inst.wxyzs, inst.scales

    def update(self, frame: SceneFrame) -> None:
        """Apply one frame of poses (call inside `server.atomic()`)."""
        if self.arms is not None and frame.arm_q:
            for i, rid in enumerate(self.robot_ids):
                q = frame.arm_q.get(rid)
                if q is not None:
                    try:
                        self._set_arm(i, q)
                    except ValueError:  # a malformed joint vector: keep the last pose
                        pass
            self.arms.batched_positions = self._arm_pos.astype(np.float32)
            self.arms.batched_wxyzs = self._arm_wxyz.astype(np.float32)
            self.arms.batched_scales = self._arm_scale.astype(np.float32)
        for i, pose in frame.mockups.items():
            self.mockups[i].position, self.mockups[i].wxyz = pose
        if frame.ghosts is not None and self.ghost_axes is not None and self.ghost_boxes is not None:
            pos, wxyz = frame.ghosts
            self.ghost_axes.batched_positions, self.ghost_axes.batched_wxyzs = pos, wxyz
            self.ghost_boxes.batched_positions, self.ghost_boxes.batched_wxyzs = pos, wxyz
        if frame.arrows is not None and self.arrows is not None:
            self.arrows.points, self.arrows.colors = frame.arrows
        if frame.trails is not None and self.trails is not None:
            self.trails.points = frame.trails

    def remove(self) -> None:
        """Remove every node of this scene (scenario reload)."""
        for h in reversed(self.handles):
            try:
                h.remove()
            except Exception:  # already removed with its parent
                pass
        self.handles.clear()


@dataclass
class SceneFrame:
    """What changed since the last frame (None / empty = unchanged)."""

    arm_q: dict[str, list[float]]
    mockups: dict[int, tuple[np.ndarray, np.ndarray]]
    ghosts: tuple[np.ndarray, np.ndarray] | None = None
    arrows: tuple[np.ndarray, np.ndarray] | None = None
    trails: np.ndarray | None = None

    def empty(self) -> bool:
        """True if nothing needs sending."""
        return not (self.arm_q or self.mockups or self.ghosts is not None or self.arrows is not None
                    or self.trails is not None)


# ---------------------------------------------------------------------------------------------------------------
# The dashboard
# ---------------------------------------------------------------------------------------------------------------


class Dashboard:
    """Scene, GUI and the render loop around one Zenoh bus and one viser server."""

    def __init__(
        self, server: viser.ViserServer, bus: ZenohBus, keys: Keys, scenario_name: str, lab_name: str,
        opts: Options,
    ) -> None:
        self.server, self.bus, self.keys, self.opts = server, bus, keys, opts
        self.lock = threading.RLock()
        self.stop_event = threading.Event()
        self.t0_s = _now_s()
        self.lab_name = lab_name
        self.workers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dashboard-bg")
        self._gain_locks: dict[str, threading.Lock] = {}
        self._gain_pending: dict[str, set[str]] = {}

        # Low-rate subscriptions decode in their callback (bounded inbox / latest value); the high-rate ones are
        # per-key Rust-side rings drained by the render thread (`Sampler`, declared per scenario).
        self.status_in = bus.inbox(keys.status("*", "*"), ServiceStatus, maxlen=256)
        self.estop_latest = bus.latest(keys.estop, EStop)
        self.ods_pause_reason = ""  # the ODS's pause reason, from its status (the freeze line)
        self.samplers: dict[str, Sampler] = {}
        self._alive_events: deque[tuple[str, str, bool, float]] = deque(maxlen=1024)
        bus.on_alive_change(lambda s, i, up: self._alive_events.append((s, i, up, _now_s())))
        self.estop = EStopLatch(bus.publisher(keys.estop, block=True))  # a command: never dropped
        self.status_pub = bus.publisher(keys.status(SERVICE, IDENT))

        # Render-loop statistics (shown in the dashboard's own health row and status).
        self.frames = 0
        self.overruns = 0
        self.max_lateness_s = 0.0
        self.render_hz = 0.0
        self.cpu_percent = 0.0
        self.render_thread_cpu_percent = 0.0
        self.mean_step_ms = 0.0
        self.plot_updates_sent = 0

        self.scene: SceneView | None = None
        self.gui_dynamic: list[Any] = []
        self.versions: dict[str, str] = {}
        self._next_versions = 0.0
        self._load_scenario_locally(scenario_name, initial=True)
        self._build_static_gui()
        self._build_dynamic_gui()
        # Liveliness history may have arrived before our listener: seed from the bus's snapshot.
        now = _now_s()
        for s, i in bus.alive_peers():
            self.health.on_alive(s, i, True, now)
        self._thread = threading.Thread(target=self._run, name="dashboard-render", daemon=True)

    # ---- scenario ---------------------------------------------------------------------------------------------
    def _load_scenario_locally(self, name: str, initial: bool = False) -> None:
        """Compile the scenario's plan (in `--lab` or its own lab) and (re)build the scene and the mapping state."""
        plan = load_plan(name, self.lab_name).dashboard
        layout = mp.SceneLayout.from_plan(plan)
        with self.lock:
            self.scenario_name, self.plan, self.layout = name, plan, layout
            settings = mp.PlotSettings(window_s=self.opts.window_s)
            self.plots = {
                s.sat_id: mp.SatellitePlots(s.sat_id, bool(s.robot), self.t0_s, settings) for s in layout.satellites
            }
            self.trails = {s.sat_id: mp.Trail(TRAIL_SEGMENTS, TRAIL_STEP_M) for s in layout.satellites}
            expected = mp.expected_services(plan, self.opts.expect_recorder)
            if initial:
                self.health = mp.HealthTracker(expected, self.opts.stale_after_s)
            else:
                self.health.set_expected(expected)
            self.robot_latest: dict[str, RobotState] = {}
            self.sat_latest: dict[str, SatelliteState] = {}
            self.wrench_latest: dict[str, tuple[ContactWrench, float]] = {}
            self._dirty_robots: set[str] = set()
            self._dirty_sats: set[str] = set()
            self._trail_versions: tuple[int, ...] = ()
            self._arrows_shown = False
            self._sent_q: dict[str, list[float]] = {}
            self._sent_ghosts: tuple = ()
            if self.scene is not None:
                self.scene.remove()
            self.scene = SceneView(self.server, layout, plan)
            self._subscribe(plan)

    def _subscribe(self, plan: DashboardPlan) -> None:
        """(Re)declare the high-rate samplers for this scenario's robots, satellites and sensors."""
        for smp in self.samplers.values():
            smp.close()
        k, session = self.keys, self.bus.session
        self.samplers = {
            # newest robot state per frame: the scene and the 25 Hz tracking plots need no more
            "robot": Sampler(session, [k.robot_state(r.robot_id) for r in plan.robots], RobotState, ROBOT_RING),
            # every ODS state (100 Hz): the history the isochronous error interpolates in
            "sat": Sampler(session, [k.sat_state(s.sat_id) for s in plan.satellites], SatelliteState, SAT_RING),
            # every contact wrench (500 Hz): force peaks of a collision last a few ms
            "wrench": Sampler(session, [k.sat_wrench(s.sat_id) for s in plan.satellites], ContactWrench,
                              WRENCH_RING),
            # newest raw reading per sensor, read by the 2 Hz health update
            "raw": Sampler(session, [k.ft_raw(s) for s in plan.sensors], RawWrench, 1),
            # newest thrust per chaser (10 Hz guidance periods): the arrow and the Run tab's line
            "thrust": Sampler(session, [k.sat_thrust(s) for s in plan.thrusters], Thrust, 1),
        }
        self.thrust_latest: dict[str, tuple[Thrust, float]] = {}

    # ---- GUI --------------------------------------------------------------------------------------------------
    def _build_static_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False)
        self.estop_button = gui.add_button("EMERGENCY STOP", color="red", icon=viser.Icon.HAND_STOP,
                                           hint="Latched e-stop: every controller holds until released")
        self.release_button = gui.add_button("Release e-stop", color="gray")
        self.estop_md = gui.add_markdown("E-stop: **released**")
        self.freeze_md = gui.add_markdown("")

        # The e-stop runs on viser's event loop (async callbacks), not on the GUI thread pool: slow gain or ODS
        # queries occupying the pool can never delay it.
        async def on_estop(_e: Any) -> None:
            self.engage_estop()

        async def on_release(_e: Any) -> None:
            self.release_estop()

        self.estop_button.on_click(on_estop)
        self.release_button.on_click(on_release)
        with gui.add_folder("Health"):
            self.health_html = gui.add_html(mp.health_html(self.health.rows(_now_s())))
        tabs = gui.add_tab_group()
        self.tab_run = tabs.add_tab("Run", viser.Icon.PLAYER_PLAY)
        self.tab_gains = tabs.add_tab("Gains", viser.Icon.ADJUSTMENTS)
        self.tab_sensors = tabs.add_tab("Sensors", viser.Icon.HAND_FINGER)
        self.tab_plots = tabs.add_tab("Plots", viser.Icon.CHART_LINE)
        self.tab_view = tabs.add_tab("View", viser.Icon.EYE)
        with self.tab_run:
            names = list_scenarios() or [self.scenario_name]
            if self.scenario_name not in names:
                names = [self.scenario_name, *names]
            self.scenario_dd = gui.add_dropdown("Scenario", names, initial_value=self.scenario_name)
            self.ods_buttons = {}
            for cmd in ("load", "start", "pause", "resume", "reset", "stop"):
                b = gui.add_button(cmd.capitalize(), hint=f"ODS: {cmd}")
                b.on_click(_clicked(self.ods_command, cmd))
                self.ods_buttons[cmd] = b
            self.ods_reply = gui.add_text("ODS reply", "", disabled=True)
            self.ods_state_md = gui.add_markdown("ODS: —")
            self.versions_md = gui.add_markdown("Scenario per service: —")
        with self.tab_view:
            self.show_trails = gui.add_checkbox("Show trails", True)
            self.show_trails.on_update(lambda _e: self._set_visible("trails", self.show_trails.value))
            self.arrow_scale = gui.add_slider("Force arrow [m/N]", 0.01, 0.5, 0.01, mp.ArrowStyle().m_per_n)
            self.clear_trails = gui.add_button("Clear trails and plots")
            self.clear_trails.on_click(lambda _e: self._clear_history())

    def _build_dynamic_gui(self) -> None:
        """Per-scenario widgets: gains per controller, sensor tools, plots per satellite."""
        gui = self.server.gui
        for h in self.gui_dynamic:
            h.remove()
        self.gui_dynamic = []
        self.gain_widgets: dict[str, dict[str, Any]] = {}
        self.gain_replies: dict[str, Any] = {}
        with self.tab_gains:
            for robot in self.plan.robots:
                rid, gains = robot.robot_id, gains_msg(robot.gains)  # the gains the controller starts with
                folder = gui.add_folder(f"Controller {rid}")
                self.gui_dynamic.append(folder)
                with folder:
                    w: dict[str, Any] = {}
                    for field, (label, lo, hi, step) in GAIN_SLIDERS.items():
                        init = float(getattr(gains, field))
                        w[field] = gui.add_slider(f"{label} ({rid})", lo, max(hi, init), step, init)
                    w["iterations"] = gui.add_slider(f"iterations ({rid})", *ITERATIONS_RANGE, 1,
                                                     int(min(max(gains.iterations, 1), ITERATIONS_RANGE[1])))
                    for field, handle in w.items():
                        handle.on_update(lambda e, rid=rid, f=field: self._on_gain_slider(e, rid, f))
                    read = gui.add_button(f"Read gains ({rid})")
                    read.on_click(_clicked(self.read_gains, rid))
                    self.gain_replies[rid] = gui.add_text(f"Gains reply ({rid})", "", disabled=True)
                    self.gain_widgets[rid] = w
                    self._gain_locks.setdefault(rid, threading.Lock())
        self.approach_md: dict[str, Any] = {}
        self.approach_replies: dict[str, Any] = {}
        with self.tab_run:
            for robot in self.plan.robots:
                rid = robot.robot_id
                folder = gui.add_folder(f"Approach {rid} (real arm)", expand_by_default=robot.backend != "sim")
                self.gui_dynamic.append(folder)
                with folder:
                    self.approach_md[rid] = gui.add_markdown(approach_text(None))
                    go = gui.add_button(f"Approach start pose ({rid})",
                                        hint="Move the arm to the scenario's start pose along a checked joint path "
                                             f"at {robot.approach_speed_fraction:.0%} of the joint speed limits")
                    go.on_click(_clicked(lambda r: self.approach_command(r, "start"), rid))
                    ab = gui.add_button(f"Abort approach ({rid})", color="red")
                    ab.on_click(_clicked(lambda r: self.approach_command(r, "abort"), rid))
                    self.approach_replies[rid] = gui.add_text(f"Approach reply ({rid})", "", disabled=True)
        self.thrust_md: dict[str, Any] = {}
        with self.tab_run:
            for sat in self.plan.thrusters:
                folder = gui.add_folder(f"Thrust {sat} (guidance)")
                self.gui_dynamic.append(folder)
                with folder:
                    self.thrust_md[sat] = gui.add_markdown(mp.thrust_summary(None))
        with self.tab_sensors:
            folder = gui.add_folder("Operator push / tare")
            self.gui_dynamic.append(folder)
            with folder:
                ids = list(self.plan.sensors) or ["(none)"]
                self.sensor_dd = gui.add_dropdown("Sensor", ids, initial_value=ids[0])
                self.push_dir = gui.add_vector3("Push direction (R)", (1.0, 0.0, 0.0), step=0.1)
                self.push_mag = gui.add_number("Push force [N]", 1.0, min=0.0, max=50.0, step=0.1)
                self.push_dur = gui.add_number("Push duration [s]", 0.5, min=0.0, max=10.0, step=0.1)
                for cmd, label in (("push", "Push"), ("tare", "Tare"), ("clear_fault", "Clear fault")):
                    b = gui.add_button(label)
                    b.on_click(_clicked(self.sensor_command, cmd))
                self.sensor_reply = gui.add_text("Sensor reply", "", disabled=True)
        self.plot_handles: dict[str, dict[str, Any]] = {}
        with self.tab_plots:
            for s in self.layout.satellites:
                folder = gui.add_folder(f"Plots {s.sat_id}", expand_by_default=True)
                self.gui_dynamic.append(folder)
                with folder:
                    self.plot_handles[s.sat_id] = self._add_plots(s.sat_id)
        self._plot_versions: dict[tuple[str, str], int] = {}

    def _add_plots(self, sat_id: str) -> dict[str, Any]:
        plots = self.plots[sat_id]
        gui = self.server.gui
        scales: Any = {"x": {"time": False}}  # viser's uPlot TypedDicts (Scale, Series), given as plain dicts

        def series(cols: tuple[str, ...], desired_actual: bool) -> tuple[Any, ...]:
            out: list[dict[str, Any]] = [{"label": "t [s]"}]
            for k, c in enumerate(cols):
                colour = AXIS_COLOURS[k % 3] if k < 6 else "#495057"
                s: dict[str, Any] = {"label": c, "stroke": colour, "width": 1.5}
                if desired_actual and k < 3:
                    s["dash"] = (6.0, 4.0)
                out.append(s)
            return tuple(out)

        def empty(n: int) -> tuple[np.ndarray, ...]:
            return tuple(np.zeros(0) for _ in range(n + 1))

        force_series: list[Any] = list(series(mp.FORCE_COLUMNS, False))
        force_series[4] = {"label": "|F|", "stroke": "#495057", "width": 2.0}
        err_series: tuple[Any, ...] = (
            {"label": "t [s]"}, {"label": mp.ERROR_COLUMNS[0], "stroke": "#c2255c", "width": 1.5},
            {"label": mp.ERROR_COLUMNS[1], "stroke": "#5f3dc4", "width": 1.5})
        return {
            "forces": gui.add_uplot(empty(4), tuple(force_series), title=f"{sat_id}: contact force at COM [N] (R)",
                                    scales=scales, aspect=1.6),
            "velocity": gui.add_uplot(empty(6), series(mp.VELOCITY_COLUMNS, True),
                                      title=f"{sat_id}: velocity desired (dashed) vs actual [m/s]", scales=scales,
                                      aspect=1.6),
            "position": gui.add_uplot(empty(6), series(mp.POSITION_COLUMNS, True),
                                      title=f"{sat_id}: position desired (dashed) vs actual [m]", scales=scales,
                                      aspect=1.6),
            "error": gui.add_uplot(empty(2), err_series, title=f"{sat_id}: isochronous tracking error",
                                   scales=scales, aspect=1.6),
            "_series": {"forces": plots.forces, "velocity": plots.velocity, "position": plots.position,
                        "error": plots.error},
        }

    def _set_visible(self, what: str, visible: bool) -> None:
        with self.lock:
            if what == "trails" and self.scene is not None and self.scene.trails is not None:
                self.scene.trails.visible = visible

    def _clear_history(self) -> None:
        with self.lock:
            for p in self.plots.values():
                p.clear()
            for t in self.trails.values():
                t.clear()

    # ---- actions (GUI thread pool: short, bounded queries only) ------------------------------------------------
    def _alive(self, service: str, ident: str) -> bool:
        return (service, ident) in self.bus.alive_peers()

    def ods_command(self, command: str) -> str:
        """Send an ODS control command if the ODS is alive; show and return the reply text."""
        if not self._alive("ods", "ods"):
            text = f"not sent ({command}): ods is not alive"
            self.ods_reply.value = text  # type: ignore[misc]  # viser: setter apart from its getter
            return text
        scenario = str(self.scenario_dd.value) if command == "load" else ""
        if command == "load":
            return self.load_scenario(scenario)
        # the buttons name commands of ODS_COMMANDS (the request type checks it again when decoded)
        req = OdsControlRequest(command=cast(OdsCommand, command), scenario=scenario, reason="dashboard")
        try:
            rep = self.bus.query(self.keys.ods_control, req, OdsControlReply, self.opts.query_timeout_s)[0]
            text = _fmt_reply(rep.ok, f"{command} → {rep.state}" + (f" · {rep.message}" if rep.message else "")
                              + (f" · paused: {rep.pause_reason}" if rep.pause_reason else ""))
            if rep.ok and command == "load" and scenario and scenario != self.scenario_name:
                self._reload(scenario)
            self.ods_state_md.content = f"ODS: **{rep.state}** · t = {rep.scenario_time_s:.2f} s · {rep.scenario}"
        except QueryError as err:
            text = f"FAILED · {command}: {err}"
        self.ods_reply.value = text  # type: ignore[misc]  # viser: setter apart from its getter
        log.info("ods command", extra={"command": command, "reply": text})
        return text

    def load_scenario(self, name: str) -> str:
        """Load `name` into every live service (ODS, controllers, sensors: `services.reload`), or into none when
        one refuses (a robot moving, the scenario running); then show it here. Shows and returns the reply."""
        peers = [p for p in self.bus.alive_peers() if p[0] in PLAN_SERVICES]
        try:
            res = load_everywhere(self.bus, self.keys, peers, name, self.opts.query_timeout_s)
        except Exception as err:  # never let a bad reply kill the GUI thread
            res = None
            text = f"FAILED · load: {err}"
        if res is not None:
            text = _fmt_reply(res.ok, f"load {name} · {res.message}")
            if res.ok and name != self.scenario_name:
                self._reload(name)
        self.ods_reply.value = text  # type: ignore[misc]  # viser: setter apart from its getter
        self.refresh_versions()
        self.workers.submit(self._quiet, self._ods_status)
        log.info("load", extra={"scenario": name, "reply": text})
        return text

    def refresh_versions(self) -> dict[str, str]:
        """Ask every live service which scenario version it runs; show `service/id: name@hash`."""
        versions: dict[str, str] = {}
        for service, ident in sorted(p for p in self.bus.alive_peers() if p[0] in PLAN_SERVICES):
            try:
                r = self.bus.query(self.keys.plan(service, ident), PlanRequest(op="status"), PlanReply,
                                   self.opts.query_timeout_s)[0]
                versions[f"{service}/{ident}"] = f"{r.scenario}@{r.scenario_hash}"
            except QueryError:
                versions[f"{service}/{ident}"] = "(no answer)"
        self.versions = versions
        mine = f"{self.plan.scenario.name}@{self.plan.scenario.content_hash}"
        lines = [f"- {k}: `{v}`" + ("" if v == mine else " ⚠ differs from the dashboard's") for k, v in
                 versions.items()]
        content = "Scenario per service (dashboard: `" + mine + "`):\n" + ("\n".join(lines) or "- none alive")
        if content != self.versions_md.content:
            self.versions_md.content = content
        return versions

    def _reload(self, name: str) -> None:
        try:
            self._load_scenario_locally(name)
            with self.lock:
                self._build_dynamic_gui()
        except (ConfigError, FileNotFoundError, KeyError, ValueError) as err:
            log.error("cannot show scenario", extra={"scenario": name, "error": str(err)})

    def engage_estop(self) -> None:
        """Publish the latched e-stop (re-published at 2 Hz while latched) and show it."""
        self.estop.engage()
        self.estop_md.content = "E-stop: **ENGAGED** (dashboard) — robots hold until released"
        log.warning("e-stop engaged from the dashboard")

    def release_estop(self) -> None:
        """Publish the e-stop release and show it."""
        self.estop.release()
        self.estop_md.content = "E-stop: **released** (dashboard)"
        log.info("e-stop released from the dashboard")

    def _on_gain_slider(self, event: Any, robot_id: str, field: str) -> None:
        if event.client is None:  # set by us (read-back): not an operator action
            return
        self.set_gain(robot_id, field)

    def set_gain(self, robot_id: str, field: str) -> str:
        """Send the slider's current value of one gain; read back and show the gains in force.

        Per robot one query at a time, and no GUI thread ever waits for another's query: a change arriving
        while a query is in flight is marked pending and sent (with the newest slider value) by the thread that
        holds the robot's lock. A dragged slider therefore costs one query in flight, and the thread pool stays
        free (the e-stop does not use it anyway).
        """
        lock = self._gain_locks.setdefault(robot_id, threading.Lock())
        pending = self._gain_pending.setdefault(robot_id, set())
        pending.add(field)
        text = "queued"
        while pending and lock.acquire(blocking=False):
            try:
                while pending:
                    f = pending.pop()
                    widget = self.gain_widgets[robot_id][f]
                    value = int(widget.value) if f == "iterations" else float(widget.value)
                    text = self._gains_query(robot_id, gains_request(f, value))
            finally:
                lock.release()
        return text

    def read_gains(self, robot_id: str) -> str:
        """Query the controller's gains and show them in the sliders."""
        return self._gains_query(robot_id, GainsRequest(op="get"))

    def _gains_query(self, robot_id: str, req: GainsRequest) -> str:
        reply_box = self.gain_replies.get(robot_id)
        if not self._alive("controller", robot_id):
            text = f"not sent ({req.op}): controller/{robot_id} is not alive"
        else:
            try:
                rep = self.bus.query(self.keys.robot_gains(robot_id), req, GainsReply, self.opts.query_timeout_s)[0]
                if rep.gains is not None:
                    self._show_gains(robot_id, rep.gains)
                g = rep.gains
                text = _fmt_reply(rep.ok, (f"P {g.p_trans:g}/{g.p_rot:g} D {g.d_trans:g}/{g.d_rot:g} "
                                           f"scale {g.error_scale:g} it {g.iterations}" if g else "")
                                  + (f" · {rep.message}" if rep.message else ""))
            except QueryError as err:
                text = f"FAILED · {err}"
        if reply_box is not None:
            reply_box.value = text
        return text

    def approach_command(self, robot_id: str, op: str) -> str:
        """Start or abort a real arm's approach to the start pose (the controller's approach queryable)."""
        if not self._alive("controller", robot_id):
            text = f"not sent ({op}): controller/{robot_id} is not alive"
        else:
            try:
                rep = self.bus.query(self.keys.robot_approach(robot_id), ApproachRequest(op=op), ApproachReply,
                                     self.opts.query_timeout_s)[0]
                text = _fmt_reply(rep.ok, f"{rep.state} · {rep.message}" if rep.message else rep.state)
            except QueryError as err:
                text = f"FAILED · {err}"
        box = self.approach_replies.get(robot_id)
        if box is not None:
            box.value = text
        return text

    def _show_gains(self, robot_id: str, gains: Gains) -> None:
        w = self.gain_widgets.get(robot_id, {})
        for field, handle in w.items():
            v = getattr(gains, field)
            if handle.value != v:
                if v > handle.max:
                    handle.max = v
                handle.value = v  # triggers on_update with client None: ignored

    def sensor_command(self, command: str) -> str:
        """Send a sensor command (push / tare / clear_fault) if the sensor service is alive; show the reply."""
        sensor = str(self.sensor_dd.value)
        if not self._alive("ftsensor", sensor):
            text = f"not sent ({command}): ftsensor/{sensor} is not alive"
        else:
            d = [float(x) for x in self.push_dir.value]
            if command == "push" and not (np.linalg.norm(d) > 0 and all(math.isfinite(x) for x in d)):
                text = "not sent: the push direction must be a non-zero vector"
                self.sensor_reply.value = text  # type: ignore[misc]  # viser: setter apart from its getter
                return text
            req = SensorCommandRequest(command=cast(SensorCommand, command), direction=d,  # a button's command
                                       magnitude_n=float(self.push_mag.value), duration_s=float(self.push_dur.value))
            try:
                rep = self.bus.query(self.keys.ft_command(sensor), req, SensorCommandReply,
                                     self.opts.query_timeout_s)[0]
                text = _fmt_reply(rep.ok, f"{command} {sensor}" + (f" · {rep.message}" if rep.message else "")
                                  + (f" · fault: {rep.fault}" if rep.faulty else ""))
            except QueryError as err:
                text = f"FAILED · {err}"
        self.sensor_reply.value = text  # type: ignore[misc]  # viser: setter apart from its getter
        return text

    # ---- render loop ------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the render loop."""
        self._thread.start()

    def close(self) -> None:
        """Stop the loop and background work (the caller closes the bus and the server)."""
        self.stop_event.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.workers.shutdown(wait=False, cancel_futures=True)
        for smp in self.samplers.values():
            smp.close()

    def _run(self) -> None:
        period = 1.0 / self.opts.render_hz
        next_t = time.monotonic()
        next_plot = next_house = next_t
        win_t, win_cpu, win_thread_cpu, win_frames, win_step = time.monotonic(), time.process_time(), \
            time.thread_time(), 0, 0.0
        while not self.stop_event.is_set():
            now_m = time.monotonic()
            lateness = now_m - next_t
            if lateness > period:
                self.overruns += 1
                next_t = now_m  # skip missed slots instead of bursting
            self.max_lateness_s = max(self.max_lateness_s, lateness)
            t_step = time.perf_counter()
            try:
                self.step(send_plots=now_m >= next_plot, housekeeping=now_m >= next_house)
            except Exception:  # never let a bad message kill the page
                log.exception("render step failed")
            if now_m >= next_plot:
                next_plot = now_m + 1.0 / self.opts.plot_hz
            if now_m >= next_house:
                next_house = now_m + HOUSEKEEPING_PERIOD_S
            win_step += time.perf_counter() - t_step
            self.frames += 1
            win_frames += 1
            if now_m - win_t >= 2.0:
                dt = now_m - win_t
                self.render_hz = win_frames / dt
                self.cpu_percent = 100.0 * (time.process_time() - win_cpu) / dt
                self.render_thread_cpu_percent = 100.0 * (time.thread_time() - win_thread_cpu) / dt
                self.mean_step_ms = 1e3 * win_step / max(win_frames, 1)
                win_t, win_cpu, win_thread_cpu, win_frames, win_step = now_m, time.process_time(), \
                    time.thread_time(), 0, 0.0
            next_t += period
            self.stop_event.wait(max(0.0, next_t - time.monotonic()))

    def step(self, send_plots: bool = True, housekeeping: bool = True) -> None:
        """One frame: drain inboxes into the mapping, push changed poses (and plots, health) to the browsers."""
        now = _now_s()
        with self.lock:
            self._ingest(now)
            clients = len(self.server.get_clients())
            frame = self._scene_frame(now) if clients else None
            plot_updates = self._plot_updates() if (clients and send_plots) else []
        if frame is not None and not frame.empty() and self.scene is not None:
            with self.server.atomic():
                self.scene.update(frame)
        for handle, data in plot_updates:
            handle.data = data
        self.plot_updates_sent += len(plot_updates)
        if housekeeping:
            self._housekeeping(now, clients)

    def _ingest(self, now: float) -> None:
        while self._alive_events:
            s, i, up, t = self._alive_events.popleft()
            was = self.health.is_alive(s, i)
            self.health.on_alive(s, i, up, t)
            if up and not was and s == "controller" and i in self.gain_widgets:
                self.workers.submit(self._quiet, self.read_gains, i)
            if up and not was and s == "ods":
                self.workers.submit(self._quiet, self._ods_status)
        for r in self.status_in.drain():
            self.health.on_status(r.msg, now)
            if r.msg.service == "ods":
                self.ods_pause_reason = r.msg.message
        for m in self.samplers["sat"].drain():
            self.health.on_sat_state(now)
            if m.sat_id in self.plots:
                self.plots[m.sat_id].on_sat_state(m)
                self.sat_latest[m.sat_id] = m
                self._dirty_sats.add(m.sat_id)
        for m in self.samplers["robot"].drain():
            self.health.on_robot_state(m, now)
            if m.robot_id in self.layout.arms:
                self.robot_latest[m.robot_id] = m
                self._dirty_robots.add(m.robot_id)
                if m.sat_id in self.plots:
                    self.plots[m.sat_id].on_robot_state(m)
        for m in self.samplers["thrust"].drain():
            self.thrust_latest[m.sat_id] = (m, now)
        for m in self.samplers["wrench"].drain():
            self.health.on_contact_wrench(m, now)
            if m.sat_id in self.plots:
                self.plots[m.sat_id].on_wrench(m)
                self.wrench_latest[m.sat_id] = (m, now)

    def _show_freeze(self) -> None:
        """The freeze line under the e-stop buttons: latched / released, awaiting resume / re-converging."""
        latest = self.estop_latest.get()
        engaged = self.estop.latched or (latest is not None and latest.msg.engaged)
        with self.lock:
            sats = list(self.sat_latest.values())
            robots = list(self.robot_latest.values())
        run_state = sats[0].run_state if sats else ""
        text = mp.freeze_summary(engaged, run_state, self.ods_pause_reason, robots)
        if text != self.freeze_md.content:
            self.freeze_md.content = text

    def _quiet(self, fn: Callable[..., object], *args: object) -> None:
        try:
            fn(*args)
        except Exception:
            log.exception("background action failed")

    def _ods_status(self) -> None:
        try:
            rep = self.bus.query(self.keys.ods_control, OdsControlRequest(command="status"), OdsControlReply,
                                 self.opts.query_timeout_s)[0]
            self.ods_state_md.content = f"ODS: **{rep.state}** · t = {rep.scenario_time_s:.2f} s · {rep.scenario}"
        except QueryError:
            pass

    def _scene_frame(self, now: float) -> SceneFrame:
        layout = self.layout
        frame = SceneFrame(arm_q={}, mockups={})
        for rid in list(self._dirty_robots):
            q = self.robot_latest[rid].q
            last = self._sent_q.get(rid)
            if last is not None and len(last) == len(q) and np.allclose(q, last, rtol=0.0, atol=SCENE_EPS):
                self._dirty_robots.discard(rid)  # nothing moved: send nothing (idle robots cost no bandwidth)
                continue
            frame.arm_q[rid] = self._sent_q[rid] = list(q)
        moved = False
        for i, s in enumerate(layout.satellites):
            pose_R = None
            if s.robot and s.robot in self._dirty_robots:
                pose_R = self.robot_latest[s.robot].tcp_R
            elif not s.robot and s.sat_id in self._dirty_sats:
                pose_R = self.sat_latest[s.sat_id].pose
            if pose_R is not None:
                T = layout.lab_pose_of_R_pose(pose_R)
                frame.mockups[i] = mp.viser_pose(T)
                self.trails[s.sat_id].add(T.translation)
                moved = True
        ghost_key = tuple((m.pose.position.to_list(), m.pose.orientation.to_list()) for m in self.sat_latest.values())
        if ghost_key == self._sent_ghosts:
            self._dirty_sats.clear()
        if self._dirty_sats:
            self._sent_ghosts = ghost_key
            pos = np.zeros((len(layout.satellites), 3))
            wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (len(layout.satellites), 1))
            have_all = True
            for i, s in enumerate(layout.satellites):
                st = self.sat_latest.get(s.sat_id)
                if st is None:
                    have_all = False
                    break
                pos[i], wxyz[i] = mp.viser_pose(layout.lab_pose_of_R_pose(st.pose))
            if have_all:
                frame.ghosts = (pos.astype(np.float32), wxyz.astype(np.float32))
        # Force arrows at the mockup COM (actual pose), force rotated from R to lab.
        style = mp.ArrowStyle(m_per_n=float(self.arrow_scale.value))
        pts = np.zeros((len(layout.satellites), 2, 3))
        cols = np.zeros((len(layout.satellites), 3), dtype=np.uint8)
        any_force = False
        for i, s in enumerate(layout.satellites):
            com = self._mockup_position(s)
            w = self.wrench_latest.get(s.sat_id)
            force = np.zeros(3)
            arrow = style
            if w is not None and now - w[1] <= WRENCH_DISPLAY_TIMEOUT_S:
                force = layout.lab_vector_of_R(vec(w[0].wrench.force))
            elif (th := self.thrust_latest.get(s.sat_id)) is not None and now - th[1] <= THRUST_DISPLAY_TIMEOUT_S:
                force, arrow = layout.lab_vector_of_R(vec(th[0].force)), mp.THRUST_ARROW  # a chaser's thrust
            seg, colour, mag = mp.force_arrow(com, force, arrow)
            pts[i], cols[i] = seg, colour
            any_force = any_force or mag >= arrow.min_force_n
        if any_force or self._arrows_shown or moved:
            frame.arrows = (pts.astype(np.float32), cols)
            self._arrows_shown = any_force
        versions = tuple(t.version for t in self.trails.values())
        if versions != self._trail_versions:
            self._trail_versions = versions
            frame.trails = np.concatenate([self.trails[s.sat_id].segments() for s in layout.satellites]).astype(
                np.float32
            )
        self._dirty_robots.clear()
        self._dirty_sats.clear()
        return frame

    def _mockup_position(self, s: mp.SatelliteLayout) -> np.ndarray:
        if s.robot and s.robot in self.robot_latest:
            return self.layout.lab_pose_of_R_pose(self.robot_latest[s.robot].tcp_R).translation
        st = self.sat_latest.get(s.sat_id)
        if st is not None:
            return self.layout.lab_pose_of_R_pose(st.pose).translation
        return self.layout.lab_T_R.translation.copy()

    def _plot_updates(self) -> list[tuple[Any, tuple[np.ndarray, ...]]]:
        out = []
        for sat_id, handles in self.plot_handles.items():
            for name, series in handles["_series"].items():
                key = (sat_id, name)
                if self._plot_versions.get(key) != series.version:
                    self._plot_versions[key] = series.version
                    out.append((handles[name], series.arrays()))
        return out

    def _housekeeping(self, now: float, clients: int) -> None:
        with self.lock:
            for raw in self.samplers["raw"].drain():  # the newest raw reading per sensor
                self.health.on_raw_wrench(raw, now)
            rows = self.health.rows(now)
            approach = {rid: approach_text(self.robot_latest.get(rid)) for rid in getattr(self, "approach_md", {})}
            thrust = {sat: mp.thrust_summary(x[0] if (x := self.thrust_latest.get(sat)) else None)
                      for sat in getattr(self, "thrust_md", {})}
        for sat, text in thrust.items():
            if self.thrust_md[sat].content != text:
                self.thrust_md[sat].content = text
        for rid, text in approach.items():
            if self.approach_md[rid].content != text:
                self.approach_md[rid].content = text
        content = mp.health_html(rows)
        if content != self.health_html.content:
            self.health_html.content = content
        self.estop.republish()  # keep the latch visible to late joiners and lossy links
        if time.monotonic() >= self._next_versions:
            self._next_versions = time.monotonic() + VERSIONS_PERIOD_S
            self.workers.submit(self._quiet, self.refresh_versions)
        latest = self.estop_latest.get()
        if latest is not None and not self.estop.latched:
            e = latest.msg
            text = (f"E-stop: **ENGAGED** by {e.source or '?'} ({e.reason})" if e.engaged
                    else f"E-stop: **released** ({e.source or '?'})")
            if text != self.estop_md.content:
                self.estop_md.content = text
        self._show_freeze()
        self.status_pub.put(ServiceStatus(
            timestamp=Time.from_ns(time.time_ns()), service=SERVICE, id=IDENT, state="running",
            message=f"{clients} browser(s)", loop_hz=round(self.render_hz, 1), cycles=self.frames,
            overruns=self.overruns, max_lateness_s=self.max_lateness_s,
            details={"cpu_percent": round(self.cpu_percent, 1), "render_hz": round(self.render_hz, 1),
                     "render_thread_cpu_percent": round(self.render_thread_cpu_percent, 1),
                     "step_ms": round(self.mean_step_ms, 2), "clients": clients,
                     "plot_updates": self.plot_updates_sent},
        ))


# ---------------------------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------------------------


def scenario_display_name(name_or_path: str) -> str:
    """A scenario under scenarios/ by its name (what the dropdown lists and the ODS accepts), else as given."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.resolve().parent == SCENARIO_DIR.resolve():
        return p.stem
    return name_or_path


def build_parser() -> argparse.ArgumentParser:
    """The dashboard's flags: the common service flags plus web-server and rendering options."""
    p = base_parser("orbitemu dashboard", "The operator dashboard (viser, in the browser).", needs_id=False)
    g = p.add_argument_group("dashboard")
    g.add_argument("--host", default="127.0.0.1", help="address the web server binds to (default 127.0.0.1)")
    g.add_argument("--port", type=int, default=8080, help="web port (a taken port moves to the next free one)")
    g.add_argument("--render-hz", type=float, default=30.0, help="scene update rate [Hz] (default 30)")
    g.add_argument("--plot-hz", type=float, default=4.0, help="plot refresh rate [Hz] (default 4)")
    g.add_argument("--window-s", type=float, default=20.0, help="rolling plot window [s] (default 20)")
    g.add_argument("--query-timeout-s", type=float, default=1.0, help="timeout of every control query [s]")
    g.add_argument("--stale-after-s", type=float, default=2.0,
                   help="a service whose token is present but which sent nothing for this long shows as stale [s]")
    g.add_argument("--no-env-map", action="store_true",
                   help="no environment map and no shadows (fast software rendering: tests, old laptops)")
    g.add_argument("--expect-recorder", action="store_true",
                   help="list the recorder as an expected service in the health panel (when `up --record` runs one)")
    p.set_defaults(nice=DASHBOARD_NICE)
    return p


def options_from(args: argparse.Namespace) -> Options:
    """Options from parsed flags (range-checked)."""
    for name in ("render_hz", "plot_hz", "window_s", "query_timeout_s", "stale_after_s"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be 0..65535, got {args.port}")
    return Options(host=args.host, port=args.port, render_hz=args.render_hz, plot_hz=args.plot_hz,
                   window_s=args.window_s, query_timeout_s=args.query_timeout_s, env_map=not args.no_env_map,
                   expect_recorder=args.expect_recorder, stale_after_s=args.stale_after_s)


def watch_render_loop(app: Dashboard, stop: threading.Event, notify: SdNotify,
                      every: Callable[[], None] | None = None) -> None:
    """Until `stop`: feed systemd's watchdog while the render loop makes progress (its frame count grows), so a
    hung render loop stops the pings and systemd restarts the dashboard; `every` runs each period too."""
    frames = -1
    period = max(0.05, min(1.0, notify.watchdog_s / 4)) if notify.watchdog_s else 0.5
    while not stop.wait(period):
        if app.frames != frames:
            frames = app.frames
            notify.ping()
        if every is not None:
            try:
                every()
            except Exception:  # the access panel must never stop the watchdog
                log.exception("access panel update failed")


def exposure(args: argparse.Namespace, options: dict[str, Any], opts: Options) -> tuple[str, int, str | None]:
    """(host, port, password hash or None) from the flags over the config's [options] host/port/password_hash.
    A non-loopback host without a password hash is refused: anyone on the lab network could operate the lab."""
    unknown = set(options) - {"host", "port", "password_hash"}
    if unknown:
        raise ValueError(f"[options]: unknown key(s) {', '.join(sorted(unknown))} (allowed: host, port, password_hash)")
    host = opts.host if opts.host != "127.0.0.1" else str(options.get("host", opts.host))
    port = opts.port if opts.port != 8080 else int(options.get("port", opts.port))
    stored = options.get("password_hash")
    if is_loopback(host):
        return host, port, None
    if not stored:
        raise ValueError(f"binding the dashboard to {host} (not loopback) needs a password: set [options] "
                         "password_hash from `orbitemu deploy dashboard-password` (docs/dashboard.md)")
    check_hash(str(stored))
    return host, port, str(stored)


def main(argv: list[str] | None = None) -> int:
    """Run the dashboard until SIGINT/SIGTERM. Prints `dashboard: http://HOST:PORT` once serving."""
    args = build_parser().parse_args(argv)
    try:
        cfg = resolve_config(args)
        opts = options_from(args)
    except (ConfigError, ValueError) as err:
        print(f"orbitemu dashboard: {err}", file=sys.stderr)
        return 2
    try:
        setup_logging(SERVICE, IDENT, cfg.log_level, cfg.log_format)
        keys = Keys(cfg.key_prefix)
    except ValueError as err:
        print(f"orbitemu dashboard: {err}", file=sys.stderr)
        return 2
    scenario = scenario_display_name(cfg.scenario or next(iter(list_scenarios()), ""))
    if not scenario:
        print("orbitemu dashboard: no --scenario given and no scenario in scenarios/", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_signals(stop)
    init_zenoh_log()
    zopts = zenoh_options(args, cfg)
    try:
        bus = ZenohBus(zopts, keys, SERVICE, IDENT)
    except Exception as err:  # zenoh raises its own error type
        log.error("cannot open the Zenoh session", extra={"error": str(err)})
        return 3
    links = log_session(bus.session, zopts)  # noqa: F841 - kept alive: logs every link up/down
    notify = SdNotify()
    server: viser.ViserServer | None = None
    app: Dashboard | None = None
    proxy: AuthProxy | None = None
    try:
        host, port, password_hash = exposure(args, cfg.options, opts)
    except ValueError as err:
        log.error("cannot start", extra={"error": str(err)})
        bus.close()
        return 2
    try:
        # on the lab network viser listens on loopback only, behind the password gate (dashboard/access.py)
        server = viser.ViserServer(host=host if password_hash is None else "127.0.0.1",
                                   port=port if password_hash is None else 0, label="orbitemu", verbose=False)
        if password_hash is not None:
            proxy = AuthProxy(host, port, server.get_port(), password_hash)
            proxy.start()
        opts = Options(**{**opts.__dict__, "host": host})
        server.scene.set_up_direction("+z")
        if not opts.env_map:
            server.scene.configure_environment_map(hdri=None)
            server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        server.initial_camera.position = (2.6, -2.6, 2.2)
        server.initial_camera.look_at = (0.0, 0.0, 1.1)
        try:
            app = Dashboard(server, bus, keys, scenario, cfg.lab, opts)
        except (ConfigError, FileNotFoundError, KeyError, ValueError) as err:
            log.error("cannot start", extra={"error": str(err).strip('"')})
            return 2
        app.start()
        for problem in normal_share(args, fast_loop=False):  # after every thread is started: all of them
            log.warning(problem)
        port = server.get_port() if proxy is None else proxy.port
        access = server.gui.add_markdown(connected_text(proxy, len(server.get_clients())))
        shown_host = "127.0.0.1" if opts.host in ("0.0.0.0", "127.0.0.1", "localhost") else opts.host
        print(f"dashboard: http://{shown_host}:{port}", flush=True)
        log.info("serving", extra={"url": f"http://{shown_host}:{port}", "bind": opts.host, "scenario": scenario})
        notify.ready(f"serving http://{shown_host}:{port}")
        watch_render_loop(app, stop, notify, lambda: setattr(
            access, "content", connected_text(proxy, len(server.get_clients()))))
        notify.stopping()
        return 0
    except Exception:
        log.exception("crashed")
        return 1
    finally:
        if app is not None:
            app.close()
        if proxy is not None:
            proxy.stop()
        if server is not None:
            server.stop()
        bus.close()


if __name__ == "__main__":
    sys.exit(main())
