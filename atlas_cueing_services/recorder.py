"""Record decoded streams to CSV files named after their keys (``--record DIR``)."""

from __future__ import annotations

import csv
import threading
from pathlib import Path
from typing import Any

import zenoh

from atlas_cueing import keys
from atlas_cueing.messages import DecodeError, decode_any

STREAMS = (keys.VEHICLE_STATE, keys.MOTION_COMMAND, keys.ACTUATOR_COMMAND)


class Recorder:
    """One CSV per stream: a time column ``t`` [s] (the message stamp, CLOCK_REALTIME),
    ``seq``, then the decoded fields. Undecodable payloads are counted, not written."""

    def __init__(self, session: zenoh.Session, platform_id: str, out_dir: Path) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.lock = threading.Lock()
        self.files: dict[str, tuple[Any, Any]] = {}
        self.counts: dict[str, int] = {}
        self.bad = 0
        self.subs = []
        for stream in STREAMS:
            k = keys.key(platform_id, stream)
            self.subs.append(session.declare_subscriber(k, self._handler(k)))

    def _handler(self, key_expr: str) -> Any:
        return lambda sample: self.on_sample(key_expr, sample)

    def on_sample(self, key_expr: str, sample: zenoh.Sample) -> None:
        try:
            msg = decode_any(sample.payload.to_bytes())
        except DecodeError:
            self.bad += 1
            return
        with self.lock:
            if key_expr not in self.files:
                fh = (self.dir / keys.record_file_name(key_expr)).open("w", newline="")
                w = csv.writer(fh)
                w.writerow(["t", "seq", *msg.fields()])
                self.files[key_expr] = (fh, w)
            fh, w = self.files[key_expr]
            w.writerow([f"{msg.header.stamp_ns * 1e-9:.6f}", msg.header.seq, *(f"{x:.9g}" for x in msg.row())])
            self.counts[key_expr] = self.counts.get(key_expr, 0) + 1

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        with self.lock:
            for fh, _ in self.files.values():
                fh.close()
