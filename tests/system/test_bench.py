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


def _deadline_tasks() -> int:
    """Processes running SCHED_DEADLINE now (their /proc/<pid>/sched says policy 6)."""
    import os

    n = 0
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/sched") as f:
                n += any(ln.startswith("policy") and ln.split()[-1] == "6" for ln in f)
        except OSError:
            continue
    return n


def test_slow_host_runs_the_command_beside_its_spinners_and_refuses_bad_input():
    """bench/slow_host.py (root: deadline tasks): the command runs beside one deadline spinner per
    CPU with its own options and exit code, the spinners are gone after it, and a share out of
    range is refused before anything runs."""
    import os

    import pytest

    if os.geteuid() != 0:
        pytest.skip("bench/slow_host.py needs root (SCHED_DEADLINE)")
    tool = str(ROOT / "bench" / "slow_host.py")
    probe = ("import sys; from tests.system.test_bench import _deadline_tasks; print(_deadline_tasks()); sys.exit(3)")
    r = subprocess.run([sys.executable, tool, "0.2", "--period-ms", "5", "--", sys.executable, "-c", probe],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 3, r.stderr
    assert int(r.stdout.strip()) == (os.cpu_count() or 1), r.stdout
    assert _deadline_tasks() == 0
    bad = subprocess.run([sys.executable, tool, "1.5", "--", "true"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "expected a share in (0, 0.95)" in bad.stderr and "got share 1.5" in bad.stderr
