"""Zenoh sessions from the platform config: one place that knows zenoh's config keys."""

from __future__ import annotations

import json

import zenoh

from atlas_cueing import keys
from atlas_cueing.config import ZenohConfig, ZenohTlsConfig


def zenoh_config(zc: ZenohConfig, listen: list[str] | None = None, connect: list[str] | None = None,
                 mode: str | None = None) -> zenoh.Config:
    """A zenoh.Config: peer or client mode, explicit endpoints, multicast scouting off by
    default (a machine with only loopback has no multicast interface)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode or zc.mode))
    conf.insert_json5("listen/endpoints", json.dumps(zc.listen if listen is None else listen))
    conf.insert_json5("connect/endpoints", json.dumps(zc.connect if connect is None else connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    conf.insert_json5("transport/link/tx/queue/size/real_time", json.dumps(zc.tx_queue_batches))
    if zc.low_latency:
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    if zc.tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls_settings(zc.tls)))
    return conf


def tls_settings(tls: ZenohTlsConfig) -> dict:
    """zenoh's ``transport/link/tls``: mutual TLS, one certificate for listening and connecting."""
    return {"root_ca_certificate": tls.root_ca_certificate, "enable_mtls": True,
            "listen_certificate": tls.certificate, "listen_private_key": tls.private_key,
            "connect_certificate": tls.certificate, "connect_private_key": tls.private_key,
            "verify_name_on_connect": tls.verify_name_on_connect}


#: What each identity (certificate common name) may put, declare as a queryable (and reply
#: on) and hold a liveliness token on, beyond reading; keys under ``atlas/<any platform>/``.
_WRITES: dict[str, dict[str, list[str]]] = {
    "cueing": {"put": [keys.MOTION_COMMAND]},
    "kinematics": {"put": [keys.ACTUATOR_COMMAND], "queryable": [keys.PLATFORM_STATE]},
    "api": {"put": [f"{keys.CONFIG}/**", keys.ESTOP],
            "queryable": [f"{keys.CONFIG}/*", keys.ESTOP]},
    "source": {"put": []},
}


def access_control(tls: ZenohTlsConfig) -> dict:
    """zenoh's ``access_control`` for the router: denied unless granted. Every session on a
    TLS link (so with a certificate of the CA) may subscribe, query and receive everything
    under ``atlas/``; each stage identity may put only its own stream and status, hold only
    its own liveliness token, and answer only its own queries; ``vehicle_publishers`` put
    vehicle/state; another site's router (``routers``) forwards what its own clients were
    let put. Anything else is dropped at the router, so a session with the wrong
    certificate cannot get a command through to a subscriber."""
    def under(parts: list[str]) -> list[str]:
        return [f"{keys.ROOT}/*/{p}" for p in parts]

    rules: list[dict] = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"], "key_exprs": [f"{keys.ROOT}/**"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "key_exprs": [f"{keys.ROOT}/**"],
         "messages": ["put", "delete", "reply", "liveliness_token", "declare_queryable"]},
        {"id": "put-vehicle", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": under([keys.VEHICLE_STATE])},
        {"id": "forward", "permission": "allow", "flows": ["ingress"], "key_exprs": [f"{keys.ROOT}/**"],
         "messages": ["put", "delete", "reply", "liveliness_token", "declare_queryable"]},
    ]
    subjects: list[dict] = [{"id": "tls", "link_protocols": ["tls"]},
                            {"id": "vehicle-publishers", "cert_common_names": list(tls.vehicle_publishers)},
                            {"id": "routers", "cert_common_names": list(tls.routers)}]
    policies: list[dict] = [{"rules": ["read", "deliver"], "subjects": ["tls"]},
                            {"rules": ["put-vehicle"], "subjects": ["vehicle-publishers"]},
                            {"rules": ["forward"], "subjects": ["routers"]}]
    for stage, grant in _WRITES.items():
        ids = [f"{stage}-put", f"{stage}-alive"]
        rules.append({"id": ids[0], "permission": "allow", "flows": ["ingress"], "messages": ["put", "delete"],
                      "key_exprs": under([*grant["put"], f"{keys.STATUS}/{stage}"])})
        rules.append({"id": ids[1], "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
                      "key_exprs": under([f"{keys.ALIVE}/{stage}"])})
        if grant.get("queryable"):
            ids.append(f"{stage}-answer")
            rules.append({"id": ids[2], "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"], "key_exprs": under(grant["queryable"])})
        subjects.append({"id": stage, "cert_common_names": [stage]})
        policies.append({"rules": ids, "subjects": [stage]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def open_session(zc: ZenohConfig, listen: list[str] | None = None, connect: list[str] | None = None,
                 mode: str | None = None, acl: bool = False) -> zenoh.Session:
    """A session; ``acl``: with the platform's access control (a TLS router's)."""
    conf = zenoh_config(zc, listen, connect, mode)
    if acl and zc.tls is not None:
        conf.insert_json5("access_control", json.dumps(access_control(zc.tls)))
    return zenoh.open(conf)


def encoding_for(stream: str) -> zenoh.Encoding:
    """application/octet-stream with the schema of an atlas-cueing binary stream."""
    return zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(keys.ENCODING_SCHEMA[stream])


def binary_publisher(session: zenoh.Session, platform_id: str, stream: str) -> zenoh.Publisher:
    """A publisher for a control stream: express (no batching), reliable, dropping rather
    than blocking the control loop if a subscriber cannot keep up (drops show as gaps)."""
    return session.declare_publisher(keys.key(platform_id, stream), encoding=encoding_for(stream), express=True,
                                     congestion_control=zenoh.CongestionControl.DROP,
                                     priority=zenoh.Priority.REAL_TIME)
