"""`orbitemu up --rt-priority auto`: SCHED_FIFO where the user may, normal scheduling with a warning where not,
and the policy of the probing thread left as it was. (The children's policies in a live run: test_live_up.)"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.up import RT_AUTO, RT_AUTO_PRIORITY, resolve_rt_priority, rt_permitted, rt_priority_arg

ROOT = Path(__file__).resolve().parents[2]


def test_the_argument_takes_auto_off_or_a_priority() -> None:
    assert rt_priority_arg("auto") == RT_AUTO
    assert rt_priority_arg(" AUTO ") == RT_AUTO
    assert rt_priority_arg("0") == 0
    assert rt_priority_arg("99") == 99
    for bad in ("x", "-1", "100", "5.5", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="expected auto, 0 or a priority 1-99"):
            rt_priority_arg(bad)


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no POSIX scheduling API")
def test_the_probe_leaves_the_thread_as_it_was() -> None:
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    rt_permitted(RT_AUTO_PRIORITY)
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


def test_explicit_values_are_passed_on_unchanged() -> None:
    assert resolve_rt_priority(0) == 0
    assert resolve_rt_priority(30) == 30


def _resolve_in_child(*prefix: str) -> subprocess.CompletedProcess[str]:
    code = ("import resource; resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0)); "  # no rtprio allowance either
            "from services.up import RT_AUTO, resolve_rt_priority; "
            "from services.runtime.service import setup_logging; setup_logging('supervisor', 'up', 'info'); "
            "print('resolved', resolve_rt_priority(RT_AUTO))")
    return subprocess.run([*prefix, sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root and util-linux's setpriv to take CAP_SYS_NICE away (CI runs as root)")
def test_auto_is_fifo_with_the_capability_and_normal_without() -> None:
    allowed = _resolve_in_child()
    assert allowed.returncode == 0, allowed.stderr
    assert f"resolved {RT_AUTO_PRIORITY}" in allowed.stdout
    assert 'msg="real-time scheduling" controllers=50 ods=49 ftsensors=48' in allowed.stderr + allowed.stdout
    denied = _resolve_in_child("setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice")
    assert denied.returncode == 0, denied.stderr
    assert "resolved 0" in denied.stdout
    assert "level=warning" in denied.stderr + denied.stdout and "SCHED_FIFO not permitted" in (
        denied.stderr + denied.stdout)
