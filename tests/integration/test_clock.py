"""Clock skew (issue 5): injected into one agent's wall clock (`tvf swarm --skew ID:S`, the agent's
`--clock-offset`). A follower measures its clock's offset to the leader's from the epoch beacon's
stamps and refuses to close the loop beyond `--max-clock-offset`; the report measures every
sender's offset against the recorder's clock."""

from __future__ import annotations

import pytest

from tests.integration.test_swarm import tvf, unique_topology

pytestmark = pytest.mark.timeout(240)


def test_a_follower_refuses_to_close_the_loop_beyond_the_clock_bound(tmp_path) -> None:  # type: ignore[no-untyped-def]
    topo = unique_topology(tmp_path, "example1", "skew")
    r = tvf("swarm", str(topo), "--duration", "10", "--out", str(tmp_path / "run.mcap"), "--skew", "3:200ms",
            "--max-clock-offset", "50ms", timeout=180)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "follower-3 (exit 2)" in r.stderr, r.stderr[-2000:]
    log3 = (tmp_path / "run.logs" / "follower-3.log").read_text()
    line = next(x for x in log3.splitlines() if "clock offset to the leader" in x)
    # +200 ms plus the beacon's delay, and what was expected
    offset_ms = float(line.split("clock offset to the leader ")[1].split(" ms")[0])
    assert 200.0 <= offset_ms < 205.0, line
    assert "expected within +-50 ms (--max-clock-offset)" in line and "synchronise" in line, line
    assert "Traceback" not in log3


# A skew within the bound, measured by the report: test_faults.py::test_follower_restart_leader_loss_and_clock_skew_in_one_run
