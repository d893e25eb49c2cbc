"""tvf_mesh: fully distributed adaptive output time-varying formation control."""

import functools
import hashlib
import os
from pathlib import Path

__version__ = "0.1.0"


@functools.cache  # the code this process runs (6 ms a call: every topology load asks)
def source_hash() -> str:
    """sha256 (hex) of every source file of the package: names the caches built from this code."""
    h = hashlib.sha256()
    for p in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def cache_base() -> Path:
    """`$XDG_CACHE_HOME/tvf_mesh` (default `~/.cache/tvf_mesh`): compiled code, designed gains."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tvf_mesh"


def _numba_cache_dir() -> str:
    """A compiled-code cache per version of the package's sources.

    numba invalidates a cached function only when its own file changes, not when a compiled
    function it calls (in another module) does, so a kernel could silently run stale code. Keying the
    whole cache by a hash of every source file rules that out."""
    return str(cache_base() / f"numba-{source_hash()[:16]}")


# Must be set before numba is imported (numba reads its configuration once, at import).
if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()

# One BLAS/OpenMP thread: every matrix here is tiny, and a real-time (SCHED_FIFO) agent whose
# LAPACK call waits on normal-priority BLAS workers spins while they cannot run: measured, a
# follower predicting a lost leader with scipy's expm took both cores and stalled the whole
# swarm for 1-2 s (until the kernel's RT throttling let the workers in). Must precede numpy's import.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
