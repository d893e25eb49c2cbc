"""The compose deployment under a real container engine (Debian's docker.io, Compose v2): what
`./dev compose-check` runs, twice: a clean 30 s run of Example 1 with mutual TLS and the ACL, and
one where a follower's process dies mid-run and its restart policy brings it back.

Skipped only where no engine can be installed or started (not root, no apt): the reason is printed.
The images are built once and reused (tagged by a hash of what goes into them), so after the first
suite on a machine each run costs its 30 s plus start and stop."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.hoststall import (
    SlowHost,
    assert_matches_its_replay,
    host_state,
    note_windows,
    once_more_if_the_host_explains,
)
from tvf_mesh.deploy.engine import CheckResult, ensure_engine, mcap_finished, run_check
from tvf_mesh.errors import DeployError
from tvf_mesh.reports.report import tracking_errors
from tvf_mesh.runfile.recording import read_run

pytestmark = [pytest.mark.timeout(1200)]


@pytest.fixture(scope="module")
def engine() -> str:
    try:
        return ensure_engine()
    except DeployError as e:
        pytest.skip(f"no container engine could be installed or started here: {e}")


def _figures(res: CheckResult) -> str:
    r: dict[str, Any] = res.report
    return (f"image {res.image} on {res.base}; {res.services_up} services up; exits {res.exit_codes}; "
            f"error over the last 10 s {r.get('tracking_error_max_last_10s')}, twin "
            f"{r.get('sim_tracking_error_max_last_10s')}, ratio {r.get('ratio_to_sim')}; replay twin "
            f"{r.get('replay_tracking_error_max_last_10s')}, ratio {r.get('ratio_to_replay')} over "
            f"{r.get('replay_coverage')} of the ticks; delivery min "
            f"{r.get('observer_delivery_min')}; misses {r.get('deadline_miss_fraction')}; real-time "
            f"{r.get('realtime_all')}; recorder lag {r.get('recorder_lag_max_s')} s; start-up {r.get('startup_s')} s; "
            f"host busy {r.get('host_busy')}; worst second {r.get('worst_window')}; real-time budgets {r.get('engine_rt')}; "
            f"{host_state()}; timings {res.timings}")


def test_compose_up_example1_30s_mtls(engine: str, tmp_path: Path) -> None:
    # measured once more when the host explains or saturated the first attempt's worst second (a
    # CI run at a slow hour: error 1.38 against the twin's 0.20 with the host 91 % busy over the
    # run, its replay exact: late samples, not the control; likely the agents' real-time budgets
    # exhausted, which engine_rt now shows: docs/deploy.md)
    once_more_if_the_host_explains(_compose_mtls, tmp_path)


def _compose_mtls(work: Path, seen: dict[str, Any]) -> None:
    out = ROOT / "runs" / "compose"  # what `./dev compose-check` leaves; a second attempt replaces it
    host = SlowHost()
    res = run_check(ROOT, out, duration=30.0)
    host.judge(res.report)
    fig = f"{_figures(res)}; {host.why}"
    print(f"compose check ({work.name}): {fig}")
    r = res.report
    note_windows(seen, r)
    # the agents' real-time budgets were watched through the run (every agent container has one);
    # a throttled one says so in the figures (its ticks and network threads stopped until its period ended)
    rt = r["engine_rt"]  # (the engine runs as root here, so the scheduler's debug file can be read)
    assert rt["services"] is not None and rt["samples"] >= 40, fig
    assert {"leader", *(f"follower-{i}" for i in range(1, 7))} <= set(rt["services"]), fig
    assert res.services_up == 9 and set(res.exit_codes.values()) == {0}, fig
    assert mcap_finished(out / "run.mcap") and (out / "run.report.json").is_file(), fig
    assert len(r["agents_with_final_stats"]) == 7 and r["truncated"] is False, fig
    err, twin = float(r["tracking_error_max_last_10s"]), float(r["sim_tracking_error_max_last_10s"])
    # On a slow host that the nine containers saturate all run, the agents' ticks and network
    # threads exhaust their real-time budgets (engine_rt: throttled until the period ends) and
    # their samples come late: CI at a slow hour saw 0.77 and 1.38 against the twin's ~0.2 (6.9x),
    # the replay exact. Held there to what still tells a converging loop (~20 at t = 0) from one
    # that is not: 2.0, ten times the twin, 95 % delivered
    assert err <= host.bound(0.6, 2.0), fig
    # the containers computed what the simulator computes from the run's own sample ages (to
    # rounding: 1e-10 measured), whatever the host did to them; against the link model (each link's
    # usual age and hold share) a saturated host adds its stalls: 1.51 at 92 % busy in one CI run,
    # 1.0-1.1 on a quiet one; the 4x margin still catches a loop that did not converge
    assert_matches_its_replay(r, 1e-3)
    assert err <= host.bound(4.0, 10.0) * twin, fig
    assert float(r["observer_delivery_min"]) >= host.bound(0.999, 0.95), fig
    # the engine grants the agents a real-time budget; the report says whether they got it
    assert r["realtime_all"] is True, fig


def test_compose_follower_dies_and_is_restarted_by_its_policy(engine: str, tmp_path: Path) -> None:
    """SIGKILL to follower 3's process (as a crash would; `docker kill` counts as stopped by hand
    and the engine would not restart it): the restart policy starts it again, it rejoins at the
    running epoch with its plant state, and the formation recovers, as in the process tests."""
    out = tmp_path / "crash"
    host = SlowHost()
    res = run_check(ROOT, out, duration=40.0, crash="follower-3", crash_at=12.0, project="tvf-check-crash")
    host.judge(res.report)
    fig = f"{_figures(res)}; {host.why}"
    print(f"compose crash check: {fig}")
    assert res.timings["restarts"] == 1.0 and set(res.exit_codes.values()) == {0}, fig
    run = read_run(out / "run.mcap")
    f3 = run.agents[3]
    gaps = np.diff(f3.t)
    down = float(gaps.max())
    t_back = float(f3.t[int(np.argmax(gaps)) + 1])
    # down for the restart: the engine's restart, an interpreter's start-up and the rejoin
    assert 0.5 < down <= 20.0, (down, fig)
    t, _, e = tracking_errors(run)
    tail = float(np.max(e[t >= t.max() - 5.0]))
    assert tail <= host.bound(0.6, 2.0), (tail, t_back, fig)  # (the mTLS check says why 2.0 on a slow, saturated host)
