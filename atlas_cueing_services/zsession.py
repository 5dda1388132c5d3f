"""Zenoh sessions from the platform config: one place that knows zenoh's config keys."""

from __future__ import annotations

import json

import zenoh

from atlas_cueing import keys
from atlas_cueing.config import ZenohConfig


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
    return conf


def open_session(zc: ZenohConfig, listen: list[str] | None = None, connect: list[str] | None = None,
                 mode: str | None = None) -> zenoh.Session:
    return zenoh.open(zenoh_config(zc, listen, connect, mode))


def encoding_for(stream: str) -> zenoh.Encoding:
    """application/octet-stream with the schema of an atlas-cueing binary stream."""
    return zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(keys.ENCODING_SCHEMA[stream])


def binary_publisher(session: zenoh.Session, platform_id: str, stream: str) -> zenoh.Publisher:
    """A publisher for a control stream: express (no batching), reliable, dropping rather
    than blocking the control loop if a subscriber cannot keep up (drops show as gaps)."""
    return session.declare_publisher(keys.key(platform_id, stream), encoding=encoding_for(stream), express=True,
                                     congestion_control=zenoh.CongestionControl.DROP,
                                     priority=zenoh.Priority.REAL_TIME)
