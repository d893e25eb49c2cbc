"""In-process impairment on the agents' receive path and delay compensation, over real Zenoh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.integration.test_swarm import _host_state, swarm, unique_topology
from tvf_mesh.runfile.recording import read_run

pytestmark = pytest.mark.timeout(300)


def test_delay_and_loss_show_in_the_link_ages_and_the_twin_follows(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "imp")
    out = tmp_path / "run.mcap"
    m = swarm(topo, out, 14.0, "--delay", "20ms", "--loss", "20%", "--seed", "5")
    # each received sample is held 20 ms before the tick may use it: receive - send ages are the
    # delay plus loopback (~0.3 ms)
    age = m["link_age_ms"]
    assert isinstance(age, dict)
    assert 19.9 <= float(age["median"]) <= 22.0
    # 20 % of the samples dropped on every link: the sequence gaps count them as lost
    links = m["links"]
    assert isinstance(links, list) and len(links) == 9
    for ln in links:
        assert 0.76 <= float(ln["delivery"]) <= 0.84, ln
        # the gaps are the injected drops (one among the last samples is not a gap yet: up to 2
        # more injected than seen) and the host's own: loopback datagrams dropped on a full queue
        # while the host stalls (7 of ~2800 seen once); more than 0.5 % is no longer the host
        own = ln["lost"] - ln["impaired_lost"]
        sent = int(ln["received"]) + int(ln["lost"])
        assert -2 <= own <= max(3, 0.005 * sent), (ln, m.get("common_stalls"), m.get("agent_stall_max_ms"), _host_state())
    assert m["recorded_fraction"] is not None and float(m["recorded_fraction"]) >= 0.999  # type: ignore[arg-type]
    run = read_run(out)
    imp = run.manifest["impairment"]
    assert imp["backend"] == "in-process" and imp["delay"] == 0.02 and imp["loss"] == 0.2 and imp["seed"] == 5
    assert run.manifest["settings"]["compensation"] == "derivative"
    # the law the followers ran: the projection sized for 22.5 ms old data (20 ms + half a tick), the
    # continuous variant's leakage scaled by 5 ms / 22.5 ms (docs/delay.md)
    law = run.manifest["adaptation"]
    assert law["mode"] == "projection" and law["eps_scale"] == pytest.approx(5.0 / 22.5), law
    # the twin replays the measured links (3-4 ticks of age, holds) with the same compensation
    assert m["sim_settings"]["compensation"] == "derivative"  # type: ignore[index]
    ratio = float(m["ratio_to_sim"])  # type: ignore[arg-type]
    assert 0.67 <= ratio <= 1.5
    assert float(m["tracking_error_max_last_10s"]) < 8.0  # type: ignore[arg-type]


def test_exchange_period_thins_what_senders_publish(tmp_path: Path) -> None:
    topo = unique_topology(tmp_path, "example1", "xp")
    out = tmp_path / "run.mcap"
    m = swarm(topo, out, 8.0, "--exchange-period", "10ms")
    run = read_run(out)
    # 200 Hz ticks, one observer sample every other tick: about 100 per second per agent
    for aid in (1, 4):
        t = np.asarray(run.observers[aid].fields["t"])
        rate = (t.size - 1) / (t[-1] - t[0])
        assert 98.0 <= rate <= 102.0, (aid, rate)
        assert np.allclose(np.diff(t), 0.01, atol=1e-9)
    assert m["observer_delivery_min"] is not None and float(m["observer_delivery_min"]) >= 0.999  # type: ignore[arg-type]
    assert m["sim_settings"]["exchange_period"] == pytest.approx(0.01)  # type: ignore[index]
