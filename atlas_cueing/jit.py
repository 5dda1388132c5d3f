"""The one way the core compiles its per-tick code (numba).

``error_model="numpy"``: a division by zero gives inf/nan instead of a Python exception,
which removes a branch from every division (inputs are validated at the edges, and the
tick guards its own divisions). ``cache=True``: compiled code is kept on disk, in a
directory keyed by the sources (below).
No ``fastmath``: results must not depend on how a call site was inlined, so that the live
path and a replay agree bit for bit.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numba
from numba import njit


def _cache_dir() -> str:
    """A numba cache directory keyed by the contents of every core source file.

    numba checks a cached function against its own file only, so a change in a callee in
    another module would silently keep running the stale machine code; keying the whole
    cache on all sources makes any change recompile everything, once.
    """
    h = hashlib.sha256(numba.__version__.encode())
    for f in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(str(f.relative_to(Path(__file__).parent)).encode())
        h.update(f.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "atlas-cueing"
    d = base / f"numba-{h.hexdigest()[:16]}"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        d = Path(tempfile.gettempdir()) / f"atlas-cueing-numba-{h.hexdigest()[:16]}"
        d.mkdir(parents=True, exist_ok=True)
    return str(d)


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = _cache_dir()  # type: ignore[attr-defined]

F = TypeVar("F", bound=Callable)


def compiled(fn: F) -> F:
    return njit(cache=True, error_model="numpy")(fn)  # type: ignore[return-value]


def compiled_inline(fn: F) -> F:
    """``compiled``, inlined into its callers at numba's level: for a callee of the tick that
    runs every tick and returns several values (a call of one costs ~8 % of a tick)."""
    return njit(cache=True, error_model="numpy", inline="always")(fn)  # type: ignore[return-value]


def compiled_nogil(fn: F) -> F:
    """``compiled``, releasing the GIL while it runs: for work on a worker thread beside the
    control thread (the mpc mode's nominal run ahead)."""
    return njit(cache=True, error_model="numpy", nogil=True)(fn)  # type: ignore[return-value]


#: Magnitudes below this are flushed to zero in filter, limiter and Kalman states. Decaying
#: states otherwise sink into subnormal floats, on which every operation costs ~100 cycles
#: (a replay slowed 3x by it); 1e-150 of any SI quantity here is physically nothing.
TINY = 1e-150


@compiled
def flush(x: float) -> float:
    """x, or 0.0 when |x| < TINY (keeps state out of the subnormal range)."""
    return x if abs(x) >= TINY else 0.0
