"""Who may do what on the bus: the permission table of secure mode, derived from the key contract.

One table (:data:`KEY_RULES`) says, for every data key of the contract (README, "Keys"), which
identities may publish it, which may subscribe to it and which answer late joiners' queries. Every
identity is the common name of an X.509 certificate (``clarkeflow secure init`` writes them):
``sim``, ``trajectory``, ``planner``, ``logger``, ``launcher``, ``controller-<k>``, ``encoder-<k>``,
``external-<k>`` for every segment k, ``operator`` and ``observer``. From the table this module
generates

- :func:`access_control`: the ``access_control`` section of the router's Zenoh config
  (default deny; one subject per certificate common name; rules on put, declare_subscriber,
  query, declare_queryable, reply and the liveliness messages, each with its flow as the router
  sees it: a client's put arrives on *ingress*, a put forwarded to a subscriber leaves on
  *egress*);
- :func:`permissions_markdown`: the human-readable page (``DIR/permissions.md`` and the README's
  "Secure mode" table, which ``tests/test_readme.py`` checks against it).

Zenoh facts the rules rely on (middleware.md section 6): ``**`` does not match ``@``-chunks, so the
administration space (``@alive``, ``@status``, ``@errors``) has rules of its own; a rule's key
expression must include the whole key expression of the message (a subscription on
``seg/*/joints/command`` needs a rule on ``seg/*/...``); a subscriber needs ``put`` on egress to
receive. No Zenoh here: the output is plain JSON-able data.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

from common.wire.keys import Keys

SEG = "{k}"
"""Placeholder of a per-segment key or identity: ``controller-{k}`` may write ``seg/{k}/command``."""

ROUTER_IDENTITY = "router"
"""Common name of the routers' certificate: routers linked to each other trust each other fully
(each one enforces the policy on its own clients)."""


@dataclass(frozen=True)
class Identity:
    """One certificate identity: its common name and what it is for.

    ``service`` is the name under which it declares its liveliness token and publishes Status
    and Errors (``@alive/<service>[/<k>]``); None for identities without a Node (operator, observer).
    """

    name: str
    service: str | None
    segment: int | None
    role: str
    extra_services: tuple[str, ...] = ()
    """Further administration names (the launcher is ``launcher`` under ``up`` and ``demo`` under the demo)."""


@dataclass(frozen=True)
class KeyRule:
    """One contract key and who may use it.

    ``leaf`` is the key below ``clarke/<robot>/`` (``seg/{k}/...`` per segment). Identity patterns
    with ``{k}`` are the instance of the same segment; patterns without it act on every segment
    (their rule key has ``*`` in place of ``{k}``). ``answer`` are the identities that answer
    queries on the key (latched publishers, relays); ``readers`` of a key with answerers may
    query it.
    """

    leaf: str
    writers: tuple[str, ...]
    readers: tuple[str, ...]
    answer: tuple[str, ...] = ()
    why: str = ""


KEY_RULES: tuple[KeyRule, ...] = (
    KeyRule("clock", ("sim",), ("encoder-{k}", "controller-{k}", "external-{k}", "trajectory", "planner"),
            why="the sim owns the clock (encoders and controllers read its mode once, for real-time scheduling)"),
    KeyRule("plan", ("trajectory",), ("trajectory", "planner"), answer=("trajectory", "planner"),
            why="latched; the planner keeps the newest plan for a restarted trajectory"),
    KeyRule("seg/{k}/goal", ("planner", "operator"), ("trajectory", "planner"), answer=("planner",),
            why="latched goals"),
    KeyRule("seg/{k}/setpoint", ("trajectory",), ("controller-{k}",)),
    KeyRule("seg/{k}/external/setpoint", ("external-{k}",), ("controller-{k}",)),
    KeyRule("seg/{k}/source", ("operator",), ("controller-{k}",), why="selects what moves the segment"),
    KeyRule("seg/{k}/measured", ("encoder-{k}",), ("controller-{k}",)),
    KeyRule("seg/{k}/command", ("controller-{k}",), ()),
    KeyRule("seg/{k}/joints/command", ("controller-{k}",), ("sim",), why="moves the robot"),
    KeyRule("seg/{k}/joints/measured", ("sim",), ("encoder-{k}",), why="the robot's measurement"),
    KeyRule("seg/{k}/joints/external", ("operator",), ("external-{k}",)),
)
"""The key contract's permissions; everything not granted here or below is denied."""

READ_ALL = ("logger", "observer", "operator", "launcher")
"""Identities that may subscribe to (and query) every key of the robot, administration space included."""

ADMIN_SPACES = ("@alive", "@status", "@errors")


def identities(K: int) -> list[Identity]:
    """Every identity of a robot of ``K`` segments, in a fixed order."""
    out = [Identity("sim", "sim", None, "hardware-abstraction layer: the clock and measured joints"),
           Identity("trajectory", "trajectory", None, "plan and setpoints"),
           Identity("planner", "planner", None, "goals"),
           Identity("logger", "logger", None, "reads everything (Rerun recording)"),
           Identity("launcher", "launcher", None, "`clarkeflow up` / `demo`: reads everything, its own Status",
                    extra_services=("demo",))]
    for k in range(K):
        out += [Identity(f"controller-{k}", "controller", k, f"segment {k}: joint commands"),
                Identity(f"encoder-{k}", "encoder", k, f"segment {k}: measured Clarke coordinates"),
                Identity(f"external-{k}", "external", k, f"segment {k}: external setpoints (external encoder)")]
    out += [Identity("operator", None, None, "selects the source, streams external joints, publishes goals; reads everything"),
            Identity("observer", None, None, "reads everything, writes nothing")]
    return out


def identity_names(K: int) -> list[str]:
    """Common names of :func:`identities` (``sim``, ``controller-0``, ...)."""
    return [i.name for i in identities(K)]


def default_identity(command: str, segment: int | None = None, external: bool = False) -> str:
    """The identity a command runs as unless ``--identity`` says otherwise.

    ``controller`` with ``--segment 2`` -> ``controller-2``; ``encoder --external`` -> ``external-k``;
    ``up`` and ``demo`` -> ``launcher``; ``inject`` -> ``operator``; other services: their name.
    """
    if command in ("up", "demo"):
        return "launcher"
    if command == "inject":
        return "operator"
    if command == "encoder" and external:
        command = "external"
    return command if segment is None else f"{command}-{segment}"


def _matches(pattern: str, identity: Identity) -> bool:
    if SEG in pattern:
        return identity.segment is not None and pattern.replace(SEG, str(identity.segment)) == identity.name
    return pattern == identity.name


def _key(keys: Keys, leaf: str, pattern: str, identity: Identity) -> str:
    seg = str(identity.segment) if SEG in pattern else "*"
    return f"{keys.root}/{leaf.replace(SEG, seg)}"


@dataclass(frozen=True)
class Grant:
    """What one identity may do: key expressions per capability (full keys, ``clarke/<robot>/...``)."""

    publish: tuple[str, ...]
    subscribe: tuple[str, ...]
    answer: tuple[str, ...]
    query: tuple[str, ...]
    token: tuple[str, ...]
    watch: tuple[str, ...]


def grant(identity: Identity, keys: Keys) -> Grant:
    """The permissions of ``identity`` on the robot of ``keys``, from :data:`KEY_RULES`."""
    publish, subscribe, answer, query, token, watch = [], [], [], [], [], []
    for rule in KEY_RULES:
        for pattern in rule.writers:
            if _matches(pattern, identity):
                publish.append(_key(keys, rule.leaf, pattern, identity))
        for pattern in rule.readers:
            if _matches(pattern, identity):
                subscribe.append(_key(keys, rule.leaf, pattern, identity))
                if rule.answer:
                    query.append(_key(keys, rule.leaf, pattern, identity))
        for pattern in rule.answer:
            if _matches(pattern, identity):
                answer.append(_key(keys, rule.leaf, pattern, identity))
    if identity.name in READ_ALL:
        subscribe = [f"{keys.root}/**"] + [f"{keys.root}/{space}/**" for space in ADMIN_SPACES]
        query = [f"{keys.root}/**"]
        watch = [f"{keys.root}/@alive/**"]
    elif identity.service is not None:
        # the health protocol: every service may watch every other one's token and Status
        subscribe += [f"{keys.root}/@status/**"]
        watch = [f"{keys.root}/@alive/**"]
    for service in ((identity.service,) if identity.service else ()) + identity.extra_services:
        token.append(keys.alive(service, identity.segment))
        publish += [keys.status(service, identity.segment), keys.errors(service, identity.segment)]
    return Grant(*(tuple(dict.fromkeys(xs)) for xs in (publish, subscribe, answer, query, token, watch)))


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: tuple[str, ...]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": [flow], "key_exprs": list(key_exprs), "permission": "allow"}


def policy_digest(K: int, robot: str) -> str:
    """A short digest of :func:`access_control` for ``K`` segments of ``robot``: a keystore records it,
    so a router config generated from another version of this table is found before a run."""
    text = json.dumps(access_control(K, robot), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def access_control(K: int, robot: str) -> dict:
    """The router's ``access_control`` config section (default deny) for a robot of ``K`` segments.

    Flows are as the router sees them: what a client sends arrives on ingress, what the router
    forwards to a client leaves on egress. A publisher needs ``put`` on ingress and the
    subscribers' declarations on egress (so its publisher knows where to send); a subscriber
    needs ``declare_subscriber`` on ingress and ``put`` on egress; a queryable (latched
    publisher) needs ``declare_queryable`` and ``reply`` on ingress and ``query`` on egress; a
    querier the converse; a liveliness watcher gets tokens on egress. What leaves toward a
    publisher are subscribers' declarations on any key (key expressions, not data).
    """
    keys = Keys(robot)
    rules, subjects, policies = [], [], []
    everything = (f"{keys.root}/**",) + tuple(f"{keys.root}/{space}/**" for space in ADMIN_SPACES)
    for ident in identities(K) + [Identity(ROUTER_IDENTITY, None, None, "linked router")]:
        n = ident.name
        ids = []

        def add(suffix: str, messages: list[str], flow: str, exprs: tuple[str, ...]) -> None:
            if exprs:
                rules.append(_rule(f"{n}:{suffix}", messages, flow, exprs))
                ids.append(f"{n}:{suffix}")

        if n == ROUTER_IDENTITY:
            every = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                     "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
            add("in", every, "ingress", everything)
            add("out", every, "egress", everything)
        else:
            g = grant(ident, keys)
            add("publish", ["put"], "ingress", g.publish)
            # the subscribers' declarations (key expressions only, no data) let a publisher know
            # where to send; subscriptions are wildcards (the sim's seg/*/joints/command, the
            # logger's **), which a rule on the publisher's own key would not include
            add("publish-match", ["declare_subscriber"], "egress", everything if g.publish else ())
            add("subscribe", ["declare_subscriber"], "ingress", g.subscribe)
            add("receive", ["put"], "egress", g.subscribe)
            add("answer", ["declare_queryable", "reply"], "ingress", g.answer)
            add("answer-queries", ["query"], "egress", g.answer)
            add("query", ["query"], "ingress", g.query)
            add("query-replies", ["reply", "declare_queryable"], "egress", g.query)
            add("token", ["liveliness_token"], "ingress", g.token)
            add("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", g.watch)
            add("watch-tokens", ["liveliness_token"], "egress", g.watch)
        subjects.append({"id": n, "cert_common_names": [n]})
        policies.append({"id": n, "rules": ids, "subjects": [n]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _seg(text: str) -> str:
    return text.replace(SEG, "<k>")


def permissions_table() -> str:
    """The Markdown table of :data:`KEY_RULES` (key, who publishes, who subscribes, who answers queries)."""
    lines = ["| key (below `clarke/<robot>/`) | may publish | may subscribe | answers late joiners |",
             "|---|---|---|---|"]
    for r in KEY_RULES:
        cells = [", ".join(f"`{_seg(x)}`" for x in xs) or "-" for xs in (r.writers, r.readers, r.answer)]
        lines.append(f"| `{_seg(r.leaf)}` | {cells[0]} | {cells[1]} | {cells[2]} |")
    lines.append("| `@alive/<service>[/<k>]` | its own token: every identity with a service | every service "
                 "(peer health) | - |")
    lines.append("| `@status/<service>[/<k>]`, `@errors/...` | its own: every identity with a service | "
                 "`@status`: every service; both: " + ", ".join(f"`{x}`" for x in READ_ALL) + " | - |")
    lines.append("| `**` (every key) | - | " + ", ".join(f"`{x}`" for x in READ_ALL) + " | - |")
    return "\n".join(lines)


def permissions_markdown(K: int, robot: str) -> str:
    """The permissions page (``DIR/permissions.md``): identities, then the key table."""
    lines = [f"# Permissions of robot `{robot}` ({K} segments)", "",
             "Generated by `clarkeflow secure init` from `common/wire/permissions.py`; the router "
             "(`router.json5`) denies everything not listed here. `<k>` in an identity means the same "
             "segment as in the key; an identity without `<k>` acts on every segment.", "",
             "| identity (certificate CN) | what it is |", "|---|---|"]
    lines += [f"| `{i.name}` | {i.role} |" for i in identities(K)]
    lines += ["", permissions_table(), ""]
    return "\n".join(lines)
