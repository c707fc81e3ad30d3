"""Which implementation of ur-rtde's interfaces a UR backend uses: the real ``rtde_control``/``rtde_receive``
modules, or — for tests only — a module named by ``ORBITEMU_RTDE_MODULE`` (e.g. ``tests.fakes.fake_rtde``).

Never a silent fallback: without the variable the real package is imported (a clear ImportError if it is not
installed); with it, exactly the named module is imported (an ImportError if it cannot be), and every process
that uses it logs a warning naming it, so a lab never drives a fake by accident or a real arm by surprise.
"""
from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Callable
from typing import Any

log = logging.getLogger("orbitemu.rtde")

#: Environment variable naming a module that provides RTDEControlInterface and RTDEReceiveInterface (tests only).
RTDE_MODULE_ENV = "ORBITEMU_RTDE_MODULE"


def rtde_classes() -> tuple[Callable[..., Any], Callable[..., Any], str]:
    """(RTDEControlInterface, RTDEReceiveInterface, where they come from)."""
    name = os.environ.get(RTDE_MODULE_ENV, "").strip()
    if name:
        try:
            mod = importlib.import_module(name)
        except ImportError as exc:
            raise ImportError(f"{RTDE_MODULE_ENV}={name!r} cannot be imported ({exc}); unset it to use the real "
                              "ur-rtde package") from exc
        missing = [c for c in ("RTDEControlInterface", "RTDEReceiveInterface") if not hasattr(mod, c)]
        if missing:
            raise ImportError(f"{RTDE_MODULE_ENV}={name!r} has no {', '.join(missing)}")
        log.warning("RTDE interfaces from %s (%s is set: test only, no real robot is driven)", name, RTDE_MODULE_ENV)
        return mod.RTDEControlInterface, mod.RTDEReceiveInterface, name
    try:
        import rtde_control  # optional dependency, imported only when used
        import rtde_receive
    except ImportError as exc:
        raise ImportError(
            "the ur_rtde backend needs the 'ur-rtde' package (modules rtde_control, rtde_receive): "
            "pip install ur-rtde  (or: pip install orbitemu[ur]); use the 'sim' backend without a robot"
        ) from exc
    return rtde_control.RTDEControlInterface, rtde_receive.RTDEReceiveInterface, "ur-rtde"
