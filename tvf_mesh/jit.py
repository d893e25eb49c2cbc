"""Compiled code: numba's njit as the project uses it (on-disk cache, no GIL, fast math without
finite-math assumptions). The bottom layer beside :mod:`tvf_mesh.errors`: the plants
(:mod:`tvf_mesh.model.systems`), the protocol steps and the simulator's kernel all compile with it."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import numba
from numba.core import caching, config

_F = TypeVar("_F", bound=Callable[..., Any])

# Reassociation and FMA contraction let LLVM vectorise the small dot products; no finite-math
# assumptions (nnan/ninf stay off) so the divergence checks on NaN/Inf keep working.
FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


_PACKAGE = Path(__file__).resolve().parent


def _cache_dir() -> str:
    return str(config.CACHE_DIR or "")  # type: ignore[attr-defined]  # numba sets its config at import


class PackageCacheLocator(caching.UserProvidedCacheLocator):
    """The compiled-code cache of a function of this package, by its path inside the package.

    numba names a file's cache by a hash of its absolute directory, so every clone, worktree or
    install of the same sources compiled everything again (46 s for Example 1's simulator here).
    The cache directory is already one per version of the package's sources (NUMBA_CACHE_DIR, set
    in ``tvf_mesh/__init__.py``) and numba checks each file's content hash, so identical sources
    may share it wherever they live."""

    def __init__(self, py_func: Any, py_file: str) -> None:
        super().__init__(py_func, py_file)  # type: ignore[no-untyped-call]
        rel = Path(py_file).resolve().parent.relative_to(_PACKAGE)
        self._cache_path = os.path.join(_cache_dir(), "tvf_mesh", *rel.parts)

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> Any:
        try:
            Path(py_file).resolve().relative_to(_PACKAGE)
        except ValueError:
            return None
        if not _cache_dir():
            return None
        return super().from_function(py_func, py_file)  # type: ignore[no-untyped-call]


# Consulted before numba's own locators (which it falls back to for anything outside the package).
if PackageCacheLocator not in caching.CacheImpl._locator_classes:
    caching.CacheImpl._locator_classes.insert(0, PackageCacheLocator)


def jit(fn: _F) -> _F:
    """numba.njit with an on-disk cache, typed for mypy."""
    out = cast(_F, numba.njit(cache=True, nogil=True, fastmath=FASTMATH)(fn))
    return out


def jit_exact(fn: _F) -> _F:
    """numba.njit without fast math: the same IEEE results as the Python it replaces (a division
    stays a division), for code held bit for bit to a Python reference."""
    out = cast(_F, numba.njit(cache=True, nogil=True)(fn))
    return out


def jit_inline(fn: _F) -> _F:
    """Small hot helpers: inlined at numba IR level so array reference counting is pruned."""
    out = cast(_F, numba.njit(cache=True, nogil=True, inline="always")(fn))
    return out


__all__ = ["FASTMATH", "PackageCacheLocator", "jit", "jit_exact", "jit_inline"]
