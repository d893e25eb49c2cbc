"""Compiled code: numba's njit as the project uses it (on-disk cache, no GIL, fast math without
finite-math assumptions). The bottom layer beside :mod:`tvf_mesh.errors`: the plants
(:mod:`tvf_mesh.model.systems`), the protocol steps and the simulator's kernel all compile with it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

_F = TypeVar("_F", bound=Callable[..., Any])

# Reassociation and FMA contraction let LLVM vectorise the small dot products; no finite-math
# assumptions (nnan/ninf stay off) so the divergence checks on NaN/Inf keep working.
FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


def jit(fn: _F) -> _F:
    """numba.njit with an on-disk cache, typed for mypy."""
    out = cast(_F, numba.njit(cache=True, nogil=True, fastmath=FASTMATH)(fn))
    return out


def jit_inline(fn: _F) -> _F:
    """Small hot helpers: inlined at numba IR level so array reference counting is pruned."""
    out = cast(_F, numba.njit(cache=True, nogil=True, inline="always")(fn))
    return out


__all__ = ["FASTMATH", "jit", "jit_inline"]
