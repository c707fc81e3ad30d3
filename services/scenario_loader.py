"""Scenario loads requested over the bus: only allowed files, never on the loop thread.

The one load path of a running service: the ODS's `emu/ods/control` "load" and every node's reload
(`emu/plan/{service}/{id}`, `services.reload`) go through a `ScenarioLoader`. A request names a scenario; it may
only resolve to a `.toml` regular file of at most `MAX_SCENARIO_BYTES` in the shipped `scenarios/` folder, in a
folder of the allow-list (the service config's `[options] scenario_dirs`), or to the file the operator started
the service with. The file is read, validated and compiled into a run plan (in the service's lab, with its
overrides: `services.plan.plan_from_scenario`) on a worker thread: the 500 Hz loop never waits on a file system
(`ctl load /dev/zero` blocked the ODS loop 1.47 s before). This module is part of the plan layer (with
`services.plan`): nodes get `RunPlan`s from it, never a `Scenario`.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

from services.interfaces.keys import ID_PATTERN
from services.interfaces.scenario import SCENARIO_DIR, Scenario
from services.interfaces.tomlconfig import loads
from services.plan import Overrides, RunPlan, plan_from_scenario

#: Largest scenario file a live load reads [bytes] (the shipped ones are under 10 KB).
MAX_SCENARIO_BYTES = 1_000_000


class ScenarioNotAllowedError(ValueError):
    """A requested scenario that is not allowed (outside the folders, not a regular .toml file, too large)."""


class ScenarioLoader:
    """Resolves a requested scenario against the allow-list, reads it and compiles its run plan (in `lab`, with
    `overrides`: those the service started with) on its own thread. `loader(name)` does it all right away."""

    def __init__(self, dirs: Iterable[str | Path] = (), files: Iterable[str | Path] = (), lab: str | Path = "",
                 overrides: Overrides | None = None) -> None:
        self.dirs = [Path(SCENARIO_DIR).resolve(), *(Path(d).resolve() for d in dirs)]
        self.files = {Path(f).resolve() for f in files}
        self.lab = lab
        self.overrides = overrides
        self._pool: ThreadPoolExecutor | None = None

    @classmethod
    def for_service(cls, scenario: str, options: Mapping[str, object], lab: str | Path = "",
                    overrides: Overrides | None = None) -> ScenarioLoader:
        """The loader of a service started with `scenario` (that file stays allowed) and config `[options]`
        (`scenario_dirs`: more folders loads may read from). ValueError on a malformed `scenario_dirs`."""
        dirs = options.get("scenario_dirs", [])
        if not (isinstance(dirs, list) and all(isinstance(d, str) for d in dirs)):
            raise ValueError("[options] scenario_dirs: a list of folder paths live loads may read scenarios from")
        return cls(dirs, [scenario] if Path(scenario).suffix == ".toml" else [], lab, overrides)

    def resolve(self, name: str) -> Path:
        """The allowed file `name` stands for: a bare name (with or without `.toml`) is looked up in the allowed
        folders in order; a path must lie inside one of them (or be an allowed file). Raises ScenarioNotAllowedError."""
        if not name or "\x00" in name:
            raise ScenarioNotAllowedError("no scenario named")
        stem = name[:-5] if name.endswith(".toml") else name
        if ID_PATTERN.match(stem):
            for d in self.dirs:
                cand = d / f"{stem}.toml"
                if cand.is_file():
                    return self._check(cand)
            raise ScenarioNotAllowedError(f"scenario {name!r} not found in {', '.join(map(str, self.dirs))}")
        path = Path(name).resolve()
        if path in self.files or any(path.is_relative_to(d) for d in self.dirs):
            return self._check(path)
        raise ScenarioNotAllowedError(
            f"scenario {name!r} is outside the allowed folders ({', '.join(map(str, self.dirs))}); "
            "add its folder to the ODS's [options] scenario_dirs"
        )

    @staticmethod
    def _check(path: Path) -> Path:
        if path.suffix != ".toml":
            raise ScenarioNotAllowedError(f"{path}: a scenario is a .toml file")
        try:
            st = os.stat(path)
        except OSError as err:
            raise ScenarioNotAllowedError(f"{path}: {err.strerror or err}") from None
        if not stat.S_ISREG(st.st_mode):
            raise ScenarioNotAllowedError(f"{path}: not a regular file")
        if st.st_size > MAX_SCENARIO_BYTES:
            raise ScenarioNotAllowedError(f"{path}: {st.st_size} bytes, more than {MAX_SCENARIO_BYTES}")
        return path

    def read(self, name: str) -> Scenario:
        """Resolve, read (bounded) and validate a scenario (blocking: call it off the loop thread)."""
        path = self.resolve(name)
        with open(path, "rb") as f:
            data = f.read(MAX_SCENARIO_BYTES + 1)
        if len(data) > MAX_SCENARIO_BYTES:
            raise ScenarioNotAllowedError(f"{path}: more than {MAX_SCENARIO_BYTES} bytes")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as err:
            raise ScenarioNotAllowedError(f"{path}: not UTF-8 ({err.reason})") from None
        return loads(text, Scenario, str(path))

    def __call__(self, name: str) -> RunPlan:
        """The run plan of the allowed scenario `name` (blocking: call it off the loop thread, or in-process)."""
        return plan_from_scenario(self.read(name), self.resolve(name), name, self.lab, self.overrides)

    def submit(self, name: str) -> Future[RunPlan]:
        """`loader(name)` on the loader's worker thread."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="scenario-load")
        return self._pool.submit(self, name)

    def close(self) -> None:
        """Stop the worker thread (a read in progress finishes)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
