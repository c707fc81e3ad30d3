"""Loading another scenario into a running system: every service, or none.

Each node (ODS, controllers, sensors) serves `emu/plan/{service}/{id}` (`serve_plan`): `status` says which
scenario version it runs (name and content hash of the run plan), `check` compiles the new scenario's plan and
says whether it could switch now, `load` switches. A controller refuses while its robot is moving (tracking a
running scenario, or its joints still moving); the ODS refuses while the scenario runs. A robot or sensor the
new scenario does not use stays up, holding (a controller) or silent (a sensor), and reports the new scenario
with "not used".

`load_everywhere` is what the dashboard's Load (and `orbitemu ctl load`) do: `check` on every live service, and
only if every one agrees, `load` on each (the ODS last: `LOAD_ORDER`) — so a refusal leaves every service on the
scenario it had.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from services.interfaces.keys import Keys
from services.interfaces.messages import PLAN_OPS, PlanOp, PlanReply, PlanRequest
from services.interfaces.tomlconfig import ConfigError
from services.plan import RunPlan, ScenarioVersion
from services.runtime.bus import Bus

log = logging.getLogger("orbitemu.reload")

#: The services that hold a run plan (answer `emu/plan/...`), in the order `load` goes to them.
PLAN_SERVICES = ("ods", "controller", "ftsensor")
#: The order of the `load` phase: the ODS last. A node reads and compiles the new plan off its loop while the loop
#: runs on, so the controllers must have switched before the ODS publishes the new scenario's states: with the
#: ODS first, a controller still on the old plan tracked the new states during its own read and then refused its
#: load as "moving" (half the services switched).
LOAD_ORDER = ("controller", "ftsensor", "ods")


class Reloadable(Protocol):
    """A node that runs a plan and can switch to another one."""

    service: str
    ident: str

    def plan_version(self) -> ScenarioVersion:
        """The scenario version it runs."""
        ...

    def check_reload(self, plan: RunPlan) -> str:
        """Why it cannot switch to `plan` now ("" = it can)."""
        ...

    def apply_reload(self, plan: RunPlan) -> str:
        """Switch to `plan`; a note for the reply ("" or e.g. "not used by this scenario")."""
        ...


class PlanLoader(Protocol):
    """Where a node's reloads come from (`services.scenario_loader.ScenarioLoader`): the run plan of an allowed
    scenario, now (`loader(name)`) or on a worker thread (`submit`)."""

    def __call__(self, name: str) -> RunPlan:
        ...

    def submit(self, name: str) -> Future[RunPlan]:
        ...

    def close(self) -> None:
        ...


R = TypeVar("R")


class PlanServer:
    """A node's one load path: reads a scenario's plan through its loader and finishes the request on the loop.

    Live (a bus that defers replies) the file is read on the loader's thread and `poll` (called by the node on its
    loop thread, every tick) hands the plan to the request's `finish` and answers it; in-process it is read and
    finished right away. One load at a time; every failed read is counted under the request's key."""

    def __init__(self, bus: Bus, loader: PlanLoader) -> None:
        self.bus, self.loader = bus, loader
        self._pending: tuple[str, str, Future[RunPlan], Callable[[RunPlan | None, str], Any], Future[Any]] | None
        self._pending = None

    @property
    def busy(self) -> str:
        """The scenario being read ("" = none)."""
        return self._pending[1] if self._pending is not None else ""

    def request(self, key: str, name: str, finish: Callable[[RunPlan | None, str], R]) -> R | Future[R]:
        """Read `name`'s plan; `finish(plan, "")` or `finish(None, why)` makes the reply (on the loop thread)."""
        if self._pending is not None:
            return finish(None, f"a load of {self._pending[1]!r} is in progress")
        if not getattr(self.bus, "deferred_replies", False):  # in-process: no loop to protect, no deferral
            try:
                plan = self.loader(name)
            except (ConfigError, OSError, KeyError, ValueError) as err:
                return finish(None, self._refused(key, name, err))
            return finish(plan, "")
        reply: Future[R] = Future()
        self._pending = (key, name, self.loader.submit(name), finish, reply)
        return reply

    def _refused(self, key: str, name: str, err: BaseException) -> str:
        why = f"cannot load {name!r}: {str(err).strip(chr(34))}"
        self.bus.rejections.note(key, f"load: {why}")
        return why

    def poll(self) -> None:
        """Finish a load whose plan has been read (loop thread)."""
        pending = self._pending
        if pending is None or not pending[2].done():
            return
        self._pending = None
        key, name, read, finish, reply = pending
        err = read.exception()
        try:
            if err is not None:
                reply.set_result(finish(None, self._refused(key, name, err)))
            else:
                reply.set_result(finish(read.result(), ""))
        except Exception as bug:  # the querier still gets an answer (an error reply)
            reply.set_exception(bug)

    def close(self) -> None:
        """Stop the loader's thread."""
        self.loader.close()


def serve_plan(bus: Bus, keys: Keys, node: Reloadable, server: PlanServer) -> None:
    """Serve `emu/plan/{service}/{id}` for `node`; `server` reads the scenario's plan (in this service's lab, with
    its overrides, only from the allowed folders, off the loop: `PlanServer`)."""
    key = keys.plan(node.service, node.ident)

    def reply(ok: bool, message: str = "") -> PlanReply:
        v = node.plan_version()
        return PlanReply(ok=ok, service=node.service, id=node.ident, scenario=v.name, scenario_hash=v.content_hash,
                         message=message)

    def handler(req: PlanRequest) -> PlanReply | Future[PlanReply]:
        if req.op not in PLAN_OPS:
            return reply(False, f"unknown op {req.op!r} (allowed: {', '.join(PLAN_OPS)})")
        if req.op == "status":
            return reply(True)
        if not req.scenario:
            return reply(False, f"{req.op} needs a scenario")

        def finish(plan: RunPlan | None, why: str) -> PlanReply:
            if plan is None:
                return reply(False, why)
            why = node.check_reload(plan)
            if why:
                return reply(False, why)
            if req.op == "check":
                return reply(True, f"can load {plan.scenario.label()}")
            note = node.apply_reload(plan)
            log.info("scenario loaded", extra={"service": node.service, "id": node.ident,
                                               "scenario": plan.scenario.label(), "note": note})
            return reply(True, note or f"loaded {plan.scenario.label()}")

        return server.request(key, req.scenario, finish)

    def refused(reason: str) -> PlanReply:  # a request the bus could not decode or out of its bounds
        if "$.op" in reason:
            reason += f" (allowed: {', '.join(PLAN_OPS)})"
        return reply(False, reason)

    bus.queryable(key, PlanRequest, handler, reject=refused)


@dataclass(frozen=True)
class LoadResult:
    """What `load_everywhere` did: ok if every service now runs the scenario; the replies; why not."""

    ok: bool
    replies: tuple[PlanReply, ...]
    message: str


class _QueryBus(Protocol):
    def query(self, key: str, req: PlanRequest, reply_type: type[PlanReply], timeout_s: float) -> list[PlanReply]:
        ...


def load_everywhere(bus: _QueryBus, keys: Keys, peers: Iterable[tuple[str, str]], scenario: str,
                    timeout_s: float = 2.0) -> LoadResult:
    """Load `scenario` into every live service of `peers` ((service, id); others are ignored), or into none.

    Refuses (nothing loaded) when a service says it cannot switch now or does not answer."""
    targets = sorted({(s, i) for s, i in peers if s in PLAN_SERVICES}, key=lambda p: (PLAN_SERVICES.index(p[0]), p[1]))
    if not any(s == "ods" for s, _ in targets):
        return LoadResult(False, (), "the ODS is not alive: nothing loaded")

    def ask(op: PlanOp, service: str, ident: str) -> PlanReply | str:
        try:
            return bus.query(keys.plan(service, ident), PlanRequest(op=op, scenario=scenario), PlanReply,
                             timeout_s)[0]
        except Exception as err:  # a QueryError, or a peer gone between the two phases
            return f"{service}/{ident}: no answer ({err})"

    problems = []
    for service, ident in targets:
        r = ask("check", service, ident)
        if isinstance(r, str):
            problems.append(r)
        elif not r.ok:
            problems.append(f"{service}/{ident}: {r.message}")
    if problems:
        return LoadResult(False, (), "refused, nothing loaded: " + "; ".join(problems))
    replies, failed = [], []
    for service, ident in sorted(targets, key=lambda p: (LOAD_ORDER.index(p[0]), p[1])):
        r = ask("load", service, ident)
        if isinstance(r, str) or not r.ok:
            failed.append(r if isinstance(r, str) else f"{service}/{ident}: {r.message}")
        else:
            replies.append(r)
    if failed:
        return LoadResult(False, tuple(replies), "loaded only partly: " + "; ".join(failed))
    versions = {f"{r.scenario}@{r.scenario_hash}" for r in replies}
    return LoadResult(True, tuple(replies), f"loaded {', '.join(sorted(versions))} into {len(replies)} services")
