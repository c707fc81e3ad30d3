"""The lab's Zenoh access control, as data: who may put, declare or answer what (docs/deploy.md).

Enforced by Zenoh itself in every receiving session (ingress), so every process carries the same block:
- only `ods` puts satellite states and thrusts (of every satellite, whatever a scenario names it) and answers
  `ods/control`;
- only `controller-R` puts robot R's state and target and answers its gains and its approach;
- only `ftsensor-S` puts sensor S's raw wrench and the processed wrench of its satellite (the satellite given
  here: a scenario that mounts S on another one needs the rule extended; `deploy check` names such scenarios), and
  answers its commands;
- every node answers its own `plan/{service}/{id}` (which scenario it runs; scenario loads);
- the nodes that follow the e-stop (`ods`, every `controller-R`) answer `estop/latched` and ask it when they
  start (a node restarted during an e-stop comes up latched: services/estop_latch.py);
- only operator identities (`dashboard`, `operator` = `orbitemu ctl`) put the e-stop and send gains, approach,
  scenario control, scenario load and sensor command queries;
- everyone may subscribe (and watch liveliness); each identity announces only its own liveliness and status;
- `control-host` (the control computer's one-process unit, `orbitemu host --only controller --only ftsensor`:
  one session, so one identity) holds exactly the union of every `controller-R`'s and `ftsensor-S`'s grants.
Egress is allowed to every subject: a process trusts itself, its peers filter what they receive.
The shipped `deploy/zenoh/*.json5` hold this block verbatim; a test checks they equal `lab_acl(...)`.
"""

from __future__ import annotations

from typing import Any

from services.deploy.certs import OPERATORS
from services.runtime.bus import key_matches

#: The identity of the control computer's one-process unit (`orbitemu-control-host.service`).
CONTROL_HOST = "control-host"
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def _rule(rid: str, messages: list[str], keys: list[str], flows: list[str] | None = None) -> dict[str, object]:
    return {"id": rid, "permission": "allow", "flows": flows or ["ingress"], "messages": messages, "key_exprs": keys}


def _owns(rid: str, service: str, ident: str, puts: list[str], answers: list[str], p: str,
          asks: list[str] | None = None) -> list[dict[str, object]]:
    """An identity's own keys: its puts, its queryables and replies (its own `plan/{service}/{id}` always, when it
    answers anything), the queries it sends, its liveliness token and status."""
    rules = [_rule(rid + "-put", ["put"], [*puts, f"{p}/status/{service}/{ident}"]),
             _rule(rid + "-alive", ["liveliness_token"], [f"{p}/alive/{service}/{ident}"])]
    if answers:
        rules.append(_rule(rid + "-answer", ["declare_queryable", "reply"], [*answers, f"{p}/plan/{service}/{ident}"]))
    if asks:
        rules.append(_rule(rid + "-ask", ["query"], asks))
    return rules


def lab_acl(robot_sat_sensor: list[tuple[str, str, str]], prefix: str = "emu") -> dict[str, object]:
    """The `access_control` block for robots, each with its satellite and sensor: [(robot, sat, sensor)]."""
    p = prefix
    rules: list[dict[str, object]] = [
        _rule("egress-all", ALL_MESSAGES, [f"{p}/**"], ["egress"]),
        _rule("subscribe", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], [f"{p}/**"]),
    ]
    subjects: list[dict[str, object]] = [{"id": "anyone"}]
    policies: list[dict[str, object]] = [{"id": "everyone", "rules": ["egress-all", "subscribe"],
                                          "subjects": ["anyone"]}]

    def grant(name: str, service: str, ident: str, puts: list[str], answers: list[str],
              asks: list[str] | None = None) -> None:
        own = _owns(name, service, ident, puts, answers, p, asks)
        rules.extend(own)
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": [r["id"] for r in own], "subjects": [name]})

    latch = f"{p}/estop/latched"  # the e-stop followers answer it and ask it when they start
    # every satellite a scenario names is the ODS's, whatever the scenario calls it (rendezvous: target, chaser)
    grant("ods", "ods", "ods", [f"{p}/sat/*/state", f"{p}/sat/*/thrust"], [f"{p}/ods/control", latch], [latch])
    grant("recorder", "recorder", "recorder", [], [])
    for robot, _, _ in robot_sat_sensor:
        grant(f"controller-{robot}", "controller", robot, [f"{p}/robot/{robot}/state", f"{p}/robot/{robot}/target"],
              [f"{p}/robot/{robot}/gains", f"{p}/robot/{robot}/approach", latch], [latch])
    for _, sat, sensor in robot_sat_sensor:
        grant(f"ftsensor-{sensor}", "ftsensor", sensor, [f"{p}/ft/{sensor}/raw", f"{p}/sat/{sat}/wrench"],
              [f"{p}/ft/{sensor}/command"])
    # the control computer's nodes in one process (one session = one identity): the union of their grants
    hosted = [r["id"] for r in rules if str(r["id"]).startswith(("controller-", "ftsensor-"))]
    subjects.append({"id": CONTROL_HOST, "cert_common_names": [CONTROL_HOST]})
    policies.append({"id": CONTROL_HOST, "rules": hosted, "subjects": [CONTROL_HOST]})
    operate = [
        _rule("operate-put", ["put"], [f"{p}/estop", f"{p}/status/dashboard/dashboard"]),
        _rule("operate-query", ["query"], [f"{p}/ods/control", f"{p}/robot/*/gains", f"{p}/robot/*/approach",
                                           f"{p}/ft/*/command", f"{p}/plan/*/*"]),
        _rule("operate-alive", ["liveliness_token"], [f"{p}/alive/dashboard/dashboard", f"{p}/alive/ctl/*"]),
    ]
    rules.extend(operate)
    subjects.append({"id": "operators", "cert_common_names": list(OPERATORS)})
    policies.append({"id": "operators", "rules": [r["id"] for r in operate], "subjects": ["operators"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def allows(acl: dict[str, object], identity: str, message: str, key: str) -> bool:
    """Whether the rule set lets `identity` (a certificate common name) send `message` on the concrete `key`, as a
    receiving session checks it (ingress), the way Zenoh decides: access control off lets everything through; else a
    matching deny wins over a matching allow, and with neither the default permission decides. A rule without
    flows applies to both. Subjects are matched on their common names alone (a subject without any matches every
    identity): interfaces, link protocols, user names and ids are not known here."""
    def items(d: object, name: str) -> list[Any]:  # (Zenoh writes the fields a file leaves out as null)
        return list((d.get(name) if isinstance(d, dict) else None) or [])

    if not acl.get("enabled"):
        return True
    subjects = {str(s.get("id")) for s in items(acl, "subjects")
                if isinstance(s, dict) and (s.get("cert_common_names") is None or identity in s["cert_common_names"])}
    rules = {str(r.get("id")): r for r in items(acl, "rules") if isinstance(r, dict)}
    verdicts = set()
    for pol in items(acl, "policies"):
        if not subjects & set(items(pol, "subjects")):
            continue
        for rid in items(pol, "rules"):
            r = rules.get(rid, {})
            if (("ingress" in items(r, "flows") or r.get("flows") is None) and message in items(r, "messages")
                    and any(key_matches(k, key) for k in items(r, "key_exprs"))):
                verdicts.add(r.get("permission"))
    if "deny" in verdicts:
        return False
    return "allow" in verdicts or acl.get("default_permission") == "allow"
