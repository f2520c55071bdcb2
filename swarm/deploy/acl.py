"""Who may publish what: the router's ``access_control`` and ``usrpwd`` sections,
generated from the protocol's grants (:mod:`swarm.protocol.grants`), and how
fast: its per-link rate limits (:func:`router_limits`).

The router is the only place where Zenoh enforces access control, so the
policy below is written from the router's point of view: *ingress* is a
message arriving at the router from a client, *egress* a message the router
forwards to a client.  Every process authenticates with a username
(``transport/auth/usrpwd``); each username holds protocol roles
(:data:`USER_ROLES`): ``world`` the world, ``agent-i`` agent i, ``viewer`` a
viewer and the launcher's state monitor, ``injector`` the launcher's
process-fault injector.  What each may do is the union of its
roles' grants, for example (run-relative keys):

========== =================================================================
username   may
========== =================================================================
``world``  put ``clock``, ``state``; answer ``sense/*``; query
           ``faults/tick``; subscribe to ``cmd/*``, ``event/*``, ``ready/*``,
           ``stats/*``; declare ``alive/world``; watch ``alive/*``
``agent-i`` put ``cmd/i``, ``event/i``, ``ready/i``, ``stats/i``; query
           ``sense/i``; subscribe to ``clock`` and ``event/*``; declare
           ``alive/i``; watch ``alive/*``
``viewer`` subscribe to ``clock`` and ``state``; watch ``alive/*``
``injector`` answer ``faults/tick``
========== =================================================================

Everything else is denied (``default_permission: "deny"``).  A denied put is
dropped silently at the router, a denied query gets no reply, a denied
declaration is simply not propagated: nothing fails on the sender's side.

Which ``messages``/``flows`` each capability needs was established against
eclipse-zenoh 1.10.2 by ablation (``tests/test_acl.py``): removing any one
message from any rule this module emits stops the legitimate flow it is
stated to enable, and the rogue checks show what the whole keeps out.  See
:data:`CAPABILITIES` for the mapping.  Declarations (subscribers,
queryables, liveliness) are matched by *inclusion*: a declared key
expression must lie inside a rule's key, so ``swarm/<run>/**`` subscriptions
are denied to everyone (see :func:`subscriber_patterns`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from swarm.protocol import keys as roles
from swarm.protocol.grants import grants, minimal

log = logging.getLogger(__name__)

#: Username of the world process.
WORLD = "world"
#: Username of a passive viewer / recorder.
VIEWER = "viewer"
#: Username of the launcher's process-fault injector.
INJECTOR = "injector"


def agent_user(i: int) -> str:
    """Username of agent ``i``: ``agent-<i>``."""
    return f"agent-{i}"


def all_users(n_agents: int) -> list[str]:
    """Every username a run of ``n_agents`` needs, world first."""
    _check_n(n_agents)
    return [WORLD, VIEWER, INJECTOR] + [agent_user(i) for i in range(n_agents)]


def _check_n(n_agents: int) -> None:
    if not isinstance(n_agents, int) or isinstance(n_agents, bool) or n_agents < 1:
        raise ValueError(f"n_agents must be an integer >= 1, got {n_agents!r}")


def _check_run(run: str) -> None:
    bad = set("/*$?#@ ")
    if not isinstance(run, str) or not run or any(c in bad for c in run):
        raise ValueError(
            f"run must be a non-empty key chunk without '/', '*', '$', '?', '#', '@' "
            f"or spaces, got {run!r}")


def _rule(rule_id: str, flows: list[str], messages: list[str], keys: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": flows,
            "messages": messages, "key_exprs": keys}


#: Capabilities → (flows, messages) at the router, as proven with 1.10.2.
#: ``publish``: the put arrives (ingress put), and the router may tell the
#: publisher about matching subscribers (egress declare_subscriber) — without
#: that a *declared* publisher (``Session.declare_publisher``, which
#: ZenohTransport uses) sends a few samples before it learns, then nothing,
#: while ``Session.put`` still works.  Delivery to a subscriber is the
#: subscriber's ``subscribe`` capability: the declaration arrives (ingress
#: declare_subscriber) and samples are forwarded to it (egress put).
#: ``query``: the query arrives (ingress query) and its replies are sent back
#: to the querier (egress reply).  ``answer``: the queryable declaration
#: arrives (ingress declare_queryable), queries are forwarded to it (egress
#: query) and its replies arrive (ingress reply).  ``token``: ingress
#: liveliness_token.  ``watch``: ingress declare_liveliness_subscriber and
#: liveliness_query, egress liveliness_token (the tokens it hears about).
CAPABILITIES: dict[str, list[tuple[str, str]]] = {
    "publish": [("ingress", "put"), ("egress", "declare_subscriber")],
    "subscribe": [("ingress", "declare_subscriber"), ("egress", "put")],
    "query": [("ingress", "query"), ("egress", "reply")],
    "answer": [("ingress", "declare_queryable"), ("egress", "query"), ("ingress", "reply")],
    "token": [("ingress", "liveliness_token")],
    "watch": [("ingress", "declare_liveliness_subscriber"), ("ingress", "liveliness_query"),
              ("egress", "liveliness_token")],
}


def subscriber_patterns(keys: list[str]) -> list[str]:
    """The subscription key expressions a publisher of ``keys`` must learn of.

    Declarations are checked by *inclusion* (a declared key expression must
    lie inside a rule's ``key_exprs``), so a publisher of ``…/ready/3``
    allowed to hear of subscribers on ``…/ready/3`` only would never hear of
    the world's ``…/ready/*``: for a key ending in an index the wildcard
    ``…/<kind>/*`` is added.
    """
    out = set(keys)
    for k in keys:
        head, _, last = k.rpartition("/")
        if last.isdigit():
            out.add(f"{head}/*")
    return sorted(out)


def _capability_rules(rule_id: str, capability: str, keys: list[str]) -> list[dict]:
    """The allow rules granting ``capability`` on ``keys`` (one rule per flow)."""
    by_flow: dict[str, list[str]] = {}
    for flow, message in CAPABILITIES[capability]:
        by_flow.setdefault(flow, []).append(message)
    rules = []
    for flow, msgs in sorted(by_flow.items()):
        if capability == "publish" and flow == "egress":
            rules.append(_rule(f"{rule_id}-{flow}", [flow], msgs, subscriber_patterns(keys)))
        else:
            rules.append(_rule(f"{rule_id}-{flow}", [flow], msgs, keys))
    return rules


#: Protocol roles of each username (``agent-i``: the agent role with id i).
USER_ROLES: dict[str, tuple[str, ...]] = {WORLD: (roles.WORLD,), VIEWER: (roles.VIEWER, roles.MONITOR),
                                          INJECTOR: (roles.INJECTOR,)}

#: Protocol capability → the ACL capability of :data:`CAPABILITIES`, and the verb in rule ids.
_ACL_CAPABILITY = {"put": ("publish", "publish"), "subscribe": ("subscribe", "listen"),
                   "query": ("query", "query"), "reply": ("answer", "answer"), "token": ("token", "token"),
                   "watch": ("watch", "watch")}


def user_grants(user: str, n_agents: int) -> dict[str, tuple[str, ...]]:
    """Protocol capability → run-relative key expressions, for ``user`` (its roles' union)."""
    if user.startswith("agent-"):
        parts = [grants(roles.AGENT, int(user[len("agent-"):]))]
    else:
        parts = [grants(role) for role in USER_ROLES[user]]
    out: dict[str, set[str]] = {}
    for g in parts:
        for capability, key_exprs in g.items():
            out.setdefault(capability, set()).update(key_exprs)
    return {c: tuple(sorted(minimal(k))) for c, k in out.items()}


def _grants(run: str, n_agents: int) -> list[tuple[str, str, list[str], list[str]]]:
    """``(rule_id, capability, keys, subjects)`` for every grant of a run: one per
    capability and set of keys, shared by the users that hold the same set (all agents'
    ``listen``, everyone's ``watch``), else per user (``agent-3-publish``)."""
    p = f"swarm/{run}"
    users = all_users(n_agents)
    agents = [agent_user(i) for i in range(n_agents)]
    held: dict[tuple[str, tuple[str, ...]], list[str]] = {}
    for user in users:
        for capability, key_exprs in user_grants(user, n_agents).items():
            held.setdefault((capability, key_exprs), []).append(user)
    out = []
    for (capability, key_exprs), subjects in held.items():
        acl_cap, verb = _ACL_CAPABILITY[capability]
        shared = not any("{i}" in k for k in grants(roles.AGENT).get(capability, ()))
        others = [u for u in subjects if u not in agents]
        if subjects == users and len(users) > 1:
            rule_id = f"everyone-{verb}"
        elif subjects == agents and shared:
            rule_id = f"agents-{verb}"
        elif shared and set(agents) <= set(subjects) and others:
            rule_id = f"{'+'.join(others)}+agents-{verb}"
        elif len(subjects) == 1:
            rule_id = f"{subjects[0]}-{verb}"
        else:
            rule_id = f"{'+'.join(subjects)}-{verb}"
        out.append((rule_id, acl_cap, [f"{p}/{k}" for k in key_exprs], list(subjects)))
    ids = [g[0] for g in out]
    assert len(set(ids)) == len(ids), ids
    return out


def acl_config(run: str, n_agents: int) -> dict[str, Any]:
    """The ``access_control`` section for run ``run`` with agents ``0..n_agents-1``.

    Default deny; one subject per username; each policy joins the rules of
    one grant with the subjects holding it.  The result is plain JSON and can
    be inserted with ``Config.insert_json5("access_control", json.dumps(...))``
    or written under ``access_control`` in a ``zenohd -c`` file.
    """
    _check_run(run)
    _check_n(n_agents)
    rules: list[dict] = []
    policies: list[dict] = []
    for rule_id, capability, keys, subjects in _grants(run, n_agents):
        granted = _capability_rules(rule_id, capability, keys)
        rules += granted
        policies.append({"id": rule_id, "rules": [r["id"] for r in granted],
                         "subjects": list(subjects)})
    subjects = [{"id": user, "usernames": [user]} for user in all_users(n_agents)]
    log.debug("acl for run %r, %d agents: %d rules, %d policies",
              run, n_agents, len(rules), len(policies))
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def auth_config(dictionary_file: str | Path) -> dict[str, Any]:
    """The router's ``transport/auth`` section: ``usrpwd`` with ``dictionary_file``.

    ``dictionary_file`` holds one ``user:password`` line per process
    (see :mod:`swarm.deploy.keys`).
    """
    path = Path(dictionary_file)
    if not path.is_file():
        raise FileNotFoundError(f"usrpwd dictionary file not found: {path}")
    return {"usrpwd": {"dictionary_file": str(path.resolve())}}


def router_limits() -> list[dict[str, Any]]:
    """The router's ``downsampling``: the protocol's per-link rate limits
    (:data:`swarm.protocol.integrity.RATE_LIMITS`) for every run (``swarm/*/``).
    The packaged router.json5 and router-secure.json5 carry the same (a test holds them to it)."""
    from swarm.protocol.integrity import RATE_LIMITS
    from swarm.transport.zenoh_backend import downsampling_config
    return downsampling_config("swarm/*/", RATE_LIMITS)
