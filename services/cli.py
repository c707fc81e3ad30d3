"""`orbitemu` — the one command: services, the supervisor, the simulator and the offline tools.

Each subcommand's module is imported only when used, so `orbitemu --help` is instant and a service pulls in
only what it needs.
"""

from __future__ import annotations

import importlib
import sys

#: subcommand → (module, function, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "up": ("services.up", "main", "start every service of a scenario on this machine (the demo)"),
    "simulate": ("services.sim", "main", "run a scenario in one process on a simulated clock, write mcap"),
    "host": ("services.host", "main", "several nodes of a scenario (all, or a machine's set) in one process"),
    "ods": ("services.ods.service", "main", "the Orbital Dynamics Simulator service"),
    "controller": ("services.controller.service", "main", "the VFDM Cartesian controller for one robot"),
    "ftsensor": ("services.ftsensor.service", "main", "the F/T sensor service for one sensor"),
    "recorder": ("services.recorder.recorder", "main", "record every key to mcap"),
    "review": ("services.recorder.review", "main", "figures and metrics from a recording"),
    "replay": ("services.recorder.replay", "main", "republish a recording onto Zenoh"),
    "dashboard": ("dashboard.app", "main", "the operator dashboard (viser, in the browser)"),
    "track": ("services.controller.track", "track_main", "track a TCP trajectory CSV offline with the sim robot"),
    "ctl": ("services.ctl", "main", "send a command to a running scenario (start, pause, estop, gains...)"),
    "deploy": ("services.deploy.install", "main", "lab deployment: certificates, install on a computer, check it"),
    "identify": ("services.controller.identify", "main", "identify a robot's servo lag model into the lab file"),
    "sweep": ("services.sweep", "main", "run a grid of simulate runs in parallel, one table of their metrics"),
}


def usage() -> str:
    """The top-level help text."""
    width = max(len(c) for c in COMMANDS)
    lines = ["usage: orbitemu COMMAND [options]   (orbitemu COMMAND --help for each)", "", "commands:"]
    lines += [f"  {name:<{width}}  {spec[2]}" for name, spec in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a subcommand."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"orbitemu: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[name]
    fn = getattr(importlib.import_module(module), func)
    result = fn(rest)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
