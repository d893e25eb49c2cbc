"""The rogue-session test in the netns lab: `tvf lab` runs Example 1 with mutual TLS and the
topology's access control (its default), and an intruder host joins the lab's bridge with agent 5's
stolen certificate, with no certificate, with a forged one and over plain TCP. Needs root."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT, TOPOLOGIES
from tests.hoststall import SlowHost
from tests.integration.test_security import Deployment, forged_identity, run_probes
from tests.security_probe import check_rogue_outcome
from tvf_mesh.deploy.lab import LabHost, Layout, setup_commands
from tvf_mesh.deploy.plan import Service, make_plan
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.runfile.recording import read_run

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0, reason="tvf lab needs root (network namespaces, veth, traffic control): "
                                                 "run the suite as root to include it"),
    pytest.mark.timeout(180),
]

EX1 = TOPOLOGIES / "example1.toml"
INTRUDER = "10.213.0.200"


def namespaces(prefix: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    return [ln.split()[0] for ln in out.splitlines() if ln.startswith(prefix)]


def intruder_commands(prefix: str) -> list[list[str]]:
    """A host of our own on the lab's bridge (the lab's setup commands for one more host, without
    the hub the lab already made)."""
    host = LabHost(Service("intruder", "follower", None, INTRUDER, (), (), ()), f"{prefix}-intruder", "v99", 99)
    return setup_commands(Layout(prefix, f"{prefix}-hub", (host,), 24))[4:]


def test_rogue_sessions_cannot_reach_the_secure_lab(tmp_path: Path) -> None:
    out = tmp_path / "lab.mcap"
    host = SlowHost()
    t0 = time.monotonic()
    lab = subprocess.Popen([sys.executable, "-m", "tvf_mesh.cli", "lab", str(EX1), "--duration", "16", "--out", str(out),
                            "--compare-sim", "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    prefix = f"tvflab-{lab.pid}"
    intruder = f"{prefix}-intruder"
    made = False
    try:
        leader_log = tmp_path / "lab.logs" / "leader.log"
        end = time.monotonic() + 90
        # the lab's hosts exist (its agents start in them next): the probes set up meanwhile
        while time.monotonic() < end and lab.poll() is None and not (
                leader_log.exists() and len(namespaces(prefix)) == 10):
            time.sleep(0.2)
        assert lab.poll() is None and len(namespaces(prefix)) == 10, lab.stderr.read() if lab.poll() else ""
        cmds = intruder_commands(prefix)
        assert cmds[0] == ["ip", "netns", "add", intruder]
        for argv in cmds:
            subprocess.run(argv, check=True, capture_output=True)
            made = True
        dep = Deployment(make_plan(load_scenario(EX1), EX1.name, secure=True), tmp_path / "lab.lab")
        assert dep.endpoint == "quic/10.213.0.2:7447?mixed_rel=1" and (dep.certs / "follower-5.key").is_file()

        def at_t1() -> None:
            end = time.monotonic() + 90
            while time.monotonic() < end and lab.poll() is None and "epoch" not in leader_log.read_text():
                time.sleep(0.1)
            assert lab.poll() is None, lab.stderr.read()
            time.sleep(2.0)  # the epoch is fixed 1 s ahead: t ~ 1 s

        probes = run_probes(dep, tmp_path, forged_identity(tmp_path, "example1"), 6.0, at_t1,
                            prefix=("ip", "netns", "exec", intruder))
        so, se = lab.communicate(timeout=120)
    finally:
        if lab.poll() is None:
            lab.send_signal(signal.SIGTERM)
            lab.communicate(timeout=60)
        if made:
            subprocess.run(["ip", "netns", "del", intruder], capture_output=True)
    wall = time.monotonic() - t0
    assert lab.returncode == 0, so[-2000:] + se[-3000:]
    m: dict[str, Any] = json.loads(so)  # with --json, standard output is the report alone
    prof = json.loads((tmp_path / "lab.impairment.json").read_text())
    assert prof["transport"] == "quic+tls" and prof["security"] == "mtls+acl"
    # the lab's CA signed the run's certificates and is gone: nothing more can be signed for this run
    assert not (tmp_path / "lab.lab" / "certs" / "ca.key").exists()
    check_rogue_outcome("example1", probes, m, read_run(out), host)
    print(f"secure lab: {wall:.1f} s; rogue sent {sum(probes['rogue']['sent'].values())} messages from "
          f"{INTRUDER}, delivered 0; intruders {probes['intruders']}; ratio_to_sim {m['ratio_to_sim']:.3f}")
    assert namespaces(prefix) == []
    assert wall < 90.0
