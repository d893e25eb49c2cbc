"""The benchmark command runs (speed itself is measured by bench/run.py, not asserted here)."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import ROOT


def test_bench_quick_runs_and_cross_validates(tmp_path):
    out = tmp_path / "bench.json"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "run.py"), "--quick", "--json", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "ratio" in p.stdout
    res = json.loads(out.read_text())
    assert res, "no benchmark results written"
