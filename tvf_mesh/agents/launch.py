"""Process entry points (`tvf agent|leader|record|router|swarm`) and the local multi-process launcher.

The launcher designs the gains once and hands every process the same gains file (each agent could
design its own from its dynamics alone: the design never uses the graph), warms the compiled
protocol cache, then starts the recorder, the followers and the leader as separate OS processes,
each with its own Zenoh session. The leader awaits every member's liveliness token before it fixes
the epoch. When the agents have finished their duration the launcher stops the recorder with
SIGINT; SIGINT/SIGTERM to the launcher are forwarded to every child, which all finish cleanly.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tvf_mesh.agents.runtime import RunSettings, check_settings, members_of
from tvf_mesh.design import Gains, design, gains_from_json, gains_to_json
from tvf_mesh.errors import AgentError, RecordingError
from tvf_mesh.local import local_view
from tvf_mesh.router import setup_logging
from tvf_mesh.scenario import Scenario
from tvf_mesh.topology import load_scenario

log = logging.getLogger(__name__)


def load_gains(scenario: Scenario, gains_path: str | None) -> Gains:
    if gains_path is None:
        return design(scenario)
    p = Path(gains_path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise AgentError(f"--gains {p}: expected a readable JSON gains file (tvf design --json), got: {e}") from e
    return gains_from_json(data.get("gains", data) if isinstance(data, dict) else data, f"--gains {p}")


def cmd_agent(path: str, agent_id: int, gains_path: str | None, settings: RunSettings) -> int:
    """A follower (or the leader, when agent_id is the leader's id) as this process."""
    from tvf_mesh.agents.runtime import run_agent

    check_settings(settings)
    sc = load_scenario(path)
    view = local_view(sc, load_gains(sc, gains_path), agent_id)
    setup_logging(name=f"{view.role}-{agent_id}")
    return asyncio.run(run_agent(view, settings))


def cmd_agents(path: str, ids: list[int], gains_path: str | None, settings: RunSettings) -> int:
    """Several followers in this process (`tvf agents FILE --ids 1,2,3`), one shared session."""
    from tvf_mesh.agents.runtime import run_agents

    check_settings(settings)
    sc = load_scenario(path)
    gains = load_gains(sc, gains_path)
    views = [local_view(sc, gains, i) for i in ids]
    setup_logging(name=f"agents-{ids[0]}..{ids[-1]}")
    return asyncio.run(run_agents(views, settings))


def cmd_leader(path: str, gains_path: str | None, settings: RunSettings) -> int:
    sc = load_scenario(path)
    if sc.graph.leader is None:
        raise AgentError(f"{path}: [agents] leader: expected a leader id for `tvf leader`, got none")
    return cmd_agent(path, sc.graph.leader, gains_path, settings)


def cmd_record(
    path: str, out: str, gains_path: str | None, settings: RunSettings, impairment_json: str | None = None,
) -> int:
    from tvf_mesh.agents.recorder import run_recorder

    sc = load_scenario(path)
    gains = load_gains(sc, gains_path)
    impairment: dict[str, Any] | None = None
    if impairment_json:
        try:
            impairment = json.loads(Path(impairment_json).read_text())
        except (OSError, ValueError) as e:
            raise RecordingError(f"--impairment-json {impairment_json}: expected a readable JSON object, got: {e}") from e
        if not isinstance(impairment, dict):
            raise RecordingError(f"--impairment-json {impairment_json}: expected a JSON object, got "
                                 f"{type(impairment).__name__}")
    setup_logging(name="recorder")
    try:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RecordingError(f"cannot write run file {out}: cannot create its folder: {e.strerror or e}") from e
    return asyncio.run(run_recorder(sc, gains, out, settings, impairment))


def warm_compiled(scenario: Scenario, gains: Gains, settings: RunSettings) -> None:
    """Compile (or load from the on-disk cache) the protocol step once, before N processes race to."""

    from tvf_mesh.agents.step import FollowerStep

    views = [local_view(scenario, gains, f) for f in scenario.graph.followers]
    # one that hears the leader compiles the lost-leader prediction as well
    view = next((v for v in views if any(e.leader for e in v.in_edges)), views[0])
    step = FollowerStep(view, settings.variant, 1.0 / settings.rate, settings.compensation, settings.stale)
    step.warm()


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    code: int | None = None
    exits: list[int] = field(default_factory=list)  # exit codes of earlier processes (restarted)

    def start(self, env: dict[str, str]) -> None:
        fh = open(self.log_path, "ab" if self.exits else "wb")  # noqa: SIM115 - the child owns it
        self.proc = subprocess.Popen(self.argv, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        fh.close()
        self.started = time.monotonic()


@dataclass
class SwarmResult:
    out: Path
    run_dir: Path
    codes: dict[str, int | None]
    wall_s: float
    logs: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False
    restarted: dict[str, list[int]] = field(default_factory=dict)  # name -> exit codes of the restarted

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "run_dir": str(self.run_dir), "exit_codes": self.codes,
                "wall_s": self.wall_s, "logs": self.logs, "interrupted": self.interrupted,
                "restarted": self.restarted}


def impair_args(settings: RunSettings) -> list[str]:
    """CLI flags reproducing the settings' compensation and impairment (children, compose, lab)."""
    imp = settings.impairment
    out = ["--compensation", settings.compensation, "--stale", repr(settings.stale)]
    for flag, val, dflt in (("--delay", imp.delay, 0.0), ("--jitter", imp.jitter, 0.0), ("--loss", imp.loss, 0.0),
                            ("--burst", imp.burst, 1.0), ("--reorder", imp.reorder, 0.0),
                            ("--reorder-delay", imp.reorder_delay, 0.01),
                            ("--exchange-period", imp.exchange_period, 0.0)):
        if val != dflt:
            out += [flag, repr(val)]
    for a, b in imp.links:
        out += ["--impair-link", f"{a}:{b}"]
    if imp.seed:
        out += ["--seed", str(imp.seed)]
    return out


def _tvf(*args: str) -> list[str]:
    return [sys.executable, "-m", "tvf_mesh.cli", *args]


def swarm_children(
    path: str, out: Path, gains_path: Path, settings: RunSettings, scenario: Scenario, log_dir: Path,
    rows: dict[int, str] | None = None, per_process: int = 1, skews: dict[int, float] | None = None,
) -> list[Child]:
    """The processes of a local swarm: recorder, followers, leader (in start order)."""
    common = ["--gains", str(gains_path), "--rate", repr(settings.rate), "--wait", repr(settings.wait),
              *settings.net.to_args(), *impair_args(settings)]
    if settings.variant:
        common += ["--variant", settings.variant]
    timed = common + (["--duration", repr(settings.duration)] if settings.duration is not None else [])
    timed += ["--telemetry-rate", repr(settings.telemetry_rate), "--realtime", settings.realtime]
    if settings.phase is not None:
        timed += ["--phase", repr(settings.phase)]
    if settings.net_priority != RunSettings.net_priority:
        timed += ["--net-priority", str(settings.net_priority)]
    if settings.state_dir:
        timed += ["--state-dir", settings.state_dir]
    if settings.leader_timeout != RunSettings.leader_timeout:
        timed += ["--leader-timeout", repr(settings.leader_timeout)]
    if settings.max_clock_offset != RunSettings.max_clock_offset:
        timed += ["--max-clock-offset", repr(settings.max_clock_offset)]

    def skew(i: int) -> list[str]:
        return ["--clock-offset", repr(skews[i])] if skews and i in skews else []

    kids = [Child("recorder", _tvf("record", path, "--out", str(out), *common), log_dir / "recorder.log")]
    fol = list(scenario.graph.followers)
    if per_process <= 1:
        for i in fol:
            file = (rows or {}).get(i, path)
            kids.append(Child(f"follower-{i}", _tvf("agent", file, "--id", str(i), *timed, *skew(i)),
                              log_dir / f"follower-{i}.log"))
    else:
        for c in range(0, len(fol), per_process):
            grp = fol[c : c + per_process]
            name = f"followers-{grp[0]}-{grp[-1]}"
            kids.append(Child(name, _tvf("agents", path, "--ids", ",".join(map(str, grp)), *timed), log_dir / f"{name}.log"))
    if scenario.graph.leader is not None:
        members = ",".join(members_of(scenario.graph.followers, True))
        kids.append(Child(
            f"leader-{scenario.graph.leader}",
            _tvf("leader", path, *timed, "--await", members, "--start-lead", repr(settings.start_lead),
                 *skew(scenario.graph.leader)),
            log_dir / f"leader-{scenario.graph.leader}.log",
        ))
    return kids


def run_swarm(
    path: str, out: str, settings: RunSettings, *, rows: dict[int, str] | None = None,
    grace_s: float = 20.0, per_process: int = 1, restarts: int = 0, gains_file: str | None = None,
    skews: dict[int, float] | None = None,
) -> SwarmResult:
    """Run a local swarm to completion. Raises AgentError naming every process that failed.

    restarts: a follower process or the recorder that dies is started again (same arguments) up
    to this many times each; a restarted follower takes its plant over from the run's state
    directory, a restarted recorder writes the next file of the run. 0: a failure stops the swarm."""
    from tvf_mesh.checks import require_assumptions

    check_settings(settings)
    if settings.duration is None:
        raise AgentError("--duration: expected the swarm's run time in seconds, got none")
    duration = settings.duration
    t0 = time.monotonic()
    sc = load_scenario(path)
    gains = load_gains(sc, gains_file)  # designed here when no --gains file is given
    require_assumptions(sc, gains.K1)
    local_view(sc, gains, sc.graph.followers[0])  # refuses protocols that cannot run networked
    outp = Path(out)
    run_dir = outp.parent
    run_dir.mkdir(parents=True, exist_ok=True)
    log_dir = run_dir / f"{outp.stem}.logs"
    log_dir.mkdir(exist_ok=True)
    gains_path = run_dir / f"{outp.stem}.gains.json"
    gains_path.write_text(json.dumps(gains_to_json(gains), indent=1, default=float))
    if settings.state_dir is None:
        state_dir = run_dir / f"{outp.stem}.state"
        shutil.rmtree(state_dir, ignore_errors=True)  # a new run: no plant to take over
        settings = replace(settings, state_dir=str(state_dir))
    warm_compiled(sc, gains, settings)
    if per_process > 1 and rows:
        raise AgentError("--per-process and --row-only: expected one of them, got both")
    if skews and per_process > 1:
        raise AgentError("--skew and --per-process: expected one of them (agents sharing a process share its clock)")
    kids = swarm_children(path, outp, gains_path, settings, sc, log_dir, rows, per_process, skews)
    stopping = False

    def forward(sig: int, _frm: object) -> None:
        # agents first: their final statistics must still reach the recorder, stopped after them
        nonlocal stopping
        stopping = True
        for k in kids:
            if k.name != "recorder" and k.proc is not None and k.proc.poll() is None:
                k.proc.send_signal(signal.SIGINT)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        for k in kids:
            k.start(env)
            if k.name == "recorder":
                time.sleep(0.3)  # its subscriptions first; the leader awaits its token anyway
        agents = [k for k in kids if k.name != "recorder"]
        deadline = time.monotonic() + settings.wait + settings.start_lead + duration + grace_s
        while not stopping and time.monotonic() < deadline:
            if all(k.proc is not None and k.proc.poll() is not None for k in agents):
                break
            failed = [k for k in kids if k.proc is not None and k.proc.poll() not in (None, 0)]
            if any(len(k.exits) >= restarts or k.name.startswith("leader") for k in failed):
                break  # one failed for good (the recorder included): stop the rest
            for k in failed:
                assert k.proc is not None
                code = k.proc.returncode
                k.exits.append(code)
                log.warning("%s exited %s; restarting it (%d of %d)", k.name, code, len(k.exits), restarts)
                k.start(env)
            time.sleep(0.1)
        for k in agents:
            if k.proc is not None and k.proc.poll() is None:
                k.proc.send_signal(signal.SIGINT)
        end = time.monotonic() + 15.0
        while time.monotonic() < end and any(k.proc is not None and k.proc.poll() is None for k in agents):
            time.sleep(0.05)
        time.sleep(0.5)  # last messages in flight reach the recorder
        stop_children(kids)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for k in kids:
            if k.proc is not None and k.proc.poll() is None:
                k.proc.kill()
    res = SwarmResult(outp, run_dir, {k.name: k.code for k in kids}, time.monotonic() - t0,
                      {k.name: str(k.log_path) for k in kids}, stopping, {k.name: k.exits for k in kids if k.exits})
    if not stopping and any(c != 0 for c in res.codes.values()):
        raise AgentError("swarm: expected every process to exit 0, got " + failure_tails(kids))
    return res


def stop_children(kids: list[Child], timeout_s: float = 15.0) -> None:
    """SIGINT every child still running, then wait for each (killed after timeout_s); sets .code."""
    for k in kids:
        if k.proc is not None and k.proc.poll() is None:
            k.proc.send_signal(signal.SIGINT)
    for k in kids:
        if k.proc is None:
            continue
        try:
            k.code = k.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            k.proc.kill()
            k.code = k.proc.wait()
            log.error("%s did not stop within %g s of SIGINT; killed", k.name, timeout_s)


def failure_tails(kids: list[Child]) -> str:
    """`name (exit c): last log lines` of every child that did not exit 0 (swarm and lab errors)."""
    tails = []
    for k in kids:
        if k.code != 0:
            try:
                lines = k.log_path.read_text(errors="replace").strip().splitlines()[-3:]
            except OSError:
                lines = []
            tails.append(f"{k.name} (exit {k.code}): " + " | ".join(lines))
    return "; ".join(tails)


__all__ = ["SwarmResult", "cmd_agent", "cmd_agents", "cmd_leader", "cmd_record", "load_gains", "run_swarm", "swarm_children"]
