"""``atlas-cueing echo KEY_EXPR``: print decoded messages, like ``ros2 topic echo``."""

from __future__ import annotations

import json
import queue
import signal
import sys
import threading
from dataclasses import asdict

import zenoh

from atlas_cueing.config import ZenohConfig
from atlas_cueing.messages import DecodeError, decode_any

from .zsession import open_session


def decode_sample(sample: zenoh.Sample) -> dict:
    """A sample as a JSON-able dict: binary messages decoded, JSON passed, else hex."""
    payload = sample.payload.to_bytes()
    out: dict = {"key": str(sample.key_expr), "encoding": str(sample.encoding)}
    try:
        msg = decode_any(payload)
        d = asdict(msg)
        out["type"] = type(msg).__name__
        out.update(d)
        return out
    except DecodeError as err:
        binary_error = str(err)
    try:
        out["json"] = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        out["error"] = binary_error
        out["hex"] = payload[:64].hex()
    return out


def run_echo(zc: ZenohConfig, key_expr: str, count: int | None, as_json: bool,
             listen: list[str] | None = None, connect: list[str] | None = None, timeout_s: float | None = None) -> int:
    q: queue.Queue = queue.Queue()
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    n = 0
    with open_session(zc, listen, connect) as s:
        sub = s.declare_subscriber(key_expr, lambda smp: q.put(decode_sample(smp)))
        waited = 0.0
        while not stop.is_set() and (count is None or n < count):
            try:
                d = q.get(timeout=0.2)
            except queue.Empty:
                waited += 0.2
                if timeout_s is not None and waited >= timeout_s:
                    break
                continue
            waited = 0.0
            n += 1
            if as_json:
                sys.stdout.write(json.dumps(d, default=str) + "\n")
            else:
                sys.stdout.write(f"{d.get('key')}: {d}\n")
            sys.stdout.flush()
        sub.undeclare()
    return 0 if count is None or n >= count else 1
