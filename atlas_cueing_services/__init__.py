"""The thin shells: stage processes, the CLI, the API (see ``atlas_cueing`` for the core)."""

import os

# Every matrix here is small (at most tens of rows): a BLAS thread pool never speeds one
# up, and OpenBLAS's threads spin while they wait, taking the core a stage or another
# process needs (measured: a filter-design test used 55 s of CPU for 32 s of wall time with
# the pool, 33 s without). Set before numpy loads BLAS; a value already set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
