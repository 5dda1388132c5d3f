"""What every stage shares: a zenoh session, a liveliness token, counters, a status
stream, bounded error logs, and clean shutdown on SIGINT/SIGTERM."""

from __future__ import annotations

import collections
import gc
import json
import logging
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from atlas_cueing import keys
from atlas_cueing.config import PlatformConfig

from .zsession import open_session

if TYPE_CHECKING:
    from atlas_cueing.config_change import DrivableCheck


class LatencyWindow:
    """The last N latencies [us], for p50/p99 in status."""

    def __init__(self, n: int = 2000) -> None:
        self.buf: collections.deque[float] = collections.deque(maxlen=n)

    def add(self, us: float) -> None:
        self.buf.append(us)

    def summary(self) -> dict[str, float] | None:
        if not self.buf:
            return None
        a = np.fromiter(self.buf, float)
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class Stage:
    """Base of a stage process. Subclasses set ``name`` and implement ``run``."""

    name = "stage"
    #: Takes its config and e-stop state from the api stage (all but the api itself).
    follows_api = True
    #: On the control path: runs at ``stages.realtime_priority`` (SCHED_RR) when it may.
    realtime = False

    def __init__(self, cfg: PlatformConfig, listen: list[str] | None = None, connect: list[str] | None = None,
                 config_revision: int = 0) -> None:
        """Bookkeeping only: no session, no socket, no thread until :meth:`open`."""
        self.cfg = cfg
        self.pid = cfg.platform_id
        self.log = logging.getLogger(f"atlas.{self.name}")
        self.listen, self.connect = listen, connect
        self.session: zenoh.Session | None = None
        self.token: zenoh.LivelinessToken | None = None  # declared in serve(): alive means ready
        self.stop_event = threading.Event()
        self.counters: collections.Counter[str] = collections.Counter()
        self.errors: collections.deque[str] = collections.deque(maxlen=10)
        self.latency = LatencyWindow()
        self.config_revision = config_revision
        self.started = time.monotonic()
        self._rate_count = 0
        self._rate_t = time.monotonic()
        self.rate_hz = 0.0
        self._next_status = 0.0
        self.estop = False
        self.estop_reason = ""
        self.pending_restart: list[str] = []
        self.refused_revision = -1  # the last revision refused whole (its other messages skipped)
        self.cfg_lock = threading.RLock()
        self.applying_live = False  # becomes True once the stage runs: later configs apply live
        self._own_session = True
        self.stream_threads: list[threading.Thread] = []  # on the control path (real-time priority)

    def open(self, session: zenoh.Session | None = None) -> None:
        """The I/O: the session (its own, or one it shares with another stage of the same
        process), the status publisher, and (but for the api itself) the config and e-stop
        subscriptions and the current config from the api stage. Subclasses declare their
        own subscriptions after calling this."""
        self._own_session = session is None
        self.session = open_session(self.cfg.zenoh, self.listen, self.connect) if session is None else session
        self.status_pub = self.session.declare_publisher(keys.status(self.pid, self.name),
                                                         encoding=zenoh.Encoding.APPLICATION_JSON)
        if self.follows_api:
            self.config_sub = self.session.declare_subscriber(keys.config(self.pid, "*"), self._on_config_sample)
            self.safety_sub = self.subscribe_every(keys.key(self.pid, keys.ESTOP), self._on_safety_sample, "estop")
            self.fetch_live_config()
            if self.config_revision == 0:  # no api yet: keep asking in the background
                threading.Thread(target=self._keep_asking, daemon=True).start()

    def subscribe_every(self, key: str, handle, name: str) -> zenoh.Subscriber:
        """A subscriber whose every sample is handled, in order, on a thread of its own that
        runs at the control path's priority (the e-stop: a callback's thread would run at
        normal scheduling, behind the real-time stream threads)."""
        return self._subscribe_thread(key, handle, zenoh.handlers.FifoChannel(EVERY_CAPACITY), name)

    def subscribe_latest(self, key: str, handle, capacity: int, name: str) -> zenoh.Subscriber:
        """A subscriber for a control stream: samples wait in a ring of ``capacity`` (the
        oldest dropped when it is full) for a thread of its own that hands them to
        ``handle`` in order. A process that falls behind (a stall, a loaded machine) then
        takes the newest samples, counted as gaps in the stream, instead of working off a
        backlog that grows without bound (zenoh's own queue for a callback is unbounded:
        seconds of latency were measured behind it). Never for the e-stop
        (:meth:`subscribe_every`) or config (a callback): none of theirs may be dropped."""
        return self._subscribe_thread(key, handle, zenoh.handlers.RingChannel(capacity), name)

    def _subscribe_thread(self, key: str, handle, channel, name: str) -> zenoh.Subscriber:
        assert self.session is not None
        sub = self.session.declare_subscriber(key, channel)

        def loop() -> None:
            while True:
                try:
                    sample = sub.recv()
                except zenoh.ZError:
                    return  # the subscriber or the session is closed
                try:
                    handle(sample)
                except Exception as err:  # a bug must not end the stream: count, log, go on
                    self.error("handler_error", f"{type(err).__name__}: {err}")

        t = threading.Thread(target=loop, name=name, daemon=True)
        t.start()  # returns once the thread runs: its native id is known
        self.stream_threads.append(t)
        return sub

    def join_streams(self, timeout_s: float = 1.0) -> None:
        """After the session is closed: let the stream threads see it and end (a daemon
        thread still inside zenoh at interpreter exit aborts the process)."""
        for t in self.stream_threads:
            t.join(timeout_s)

    # -- live configuration and e-stop, from the api stage -------------------------------------

    def _keep_asking(self) -> None:
        while self.config_revision == 0 and not self.stop_event.wait(1.0):
            self.fetch_live_config(timeout=0.5)

    def fetch_live_config(self, timeout: float = 1.0) -> None:
        """A stage that starts after the api takes the current config and e-stop state (and
        one that started before it, as soon as it answers)."""
        assert self.session is not None
        try:
            by_revision: dict[int, dict] = {}  # the current config's sections, taken as one change
            for r in self.session.get(keys.config(self.pid, "*"), timeout=timeout):
                if r.ok is not None:
                    msg = json.loads(r.ok.payload.to_bytes())
                    by_revision.setdefault(int(msg["revision"]), {})[msg["section"]] = msg["value"]
            for revision, changes in sorted(by_revision.items()):
                self._take_changes(changes, revision, at_start=not self.applying_live, whole=False)
            for r in self.session.get(keys.key(self.pid, keys.ESTOP), timeout=timeout):
                if r.ok is not None:
                    st = json.loads(r.ok.payload.to_bytes())
                    self.estop, self.estop_reason = bool(st["estop"]), st.get("reason", "")
        except (zenoh.ZError, ValueError, KeyError, TypeError) as err:
            self.error("config_query", str(err))

    def _on_config_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._take_section(json.loads(sample.payload.to_bytes()), at_start=False)
        except (ValueError, KeyError, TypeError) as err:
            self.error("config_refused", f"unreadable config message: {err}")

    def _take_section(self, msg: dict, at_start: bool) -> None:
        """A config message: its revision's whole ``config`` (taken as one change), or one
        ``section`` and its ``value`` (a message without the config)."""
        from atlas_cueing.config import SECTIONS

        if "config" in msg:
            if not isinstance(msg["config"], dict):
                raise ValueError("'config' must be an object")
            changes = {s: v for s, v in msg["config"].items() if s in SECTIONS}
        else:
            changes = {msg["section"]: msg["value"]}
        self._take_changes(changes, int(msg["revision"]), at_start, whole="config" in msg)

    def _take_changes(self, changes: dict, revision: int, at_start: bool, whole: bool = True) -> None:
        """Take the sections ``changes`` of config ``revision`` at once. ``whole``: they are
        the revision's whole config (its other messages are then skipped, as is a revision
        refused); else one of several messages of the revision (taken in turn).

        Running, the live sections that differ from this stage's are applied (checked with
        the sections it keeps until a restart); those others are listed in
        ``pending_restart``, which a whole config makes exact (a section set back to what
        the stage runs is no longer pending). A refused revision leaves everything as it
        was and is reported (``refused_revision``); the next revision's whole config
        brings the stage to it, the refused change included."""
        from atlas_cueing.config import LIVE_SECTIONS, SECTIONS
        from atlas_cueing.config_change import ChangeRefusedError, with_sections

        with self.cfg_lock:
            if revision < self.config_revision or (whole and revision in (self.config_revision,
                                                                          self.refused_revision)):
                return
            drivable = self._drivable_check(at_start)
            running = self.cfg.model_dump(mode="json")
            try:
                if all(s in SECTIONS and running[s] == v for s, v in changes.items()):
                    # what this stage runs already (checked when it was taken): the revision
                    # changes nothing here, and no filter design is needed to say so (a stage
                    # that started before the api takes the api's first revision at once)
                    full = self.cfg
                else:
                    full = with_sections(self.cfg, changes, drivable=drivable)
            except ChangeRefusedError as err:
                self.refused_revision = revision
                self.error("config_refused", f"revision {revision}: {err.detail}")
                return
            old, new = running, full.model_dump(mode="json")
            changed = [s for s in new if s in changes and old[s] != new[s]]
            later = [s for s in changed if s not in LIVE_SECTIONS]
            live = [s for s in changed if s in LIVE_SECTIONS]
            if at_start:
                self.cfg = full
            elif changed:
                cfg = full
                if later and live:  # the live part alone, beside the sections kept until a restart
                    try:
                        cfg = with_sections(self.cfg, {s: changes[s] for s in live}, drivable=drivable)
                    except ChangeRefusedError as err:
                        self.log.warning("revision %d: %s valid only with %s: all apply when this stage "
                                         "restarts (%s)", revision, ", ".join(live), ", ".join(later), err.detail)
                        later, live = later + live, []
                if later:
                    self.log.info("revision %d: %s applies when this stage restarts", revision, ", ".join(later))
                if live:
                    self.on_config(cfg)
                    self.cfg = cfg
                    self.log.info("revision %d: %s applied live", revision, ", ".join(live))
            if whole and not at_start:
                self.pending_restart = later
            elif not at_start:
                self.pending_restart += [s for s in later if s not in self.pending_restart]
            self.config_revision = revision
            self.refused_revision = -1

    def _drivable_check(self, at_start: bool) -> DrivableCheck:
        """How a change's fitness to drive is checked: a control stage that runs has the
        filter design done in its design process (``design_worker``: 150-450 ms of CPU that,
        in a thread of its own, would hold the GIL the control thread needs); a stage that
        starts, or one off the control path, designs in the calling thread."""
        from atlas_cueing.config_change import drivable_problems

        if self.stop_event.is_set():
            return _stopping
        if self.realtime and not at_start:
            from .design_worker import designer

            return designer(self.cfg.stages.nice).problems
        return drivable_problems

    def on_config(self, cfg: PlatformConfig) -> None:
        """Apply a validated new config live (subclasses; the default has nothing to do)."""

    def _on_safety_sample(self, sample: zenoh.Sample) -> None:
        """An e-stop message. Engaging is taken from anyone, at once (fail safe); a release
        only once every answer to a query of the e-stop state agrees (the api stage persists
        it and answers it): a message from a stranger cannot release an e-stop the operator
        engaged. (Access control on the zenoh network is what keeps strangers off it.)"""
        try:
            st = json.loads(sample.payload.to_bytes())
            on, reason = st["estop"], str(st.get("reason", ""))
            if not isinstance(on, bool):
                raise TypeError(f"estop must be true or false, got {on!r}")
        except (ValueError, KeyError, TypeError, RecursionError) as err:
            self.error("safety_refused", f"unreadable e-stop message: {err}")
            return
        if on:
            self._set_estop(True, reason)
        elif self.estop:
            threading.Thread(target=self._confirm_release, args=(reason,), daemon=True).start()

    def _confirm_release(self, reason: str) -> None:
        assert self.session is not None
        answers: list[bool] = []
        try:
            for r in self.session.get(keys.key(self.pid, keys.ESTOP), timeout=1.0):
                if r.ok is not None:
                    answers.append(json.loads(r.ok.payload.to_bytes())["estop"] is not False)
        except (zenoh.ZError, ValueError, KeyError, TypeError) as err:
            self.error("safety_refused", f"e-stop release not confirmed: {err}")
            return
        if not answers or any(answers):
            self.error("safety_refused", "e-stop release refused: the e-stop state does not say released")
            return
        self._set_estop(False, reason)

    def _set_estop(self, on: bool, reason: str) -> None:
        if on != self.estop:
            self.log.warning("E-STOP %s%s", "ENGAGED" if on else "released", f": {reason}" if reason else "")
        self.estop, self.estop_reason = on, reason
        self.on_estop(on)

    def on_estop(self, on: bool) -> None:
        """React to an e-stop change (subclasses)."""

    # -- bookkeeping ------------------------------------------------------------------------

    def error(self, kind: str, text: str) -> None:
        """Count, log (rate-limited by the bounded deque) and keep the last errors."""
        self.counters[kind] += 1
        msg = f"{kind}: {text}"
        if self.counters[kind] <= 5 or self.counters[kind] % 1000 == 0:
            self.log.warning("%s (x%d)", msg, self.counters[kind])
        self.errors.append(msg)

    def log_events(self, events: list[str]) -> None:
        """Log what a controller asked to (it keeps them bounded), then forget them."""
        for e in events:
            self.log.warning("%s", e)
        events.clear()

    def count_output(self) -> None:
        self._rate_count += 1

    def extra_status(self) -> dict[str, Any]:
        return {}

    def maybe_publish_status(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now < self._next_status:
            return
        self._next_status = now + 1.0 / self.cfg.stages.status_hz
        span = now - self._rate_t
        if span > 0:
            self.rate_hz = self._rate_count / span
        self._rate_count = 0
        self._rate_t = now
        status = {"stage": self.name, "platform_id": self.pid, "pid": os.getpid(), "rate_hz": self.rate_hz,
                  "latency_us": self.latency.summary(), "counters": dict(self.counters),
                  "last_errors": list(self.errors), "config_revision": self.config_revision,
                  "refused_revision": self.refused_revision if self.refused_revision >= 0 else None,
                  "estop": self.estop, "pending_restart": sorted(set(self.pending_restart)),
                  "uptime_s": now - self.started, "design_process": _design_status(), **self.extra_status()}
        try:
            self.status_pub.put(json.dumps(status))
        except zenoh.ZError as err:  # pragma: no cover - only at shutdown
            self.log.debug("status not published: %s", err)

    # -- lifecycle -------------------------------------------------------------------------

    def run(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        d = _design_process()
        if d is not None:
            d.close()  # first: a config thread waiting on a design returns at once
        try:
            if self.token is not None:
                self.token.undeclare()
                self.token = None
            if self.session is not None and self._own_session:
                self.session.close()
                self.join_streams()
        except zenoh.ZError:  # pragma: no cover
            pass

    def begin(self) -> None:
        """Between :meth:`open` and :meth:`run`: priority, the collector, live configs
        from now on, and the liveliness token (alive means ready)."""
        raise_priority(self.cfg.stages.nice, self.log, self.cfg.stages.realtime_priority if self.realtime else 0,
                       [t.native_id for t in self.stream_threads if t.native_id is not None],
                       self.cfg.stages.cpu_affinity if self.realtime else None)
        self.log.info("started (platform %s, pid %d)", self.pid, os.getpid())
        quiet_collector()
        with self.cfg_lock:
            self.applying_live = True
        assert self.session is not None
        self.token = self.session.liveliness().declare_token(keys.alive(self.pid, self.name))

    def serve(self) -> int:
        """Open, run until SIGINT/SIGTERM; always close the session."""
        try:
            self.open()
        except BaseException:
            self.close()
            raise
        stop_on_signals(self.stop_event, self.log)
        try:
            self.begin()
            self.run()
        finally:
            self.close()
            self.log.info("stopped")
        return 0


def _stopping(_cfg: PlatformConfig) -> list[tuple[str, str]]:
    """The check of a stage that stops: it takes no change (nor starts a design for one)."""
    return [("(stage)", "the stage is stopping")]


def _design_process():
    """This process's design process (``design_worker``), once a live change needed it (the
    module is not imported before: the stages off the control path never load it)."""
    mod = sys.modules.get("atlas_cueing_services.design_worker")
    return mod.current() if mod is not None else None


def _design_status() -> dict[str, int] | None:
    d = _design_process()
    return d.status() if d is not None else None


def stop_on_signals(stop_event: threading.Event, log: logging.Logger) -> None:
    def stop(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop_event.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)


def quiet_collector() -> None:
    """What exists now lives for the whole run: keep the cyclic collector off it, and let it
    run rarely (a full collection is a multi-millisecond pause at 1 kHz; the tick itself
    allocates nothing that makes a reference cycle)."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 50, 100)


#: Samples a ``subscribe_every`` subscriber holds before the publisher waits (e-stop
#: messages are rare: this is never reached in use).
EVERY_CAPACITY = 256

#: zenoh's runtime threads (receive, transmit, network, accept), by the name Linux shows.
ZENOH_THREADS = ("rx-", "tx-", "net-", "acc-", "app-")


def raise_priority(nice: int, log: logging.Logger, realtime: int = 0, control_threads: list[int] | None = None,
                   cpus: list[int] | None = None) -> None:
    """Run the control path ahead of batch work on the same machine (needs the right to;
    without it the stage runs at normal priority and says so, once).

    ``nice`` < 0: that nice value for every thread of the process (Linux keeps one per
    thread; threads started later inherit it). ``realtime`` > 0: SCHED_RR at that priority
    for the control path's threads only (threads they start inherit it): the calling
    thread, ``control_threads`` (native ids) and zenoh's runtime threads. Not for the
    rest: a thread pool that spins (OpenBLAS's, in a filter design) at real-time priority
    starves the thread holding the GIL, and the control path waits behind it (measured:
    braking drives during live retunes).

    A process started from such a thread inherits SCHED_RR: the control stages start only
    their design process (``design_worker``), from threads at normal scheduling, and set it
    to normal scheduling besides (the bench starts its CPU hogs at normal priority
    explicitly). ``cpus``: the CPUs the
    control path's threads (the same ones) are pinned to (``stages.cpu_affinity``).

    The stages sleep between ticks, so this only decides who runs first when a message
    arrives: measured here beside a CPU hog per core, a 1 ms sleep woke p99.9 839 us late
    at nice -10 and 165 us late under SCHED_RR.
    """
    in_force = 0  # the nice the threads run at
    if nice < 0:
        try:
            for tid in _threads():
                try:
                    os.setpriority(os.PRIO_PROCESS, tid, nice)
                except ProcessLookupError:  # a thread that has ended since
                    pass
            in_force = nice
        except OSError as err:
            log.info("could not raise priority to nice %d (%s): running at normal priority", nice, err.strerror)
    tids = _control_path_threads(control_threads) if realtime > 0 or cpus else []
    if realtime > 0 and hasattr(os, "sched_setscheduler"):
        try:
            for tid in tids:
                try:
                    os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(realtime))
                except ProcessLookupError:
                    pass
        except OSError as err:
            log.info("could not get SCHED_RR priority %d (%s): normal scheduling at nice %d", realtime,
                     err.strerror, in_force)
    if cpus:
        pin_threads(tids, cpus, log)


def _control_path_threads(control_threads: list[int] | None) -> list[int]:
    """Native ids of the control path: the calling thread, ``control_threads`` and zenoh's
    runtime threads."""
    tids = {threading.get_native_id(), *(control_threads or [])}
    tids |= {t for t in _threads() if _thread_name(t).startswith(ZENOH_THREADS)}
    return sorted(tids)


def pin_threads(tids: list[int], cpus: list[int], log: logging.Logger) -> bool:
    """Pin each thread of ``tids`` (native ids) to ``cpus`` (an isolated CPU, outside the
    default mask, included); when that is refused (a CPU that does not exist or may not be
    used, no right to), it is said once and the threads pinned so far are put back."""
    if not hasattr(os, "sched_setaffinity"):
        log.info("could not pin the control path to CPUs %s (no CPU affinity on this system)", cpus)
        return False
    done: list[tuple[int, set[int]]] = []
    try:
        for tid in tids:
            try:
                before = os.sched_getaffinity(tid)
                os.sched_setaffinity(tid, set(cpus))
                done.append((tid, before))
            except ProcessLookupError:  # a thread that has ended since
                pass
    except OSError as err:
        for tid, before in done:
            try:
                os.sched_setaffinity(tid, before)
            except OSError:
                pass
        log.info("could not pin the control path to CPUs %s (%s): left to the scheduler", cpus, err.strerror)
        return False
    log.info("control path pinned to CPUs %s", cpus)
    return True


def _thread_name(tid: int) -> str:
    try:
        with open(f"/proc/self/task/{tid}/comm") as f:
            return f.read().strip()
    except OSError:
        return ""


def sleep_until(deadline: float, stop: threading.Event) -> None:
    """Sleep to a monotonic deadline. No spinning: on a 2-core machine running five
    processes a spin loop steals the core another stage needs; Linux wakes a sleeper
    ~60 us late, which the absolute deadlines absorb (no drift)."""
    left = deadline - time.monotonic()
    if left > 0 and not stop.is_set():
        time.sleep(left)


def _threads() -> list[int]:
    """The ids of this process's threads (just this one where /proc is not there)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]
