"""Zenoh access control for a secure swarm: who may publish what, by certificate common name.

:func:`swarm_access_control` builds the ``access_control`` section of a Zenoh 1.x config
(``rules``, ``subjects``, ``policies``; everything not allowed is denied). Zenoh applies it on
every link of the node that loads it, to the subject at the other end of the link, known by
its TLS certificate's common name (:mod:`protocol.certs`):

* every member (agents, ``world``, ``observer``, ``router``) may subscribe to anything of the
  swarm (``covis/<swarm>/**``: subscriptions, liveliness subscriptions and queries) and is
  sent everything of the swarm (samples, liveliness tokens, replies, declarations);
* agent ``<id>`` may publish (put, delete) only under ``covis/<swarm>/agent/<id>/**`` and
  declare only the liveliness token ``covis/<swarm>/alive/<id>``;
* ``world`` may publish ``covis/<swarm>/agent/*/vio``, ``.../depth`` and ``covis/<swarm>/sim/truth``;
* ``router`` may forward anything of the swarm (for peers that load this section and reach
  other members through the router, which enforces the rules above at the source);
* ``observer`` may only subscribe.

The router of a swarm loads it (``covis certs`` writes it next to the certificates and into
the router's Zenoh config); peers may load it too (``TransportConfig.access_control``), so
that a peer-to-peer link is held to the same rules. Independently of all this, every covis
receiver drops and counts a message whose agent id differs from the id in its key
(:mod:`protocol.transport`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from protocol.certs import OBSERVER, ROUTER, WORLD, member_names
from protocol.keys import ROOT, alive_key, validate_ident

# Zenoh 1.x access-control message types, by what they carry.
SUBSCRIBE_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query")
DELIVERY_MESSAGES = ("put", "delete", "reply", "liveliness_token", "declare_subscriber",
                     "declare_liveliness_subscriber", "declare_queryable")
PUBLISH_MESSAGES = ("put", "delete")
FORWARD_MESSAGES = ("put", "delete", "reply", "query", "liveliness_token", "declare_subscriber",
                    "declare_liveliness_subscriber", "liveliness_query", "declare_queryable")


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(key_exprs)}


def swarm_access_control(swarm: str, agents: Sequence[str], *, world: bool = True,
                         observer: bool = True) -> dict[str, Any]:
    """The Zenoh ``access_control`` section for ``swarm`` with the given agent ids (see module doc)."""
    validate_ident(swarm, "swarm")
    names = member_names(agents, world=world, observer=observer)
    prefix = f"{ROOT}/{swarm}"
    everything = [f"{prefix}/**"]
    rules = [
        _rule("subscribe", SUBSCRIBE_MESSAGES, ("ingress",), everything),
        _rule("deliver", DELIVERY_MESSAGES, ("egress",), everything),
        _rule("forward", FORWARD_MESSAGES, ("ingress", "egress"), everything),
    ]
    subjects = [{"id": "members", "cert_common_names": list(names)},
                {"id": "router", "cert_common_names": [ROUTER]}]
    policies = [{"id": "members", "rules": ["subscribe", "deliver"], "subjects": ["members"]},
                {"id": "router", "rules": ["forward"], "subjects": ["router"]}]
    for agent in (n for n in names if n not in (ROUTER, WORLD, OBSERVER)):
        rules.append(_rule(f"publish-{agent}", PUBLISH_MESSAGES, ("ingress",), [f"{prefix}/agent/{agent}/**"]))
        rules.append(_rule(f"alive-{agent}", ("liveliness_token",), ("ingress",), [alive_key(swarm, agent)]))
        subjects.append({"id": f"agent-{agent}", "cert_common_names": [agent]})
        policies.append({"id": f"agent-{agent}", "rules": [f"publish-{agent}", f"alive-{agent}"],
                         "subjects": [f"agent-{agent}"]})
    if world:
        rules.append(_rule("publish-world", PUBLISH_MESSAGES, ("ingress",),
                           [f"{prefix}/agent/*/vio", f"{prefix}/agent/*/depth", f"{prefix}/sim/truth"]))
        subjects.append({"id": "world", "cert_common_names": [WORLD]})
        policies.append({"id": "world", "rules": ["publish-world"], "subjects": ["world"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def dumps(section: dict[str, Any]) -> str:
    """The section as JSON5 text (plain JSON is JSON5), with a header saying what it is."""
    return ("// covis: Zenoh access control (written by `covis certs`; load it with --access-control)\n"
            + json.dumps(section, indent=2) + "\n")
