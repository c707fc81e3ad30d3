"""A process's share of the CPU under normal scheduling (SCHED_OTHER): its nice value and its loop's time slice.

Under normal scheduling Linux shares the CPU fairly, and a 500 Hz loop that needs 1.3 ms of every 2 ms misses its
deadlines as soon as something else wants the same core (a browser rendering the dashboard, docs/benchmarks.md).
Two knobs stay within normal scheduling (no SCHED_FIFO, nothing is starved):

* **Weight** (`set_nice`): the nice value of every thread of the process. With autogroups on (desktop kernels,
  `/proc/sys/kernel/sched_autogroup_enabled` = 1) the kernel first shares the CPU between *sessions* (each
  `setsid`, e.g. each child of `orbitemu up`, each terminal), and a thread's nice value only counts against the
  threads of its own session; the session's weight is the nice value in `/proc/self/autogroup`. So both are set.
  Raising the nice value (less CPU) is always allowed; lowering it below 0 needs root or CAP_SYS_NICE.
* **Slice** (`request_slice`): since Linux 6.12 the fair scheduler (EEVDF) lets a thread ask for a shorter time
  slice (`sched_setattr` with SCHED_OTHER and `sched_runtime`); a thread with a shorter slice is picked sooner when
  it wakes. No privilege needed. Older kernels ignore it (`slice_ns` then says so).
"""

from __future__ import annotations

import argparse
import ctypes
import os
import platform
import struct
import threading
from pathlib import Path

#: The range the kernel accepts for a custom slice [µs] (it clamps to 0.1–100 ms).
SLICE_MIN_US, SLICE_MAX_US = 100, 100_000
#: `sched_setattr`'s syscall number per architecture (it has no libc wrapper in glibc < 2.41).
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "armv7l": 380, "riscv64": 274}
AUTOGROUP = Path("/proc/sys/kernel/sched_autogroup_enabled")
#: The dashboard's default nice value: the operator's view yields the CPU to the 500 Hz loops on the same machine
#: (raising a nice value needs no privilege). Measured with a browser on the same 2-core machine
#: (docs/benchmarks.md, issue 19): the one-process loop's misses 11–15 % → 4–7 %; the scene then runs at 17–24 Hz.
DASHBOARD_NICE = 10


def nice_arg(value: int) -> int:
    """A nice value, -20 (most CPU) … 19 (least); raises ValueError outside."""
    if not -20 <= value <= 19:
        raise ValueError(f"nice {value}: allowed -20..19")
    return value


def nice_flag(text: str) -> int:
    """argparse type of a `--nice` flag: an integer -20..19."""
    try:
        return nice_arg(int(text))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a nice value -20..19") from err


def slice_flag(text: str) -> int:
    """argparse type of a `--slice-us` flag: 0 (the kernel's slice) or SLICE_MIN_US..SLICE_MAX_US."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value != 0 and not SLICE_MIN_US <= value <= SLICE_MAX_US:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0 or a slice of {SLICE_MIN_US}-{SLICE_MAX_US} µs")
    return value


def autogroups_on() -> bool:
    """True if the kernel shares the CPU between sessions first (autogroups enabled)."""
    try:
        return AUTOGROUP.read_text().strip() == "1"
    except OSError:
        return False


def nice_permitted(value: int) -> bool:
    """True if this process may set nice `value` (≥ 0 always; below 0 with root, CAP_SYS_NICE or RLIMIT_NICE):
    tried on the calling thread and undone."""
    if value >= 0:
        return True
    before = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, value)
    except OSError:
        return False
    os.setpriority(os.PRIO_PROCESS, 0, before)
    return True


def set_nice(value: int) -> str:
    """Nice `value` for every thread of this process and for its session's autogroup (see the module doc).
    Threads started later inherit it from the thread that starts them. Returns "" or what could not be set."""
    nice_arg(value)
    problems = []
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, value)
        except ProcessLookupError:  # a thread that just ended
            continue
        except OSError as err:
            problems.append(f"nice {value} not permitted ({err.strerror}; below 0 needs root or CAP_SYS_NICE)")
            break
    if not problems and autogroups_on():
        try:
            Path("/proc/self/autogroup").write_text(str(value))
        except OSError as err:
            problems.append(f"autogroup nice {value} not set ({err.strerror})")
    return "; ".join(problems)


def slice_ns() -> int | None:
    """This thread's fair-scheduler slice [ns] as the kernel reports it (None where it does not)."""
    try:
        text = Path(f"/proc/self/task/{threading.get_native_id()}/sched").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("se.slice"):
            return int(line.split(":", 1)[1])
    return None


def request_slice(slice_us: int) -> str:
    """Ask the fair scheduler for a `slice_us` time slice for the calling thread (0: leave the kernel's default),
    keeping SCHED_OTHER and the thread's nice value. Returns "" or why it did not take effect."""
    if slice_us == 0:
        return ""
    if not SLICE_MIN_US <= slice_us <= SLICE_MAX_US:
        return f"slice {slice_us} µs: allowed {SLICE_MIN_US}-{SLICE_MAX_US} (or 0)"
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        return ""  # real-time (SCHED_FIFO from --rt-priority or systemd): slices do not apply
    number = _SCHED_SETATTR.get(platform.machine())
    if number is None:
        return f"custom slices: no sched_setattr number known for {platform.machine()}"
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    # struct sched_attr (version 1, 56 bytes): size, policy, flags, nice, priority, runtime, deadline, period,
    # util_min, util_max; for SCHED_OTHER `runtime` is the requested slice [ns]
    attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQII", 56, 0, 0, nice, 0, slice_us * 1000, 0, 0, 0, 0), 56)
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(number, 0, attr, 0) != 0:
        return f"custom slice not set ({os.strerror(ctypes.get_errno())})"
    got = slice_ns()
    if got is None:  # kernels before EEVDF (6.6) show no slice and ignore the request
        return f"custom slice not supported by this kernel ({platform.release()}: no se.slice in /proc)"
    if got != slice_us * 1000:
        return f"custom slice not supported by this kernel ({platform.release()}: slice stays {got / 1e3:.0f} µs)"
    return ""
