"""Who may put and read what: the programs' roles and the router's zenoh access control.

Each program's TLS certificate carries its role as common name (``tse-fb certs``);
the router (``tse-fb router``) lets a role put only the keys it owns, read only the
keys it needs, and denies everything else (``default_permission = "deny"``). Every
role may put and read ``estop`` and answer the clock echo on ``clock/<role>``
(:mod:`tse_fb.clock`). Use :func:`access_control` for the router's config and
:data:`ROLES` for who publishes a key (the recorder's clock alignment).
"""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Role:
    """What one program may do, as key suffixes under the robot prefix."""

    name: str
    puts: tuple[str, ...] = ()        # keys it publishes (only it: see owner)
    reads: tuple[str, ...] = ()       # keys it subscribes to
    answers: tuple[str, ...] = ()     # keys of its queryables
    asks: tuple[str, ...] = ()        # keys it may query
    tokens: tuple[str, ...] = ()      # liveliness tokens it declares


ROLES: dict[str, Role] = {r.name: r for r in (
    Role("control", puts=("drives/command", "target", "estimate", "control/status"),
         reads=("drives/state", "mocap/markers", "target")),
    Role("drives", puts=("drives/state", "sim/truth"), reads=("drives/command",)),
    Role("mocap", puts=("mocap/markers", "mocap/stats"), reads=("sim/control",),
         answers=("mocap/server_info", "mocap/model", "mocap/stats"), tokens=("mocap/alive",)),
    Role("motive_sim", reads=("sim/truth", "sim/control")),
    Role("recorder", reads=("**",)),
    Role("runner", puts=("sim/control",), reads=("control/status",)),
)}

COMMON_PUTS = ("estop", "clock/status")  # any authenticated program
COMMON_READS = ("estop",)


def owner(suffix: str) -> str | None:
    """The role that publishes key ``suffix`` (None: several or none, e.g. ``estop``)."""
    found = [r.name for r in ROLES.values() if suffix in r.puts]
    return found[0] if len(found) == 1 else None


def publishers_read_by(role: str) -> tuple[str, ...]:
    """The roles whose keys ``role`` reads: the clocks it must know."""
    reads = ROLES[role].reads
    if "**" in reads:
        return tuple(r for r in ROLES if r != role and ROLES[r].puts)
    return tuple(sorted({owner(k) for k in reads if owner(k) and owner(k) != role}))


def _rules(rule_id: str, prefix: str, keys, messages, flows) -> list[dict]:
    if not keys:
        return []
    return [{"id": rule_id, "messages": list(messages), "flows": list(flows), "permission": "allow",
             "key_exprs": [f"{prefix}/{k}" for k in keys]}]


def _role_rules(role: Role, prefix: str) -> list[dict]:
    n = role.name
    return (_rules(f"{n}/put", prefix, role.puts, ["put"], ["ingress"])
            # the router tells a publisher who subscribes
            + _rules(f"{n}/put-interest", prefix, role.puts, ["declare_subscriber"], ["egress"])
            + _rules(f"{n}/read", prefix, role.reads, ["declare_subscriber"], ["ingress"])
            + _rules(f"{n}/deliver", prefix, role.reads, ["put"], ["egress"])
            + _rules(f"{n}/answer", prefix, role.answers + (f"clock/{n}",), ["declare_queryable", "reply"],
                     ["ingress"])
            + _rules(f"{n}/asked", prefix, role.answers + (f"clock/{n}",), ["query"], ["egress"])
            + _rules(f"{n}/ask", prefix, role.asks, ["query"], ["ingress"])
            + _rules(f"{n}/answered", prefix, role.asks, ["reply"], ["egress"])
            + _rules(f"{n}/token", prefix, role.tokens, ["liveliness_token"], ["ingress"]))


def access_control(prefix: str, roles: dict[str, Role] | None = None) -> dict:
    """The router's ``access_control`` table: one subject per role (its certificate's common name),
    the role's own rules, the common ones (estop, the clock echo); the rest denied."""
    roles = ROLES if roles is None else roles
    rules, policies = [], []
    for role in roles.values():
        own = _role_rules(role, prefix)
        rules += own
        policies.append({"id": f"{role.name}", "rules": [r["id"] for r in own], "subjects": [role.name]})
    common = (_rules("all/put", prefix, COMMON_PUTS, ["put"], ["ingress"])
              + _rules("all/put-interest", prefix, COMMON_PUTS, ["declare_subscriber"], ["egress"])
              + _rules("all/read", prefix, COMMON_READS, ["declare_subscriber"], ["ingress"])
              + _rules("all/deliver", prefix, COMMON_READS, ["put"], ["egress"])
              + _rules("all/clock-ask", prefix, ("clock/*",), ["query"], ["ingress"])
              + _rules("all/clock-answered", prefix, ("clock/*",), ["reply"], ["egress"]))
    rules += common
    policies.append({"id": "authenticated", "rules": [r["id"] for r in common], "subjects": list(roles)})
    subjects = [{"id": r, "cert_common_names": [r]} for r in roles]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


__all__ = ["Role", "ROLES", "COMMON_PUTS", "COMMON_READS", "owner", "publishers_read_by", "access_control"]
