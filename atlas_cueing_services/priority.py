"""Thread priorities off the control path: a worker below the control path's real-time
priority, or back at normal scheduling (``stage.raise_priority`` sets the control path's)."""

from __future__ import annotations

import os


def realtime_thread_priority(priority: int) -> bool:
    """SCHED_RR at ``priority`` for the calling thread; False if the process may not."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
    except OSError:
        return False
    return True


def background_thread_priority(nice: int) -> None:
    """The calling thread back to normal scheduling at ``nice`` (slow work such as a
    filter design must not run at the control path's real-time priority)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)  # Linux: this thread
    except OSError:
        pass
