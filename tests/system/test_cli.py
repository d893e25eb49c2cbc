"""`tvf` end to end, as real processes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT, TOPOLOGIES
from tests.hoststall import assert_matches_its_replay

TVF = [sys.executable, "-m", "tvf_mesh.cli"]


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*TVF, *args], capture_output=True, text=True, cwd=cwd, timeout=240)


def test_design_json_certificate():
    p = run("design", str(TOPOLOGIES / "example1.toml"), "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    cert = out["certificate"]
    assert cert["conditions_hold"] is True
    assert cert["max_re_eig_A_BK2"] == pytest.approx(-1.0, abs=1e-6)
    assert cert["max_re_eig_A_FC"] < -0.4
    assert cert["max_eig_Q_lmi"] < 0 and cert["max_eig_S_lmi"] < 0
    assert min(cert["eig_Q"]) >= 1 - 1e-6 and min(cert["eig_S"]) > 0
    assert {"K1", "K2", "F", "Gamma", "Q", "S"} <= out.keys()
    assert all(a["ok"] for a in out["assumptions"])


def test_simulate_record_and_report(tmp_path: Path):
    mcap = tmp_path / "run.mcap"
    p = run("simulate", str(TOPOLOGIES / "directed_tracking.toml"), "--duration", "20", "--out", str(mcap), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    for key in ("tracking_error_final", "tracking_error_max_last_10s", "segments", "c_final", "c_bounded",
                "leader_estimation_error_final", "wall_s"):
        assert key in s
    assert s["tracking_error_final"] < 0.1  # converging from ~17 at t = 0
    r = run("report", str(mcap), "--json", "--plots", str(tmp_path / "plots"))
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    # the report recomputes the metrics from the recorded samples: same numbers up to sampling
    assert m["tracking_error_final"] == pytest.approx(s["tracking_error_final"], rel=0.05, abs=1e-3)
    # (the report's window ends at the last recorded sample, 1/record_rate before the simulator's)
    assert m["tracking_error_max_last_10s"] == pytest.approx(s["tracking_error_max_last_10s"], rel=0.05)
    assert m["c_bounded"] is True
    names = sorted(Path(x).name for x in m["plots"])
    assert names == ["coupling.png", "estimation_error.png", "snapshots.png", "tracking_error.png"]
    assert all(Path(x).stat().st_size > 10_000 for x in m["plots"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "-1"], "--duration: expected a positive number, got '-1'"),
        (["--dt", "abc"], "--dt: expected a positive number, got 'abc'"),
        (["--loss", "1.5"], "--loss: expected a probability in [0, 1) or a percentage, got '1.5'"),
        (["--delay", "5 parsecs"], "--delay: expected a duration like 20ms or 0.02, got '5 parsecs'"),
        (["--variant", "smooth"], "invalid choice: 'smooth'"),
    ],
)
def test_bad_flags_are_refused_with_message(args, message):
    p = run("simulate", str(TOPOLOGIES / "example1.toml"), *args)
    assert p.returncode == 2
    assert message in p.stderr


def test_bad_topology_file_message(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    text = (TOPOLOGIES / "example1.toml").read_text().replace("[graph]", "[graph]\ncolour = 'blue'", 1)
    bad.write_text(text)
    p = run("design", str(bad))
    assert p.returncode == 2
    assert "bad.toml" in p.stderr and "colour" in p.stderr


def test_dt_larger_than_duration(tmp_path: Path):
    p = run("simulate", str(TOPOLOGIES / "example1.toml"), "--duration", "0.5", "--dt", "1")
    assert p.returncode == 2
    assert "--dt: expected 0 < dt <= duration (0.5), got 1.0" in p.stderr


def test_demo_writes_report_and_figures(tmp_path: Path):
    p = run("demo", "--out-dir", str(tmp_path / "demo"), "--duration", "12")
    assert p.returncode == 0, p.stderr
    rep = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert rep["simulator"]["tracking_error_final"] < 0.1  # the paper's 200 s run
    assert (tmp_path / "demo" / "snapshots.png").stat().st_size > 10_000
    net = json.loads((tmp_path / "demo" / "swarm.report.json").read_text())
    assert net["processes"] == 8 and net["recorded_fraction"] >= 0.999
    assert 0.67 <= net["ratio_to_sim"] <= 1.5
    assert_matches_its_replay(net, 1e-6)
    assert (tmp_path / "demo" / "swarm_plots" / "tracking_error.png").stat().st_size > 10_000
    assert "digital twin: network" in p.stdout and "replay twin (every link's sample ages" in p.stdout


def test_network_flags_are_checked(tmp_path: Path):
    p = run("swarm", str(TOPOLOGIES / "example1.toml"), "--duration", "5", "--per-process", "0",
            "--out", str(tmp_path / "x.mcap"))
    assert p.returncode == 2
    assert "--per-process: expected an integer >= 1, got 0" in p.stderr
    p = run("agents", str(TOPOLOGIES / "example1.toml"), "--ids", "1,x")
    assert p.returncode == 2
    assert "--ids: expected comma-separated integer ids, got '1,x'" in p.stderr
    p = run("agent", str(TOPOLOGIES / "example1.toml"), "--id", "9")
    assert p.returncode == 2
    assert "--id: expected the leader 0 or a follower among [1, 2, 3, 4, 5, 6], got 9" in p.stderr
    p = run("agent", str(TOPOLOGIES / "undirected_tracking.toml"), "--id", "1")
    assert p.returncode == 2
    assert "expected one of directed_tracking, directed_tracking_state, bounded_input_tracking" in p.stderr
    p = run("agent", str(TOPOLOGIES / "example1.toml"), "--id", "1", "--mode", "client",
            "--zenoh-config", str(tmp_path / "missing.json5"))
    assert p.returncode == 2
    assert "--zenoh-config: expected a readable Zenoh config file" in p.stderr


@pytest.mark.parametrize(
    ("cmd", "args", "message"),
    [
        ("simulate", ["--compensation", "kalman"], "invalid choice: 'kalman'"),
        ("simulate", ["--burst", "0.5"], "--burst: expected a number >= 1, got '0.5'"),
        ("simulate", ["--impair-link", "1-2"], "--impair-link: expected SRC:DST agent ids like 0:1, got '1-2'"),
        ("simulate", ["--impair-link", "4:1"], "link impairment: expected an edge of the graph, got 4 -> 1"),
        ("agent", ["--id", "1", "--exchange-period", "7ms"],
         "--exchange-period: expected a whole number of tick periods (1/200 s), got 0.007 s"),
        ("agent", ["--id", "1", "--loss", "120%"], "--loss: expected a probability in [0, 1) or a percentage"),
        ("experiment", ["--delay", "0,fast"], "--delay: expected a duration like 20ms or 0.02, got 'fast'"),
        ("experiment", ["--compensation", "none,kalman"],
         "--compensation: expected a list of none, derivative, align; got 'kalman'"),
    ],
)
def test_impairment_flags_are_checked(cmd: str, args: list[str], message: str) -> None:
    p = run(cmd, str(TOPOLOGIES / "example1.toml"), *args)
    assert p.returncode == 2, p.stdout + p.stderr
    assert message in p.stderr


def test_simulate_reports_impairment_and_compensation() -> None:
    p = run("simulate", str(TOPOLOGIES / "example1.toml"), "--duration", "30", "--dt", "0.005", "--delay", "20ms",
            "--jitter", "2ms", "--loss", "10%", "--burst", "3", "--compensation", "derivative", "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["compensation"] == "derivative"
    assert s["link"]["delay"] == 0.02 and s["link"]["jitter"] == 0.002 and s["link"]["loss"] == 0.1
    assert s["link"]["burst"] == 3.0
    held = run("simulate", str(TOPOLOGIES / "example1.toml"), "--duration", "30", "--dt", "0.005", "--delay",
               "20ms", "--jitter", "2ms", "--loss", "10%", "--burst", "3", "--json")
    h = json.loads(held.stdout)
    assert h["compensation"] == "none"
    # compensated: about half the held error over [20, 30] at 20 ms (measured 0.6 vs 1.5)
    assert s["tracking_error_max_last_10s"] < 0.55 * h["tracking_error_max_last_10s"]


def test_experiment_sim_only_runs_resumes_and_tabulates(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    args = ("experiment", str(TOPOLOGIES / "example1.toml"), "--sim-only", "--delay", "0,20ms", "--loss", "0,30%",
            "--duration", "6", "--out", str(out))
    p = run(*args)
    assert p.returncode == 0, p.stderr
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 8  # 2 delays x 2 losses x 2 compensations, one simulator run each
    assert "| 20 | 30 | 0 | derivative |" in (out / "table.md").read_text()
    assert (out / "experiment.png").stat().st_size > 20_000
    again = run(*args)
    assert again.returncode == 0
    assert "8 of 8 runs already in" in again.stdout
    assert (out / "results.csv").read_text().splitlines() == rows
