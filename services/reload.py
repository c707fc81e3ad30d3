"""Loading another scenario into a running system: every service, or none.

Each node (ODS, controllers, sensors) serves `emu/plan/{service}/{id}` (`serve_plan`): `status` says which
scenario version it runs (name and content hash of the run plan), `check` compiles the new scenario's plan and
says whether it could switch now, `load` switches. A controller refuses while its robot is moving (tracking a
running scenario, or its joints still moving); the ODS refuses while the scenario runs. A robot or sensor the
new scenario does not use stays up, holding (a controller) or silent (a sensor), and reports the new scenario
with "not used".

`load_everywhere` is what the dashboard's Load (and `orbitemu ctl load`) do: `check` on every live service, and
only if every one agrees, `load` on each (the ODS first) — so a refusal leaves every service on the scenario it
had.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

from services.interfaces.keys import Keys
from services.interfaces.messages import PLAN_OPS, PlanReply, PlanRequest
from services.interfaces.tomlconfig import ConfigError
from services.plan import RunPlan, ScenarioVersion
from services.runtime.bus import Bus

log = logging.getLogger("orbitemu.reload")

#: The services that hold a run plan (answer `emu/plan/...`), in the order `load` goes to them.
PLAN_SERVICES = ("ods", "controller", "ftsensor")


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


def serve_plan(bus: Bus, keys: Keys, node: Reloadable, loader: Callable[[str], RunPlan]) -> None:
    """Serve `emu/plan/{service}/{id}` for `node`; `loader(name)` compiles a scenario in this service's lab with
    its overrides."""

    def reply(ok: bool, message: str = "") -> PlanReply:
        v = node.plan_version()
        return PlanReply(ok=ok, service=node.service, id=node.ident, scenario=v.name, scenario_hash=v.content_hash,
                         message=message)

    def handler(req: PlanRequest) -> PlanReply:
        if req.op not in PLAN_OPS:
            return reply(False, f"unknown op {req.op!r} (allowed: {', '.join(PLAN_OPS)})")
        if req.op == "status":
            return reply(True)
        if not req.scenario:
            return reply(False, f"{req.op} needs a scenario")
        try:
            plan = loader(req.scenario)
        except (ConfigError, FileNotFoundError, KeyError, ValueError) as err:
            return reply(False, f"cannot load {req.scenario!r}: {str(err).strip(chr(34))}")
        why = node.check_reload(plan)
        if why:
            return reply(False, why)
        if req.op == "check":
            return reply(True, f"can load {plan.scenario.label()}")
        note = node.apply_reload(plan)
        log.info("scenario loaded", extra={"service": node.service, "id": node.ident,
                                           "scenario": plan.scenario.label(), "note": note})
        return reply(True, note or f"loaded {plan.scenario.label()}")

    bus.queryable(keys.plan(node.service, node.ident), PlanRequest, handler)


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

    def ask(op: str, service: str, ident: str) -> PlanReply | str:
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
    for service, ident in targets:
        r = ask("load", service, ident)
        if isinstance(r, str) or not r.ok:
            failed.append(r if isinstance(r, str) else f"{service}/{ident}: {r.message}")
        else:
            replies.append(r)
    if failed:
        return LoadResult(False, tuple(replies), "loaded only partly: " + "; ".join(failed))
    versions = {f"{r.scenario}@{r.scenario_hash}" for r in replies}
    return LoadResult(True, tuple(replies), f"loaded {', '.join(sorted(versions))} into {len(replies)} services")
