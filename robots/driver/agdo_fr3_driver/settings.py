"""The JSON5 settings file of the command plane (same format as agdo-robots `config`, see
robots/zenoh.example.json5) turned into a zenoh.Config for the driver side, where access
control lets only the planner query the command keys."""

from __future__ import annotations

import json

import zenoh

from .plane import RigKeys

FIELDS = {
    "prefix", "rig", "mode", "listen", "connect", "multicast_scouting", "gossip", "zid", "tls",
    "access_control", "safety",
}


def load(path: str) -> dict:
    import json5

    with open(path, encoding="utf-8") as f:
        settings = json5.load(f)
    return check(settings, path)


def check(settings: dict, origin: str) -> dict:
    if not isinstance(settings, dict):
        raise ValueError(f"settings {origin}: must be an object")
    unknown = set(settings) - FIELDS
    if unknown:
        raise ValueError(f"settings {origin}: unknown fields {sorted(unknown)}")
    if "rig" not in settings:
        raise ValueError(f"settings {origin}: `rig` is required")
    settings.setdefault("prefix", "agdo")
    RigKeys(settings["prefix"], settings["rig"])
    if settings.get("mode", "peer") not in ("peer", "client"):
        raise ValueError(f"settings {origin}: `mode` must be peer or client")
    return settings


def access_control(acl: dict, keys: RigKeys) -> dict:
    planner = {"id": "planner"}
    if acl.get("planner_cert_common_names"):
        planner["cert_common_names"] = acl["planner_cert_common_names"]
    if acl.get("planner_zids"):
        planner["zids"] = acl["planner_zids"]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "plane",
                "messages": ["put", "delete", "declare_subscriber", "declare_queryable", "reply",
                             "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": ["**"],
            },
            {
                "id": "command",
                "messages": ["query"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{keys.prefix}/{keys.rig}/arm/*/cmd"],
            },
        ],
        "subjects": [{"id": "everyone"}, planner],
        "policies": [{"rules": ["plane"], "subjects": ["everyone"]}, {"rules": ["command"], "subjects": ["planner"]}],
    }


def zenoh_config(settings: dict) -> zenoh.Config:
    """The driver side's zenoh.Config."""
    c = zenoh.Config()
    put = lambda k, v: c.insert_json5(k, json.dumps(v))  # noqa: E731
    put("mode", settings.get("mode", "peer"))
    put("scouting/multicast/enabled", bool(settings.get("multicast_scouting", False)))
    put("scouting/gossip/enabled", bool(settings.get("gossip", False)))
    put("listen/endpoints", settings.get("listen", []))
    put("connect/endpoints", settings.get("connect", []))
    if settings.get("zid"):
        put("id", settings["zid"])
    tls = settings.get("tls")
    if tls:
        put("transport/link/tls/root_ca_certificate", tls["root_ca_certificate"])
        for side in ("listen", "connect"):
            put(f"transport/link/tls/{side}_certificate", tls["certificate"])
            put(f"transport/link/tls/{side}_private_key", tls["private_key"])
        put("transport/link/tls/enable_mtls", bool(tls.get("mutual", True)))
        put("transport/link/tls/verify_name_on_connect", bool(tls.get("verify_name_on_connect", True)))
    if settings.get("access_control"):
        put("access_control", access_control(settings["access_control"], RigKeys(settings["prefix"], settings["rig"])))
    return c
