"""The dashboard in a real browser (headless Debian chromium driven by Playwright), as the operator uses it.

1. With no other service running the page loads, every service shows "missing", and a control is refused
   ("not sent") instead of being sent into the void.
2. Against a live `orbitemu up collision --headless --no-start` plus a dashboard process connected to it:
   the page loads, the 3D canvas renders (screenshot `artifacts/dashboard.png`, pixel variance checked), clicking
   Start makes both satellites move (seen by a Zenoh subscriber here), moving the P slider changes the
   controller's gain (read back through the gains queryable), the e-stop button holds both robots within 0.5 s
   (RobotState mode "holding", hold_reason "estop"), "Release e-stop" lifts the latch but moves nothing (both
   hold on the e-stop's pause, the page says "awaiting resume"), "Resume" re-converges them and they track again,
   and killing a sensor service turns its health row red.

Synchronisation is on process output, liveliness, replies and published state; every wait is bounded and every
child process is killed in a `finally`. Chromium's software renderer is slow on a loaded CI box, hence the
generous page bounds; the e-stop bound is the acceptance criterion itself, timed from the click as the page
registers it, to the controllers' own time stamps of their first holding cycles.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import EStop, GainsReply, GainsRequest, RobotState, SatelliteState
from services.interfaces.scenario import load_scenario
from services.runtime.zenoh_bus import ZenohOptions, open_client_session, query
from tests.support import free_port
from tests.support import wait_until as wait_for

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts"
PY = sys.executable

#: Bounds [s]. Page/process bounds are generous (software WebGL on 2 shared cores); the e-stop one is the spec.
PROCESS_START_S = 120.0
PAGE_S = 120.0
STATE_S = 20.0
ESTOP_HOLD_S = 0.5
RED = "rgb(201, 42, 42)"  # mapping.HEALTH_COLOURS["gone"]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.live,
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} missing (apt-get install -y chromium)"),
]


# ---------------------------------------------------------------------------------------------------------------
# Helpers: child processes, a Zenoh observer, the browser
# ---------------------------------------------------------------------------------------------------------------


class Child:
    """A child process in its own process group, its merged output collected line by line."""

    def __init__(self, name: str, argv: list[str]) -> None:
        self.name = name
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        self._pump = threading.Thread(target=self._read, daemon=True)
        self._pump.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The first output line matching `pattern` (fails if the process exits first or time runs out)."""
        rx = re.compile(pattern)

        def found() -> re.Match[str] | None:
            for line in list(self.lines):
                if m := rx.search(line):
                    return m
            if self.proc.poll() is not None:
                pytest.fail(f"{self.name} exited ({self.proc.returncode}) before printing {pattern!r}:\n"
                            + "".join(self.lines[-30:]))
            return None

        return wait_for(found, timeout_s, f"{self.name} to print {pattern!r}")  # type: ignore[return-value]

    def child_pids(self) -> list[int]:
        """Pids of this process's direct children (from /proc)."""
        out = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                with contextlib.suppress(OSError):
                    stat = (d / "stat").read_text()
                    if int(stat.rsplit(")", 1)[1].split()[1]) == self.proc.pid:
                        out.append(int(d.name))
        return out

    def stop(self, grace_s: float = 20.0) -> None:
        """SIGTERM the group, SIGKILL after `grace_s`."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)


def kill_leftovers(pids: list[int]) -> None:
    """SIGKILL children of our supervisor that it did not stop (checked by command line: no pid reuse)."""
    for pid in pids:
        if "services.cli" in cmdline(pid):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)


def cmdline(pid: int) -> str:
    """A process's command line (empty if gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


class Observer:
    """The test's own Zenoh session: liveliness, satellite and robot states, gains queries."""

    def __init__(self, endpoint: str, keys: Keys) -> None:
        self.keys = keys
        self.session = open_client_session(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(endpoint,)))
        self.lock = threading.Lock()
        self.alive: set[str] = set()
        self.sats: dict[str, SatelliteState] = {}
        self.robots: list[tuple[float, RobotState]] = []
        self._decl = [
            self.session.liveliness().declare_subscriber(keys.alive_all, self._on_alive, history=True),
            self.session.declare_subscriber(keys.sat_state("*"), self._on_sat),
            self.session.declare_subscriber(keys.robot_state("*"), self._on_robot),
            self.session.declare_subscriber(keys.estop, self._on_estop),
        ]
        self.estop_seen: list[float] = []
        self.estops: list[tuple[float, bool, str, str]] = []

    def _on_alive(self, s: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(s.key_expr))
        if parsed:
            with self.lock:
                (self.alive.add if s.kind == zenoh.SampleKind.PUT else self.alive.discard)("/".join(parsed))

    def _on_sat(self, s: zenoh.Sample) -> None:
        m = codec.decode(s.payload.to_bytes(), SatelliteState)
        with self.lock:
            self.sats[m.sat_id] = m

    def _on_robot(self, s: zenoh.Sample) -> None:
        m = codec.decode(s.payload.to_bytes(), RobotState)
        with self.lock:
            self.robots.append((time.monotonic(), m))
            del self.robots[:-4000]

    def _on_estop(self, s: zenoh.Sample) -> None:
        m = codec.decode(s.payload.to_bytes(), EStop)
        with self.lock:
            self.estop_seen.append(time.monotonic())
            self.estops.append((time.monotonic(), m.engaged, m.source, m.reason))

    def wait_alive(self, names: set[str], timeout_s: float) -> None:
        """Until every `service/id` in `names` has a liveliness token."""
        wait_for(lambda: names <= self.alive, timeout_s, f"liveliness of {sorted(names)} (have {sorted(self.alive)})")

    def sat_position(self, sat: str) -> np.ndarray | None:
        """Latest published position of a satellite in R [m]."""
        with self.lock:
            m = self.sats.get(sat)
        return None if m is None else np.array(m.pose.position.to_list())

    def robots_since(self, t_mono: float) -> list[RobotState]:
        """Robot states received after `t_mono` (monotonic clock of this process)."""
        with self.lock:
            return [m for t, m in self.robots if t > t_mono]

    def gains(self, robot: str) -> GainsReply:
        """The controller's gains through its queryable."""
        return query(self.session, self.keys.robot_gains(robot), GainsRequest(op="get"), GainsReply, 2.0)[0]

    def close(self) -> None:
        """Close the session."""
        self.session.close()


@contextlib.contextmanager
def browser_page() -> Iterator[object]:
    """A fresh chromium page (closed afterwards)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 800})
            page.set_default_timeout(PAGE_S * 1000)
            yield page
        finally:
            browser.close()


def start_dashboard(*zenoh_flags: str) -> tuple[Child, str]:
    """A dashboard process (fast lighting for the software renderer) and the URL it printed."""
    dash = Child("dashboard", [PY, "-m", "services.cli", "dashboard", "--scenario", "collision", "--port", "0",
                               "--no-env-map", "--listen", "tcp/127.0.0.1:0", *zenoh_flags])
    url = dash.wait_line(r"dashboard: (http://127\.0\.0\.1:\d+)", PROCESS_START_S).group(1)
    return dash, url


def text_value(page: object, label: str) -> str:
    """The value of a viser text field by its label (viser's label `for` does not point at the <input>)."""
    xpath = (f'xpath=//label[normalize-space(.)="{label}"]'
             '/ancestor::div[contains(@class, "mantine-Flex-root")][1]//input')
    return str(page.locator(xpath).first.input_value())  # type: ignore[attr-defined]


def wait_health(page: object, name: str, state: str, timeout_s: float = PAGE_S) -> None:
    """Until the health row of `name` shows `state`, checked inside the page (the table is re-rendered often)."""
    page.wait_for_function(  # type: ignore[attr-defined]
        "([n, s]) => document.querySelector(`[data-service=\"${n}\"][data-health=\"${s}\"]`) !== null",
        arg=[name, state], polling=200, timeout=timeout_s * 1000,
    )


def health_colour(page: object, name: str) -> str:
    """Computed CSS colour of the state cell of a health row."""
    return str(page.evaluate(  # type: ignore[attr-defined]
        "n => getComputedStyle(document.querySelector(`[data-service=\"${n}\"] td:nth-child(3)`)).color", name))


def health_of(page: object) -> dict[str, str]:
    """service/id → health state, as the page shows it."""
    return {e.get_attribute("data-service"): e.get_attribute("data-health")  # type: ignore[attr-defined]
            for e in page.query_selector_all("[data-service]")}  # type: ignore[attr-defined]


def canvas_variance(png_path: Path, box: dict[str, float]) -> tuple[float, int]:
    """(grey-level variance, number of distinct colours) of the canvas region of a screenshot."""
    from PIL import Image

    img = Image.open(png_path).convert("RGB")
    x0, y0 = max(0, int(box["x"])), max(0, int(box["y"]))
    crop = np.asarray(img.crop((x0, y0, x0 + int(box["width"]), y0 + int(box["height"]))), dtype=float)
    grey = crop.mean(axis=2)
    colours = len(np.unique(crop.reshape(-1, 3).astype(np.uint8), axis=0))
    return float(grey.var()), colours


# ---------------------------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.timeout(600)
def test_startup_alone_shows_every_service_missing() -> None:
    """No other service: the page loads, every expected service is "missing", controls are refused, no crash."""
    dash = None
    try:
        dash, url = start_dashboard()
        with browser_page() as page:
            page.goto(url)
            wait_health(page, "ods/ods", "missing")
            rows = health_of(page)
            scenario = load_scenario("collision")
            expected = {"ods/ods"} | {f"controller/{r.id}" for r in scenario.robot} | {
                f"ftsensor/{s.id}" for s in scenario.sensor}
            assert expected <= set(rows), rows
            assert {rows[k] for k in expected} == {"missing"}, rows
            wait_health(page, "dashboard/dashboard", "alive")
            page.get_by_role("button", name="Start", exact=True).click()
            wait_for(lambda: "not sent" in text_value(page, "ODS reply"), STATE_S,
                     "the ODS reply to say the command was not sent")
            assert dash.proc.poll() is None, "".join(dash.lines[-30:])
    finally:
        if dash is not None:
            dash.stop()


@pytest.mark.timeout(900)
def test_live_scenario_start_gains_estop_and_health() -> None:
    """Against a live `orbitemu up collision`: render, start, P slider, e-stop within 0.5 s, killed service red."""
    ARTIFACTS.mkdir(exist_ok=True)
    keys = Keys("emu")
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    up = dash = obs = None
    up_children: list[int] = []
    try:
        up = Child("up", [PY, "-m", "services.cli", "up", "collision", "--headless", "--no-start",
                          "--zenoh-port", str(zport)])  # the services' logs too: failures quote them
        up.wait_line(r"scenario collision: loaded", PROCESS_START_S)
        up_children = up.child_pids()
        obs = Observer(endpoint, keys)
        services = {"ods/ods", "controller/robot_1", "controller/robot_2", "ftsensor/ft_1", "ftsensor/ft_2"}
        obs.wait_alive(services, STATE_S)
        dash, url = start_dashboard("--connect", endpoint)
        obs.wait_alive({"dashboard/dashboard"}, STATE_S)

        with browser_page() as page:
            page.goto(url)
            for name in sorted(services):
                wait_health(page, name, "alive")

            # The 3D canvas renders something (not a blank or uniform frame).
            canvas = page.locator("canvas").first
            canvas.wait_for(state="visible")
            shot = ARTIFACTS / "dashboard.png"

            def rendered() -> bool:
                page.screenshot(path=str(shot))
                var, colours = canvas_variance(shot, canvas.bounding_box())
                return var > 20.0 and colours > 50

            wait_for(rendered, PAGE_S, "the 3D canvas to render", poll_s=0.5)

            # Start: both satellites move (seen on the bus, not in the page).
            scenario = load_scenario("collision")
            before = {}
            for sat in scenario.satellite:  # the ODS may not publish before the start: then the initial state
                p = obs.sat_position(sat.id)
                before[sat.id] = p if p is not None else np.array(sat.position_m)
            page.get_by_role("button", name="Start", exact=True).click()
            wait_for(lambda: text_value(page, "ODS reply").startswith("OK · start"), STATE_S,
                     "the ODS to accept start")

            def moved() -> bool:
                now = {k: obs.sat_position(k) for k in before}
                return all(v is not None and np.linalg.norm(v - before[k]) > 1e-3 for k, v in now.items())

            wait_for(moved, STATE_S, "both satellites to move")

            # P slider → controller gain, read back through the queryable.
            p0 = obs.gains("robot_1").gains.p_trans
            page.get_by_role("tab", name="Gains").click()
            label = page.locator("label", has_text=re.compile(r"^P trans \(robot_1\)$"))
            slider = page.locator(f'[id="{label.get_attribute("for")}"]').get_by_role("slider")
            slider.focus()
            slider.press("ArrowRight")
            wait_for(lambda: not math.isclose(obs.gains("robot_1").gains.p_trans, p0), STATE_S,
                     "the controller's P gain to change", poll_s=0.1)
            assert obs.gains("robot_1").gains.p_trans == pytest.approx(p0 + 0.5)
            wait_for(lambda: "OK" in text_value(page, "Gains reply (robot_1)"), STATE_S,
                     "the gains reply in the page")

            # E-stop: both robots hold (reason estop) within 0.5 s of the click, timed from the moment the page
            # registers the click (a capture listener, the browser's wall clock = this host's): the time
            # Playwright's input takes to reach a page busy software-rendering is the test harness's, not the
            # operator's (measured: 0.06-0.53 s on this 2-core machine).
            page.evaluate("""() => { window.__estopAt = null; document.addEventListener('click', (e) => {
                const b = e.target.closest('button');
                if (b && b.textContent.includes('EMERGENCY STOP') && window.__estopAt === null) {
                    window.__estopAt = Date.now(); } }, true); }""")
            # Playwright's own click (waits until the button is stable and would receive the click): a click at
            # a bounding box's centre missed the button when the panel's layout moved in between (the page then
            # never saw a click at all).
            t_click = time.monotonic()
            page.get_by_role("button", name="EMERGENCY STOP").click()
            t_clicked = time.monotonic()
            wall_minus_mono = time.time() - time.monotonic()
            t_page_wall = float(page.evaluate("() => window.__estopAt")) / 1e3
            t_page = t_page_wall - wall_minus_mono  # monotonic [s]

            def both_holding() -> float | None:
                """The later of the two robots' first holding cycles, by the controllers' own time stamps
                (this observer's receive time would add its own scheduling delay)."""
                first: dict[str, float] = {}
                for m in obs.robots_since(t_click):
                    if m.mode == "holding" and m.hold_reason == "estop" and m.robot_id not in first:
                        first[m.robot_id] = m.timestamp.to_s()
                if {"robot_1", "robot_2"} <= set(first):
                    return max(first.values()) - t_page_wall
                return None

            try:
                elapsed = wait_for(both_holding, 5.0, "both robots to hold on e-stop", poll_s=0.005)
            except AssertionError as err:
                last = {m.robot_id: (m.mode, m.hold_reason) for m in obs.robots_since(t_click)}
                raise AssertionError(
                    f"{err}; the page registered the click {t_page - t_click:.3f} s after it was sent; e-stop "
                    f"messages on the bus since: {sum(t > t_click for t in obs.estop_seen)}; last robot states: "
                    f"{last}") from None
            on_bus = next((t - t_page for t in obs.estop_seen if t > t_click), math.nan)
            print(f"e-stop: Playwright's click reached the page after {t_page - t_click:.3f} s (returned after "
                  f"{t_clicked - t_click:.3f} s); from the page's click: on the bus {on_bus:.3f} s, both robots "
                  f"holding {elapsed:.3f} s")
            assert elapsed <= ESTOP_HOLD_S, (
                f"robots held {elapsed:.3f} s after the page's click (allowed {ESTOP_HOLD_S}); e-stop on the bus "
                f"{on_bus:.3f} s after it")

            # Release: the latched e-stop is lifted, but the e-stop froze the scenario too (the ODS paused), so the
            # robots hold on the pause — re-armed, not moving — and the page says so; only Resume (Run tab) moves
            # them: slowly back onto their paused satellites, then tracking again.
            t_release = time.monotonic()
            page.get_by_role("button", name="Release e-stop").click()

            def both(pred: object, since: float) -> float | None:
                states = {m.robot_id: m for m in obs.robots_since(since)}
                if all(r in states and pred(states[r]) for r in ("robot_1", "robot_2")):  # type: ignore[operator]
                    return time.monotonic() - since
                return None

            def diagnose(err: AssertionError, since: float) -> AssertionError:
                last = {m.robot_id: (m.mode, m.hold_reason) for m in obs.robots_since(since)}  # type: ignore
                seen = [(round(t - since, 3), e, src, why) for t, e, src, why in obs.estops if t > since - 1]  # type: ignore
                logs = [ln.strip()[:300] for ln in list(up.lines)  # type: ignore[union-attr]
                        if re.search(r"protective|e-stop|paused|resum|msg=\"mode", ln)]
                return AssertionError(f"{err}; last robot states: {last}; e-stop messages from 1 s before on (s "
                                      f"after, engaged, source, reason): {seen[:12]}; service log: {logs[-25:]}")

            try:
                wait_for(lambda: both(lambda m: (m.mode, m.hold_reason) == ("holding", "paused"), t_release),
                         STATE_S, "both robots to hold on the e-stop's pause after the release")
                page.get_by_text("awaiting resume").wait_for(timeout=STATE_S * 1000)
            except AssertionError as err:
                raise diagnose(err, t_release) from None
            page.get_by_role("tab", name="Run").click()
            t_resume = time.monotonic()
            page.get_by_role("button", name="Resume", exact=True).click()
            try:
                resumed = wait_for(lambda: both(lambda m: m.mode == "tracking", t_resume), STATE_S,
                                   "both robots to re-converge and track after the resume")
            except AssertionError as err:
                raise diagnose(err, t_resume) from None
            with obs.lock:  # between the release and the resume nothing tracked: re-armed, not moving
                between = [m for t, m in obs.robots if t_release < t < t_resume]
            assert between and all(m.mode == "holding" for m in between), {(m.mode, m.hold_reason) for m in between}
            print(f"release and resume: both robots tracking {resumed:.3f} s after the resume click")
            page.get_by_text("released (dashboard)").wait_for(timeout=STATE_S * 1000)

            # Kill one service: its row turns red ("gone").
            victim = next(p for p in up_children if "ftsensor" in cmdline(p) and "ft_2" in cmdline(p))
            os.kill(victim, signal.SIGKILL)
            wait_health(page, "ftsensor/ft_2", "gone", STATE_S)
            assert health_colour(page, "ftsensor/ft_2") == RED
            page.screenshot(path=str(ARTIFACTS / "dashboard_after.png"))
            assert dash.proc.poll() is None, "".join(dash.lines[-30:])
    finally:
        if obs is not None:
            obs.close()
        if dash is not None:
            dash.stop()
        if up is not None:
            up.stop()
        kill_leftovers(up_children)
