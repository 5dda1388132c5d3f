"""The mpc mode's solver in a worker thread of the cueing stage (``atlas_cueing.mpc``).

The control thread submits a request every ``cueing.mpc.solve_every_s`` and takes its plan
``latency_s`` later; the worker completes the request (the nominal run ahead) and solves
it (OSQP releases the GIL while it iterates). A plan not done when it is due is dropped
by the engine (counted ``mpc_late``): the plan in force is followed on, and none for
``max_plan_age_s`` falls back to the filters. Newest first: a request submitted while
another is still being solved replaces the one waiting.
"""

from __future__ import annotations

import threading

from atlas_cueing.mpc import MpcDesign, MpcSolver, PlanRequest, PlanResult

from .priority import background_thread_priority, realtime_thread_priority


class ThreadSolver:
    """``submit(design, request)`` / ``take(apply_k)`` (the engine's solver interface).

    Priority: SCHED_RR one below the control path's (``realtime``), where the process may
    have it. The worker holds the GIL while it runs Python (~1 ms a solve); at normal
    scheduling, a busy machine could keep it off the CPU while the control thread, which
    preempted it, waited for that GIL: a 50 ms stall of the cueing stage (one loop run of
    tests/test_mpc_live.py; the drives braked). Just below the control path it is never
    starved by other work and never preempts the ticks. Without real-time priority (0, or
    no privilege): normal scheduling at ``nice``, like the retune worker."""

    def __init__(self, nice: int = 0, realtime: int = 0) -> None:
        self._cv = threading.Condition()
        self._waiting: tuple[MpcDesign, PlanRequest] | None = None
        self._done: PlanResult | None = None
        self._stop = False
        self._nice = nice
        self._realtime = realtime
        self._thread = threading.Thread(target=self._work, name="mpc-solver", daemon=True)
        self._thread.start()

    def submit(self, design: MpcDesign, req: PlanRequest) -> None:
        with self._cv:
            self._waiting = (design, req)
            self._cv.notify()

    def take(self, apply_k: int) -> PlanResult | None:
        with self._cv:
            r = self._done
            if r is not None and r.apply_k == apply_k:
                self._done = None
                return r
            return None

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2.0)

    def _work(self) -> None:
        if not (self._realtime > 1 and realtime_thread_priority(self._realtime - 1)):
            background_thread_priority(self._nice)
        solvers: dict[int, MpcSolver] = {}
        while True:
            with self._cv:
                while self._waiting is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                assert self._waiting is not None
                design, req = self._waiting
                self._waiting = None
            try:  # a failed setup or solve is no plan, never a dead worker
                s = solvers.get(id(design))
                if s is None or s.d is not design:
                    solvers.clear()  # one design at a time: a retune's new QP replaces the old
                    s = solvers[id(design)] = MpcSolver(design)
                res = s.solve(req)
            except Exception as err:
                res = PlanResult(req.apply_k, None, f"solver error: {err}", 0.0, driver=req.driver)
            with self._cv:
                self._done = res
