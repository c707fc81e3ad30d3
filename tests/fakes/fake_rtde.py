"""A fake of ur-rtde 1.6.5's ``RTDEControlInterface`` and ``RTDEReceiveInterface`` that behaves like a UR10e.

Same class names, method names, parameter order and defaults as the pybind11 signatures of ur-rtde 1.6.5 (a test
checks them against the installed wheel's docstrings). Both interfaces attach to one :class:`FakeUrController`
(the "robot"):

* **in-process**: a controller registered in :data:`CONTROLLERS` under the host name. Robot time advances only by
  :meth:`FakeUrController.advance` (the test calls it once per control cycle: deterministic).
* **over a socket**: a host name ``127.0.0.1:PORT`` connects to a :class:`FakeUrServer` (a thread of the test
  process running the controller in real time at 500 Hz), so service processes started with
  ``ORBITEMU_RTDE_MODULE=tests.fakes.fake_rtde`` drive the fake like a real arm over the network. Only loopback
  addresses are accepted.

Servo dynamics (URScript servoj, as UR documents it): "the gain parameter works the same way as the P-term of a PID
controller, where it adjusts the current position towards the desired (q)"; "lookahead_time is used to project the
current position forward in time with the current velocity". Per joint, integrated at 2 kHz inside the 500 Hz
controller step, the P-term acts on the error to the projected position, e = q_target − (q + lookahead·dq):

* ``servo_law = "velocity"`` (default): it commands the joint velocity, dq = gain·e, i.e. (solving for dq)
  dq = gain·(q_target − q)/(1 + gain·lookahead): a first-order lag of time constant lookahead + 1/gain;
* ``servo_law = "acceleration"``: it commands the acceleration, ddq = gain·e: a second-order loop
  (ω = √gain, ζ = lookahead·√gain/2 ≈ 0.87 at the defaults) whose ramp-following lag is exactly lookahead.

Either way the acceleration is clipped to the joint's limit, the speed to the UR10e's joint speed limits
(120/120/180/180/180/180 °/s), and the target is held until the next servoJ, as UR's servo loop does. UR publishes
neither law; docs/controller.md gives the tracking numbers of both. An independent model of the same documented
behaviour as the sim robot's (a smoothing filter followed by a proportional loop).

Modes (the numbers of UR's RTDE interface, see ``getRobotMode``/``getSafetyMode``/``getSafetyStatusBits``/
``getRobotStatus`` docstrings): the test can put the robot into a protective stop (servo stops, program stops),
an emergency stop (robot e-stop: program stops, power off), reduced mode (program keeps running, speeds limited to
``reduced_speed_fraction``), or drop the connection (sockets closed; reconnect refused until restored). The
operator's release (:meth:`FakeUrController.release`) returns the robot to normal with the program stopped, as
after an unlock on the pendant; ``reuploadScript`` restarts it.

F/T: a TCP wrench can be injected (``tcp_force``, or :meth:`FakeUrController.push` for a duration on robot time).
``getActualTCPForce`` returns it as UR does (base axes, about the TCP, payload-compensated); ``getFtRawWrench``
returns what the sensor in the flange measures: the same wrench plus the payload's weight, flange axes, torque about
the flange origin.
"""
from __future__ import annotations

import contextlib
import datetime
import math
import socket
import threading
import time
from dataclasses import dataclass, field

import msgspec
import numpy as np

#: UR10e datasheet joint speed limits [rad/s] (base, shoulder: 120 °/s; elbow, wrists: 180 °/s).
UR10E_SPEED_LIMITS = tuple(math.radians(v) for v in (120.0, 120.0, 180.0, 180.0, 180.0, 180.0))
#: UR10e classic DH (UR's published values): a [m], d [m], alpha [rad]. Independent of services/controller/ur10e.py
#: (the fake computes its own forward kinematics from these numbers).
DH_A = (0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0)
DH_D = (0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING = 3, 7
SAFETY_NORMAL, SAFETY_REDUCED, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 2, 3, 7
#: getSafetyStatusBits bit numbers
BIT_NORMAL, BIT_REDUCED, BIT_PROTECTIVE, BIT_ROBOT_ESTOP, BIT_EMERGENCY, BIT_STOPPED_SAFETY = 0, 1, 2, 6, 7, 10
#: getRobotStatus bit numbers
BIT_POWER_ON, BIT_PROGRAM_RUNNING = 0, 1


def rotvec_of_matrix(R: np.ndarray) -> list[float]:
    """Rotation matrix → UR rotation vector (axis·angle)."""
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    angle = math.acos(c)
    if angle < 1e-9:
        return [0.0, 0.0, 0.0]
    if abs(angle - math.pi) < 1e-6:
        w, v = np.linalg.eigh((R + R.T) / 2.0)
        axis = v[:, int(np.argmax(w))]
        return [float(x) for x in axis * angle]
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * math.sin(angle))
    return [float(x) for x in axis * angle]


def matrix_of_rotvec(r: list[float] | np.ndarray) -> np.ndarray:
    """UR rotation vector → rotation matrix (Rodrigues)."""
    r = np.asarray(r, float)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


def flange_pose(q: list[float] | np.ndarray) -> np.ndarray:
    """base_T_flange (4×4) of the UR10e by classic DH: Π Rz(θ) Tz(d) Tx(a) Rx(α)."""
    T = np.eye(4)
    for a, d, al, th in zip(DH_A, DH_D, DH_ALPHA, q, strict=True):
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d],
                          [0.0, 0.0, 0.0, 1.0]])
    return T


def pose_matrix(p: list[float]) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] → 4×4."""
    T = np.eye(4)
    T[:3, :3] = matrix_of_rotvec(p[3:])
    T[:3, 3] = p[:3]
    return T


@dataclass
class FakeUrController:
    """The fake robot controller: servo dynamics, modes, F/T, connection (see module docstring)."""

    q: list[float] = field(default_factory=lambda: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
    qd: list[float] = field(default_factory=lambda: [0.0] * 6)
    tcp_force: list[float] = field(default_factory=lambda: [0.0] * 6)
    tcp_offset: list[float] = field(default_factory=lambda: [0.0] * 6)
    payload_mass_kg: float = 0.0
    payload_cog_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    gravity_base: list[float] = field(default_factory=lambda: [0.0, 0.0, -9.80665])
    acceleration_limit_rad_s2: float = 25.0
    reduced_speed_fraction: float = 0.25
    #: False: servoJ targets are reached at once (the old fake), True: UR's servo dynamics (module docstring)
    dynamics: bool = True
    #: how the servo law's output acts (module docstring): "velocity" (default) or "acceleration"
    servo_law: str = "velocity"
    step_s: float = 0.002
    substeps: int = 4
    reachable: bool = True
    connected: bool = True
    reconnect_succeeds: bool = True
    robot_mode: int = ROBOT_MODE_RUNNING
    safety_mode: int = SAFETY_NORMAL
    program_running: bool = True
    servoing: bool = False
    watchdog_min_frequency: float | None = None
    watchdog_kicks: int = 0
    #: robot time [s] since the controller started (getTimestamp)
    time_s: float = 0.0
    #: when set, the data package stops updating (a stuck RTDE stream: same timestamp, same values) while the robot
    #: keeps moving
    freeze_timestamp: bool = False
    calls: list[tuple] = field(default_factory=list)
    record_calls: bool = True
    #: total TCP impulse delivered by pushes/forces (base axes, N·s), integrated on robot time
    impulse: list[float] = field(default_factory=lambda: [0.0] * 6)

    def __post_init__(self) -> None:
        self.lock = threading.RLock()
        self._target = list(self.q)
        self._last_kick_s = 0.0
        self._pushes: list[tuple[float, float, list[float]]] = []  # (start, end, wrench)
        self._stamp_s = self.time_s
        self._frozen: dict[str, object] | None = None
        self._cache: tuple[tuple, dict[str, object]] | None = None
        self.stop_reason = ""

    # ---- helpers for tests (the "pendant" and the physical world) ---------------------------------------------
    @property
    def normal(self) -> bool:
        """Safety mode normal and robot running."""
        return self.safety_mode == SAFETY_NORMAL and self.robot_mode == ROBOT_MODE_RUNNING

    def protective_stop(self, reason: str = "test") -> None:
        """Enter a protective stop: servo stops (the arm brakes on its path), the program stops."""
        with self.lock:
            self.safety_mode, self.program_running, self.servoing = SAFETY_PROTECTIVE_STOP, False, False
            self.stop_reason = reason

    def emergency_stop(self) -> None:
        """Robot emergency stop: the arm brakes and powers off, the program stops."""
        with self.lock:
            self.safety_mode, self.robot_mode = SAFETY_ROBOT_EMERGENCY_STOP, ROBOT_MODE_POWER_OFF
            self.program_running, self.servoing = False, False

    def reduced_mode(self, on: bool = True) -> None:
        """Reduced mode (safety plane or the reduced-mode input): speeds limited, the program keeps running."""
        with self.lock:
            self.safety_mode = SAFETY_REDUCED if on else SAFETY_NORMAL

    def drop_connection(self) -> None:
        """Drop the RTDE connection; reconnect attempts fail until :meth:`restore_connection`."""
        with self.lock:
            self.connected, self.reconnect_succeeds = False, False

    def restore_connection(self) -> None:
        """Allow reconnecting again (the interfaces reconnect with ``reconnect()``)."""
        with self.lock:
            self.reconnect_succeeds = True

    def release(self) -> None:
        """The operator's release on the pendant: unlock / reset the e-stop, power on, brakes released; the
        program stays stopped (``reuploadScript`` restarts it)."""
        with self.lock:
            self.safety_mode, self.robot_mode = SAFETY_NORMAL, ROBOT_MODE_RUNNING
            self.stop_reason = ""

    def push(self, wrench: list[float], duration_s: float) -> None:
        """A TCP wrench [N, N·m] (base axes, about the TCP) from now for `duration_s` of robot time."""
        with self.lock:
            self._pushes.append((self.time_s, self.time_s + float(duration_s), [float(x) for x in wrench]))

    def wrench_now(self) -> list[float]:
        """The TCP wrench acting now (static `tcp_force` + active pushes)."""
        w = list(self.tcp_force)
        for t0, t1, pw in self._pushes:
            if t0 <= self.time_s < t1:
                w = [a + b for a, b in zip(w, pw, strict=True)]
        return w

    def tcp_pose_matrix(self) -> np.ndarray:
        """base_T_tcp (4×4) at the actual joints."""
        return flange_pose(self.q) @ pose_matrix(self.tcp_offset)

    def tcp_pose(self) -> list[float]:
        """Actual TCP pose [x, y, z, rx, ry, rz] (base frame, rotation vector)."""
        T = self.tcp_pose_matrix()
        return [float(x) for x in T[:3, 3]] + rotvec_of_matrix(T[:3, :3])

    def raw_wrench(self) -> list[float]:
        """What the flange sensor measures: TCP wrench + payload weight, flange axes, torque about the flange."""
        Tf = flange_pose(self.q)
        Rf = Tf[:3, :3]
        w = self.wrench_now()
        f_b, t_b = np.array(w[:3]), np.array(w[3:])
        r_tcp = np.array(self.tcp_offset[:3])
        f_fl = Rf.T @ f_b
        t_fl = Rf.T @ t_b + np.cross(r_tcp, f_fl)
        g_fl = Rf.T @ (self.payload_mass_kg * np.array(self.gravity_base))
        f_fl = f_fl + g_fl
        t_fl = t_fl + np.cross(np.array(self.payload_cog_m), g_fl)
        return [float(x) for x in (*f_fl, *t_fl)]

    # ---- robot time -------------------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Advance robot time by `dt` [s] in controller steps (servo dynamics, stops, watchdog, impulse)."""
        with self.lock:
            n = max(1, round(dt / self.step_s))
            for _ in range(n):
                self._step(dt / n)

    def _step(self, h: float) -> None:
        stopping = not self.normal and self.safety_mode != SAFETY_REDUCED
        if self.watchdog_min_frequency and self.program_running and self.time_s - self._last_kick_s > (
                1.0 / self.watchdog_min_frequency):
            self.program_running, self.servoing, self.stop_reason = False, False, "RTDE watchdog"
        w = self.wrench_now()
        self.impulse = [a + b * h for a, b in zip(self.impulse, w, strict=True)]
        hs = h / self.substeps
        a_max = self.acceleration_limit_rad_s2
        scale = self.reduced_speed_fraction if self.safety_mode == SAFETY_REDUCED else 1.0
        q, qd = self.q, self.qd
        for _ in range(self.substeps):
            for j in range(6):
                if stopping or not self.servoing:  # brake on the path at the acceleration limit
                    a = max(-a_max, min(a_max, -qd[j] / hs))
                elif self.dynamics and self.servo_law == "velocity":
                    # v = gain·(q_t − (q + T·v))  ⇒  v = gain·(q_t − q)/(1 + gain·T), limited in acceleration
                    v_des = self._gain * (self._target[j] - q[j]) / (1.0 + self._gain * self._lookahead)
                    a = max(-a_max, min(a_max, (v_des - qd[j]) / hs))
                elif self.dynamics:
                    a = self._gain * (self._target[j] - (q[j] + self._lookahead * qd[j]))
                    a = max(-a_max, min(a_max, a))
                else:
                    a = 0.0
                v = qd[j] + a * hs
                lim = UR10E_SPEED_LIMITS[j] * scale
                v = max(-lim, min(lim, v))
                q[j] += v * hs
                qd[j] = v
        self.time_s += h
        if not self.freeze_timestamp:
            self._stamp_s = self.time_s
        self._pushes = [p for p in self._pushes if p[1] > self.time_s]

    _gain = 300.0
    _lookahead = 0.1

    # ---- what the interfaces call -------------------------------------------------------------------------------
    def servo(self, q: list[float], t: float, lookahead: float, gain: float) -> bool:
        """servoJ: the new target; False (and no motion) unless running, normal or reduced, connected."""
        with self.lock:
            if not self.connected or not self.program_running or self.safety_mode not in (SAFETY_NORMAL,
                                                                                          SAFETY_REDUCED):
                return False
            self._target, self._lookahead, self._gain = [float(x) for x in q], float(lookahead), float(gain)
            self.servoing = True
            if not self.dynamics:
                self.qd = [(b - a) / t if t > 0 else 0.0 for a, b in zip(self.q, q, strict=True)]
                self.q = [float(x) for x in q]
            return True

    def servo_stop(self) -> bool:
        """servoStop: decelerate and leave servo mode (False while disconnected)."""
        with self.lock:
            if not self.connected:
                return False
            self.servoing = False
            if not self.dynamics:
                self.qd = [0.0] * 6
            return True

    def kick(self) -> bool:
        """kickWatchdog."""
        with self.lock:
            if not self.connected:
                return False
            self.watchdog_kicks += 1
            self._last_kick_s = self.time_s
            return True

    def reupload(self) -> bool:
        """reuploadScript: restart the control script if the robot is normal and connected."""
        with self.lock:
            if not self.connected or not self.normal:
                return False
            self.program_running, self._last_kick_s = True, self.time_s
            self._target = list(self.q)
            return True

    def snapshot(self) -> dict[str, object]:
        """Everything the receive interface reports (one RTDE data package)."""
        with self.lock:
            if self.freeze_timestamp and self._frozen is not None:
                return self._frozen
            key = (self.time_s, self.safety_mode, self.robot_mode, self.program_running, self.payload_mass_kg,
                   len(self._pushes), *self.q, *self.qd, *self.tcp_force, *self.tcp_offset)
            if self._cache is not None and self._cache[0] == key:  # the same data package (one per step)
                return self._cache[1]
            snap = {
                "q": list(self.q), "qd": list(self.qd), "tcp_force": self.wrench_now(), "tcp_pose": self.tcp_pose(),
                "ft_raw": self.raw_wrench(), "timestamp": self._stamp_s, "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode, "safety_bits": self.safety_bits(), "robot_status": self.robot_status(),
                "program_running": self.program_running, "payload": self.payload_mass_kg,
            }
            self._frozen = snap if self.freeze_timestamp else None
            self._cache = (key, snap)
            return snap

    def safety_bits(self) -> int:
        """getSafetyStatusBits."""
        m = self.safety_mode
        bits = {SAFETY_NORMAL: 1 << BIT_NORMAL, SAFETY_REDUCED: 1 << BIT_REDUCED,
                SAFETY_PROTECTIVE_STOP: (1 << BIT_PROTECTIVE) | (1 << BIT_STOPPED_SAFETY),
                SAFETY_ROBOT_EMERGENCY_STOP: (1 << BIT_ROBOT_ESTOP) | (1 << BIT_EMERGENCY) | (1 << BIT_STOPPED_SAFETY)}
        return bits.get(m, 1 << BIT_STOPPED_SAFETY)

    def robot_status(self) -> int:
        """getRobotStatus: bit 0 power on, bit 1 program running."""
        power = self.robot_mode not in (ROBOT_MODE_POWER_OFF,)
        return (int(power) << BIT_POWER_ON) | (int(self.program_running) << BIT_PROGRAM_RUNNING)

    def record(self, call: tuple) -> None:
        """Append to `calls` (bounded: a long live run must not grow memory)."""
        if self.record_calls:
            self.calls.append(call)
            if len(self.calls) > 20000:
                del self.calls[:10000]


#: the controller the next constructed interfaces attach to (tests set it)
CONTROLLERS: dict[str, FakeUrController] = {}


class _Local:
    """Link of an interface to an in-process controller."""

    def __init__(self, ctrl: FakeUrController) -> None:
        self.ctrl = ctrl

    def state(self) -> dict[str, object]:
        return self.ctrl.snapshot()

    def call(self, op: str, *args: object) -> object:
        c = self.ctrl
        if op == "servoJ":
            q, t, la, g = args
            return c.servo(q, t, la, g)  # type: ignore[arg-type]
        return _dispatch(c, op, args)

    @property
    def connected(self) -> bool:
        return self.ctrl.connected

    def reconnect(self) -> bool:
        c = self.ctrl
        with c.lock:
            if c.reconnect_succeeds and c.reachable:
                c.connected = True
            return c.connected

    def close(self) -> None:
        pass


def _dispatch(c: FakeUrController, op: str, args: tuple) -> object:
    """Control operations shared by the in-process link and the server."""
    if op == "servoStop":
        return c.servo_stop()
    if op == "kickWatchdog":
        return c.kick()
    if op == "setWatchdog":
        c.watchdog_min_frequency = float(args[0])  # type: ignore[arg-type]
        c._last_kick_s = c.time_s
        return True
    if op == "reuploadScript":
        return c.reupload()
    if op == "stopScript":
        c.program_running, c.servoing = False, False
        return None
    if op == "zeroFtSensor":
        c.tcp_force = [0.0] * 6
        return True
    if op == "isProgramRunning":
        return c.program_running
    if op == "isSteady":
        return all(abs(v) < 1e-4 for v in c.qd)
    if op == "getTCPOffset":
        return list(c.tcp_offset)
    if op == "setTcp":
        c.tcp_offset = [float(x) for x in args[0]]  # type: ignore[union-attr]
        return True
    if op == "getStepTime":
        return c.step_s
    raise ValueError(f"fake RTDE: unknown operation {op!r}")


#: What a test may do to a served robot (FakeUrController methods) besides reading `state`.
ADMIN_OPS = ("push", "protective_stop", "emergency_stop", "reduced_mode", "drop_connection", "restore_connection",
             "release")


def _admin(c: FakeUrController, op: str, args: tuple) -> object:
    if op == "state":
        return {"time_s": c.time_s, "impulse": list(c.impulse), "q": list(c.q), "qd": list(c.qd),
                "tcp_pose_matrix": c.tcp_pose_matrix().tolist(), "safety_mode": c.safety_mode}
    if op not in ADMIN_OPS:
        raise ValueError(f"fake RTDE: unknown admin operation {op!r}")
    getattr(c, op)(*args)
    return True


class FakeUrAdmin:
    """The test's handle on a robot served by another process (`python -m tests.fakes.fake_rtde`)."""

    def __init__(self, host: str) -> None:
        ep = _parse_endpoint(host)
        if ep is None:
            raise ValueError(f"not a fake endpoint: {host!r}")
        self._link = _Remote(ep, "admin")

    def state(self) -> dict[str, object]:
        """Robot time, delivered impulse, joints, TCP pose (4×4 list), safety mode."""
        r = self._link.call("admin.state")
        if not isinstance(r, dict):
            raise RuntimeError("fake RTDE server did not answer")
        return r

    def __getattr__(self, op: str):  # type: ignore[no-untyped-def]
        if op not in ADMIN_OPS:
            raise AttributeError(op)
        return lambda *args: self._link.call(f"admin.{op}", *args)

    def close(self) -> None:
        """Close the admin link."""
        self._link.close()


def _parse_endpoint(hostname: str) -> tuple[str, int] | None:
    host, sep, port = hostname.rpartition(":")
    if not sep or not port.isdigit():
        return None
    if host not in ("127.0.0.1", "localhost"):
        raise RuntimeError(f"fake RTDE: only loopback endpoints are allowed, got {hostname!r}")
    return "127.0.0.1", int(port)


def _link(hostname: str, kind: str) -> _Local | _Remote:
    ctrl = CONTROLLERS.get(hostname)
    if ctrl is not None:
        if not ctrl.reachable or (not ctrl.connected and not ctrl.reconnect_succeeds):
            raise RuntimeError(f"Could not connect to: {hostname} at 30004")
        return _Local(ctrl)
    ep = _parse_endpoint(hostname)
    if ep is None:
        raise RuntimeError(f"Could not connect to: {hostname} at 30004")
    return _Remote(ep, kind)


# ---- socket transport -----------------------------------------------------------------------------------------
_enc = msgspec.json.Encoder()
_dec = msgspec.json.Decoder()


class _Remote:
    """Link of an interface to a :class:`FakeUrServer` over a loopback TCP socket.

    A receive link gets one data package per robot step, pushed by the server (like RTDE's output stream) and cached;
    a control link sends requests and waits for the reply (like a servo command acknowledged by the script)."""

    def __init__(self, endpoint: tuple[str, int], kind: str) -> None:
        self.endpoint, self.kind = endpoint, kind
        self._state: dict[str, object] | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._got = threading.Event()
        if not self._connect():
            raise RuntimeError(f"Could not connect to: {endpoint[0]}:{endpoint[1]} at 30004")

    def _connect(self) -> bool:
        try:
            s = socket.create_connection(self.endpoint, timeout=1.0)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            f = s.makefile("rb")
            s.sendall(_enc.encode({"hello": self.kind}) + b"\n")
            first = f.readline()
            if not first:
                s.close()
                return False
            hello = _dec.decode(first)
            if not hello.get("ok"):
                s.close()
                return False
            if "state" in hello:
                self._state = hello["state"]
        except OSError:
            return False
        self._sock, self._file = s, f
        if self.kind == "receive":
            s.settimeout(None)
            threading.Thread(target=self._pump, args=(s, f), daemon=True).start()
        else:
            s.settimeout(2.0)
        return True

    def _pump(self, s: socket.socket, f: object) -> None:
        try:
            for line in f:  # type: ignore[attr-defined]
                self._state = _dec.decode(line)
        except (OSError, ValueError):
            pass
        with contextlib.suppress(OSError):
            s.close()
        if self._sock is s:
            self._sock = None

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def state(self) -> dict[str, object]:
        st = self._state
        if st is None:
            raise RuntimeError("fake RTDE: no data package received")
        return st

    def call(self, op: str, *args: object) -> object:
        with self._lock:
            s = self._sock
            if s is None:
                return False
            try:
                s.sendall(_enc.encode({"op": op, "args": list(args)}) + b"\n")
                line = self._file.readline()
            except OSError:
                line = b""
            if not line:
                self._drop()
                return False
            return _dec.decode(line).get("result")

    def _drop(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            with contextlib.suppress(OSError):
                s.close()

    def reconnect(self) -> bool:
        if self._sock is not None:
            return True
        return self._connect()

    def close(self) -> None:
        self._drop()


class FakeUrServer:
    """Runs a :class:`FakeUrController` in real time (500 Hz) and serves the fake interfaces on 127.0.0.1:PORT.

    `drop_connection` on the controller closes every client link at the next step; reconnects are refused until
    `restore_connection`."""

    def __init__(self, ctrl: FakeUrController, port: int = 0) -> None:
        self.ctrl = ctrl
        ctrl.record_calls = False
        self._lsock = socket.create_server(("127.0.0.1", port))
        self.port = int(self._lsock.getsockname()[1])
        self.host = f"127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._receivers: list[socket.socket] = []
        self._clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self.steps = 0
        self.late_steps = 0
        self._threads = [threading.Thread(target=self._accept, daemon=True),
                         threading.Thread(target=self._run, daemon=True)]

    def start(self) -> FakeUrServer:
        """Start serving and the 500 Hz robot clock."""
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        """Stop the clock, close every connection."""
        self._stop.set()
        with contextlib.suppress(OSError):
            self._lsock.close()
        self._close_all()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> FakeUrServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _close_all(self) -> None:
        with self._lock:
            socks, self._receivers, self._clients = self._receivers + self._clients, [], []
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                s.close()

    def _accept(self) -> None:
        self._lsock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                s, _ = self._lsock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._serve, args=(s,), daemon=True).start()

    def _serve(self, s: socket.socket) -> None:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        f = s.makefile("rb")
        try:
            hello = _dec.decode(f.readline() or b"{}")
            c = self.ctrl
            admin = hello.get("hello") == "admin"  # the test's link: survives a dropped RTDE connection
            if not admin and (not c.reachable or (not c.connected and not c.reconnect_succeeds)):
                s.sendall(_enc.encode({"ok": False}) + b"\n")
                s.close()
                return
            if not admin:
                with c.lock:
                    c.connected = True
            s.sendall(_enc.encode({"ok": True, "state": c.snapshot()}) + b"\n")
            with self._lock:
                if not admin:
                    (self._receivers if hello.get("hello") == "receive" else self._clients).append(s)
            if hello.get("hello") == "receive":
                s.settimeout(0.05)  # a client that stops reading is dropped, never stalls the robot's clock
                return  # the clock thread writes to it
            for line in f:
                req = _dec.decode(line)
                with c.lock:
                    if not c.connected and not admin:
                        break
                    args = tuple(req.get("args", ()))
                    if req["op"].startswith("admin."):  # the test's side: the pendant and the physical world
                        result = _admin(c, req["op"][6:], args)
                    elif req["op"] == "servoJ":
                        q, t, la, g = args
                        result: object = c.servo(q, t, la, g)
                    else:
                        result = _dispatch(c, req["op"], args)
                s.sendall(_enc.encode({"result": result}) + b"\n")
        except (OSError, ValueError, KeyError, TypeError):
            pass
        with contextlib.suppress(OSError):
            s.close()

    def _run(self) -> None:
        c = self.ctrl
        period = c.step_s
        t0 = time.monotonic()
        while not self._stop.is_set():
            due = t0 + (self.steps + 1) * period
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                self.late_steps += 1
            c.advance(period)
            self.steps += 1
            if not c.connected:
                self._close_all()
                continue
            payload = _enc.encode(c.snapshot()) + b"\n"
            with self._lock:
                receivers = list(self._receivers)
            for r in receivers:
                try:
                    r.sendall(payload)
                except OSError:
                    with self._lock:
                        if r in self._receivers:
                            self._receivers.remove(r)


# ---- the ur-rtde classes -------------------------------------------------------------------------------------
class RTDEControlInterface:
    """Fake of ``rtde_control.RTDEControlInterface``."""

    FLAG_UPLOAD_SCRIPT = 1

    def __init__(
        self, hostname: str, frequency: float = -1.0, flags: int = 1, ur_cap_port: int = 50002, rt_priority: int = 0
    ) -> None:
        self._link = _link(hostname, "control")
        self._local = self._link.ctrl if isinstance(self._link, _Local) else None
        self._record(("control.__init__", hostname, frequency))
        self._period = datetime.timedelta(seconds=1.0 / frequency if frequency > 0 else 0.002)

    def _record(self, call: tuple) -> None:
        if self._local is not None:
            self._local.record(call)

    def servoJ(self, q: list[float], speed: float, acceleration: float, time: float, lookahead_time: float,
               gain: float) -> bool:
        """Servo to joint position q [rad] (blocks for `time` of robot time in-process)."""
        if len(q) != 6:
            raise TypeError("servoJ(): incompatible function arguments (q must have 6 elements)")
        if not 0.03 <= lookahead_time <= 0.2 or not 100 <= gain <= 2000:
            raise RuntimeError("servoJ: lookahead_time must be in [0.03, 0.2] and gain in [100, 2000]")
        self._record(("servoJ", list(q), speed, acceleration, time, lookahead_time, gain))
        return bool(self._link.call("servoJ", [float(x) for x in q], float(time), float(lookahead_time),
                                    float(gain)))

    def servoStop(self, a: float = 10.0) -> bool:
        """Stop servo mode and decelerate."""
        self._record(("servoStop", a))
        return bool(self._link.call("servoStop", float(a)))

    def speedJ(self, qd: list[float], acceleration: float = 0.5, time: float = 0.0) -> bool:
        """Joint speed command (recorded only)."""
        self._record(("speedJ", list(qd), acceleration, time))
        return True

    def initPeriod(self) -> datetime.timedelta:
        """Start of a control period (fake steady clock)."""
        self._record(("initPeriod",))
        return datetime.timedelta(0)

    def waitPeriod(self, t_cycle_start: datetime.timedelta) -> None:
        """Wait for the rest of the period (fake: returns at once)."""
        self._record(("waitPeriod", t_cycle_start))

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        """Enable the RTDE watchdog: the program stops if not kicked this often (robot time)."""
        self._record(("setWatchdog", min_frequency))
        return bool(self._link.call("setWatchdog", float(min_frequency)))

    def kickWatchdog(self) -> bool:
        """Kick the watchdog."""
        return bool(self._link.call("kickWatchdog"))

    def isJointsWithinSafetyLimits(self, q: list[float]) -> bool:
        """Joint limits ±2π (elbow ±π) as the UR10e's defaults."""
        lim = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
        return len(q) == 6 and all(abs(x) <= m for x, m in zip(q, lim, strict=True))

    def zeroFtSensor(self) -> bool:
        """Zero the built-in F/T sensor."""
        return bool(self._link.call("zeroFtSensor"))

    def reuploadScript(self) -> bool:
        """Restart the control script (after a stop, once the robot is normal again)."""
        self._record(("reuploadScript",))
        return bool(self._link.call("reuploadScript"))

    def stopScript(self) -> None:
        """Terminate the control script."""
        self._record(("stopScript",))
        self._link.call("stopScript")

    def isProgramRunning(self) -> bool:
        """True while the control script runs."""
        return bool(self._link.call("isProgramRunning"))

    def isSteady(self) -> bool:
        """True when the robot is at rest."""
        return bool(self._link.call("isSteady"))

    def getTCPOffset(self) -> list[float]:
        """The active TCP offset (flange → TCP) as a pose."""
        r = self._link.call("getTCPOffset")
        return list(r) if isinstance(r, list) else []

    def isConnected(self) -> bool:
        """Connection state."""
        return self._link.connected

    def reconnect(self) -> bool:
        """Try to reconnect."""
        self._record(("control.reconnect",))
        return self._link.reconnect()

    def disconnect(self) -> None:
        """Disconnect."""
        self._record(("control.disconnect",))
        self._link.close()


class RTDEReceiveInterface:
    """Fake of ``rtde_receive.RTDEReceiveInterface`` (getters return the newest data package)."""

    def __init__(self, hostname: str, frequency: float = -1.0, variables: list[str] | None = None,
                 verbose: bool = False, use_upper_range_registers: bool = False, rt_priority: int = 0) -> None:
        self._link = _link(hostname, "receive")
        self._local = self._link.ctrl if isinstance(self._link, _Local) else None
        if self._local is not None:
            self._local.record(("receive.__init__", hostname, frequency))
        self._last: dict[str, object] = self._link.state()

    def _st(self) -> dict[str, object]:
        if self._link.connected:  # a dropped connection leaves the last package (ur-rtde does the same)
            self._last = self._link.state()
        return self._last

    def getActualQ(self) -> list[float]:
        """Actual joint positions [rad]."""
        return list(self._st()["q"])  # type: ignore[call-overload]

    def getActualQd(self) -> list[float]:
        """Actual joint velocities [rad/s]."""
        return list(self._st()["qd"])  # type: ignore[call-overload]

    def getActualTCPForce(self) -> list[float]:
        """TCP wrench [N, N·m]: base axes, about the TCP, payload-compensated."""
        return list(self._st()["tcp_force"])  # type: ignore[call-overload]

    def getFtRawWrench(self) -> list[float]:
        """Raw flange sensor wrench [N, N·m]: flange axes, about the flange origin, payload not compensated."""
        return list(self._st()["ft_raw"])  # type: ignore[call-overload]

    def getActualTCPPose(self) -> list[float]:
        """Actual TCP pose [x, y, z, rx, ry, rz] in the base frame (rotation vector)."""
        return list(self._st()["tcp_pose"])  # type: ignore[call-overload]

    def getTimestamp(self) -> float:
        """Robot time of the data package [s]."""
        return float(self._st()["timestamp"])  # type: ignore[arg-type]

    def getPayload(self) -> float:
        """Payload mass set on the robot [kg]."""
        return float(self._st()["payload"])  # type: ignore[arg-type]

    def isProtectiveStopped(self) -> bool:
        """Protective stop flag."""
        return bool(int(self._st()["safety_bits"]) >> BIT_PROTECTIVE & 1)  # type: ignore[call-overload]

    def isEmergencyStopped(self) -> bool:
        """Emergency stop flag."""
        return bool(int(self._st()["safety_bits"]) >> BIT_EMERGENCY & 1)  # type: ignore[call-overload]

    def getSafetyMode(self) -> int:
        """1 normal, 2 reduced, 3 protective stop, 7 robot emergency stop, ..."""
        return int(self._st()["safety_mode"])  # type: ignore[call-overload]

    def getSafetyStatusBits(self) -> int:
        """Bits 0-10: normal, reduced, protective stopped, recovery, safeguard, system e-stop, robot e-stop,
        e-stopped, violation, fault, stopped due to safety."""
        return int(self._st()["safety_bits"])  # type: ignore[call-overload]

    def getRobotMode(self) -> int:
        """7 = running, 3 = power off, ..."""
        return int(self._st()["robot_mode"])  # type: ignore[call-overload]

    def getRobotStatus(self) -> int:
        """Bits 0-3: power on, program running, teach button, power button."""
        return int(self._st()["robot_status"])  # type: ignore[call-overload]

    def isConnected(self) -> bool:
        """Connection state."""
        return self._link.connected

    def reconnect(self) -> bool:
        """Try to reconnect."""
        if self._local is not None:
            self._local.record(("receive.reconnect",))
        return self._link.reconnect()

    def disconnect(self) -> None:
        """Disconnect."""
        if self._local is not None:
            self._local.record(("receive.disconnect",))
        self._link.close()


def main(argv: list[str] | None = None) -> int:
    """Serve one fake UR10e of a lab in real time: ``python -m tests.fakes.fake_rtde --robot robot_1 --q ...``.

    Prints ``fake-ur listening 127.0.0.1:PORT``; runs until SIGTERM. Its own process (SCHED_FIFO where permitted),
    like the robot's controller: the robot's clock must not share a GIL with a busy test."""
    import argparse
    import os
    import signal

    p = argparse.ArgumentParser(prog="fake_rtde")
    p.add_argument("--lab", default="default")
    p.add_argument("--robot", required=True)
    p.add_argument("--q", type=float, nargs=6, required=True)
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--rt-priority", type=int, default=60)
    args = p.parse_args(argv)
    from services.interfaces.lab import load_lab
    from tests.fakes.ur_rig import fake_for

    if args.rt_priority:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
    server = FakeUrServer(fake_for(load_lab(args.lab), args.robot, args.q), args.port).start()
    print(f"fake-ur listening {server.host}", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    done.wait()
    server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
