"""`tests.support.Proc.stop` on a process that does not stop: before the SIGKILL it asks for every thread's stack
(SIGUSR1, which every service hands to `faulthandler`), so a test failing on a hung shutdown shows where it hung."""

from __future__ import annotations

import sys

from tests.support import Proc

#: a stand-in for a service whose loop never returns after SIGTERM (the services register SIGUSR1 the same way)
HUNG = """
import faulthandler, signal, sys, time
faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True, chain=False)
signal.signal(signal.SIGTERM, lambda *_: None)
def stuck_in_shutdown():
    while True:
        time.sleep(0.01)
print("ready", flush=True)
stuck_in_shutdown()
"""


def test_a_process_that_does_not_stop_leaves_its_stacks_in_the_output() -> None:
    proc = Proc([sys.executable, "-c", HUNG])
    proc.wait_line("^ready", 30)
    assert proc.stop(timeout_s=0.5) == -9
    out = proc.text()
    assert "most recent call first" in out and "stuck_in_shutdown" in out, out
    assert "still running 0.5 s after SIGTERM: SIGKILL" in out, out
