"""Normal-scheduling share (services/runtime/fair_share.py, `--nice`, `--slice-us`, `up --nice auto`): every
thread and the session's autogroup get the nice value, the loop thread its slice, read back from the kernel's
/proc; refusals come back as messages, never as exceptions. Each check runs in a child process in a session of
its own, so the test process's (and its session's) priority is never touched."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.runtime.fair_share import autogroups_on, nice_flag, request_slice, slice_flag
from services.runtime.service import normal_share
from services.up import NICE_AUTO, NICE_ONE_PROCESS, resolve_nice, up_nice_arg

ROOT = Path(__file__).resolve().parents[2]

# A child with three extra threads: applies what argv[1] says, then reports what the kernel has.
CHILD = r"""
import json, os, sys, threading
from services.runtime.fair_share import request_slice, set_nice, slice_ns
hold = threading.Event()
threads = [threading.Thread(target=hold.wait) for _ in range(3)]
for t in threads:
    t.start()
what = json.loads(sys.argv[1])
out = {}
if "nice" in what:
    out["nice_problem"] = set_nice(what["nice"])
if "slice_us" in what:
    out["slice_problem"] = request_slice(what["slice_us"])
    out["slice_ns"] = slice_ns()
    out["policy"] = os.sched_getscheduler(0)
out["nices"] = sorted(int(open(f"/proc/self/task/{t}/stat").read().rsplit(")", 1)[1].split()[16])
                      for t in os.listdir("/proc/self/task"))
try:
    out["autogroup"] = open("/proc/self/autogroup").read().split("nice")[-1].strip()
except OSError:
    out["autogroup"] = None
hold.set()
print(json.dumps(out))
"""


def run_child(what: dict[str, int], *prefix: str) -> dict[str, object]:
    proc = subprocess.run([*prefix, sys.executable, "-c", CHILD, json.dumps(what)], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)), start_new_session=True)
    assert proc.returncode == 0, proc.stderr
    result: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def slice_of(tid: int) -> int:
    """A thread's fair-scheduler slice [ns] from /proc (its `se.slice` line)."""
    line = next(x for x in Path(f"/proc/{tid}/sched").read_text().splitlines() if x.startswith("se.slice"))
    return int(line.split(":", 1)[1])


def kernel_takes_slices() -> bool:
    """This kernel grants a custom fair-scheduler slice (Linux ≥ 6.12 with EEVDF)."""
    got = run_child({"slice_us": 200})
    return got["slice_ns"] == 200_000


def test_the_flags_take_nice_values_and_auto() -> None:
    assert nice_flag("-20") == -20 and nice_flag("19") == 19 and nice_flag(" 5 ") == 5
    for bad in ("-21", "20", "x", "", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"expected a nice value -20\.\.19"):
            nice_flag(bad)
    assert up_nice_arg("auto") == NICE_AUTO and up_nice_arg("-3") == -3
    assert slice_flag("0") == 0 and slice_flag("100") == 100 and slice_flag("100000") == 100_000
    for bad in ("99", "100001", "-1", "x", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="expected 0 or a slice of 100-100000"):
            slice_flag(bad)


def test_a_slice_for_a_slow_loop_is_reported_not_silently_dropped() -> None:
    args = argparse.Namespace(nice=0, slice_us=200)
    assert normal_share(args, fast_loop=False) == [
        "--slice-us 200 ignored: it is for 500 Hz loops, this one runs slower"]
    assert normal_share(argparse.Namespace(nice=0, slice_us=0), fast_loop=False) == []


def test_a_raised_nice_value_reaches_every_thread_and_the_session() -> None:
    got = run_child({"nice": 7})
    assert got["nice_problem"] == ""
    assert got["nices"] == [7] * 4, got  # the main thread and the three others
    if autogroups_on():
        assert got["autogroup"] == "7", got


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root and util-linux's setpriv to take CAP_SYS_NICE away (CI runs as root)")
def test_a_lowered_nice_value_needs_the_capability_and_a_refusal_is_a_message() -> None:
    allowed = run_child({"nice": -4})
    assert allowed["nice_problem"] == "" and allowed["nices"] == [-4] * 4, allowed
    denied = run_child({"nice": -4}, "setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice")
    assert "not permitted" in str(denied["nice_problem"]) and "CAP_SYS_NICE" in str(denied["nice_problem"])
    assert denied["nices"] == [0] * 4, denied  # nothing half-set


def test_the_loop_thread_gets_its_slice_and_stays_normal() -> None:
    if not kernel_takes_slices():
        got = run_child({"slice_us": 100})
        assert "not supported" in str(got["slice_problem"]), got  # said, not silently ignored
        pytest.skip(f"this kernel ({os.uname().release}) grants no custom slices")
    got = run_child({"slice_us": 100, "nice": 3})
    assert got["slice_problem"] == "" and got["slice_ns"] == 100_000, got
    assert got["policy"] == os.SCHED_OTHER and got["nices"] == [3] * 4, got  # nice kept by the sched_setattr
    for bad in (50, 100_001, -1):
        assert "allowed 100-100000" in request_slice(bad)
    assert request_slice(0) == ""  # 0: the kernel's default, nothing done


def test_up_nice_auto_raises_only_the_one_process_host_and_only_where_permitted() -> None:
    assert resolve_nice(5, one_process=False, realtime=False) == 5  # explicit values pass
    assert resolve_nice(-3, one_process=True, realtime=True) == 0  # SCHED_FIFO: nice does not apply (warned)
    assert resolve_nice(NICE_AUTO, one_process=True, realtime=True) == 0
    assert resolve_nice(NICE_AUTO, one_process=False, realtime=False) == 0  # five sessions would starve a browser
    code = ("from services.up import NICE_AUTO, resolve_nice; from services.runtime.service import setup_logging; "
            "setup_logging('supervisor', 'up', 'info'); print('resolved', resolve_nice(NICE_AUTO, True, False))")

    def resolve(*prefix: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*prefix, sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                              timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))

    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("needs root and setpriv to compare with and without CAP_SYS_NICE")
    allowed = resolve()
    assert f"resolved {NICE_ONE_PROCESS}" in allowed.stdout, allowed.stdout + allowed.stderr
    denied = resolve("setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice")
    assert "resolved 0" in denied.stdout, denied.stdout + denied.stderr
    assert "needs root or CAP_SYS_NICE" in denied.stderr + denied.stdout
