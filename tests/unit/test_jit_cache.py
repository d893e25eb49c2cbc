"""The compiled-code cache is shared by every copy of the same sources (tvf_mesh.jit.PackageCacheLocator):
real copies of the package, real compilations in fresh processes, numba's own hit/miss counters."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

PROBE = """
import json, numpy as np
from tvf_mesh.model.systems import unicycle_hand
x = np.zeros(4)
unicycle_hand(np.array([1.0, 2.0, 0.5, 0.3, 0.1]), 0.2, x)
print(json.dumps({"file": unicycle_hand.py_func.__code__.co_filename, "x": x.tolist(),
                  "hits": sum(unicycle_hand.stats.cache_hits.values()),
                  "misses": sum(unicycle_hand.stats.cache_misses.values())}))
"""


def _copy(dst: Path) -> Path:
    shutil.copytree(ROOT / "tvf_mesh", dst / "tvf_mesh", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _probe(where: Path, cache: Path) -> dict[str, object]:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"} | {"XDG_CACHE_HOME": str(cache)}
    p = subprocess.run([sys.executable, "-c", PROBE], cwd=where, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    out: dict[str, object] = json.loads(p.stdout.strip().splitlines()[-1])
    return out


def test_a_second_copy_of_the_same_sources_loads_what_the_first_compiled(tmp_path: Path) -> None:
    a, b = _copy(tmp_path / "clone-a"), _copy(tmp_path / "elsewhere" / "clone-b")
    cache = tmp_path / "cache"
    first, second = _probe(a, cache), _probe(b, cache)
    assert str(first["file"]).startswith(str(a)) and str(second["file"]).startswith(str(b)), (first, second)
    assert (first["hits"], first["misses"]) == (0, 1), first
    assert (second["hits"], second["misses"]) == (1, 0), second  # loaded, not compiled again
    assert first["x"] == second["x"]
    (entry,) = (cache / "tvf_mesh").glob("numba-*/tvf_mesh/model/systems.unicycle_hand-*.nbi")
    assert entry.is_file()


def test_changed_sources_do_not_load_the_old_compilation(tmp_path: Path) -> None:
    a, b = _copy(tmp_path / "a"), _copy(tmp_path / "b")
    f = b / "tvf_mesh" / "model" / "systems.py"
    f.write_text(f.read_text().replace("x[0] = q[0] + L * c", "x[0] = q[0] + 2.0 * L * c"))
    cache = tmp_path / "cache"
    first, second = _probe(a, cache), _probe(b, cache)
    assert (second["hits"], second["misses"]) == (0, 1), second
    assert first["x"] != second["x"]  # the changed code ran, not the cached one
