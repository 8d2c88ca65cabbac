"""The router's access control for ``pathmod secure``: default deny, and per role exactly what it does.

Every key expression comes from the key module (``services.net.keys.Keys``, with wildcards in id
positions), so the rules follow when a key changes. zenoh's ACL (checked with eclipse-zenoh 1.10) filters the
messages that cross the router, per subject, in two directions: *ingress* is what a subject sends
to the router, *egress* what the router sends to it. A message is allowed when its key
expression is *included in* an allowed one (a subscriber on ``pathmod/**`` is not included in
``pathmod/paths/*``). Subjects are matched by certificate common name AND usrpwd user name, so
a session needs both the right certificate and the right password to act as a role. The common
name is the identity's *current* certificate's, ``NAME#SERIAL`` (services.pki): zenoh compares
it verbatim, so a certificate rotated away or of a removed identity matches no subject.

The roles:

- **operator** ``NAME``: publishes samples, info and events of its own devices only (device ids
  ``NAME.<anything>``), declares their liveliness tokens and answers their info and history
  queries; starts, stops, pauses, marks and discards only its own devices' episodes and reads and
  exports only its own episodes (control keys carry the op and the target, and the recorder
  checks the payload names the same); lists episodes; requests repairs (on
  ``repair/<service>/NAME``, its own name: the service queues fairly per name) and reads service
  status.
- **repair**: alone answers ``pathmod/repair`` (and its own per-service key and status) and
  declares ``alive/repair/*`` tokens; receives recorded paths and alone publishes ``repaired/``.
- **recorder**: alone receives device samples, queries device history, answers control and
  status, publishes recorded paths, and receives ``repaired/`` results (so it alone writes them
  into episodes).
- **viewer**: only reads: subscribes to everything under the prefix, watches liveliness, asks
  status, lists and gets episodes and device info and history. It publishes, declares and
  controls nothing and cannot ask for repairs.
"""

from __future__ import annotations

from dataclasses import dataclass

from .net.control import DEVICE_OPS, EPISODE_OPS

from .net.keys import Keys

# zenoh 1.x ACL message kinds
MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
ROLES = ("router", "repair", "recorder", "operator", "viewer")


@dataclass(frozen=True)
class Grant:
    """Some message kinds, in some directions, on some key expressions."""

    messages: tuple
    flows: tuple
    key_exprs: tuple
    permission: str = "allow"  # an explicit "deny" beats every allow


def publish(*keys) -> list[Grant]:
    return [Grant(("put",), ("ingress",), keys)]


def subscribe(*keys) -> list[Grant]:
    return [Grant(("declare_subscriber",), ("ingress",), keys), Grant(("put",), ("egress",), keys)]


def serve(*keys) -> list[Grant]:
    """Declare a queryable on ``keys`` and answer the queries it gets."""
    return [Grant(("declare_queryable", "reply"), ("ingress",), keys), Grant(("query",), ("egress",), keys)]


def ask(*keys) -> list[Grant]:
    """Query ``keys`` and get the answers."""
    return [Grant(("query",), ("ingress",), keys), Grant(("reply",), ("egress",), keys)]


def token(*keys) -> list[Grant]:
    return [Grant(("liveliness_token",), ("ingress",), keys)]


def learn(prefix: str) -> list[Grant]:
    """Hear of the subscribers and queryables under the prefix. A declared publisher sends only
    when it knows of a matching subscriber (write-side filtering), and a subscriber declared on
    ``teleop/*/state`` is not *included* in an operator's own keys: without this its samples
    would never leave. Declarations carry key expressions only, never data."""
    return [Grant(("declare_subscriber", "declare_queryable"), ("egress",), (f"{prefix}/**",))]


def watch(*keys) -> list[Grant]:
    """Follow liveliness tokens on ``keys`` (a liveliness subscriber or get)."""
    return [Grant(("declare_liveliness_subscriber", "liveliness_query"), ("ingress",), keys),
            Grant(("liveliness_token", "reply"), ("egress",), keys)]


def device_chunk(operator: str) -> str:
    """The device ids an operator owns, as one key-expression chunk: ``NAME.<anything>``."""
    return f"{operator}.$*"


def role_grants(role: str, name: str = "", prefix: str = "pathmod") -> list[Grant]:
    """What ``role`` may do (``name``: the operator's name)."""
    k, w, p = Keys(prefix), Keys(prefix, patterns=True), prefix
    repair_keys = (k.repair, f"{k.repair}/*")
    # a request that names its sender, <prefix>/repair/<service>/<identity>: the service queues
    # fairly per identity, and an operator may name only itself
    named = f"{k.repair}/*/*"
    if role == "router":
        return []  # the router's own session is not filtered; its links to others carry no grants
    if role == "repair":
        return [*learn(p), *serve(*repair_keys, named, k.status_all()), *token(k.alive_all()),
                *subscribe(k.paths_all), *publish(k.repaired_all)]
    if role == "recorder":
        dev = k.teleop_all
        control = w.recorder("*", "control")
        return [*learn(p), *subscribe(dev("state"), dev("info"), k.repaired_all), *watch(k.alive_all("teleop")),
                *ask(dev("info"), dev("history")),
                *serve(control, f"{control}/**", w.recorder("*", "status")),
                *token(k.alive_all("recorder")), *publish(k.paths_all)]
    if role == "operator":
        own = device_chunk(name)
        dev = lambda leaf: w.teleop(own, leaf)  # noqa: E731
        control = [w.control("*", op, own) for op in (*DEVICE_OPS, *EPISODE_OPS)]
        return [*learn(p), *publish(dev("state"), dev("info"), dev("events"), dev("feedback")), *token(w.alive(own, "teleop")),
                *serve(dev("info"), dev("history")),
                *ask(*control, w.control("*", "list"), w.recorder("*", "status")),
                *watch(k.alive_all("recorder")),
                *ask(*repair_keys, w.repair_by("*", name), k.status_all()), *watch(k.alive_all())]
    if role == "viewer":
        read = [w.control("*", "list"), w.control("*", "get", "*"), w.recorder("*", "status"),
                k.teleop_all("info"), k.teleop_all("history"), k.status_all()]
        # `*` also matches the chunks `.` and `..`, which the recorder would take as paths out of its store
        dots = tuple(w.control("*", "get", d) for d in (".", ".."))
        return [*learn(p), *subscribe(f"{p}/**"), *watch(f"{p}/**"), *ask(*read),
                Grant(("query",), ("ingress",), dots, "deny")]
    raise ValueError(f"unknown role {role!r} (one of {', '.join(ROLES)})")


def acl_config(identities, prefix: str = "pathmod", common_names: dict | None = None) -> dict:
    """The router's ``access_control`` section for ``identities``: (name, role) pairs.

    One subject per identity (its certificate's common name, ``common_names[name]``, default the
    bare name, and its usrpwd user, the name; both required), one rule per grant, and one policy
    tying an identity to its role's rules.
    """
    common_names = common_names or {}
    rules, subjects, policies, by_role = [], [], [], {}
    for name, role in identities:
        if role == "router":
            continue
        key = (role, name if role == "operator" else "")
        if key not in by_role:
            ids = []
            for i, g in enumerate(role_grants(role, name, prefix)):
                rid = f"{role}{'-' + name if key[1] else ''}-{i}"
                rules.append({"id": rid, "permission": g.permission, "messages": list(g.messages),
                              "flows": list(g.flows), "key_exprs": list(g.key_exprs)})
                ids.append(rid)
            by_role[key] = ids
        subjects.append({"id": name, "cert_common_names": [common_names.get(name, name)],
                         "usernames": [name]})
        policies.append({"id": f"{name}-is-{role}", "rules": by_role[key], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
