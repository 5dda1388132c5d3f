"""Which messages of a stream a consumer takes: one producer at a time, in sequence,
at a bounded rate.

Every message header carries a ``stream_id`` drawn at random when its producer starts and
a ``seq`` counting from 0 (``atlas_cueing.messages``). A consumer follows one stream:

* **single writer**: the first stream seen is followed; another stream is taken only
  once the followed one has been silent for ``takeover_s`` (its producer died and a new
  one started). A stranger's messages beside a live producer are refused and counted.
* **sequence**: duplicates and old messages are refused; a forward jump of more than
  ``max_jump`` is refused (a forged seq of 2^64 - 1 cannot jam the gate: the real
  producer's next messages are still in sequence); after ``takeover_s`` of silence the
  followed stream resyncs at whatever seq comes next. A smaller forged jump cannot jam it
  either: ``RESYNC_RUN`` consecutive messages behind the gate (the real producer, going
  on in sequence) move the gate back to them.
* **two writers**: a second resync within ``CONFLICT_WINDOW_S`` means two producers write
  the one stream (a forger keeps sending seqs just ahead of the real one). Such a stream is
  not followed at all (the drives then brake and hold: safe) until ``CLEAR_RUN``
  consecutive, in-sequence messages say a single writer is left. Authentication of the
  writers (zenoh access control) is what keeps a forger off the stream in the first place.
* **rate**: a token bucket admits at most ``rate_hz`` a second sustained, ``burst`` at once;
  a flood is refused and counted.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from ..messages import Header

#: Consecutive in-sequence messages behind the gate that move it back to them.
RESYNC_RUN = 3
#: Two resyncs this close [s]: two writers on one stream.
CONFLICT_WINDOW_S = 1.0
#: Consecutive in-sequence messages that end a conflict (one writer left).
CLEAR_RUN = 200


class TokenBucket:
    """``rate`` tokens a second, at most ``burst`` stored; time from the caller [s]."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens = burst
        self.t: float | None = None

    def take(self, now: float) -> bool:
        if self.t is not None:
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class StreamFollower:
    """Admit the messages of one producer's stream (see the module doc). Counters say why
    anything was refused."""

    takeover_s: float
    rate_hz: float
    burst: float = 50.0
    max_jump: int = 1000
    stream_id: int | None = None
    last_seq: int = -1
    last_seen: float = float("-inf")
    gaps: int = 0
    new_streams: int = 0
    counters: collections.Counter = field(default_factory=collections.Counter)
    _behind_seq: int = -2
    _behind_run: int = 0
    _last_resync: float = float("-inf")
    conflict: bool = False
    _conflict_seq: int = -2
    _conflict_run: int = 0

    def __post_init__(self) -> None:
        self.bucket = TokenBucket(self.rate_hz, self.burst)

    def silent(self, now: float) -> bool:
        """The followed stream has said nothing for ``takeover_s`` (or there is none)."""
        return self.stream_id is None or now - self.last_seen > self.takeover_s

    def admit(self, h: Header, now: float) -> bool:
        if h.stream_id != self.stream_id:
            if not self.silent(now):
                self.counters["foreign_stream"] += 1
                return False
            if not self.bucket.take(now):
                self.counters["rate_limited"] += 1
                return False
            self.stream_id, self.last_seq, self.last_seen = h.stream_id, h.seq, now
            self.new_streams += 1
            return True
        if self.conflict:
            self._conflict_run = self._conflict_run + 1 if h.seq == self._conflict_seq + 1 else 0
            self._conflict_seq = h.seq
            if self._conflict_run < CLEAR_RUN:
                self.counters["conflict"] += 1
                return False
            self.conflict = False  # one writer again: follow it
            self.last_seq, self.last_seen, self._behind_run = h.seq, now, 0
            return self.bucket.take(now)
        if h.seq <= self.last_seq:
            self._behind_run = self._behind_run + 1 if h.seq == self._behind_seq + 1 else 1
            self._behind_seq = h.seq
            if self._behind_run < RESYNC_RUN:
                self.counters["out_of_order"] += 1
                return False
            # the producer goes on in sequence behind a seq it never sent: back to it
            self.counters["resync"] += 1
            self._behind_run = 0
            if now - self._last_resync < CONFLICT_WINDOW_S:
                self.conflict, self._conflict_seq, self._conflict_run = True, h.seq, 0
                self.counters["conflicts"] += 1
                return False
            self._last_resync = now
            self.last_seq, self.last_seen = h.seq, now
            return self.bucket.take(now)
        if h.seq > self.last_seq + self.max_jump and not self.silent(now):
            self.counters["seq_jump"] += 1
            return False
        if not self.bucket.take(now):
            self.counters["rate_limited"] += 1
            return False
        if h.seq > self.last_seq + 1:
            self.gaps += h.seq - self.last_seq - 1
        self.last_seq, self.last_seen = h.seq, now
        return True
