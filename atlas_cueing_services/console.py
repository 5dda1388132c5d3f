"""The operator console's live feed: the api stage listens to the three streams and sends
each browser at most ``MAX_HZ`` telemetry frames a second as server-sent events.

It subscribes only while a browser watches. The zenoh callbacks only keep the newest
payload of each stream (no decoding at the streams' 1 kHz); a pump on the api's event
loop makes one frame at most ``MAX_HZ`` times a second (decoded through
``atlas_cueing.messages``, built by ``atlas_cueing.console_feed``) and puts it in every
browser's bounded queue, which drops the oldest frame (counted) when the browser does not
read: a slow or stalled browser costs the pipeline nothing, and the publishers drop rather
than block for the api's subscribers anyway.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import zenoh

from atlas_cueing import keys
from atlas_cueing.console_feed import DropOldestQueue, LatestMessages, RateLimiter, telemetry_frame
from atlas_cueing.jsonutil import dumps

#: At most this many frames a second to each browser.
MAX_HZ = 60.0
#: Frames a browser may have waiting; beyond it the oldest is dropped.
QUEUE_FRAMES = 8
WEB_DIR = Path(__file__).with_name("web")
STREAMS = {"vehicle": keys.VEHICLE_STATE, "motion": keys.MOTION_COMMAND, "actuator": keys.ACTUATOR_COMMAND}


class Client:
    _ids = itertools.count(1)

    def __init__(self, queue_len: int) -> None:
        self.id = next(self._ids)
        self.queue = DropOldestQueue(queue_len)
        self.ready = asyncio.Event()
        self.sent = 0
        self.connected_s = time.time()

    def stats(self) -> dict[str, Any]:
        return {"id": self.id, "sent": self.sent, "dropped": self.queue.dropped, "queued": len(self.queue),
                "offered": self.queue.put_count}


class ConsoleFeed:
    def __init__(self, session: zenoh.Session, platform_id: str, max_hz: float = MAX_HZ,
                 queue_len: int = QUEUE_FRAMES) -> None:
        self.latest = LatestMessages()
        self.lock = threading.Lock()
        self.limiter = RateLimiter(max_hz)
        self.max_hz = max_hz
        self.queue_len = queue_len
        self.clients: set[Client] = set()
        self.frames = 0
        self.dropped_gone = 0  # drops of browsers that have gone
        self.sent_gone = 0
        self.task: asyncio.Task | None = None
        self.frame_errors = 0
        self.last_error = ""
        self.session, self.pid = session, platform_id
        self.subs: list = []

    def _listener(self, stream: str):
        def on(sample: zenoh.Sample) -> None:  # zenoh's thread: keep the bytes, nothing more
            payload = sample.payload.to_bytes()
            now = time.time_ns()
            with self.lock:
                self.latest.put(stream, payload, now)
        return on

    def frame(self) -> str | None:
        """The current frame as JSON, or None when nothing arrived since the last one."""
        with self.lock:
            if self.latest.generation == getattr(self, "_gen", -1):
                return None
            self._gen = self.latest.generation
            msgs = self.latest.decoded()
            recv = self.latest.received_ns.get("actuator")
        f = telemetry_frame(msgs.get("vehicle"), msgs.get("motion"), msgs.get("actuator"), time.time_ns(), recv)
        self.frames += 1
        f["frame"] = self.frames
        return dumps(f, separators=(",", ":"))

    async def _pump(self) -> None:
        period = 1.0 / self.max_hz
        while self.clients:
            await asyncio.sleep(period)
            if not self.limiter.due(time.monotonic()):
                continue
            try:
                text = self.frame()
            except Exception as err:  # a frame the console cannot make is skipped, never the feed
                self.frame_errors += 1
                self.last_error = f"{type(err).__name__}: {err}"
                continue
            if text is None:
                continue
            for c in list(self.clients):
                c.queue.put(text)
                c.ready.set()
        self.task = None

    def _listen(self, on: bool) -> None:
        """Subscribe to the streams while a browser watches, and only then: with no console
        open the api stage costs the control path nothing (no extra subscriber for the
        publishers to serve). A browser that comes later sees nothing older than itself."""
        if on and not self.subs:
            self.subs = [self.session.declare_subscriber(keys.key(self.pid, k), self._listener(name))
                         for name, k in STREAMS.items()]
        elif not on and self.subs:
            for sub in self.subs:
                sub.undeclare()
            self.subs = []
            with self.lock:
                self.latest.payloads.clear()

    def connect(self) -> Client:
        c = Client(self.queue_len)
        self._listen(True)
        self.clients.add(c)
        if self.task is None:
            self.task = asyncio.get_running_loop().create_task(self._pump())
        return c

    def disconnect(self, c: Client) -> None:
        if c in self.clients:
            self.clients.discard(c)
            self.dropped_gone += c.queue.dropped
            self.sent_gone += c.sent
        if not self.clients:
            self._listen(False)

    async def events(self, c: Client) -> AsyncIterator[str]:
        """The server-sent events of one browser, until it goes."""
        try:
            yield "retry: 1000\n\n"
            while True:
                while not len(c.queue):
                    c.ready.clear()
                    await c.ready.wait()
                item = c.queue.get()
                c.sent += 1
                yield f"data: {item}\n\n"
        finally:
            self.disconnect(c)

    def stats(self) -> dict[str, Any]:
        clients = [c.stats() for c in sorted(self.clients, key=lambda c: c.id)]
        with self.lock:
            received = dict(self.latest.received)
            bad = dict(self.latest.bad)
        return {"max_hz": self.max_hz, "queue_frames": self.queue_len, "frames": self.frames, "clients": clients,
                "dropped_total": self.dropped_gone + sum(c["dropped"] for c in clients),
                "sent_total": self.sent_gone + sum(c["sent"] for c in clients), "received": received,
                "undecodable": bad, "frame_errors": self.frame_errors, "last_error": self.last_error or None}

    def close(self) -> None:
        self._listen(False)
