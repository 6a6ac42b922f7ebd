"""The JSON5 settings file of the command plane (same format as agdo-robots `config`, see
robots/zenoh.example.json5) turned into a zenoh.Config for the driver side, with the plane's
access control (the same policy as agdo-robots `config::access_control_json`: each role only
its own acts, every other session may only subscribe) and the link lease."""

from __future__ import annotations

import json

import zenoh

from .plane import RigKeys

FIELDS = {
    "prefix", "rig", "mode", "listen", "connect", "multicast_scouting", "gossip", "zid", "tls",
    "access_control", "lease_ms", "safety",
}
ROLES = ("planner", "drivers", "camera", "grounding")
ACL_FIELDS = set(ROLES) | {"camera_keys", "grounding_keys"}
DEFAULT_LEASE_MS = 1000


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
    lease = settings.setdefault("lease_ms", DEFAULT_LEASE_MS)
    if isinstance(lease, bool) or not isinstance(lease, int) or not 100 <= lease <= 60000:
        raise ValueError(f"settings {origin}: `lease_ms` must be 100 to 60000 milliseconds")
    acl = settings.get("access_control")
    if acl is not None:
        if not isinstance(acl, dict) or set(acl) - ACL_FIELDS:
            raise ValueError(f"settings {origin}: `access_control` takes {sorted(ACL_FIELDS)}")
        planner = acl.get("planner") or {}
        if not planner.get("cert_common_names") and not planner.get("zids"):
            raise ValueError(f"settings {origin}: `access_control.planner` must name the planner by certificate common name or zid")
    return settings


def access_control(acl: dict, keys: RigKeys) -> dict:
    """The plane's policy: egress open; on ingress everyone may subscribe, and each role may
    only do its own acts (see agdo-robots `config::access_control_json`)."""
    rig = lambda leaf: f"{keys.prefix}/{keys.rig}/{leaf}"  # noqa: E731
    camera_keys = acl.get("camera_keys") or [rig("camera/**")]
    grounding_keys = acl.get("grounding_keys") or [rig("grounding/**")]
    everything = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                  "declare_liveliness_subscriber", "liveliness_query"]

    def rule(rid, messages, flows, key_exprs):
        return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}

    rules = [
        rule("own-traffic", everything, ["egress"], ["**"]),
        rule("subscribe", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], ["ingress"],
             [rig("**")] + camera_keys + grounding_keys),
        rule("planner", ["query"], ["ingress"], [rig("arm/*/cmd")] + grounding_keys),
        rule("planner-token", ["liveliness_token"], ["ingress"], [rig("planner/alive/*")]),
        rule("driver-streams", ["put"], ["ingress"], [rig("arm/*/state"), rig("arm/*/status")]),
        rule("driver-token", ["liveliness_token"], ["ingress"], [rig("arm/*/alive")]),
        rule("driver-commands", ["declare_queryable", "reply"], ["ingress"], [rig("arm/*/cmd")]),
        rule("camera", ["put"], ["ingress"], camera_keys),
        rule("grounding", ["declare_queryable", "reply"], ["ingress"], grounding_keys),
    ]
    role_rules = {
        "planner": ["planner", "planner-token"],
        "drivers": ["driver-streams", "driver-token", "driver-commands"],
        "camera": ["camera"],
        "grounding": ["grounding"],
    }
    subjects = [{"id": "everyone"}]
    policies = [{"rules": ["own-traffic", "subscribe"], "subjects": ["everyone"]}]
    for role in ROLES:
        who = acl.get(role) or {}
        subject = {"id": role}
        if who.get("cert_common_names"):
            subject["cert_common_names"] = who["cert_common_names"]
        if who.get("zids"):
            subject["zids"] = who["zids"]
        if len(subject) > 1:  # a subject without names would match every session
            subjects.append(subject)
            policies.append({"rules": role_rules[role], "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def zenoh_config(settings: dict) -> zenoh.Config:
    """The driver side's zenoh.Config."""
    c = zenoh.Config()
    put = lambda k, v: c.insert_json5(k, json.dumps(v))  # noqa: E731
    put("mode", settings.get("mode", "peer"))
    put("scouting/multicast/enabled", bool(settings.get("multicast_scouting", False)))
    put("scouting/gossip/enabled", bool(settings.get("gossip", False)))
    put("listen/endpoints", settings.get("listen", []))
    put("connect/endpoints", settings.get("connect", []))
    put("transport/link/tx/lease", int(settings.get("lease_ms", DEFAULT_LEASE_MS)))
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
