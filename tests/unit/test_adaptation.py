"""The adaptive law of c_i over long runs (tvf_mesh.protocols.core ADAPT_*, protocols.params):
the paper's law drifts under a delayed exchange, the default projection holds c_i at its bound,
every law is the paper's where it is not active, and the summary shows the drift."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tvf_mesh.errors import DesignError
from tvf_mesh.model.design import design
from tvf_mesh.model.topology import load_scenario
from tvf_mesh.protocols.impair import Impairment
from tvf_mesh.protocols.params import (
    FULL_LEAK_AGE_S,
    PROJECTION_MARGIN,
    Adaptation,
    adaptation_for,
    build_params,
    default_adaptation,
    exchange_age,
)
from tvf_mesh.sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[2]
EX1 = ROOT / "topologies" / "example1.toml"


@pytest.fixture(scope="module")
def ex1() -> tuple[object, object]:
    sc = load_scenario(str(EX1))
    return sc, design(sc)


def test_sizing_rules_follow_the_delay_and_the_design(ex1: tuple[object, object]) -> None:
    sc, g = ex1
    norm_fc = build_params(sc, g, "continuous", dt=5e-3).norm_fc  # type: ignore[arg-type]
    tau = exchange_age(0.02, 0.0, 5e-3)
    assert tau == pytest.approx(0.0225)
    proj = adaptation_for("projection", norm_fc, tau)
    assert proj.c_bar == pytest.approx(math.pi / (2 * PROJECTION_MARGIN * norm_fc * tau))
    assert adaptation_for("projection", norm_fc, 2 * tau).c_bar == pytest.approx(proj.c_bar / 2)
    assert math.isinf(adaptation_for("projection", norm_fc, 0.0).c_bar)
    assert adaptation_for("leakage", norm_fc, tau).sigma > 0 and adaptation_for("deadzone", norm_fc, tau).dz > 0
    assert adaptation_for("paper", norm_fc, tau) == Adaptation()
    # the continuous variant's own leakage is scaled by the delay: the paper's up to 5 ms of data age,
    # FULL_LEAK_AGE_S / tau beyond, where c_bar bounds c_i (no effect on the discontinuous variant)
    assert proj.eps_scale == pytest.approx(FULL_LEAK_AGE_S / tau)
    assert build_params(sc, g, "continuous", dt=5e-3, adaptation=proj).eps == pytest.approx(1e-3 * 5 / 22.5)  # type: ignore[arg-type]
    small = adaptation_for("projection", norm_fc, exchange_age(0.0, 0.0, 5e-3))
    assert small.eps_scale == 1.0 and build_params(sc, g, "continuous", dt=5e-3, adaptation=small).eps == 1e-3  # type: ignore[arg-type]
    assert adaptation_for("projection", norm_fc, 0.0).eps_scale == 1.0
    assert Adaptation.from_json(proj.to_json()) == proj and Adaptation.from_json(None) == Adaptation()
    old = {k: v for k, v in proj.to_json().items() if k != "eps_scale"}  # a manifest from before eps_scale
    assert Adaptation.from_json(old).eps_scale == 1.0
    assert default_adaptation("none") == "paper" and default_adaptation("derivative") == "projection"


def test_under_the_projection_the_continuous_leakage_lets_c_settle_at_its_bound_within_the_half_hour() -> None:
    """The law itself (protocols.core.adapt_rate, the compiled code both sides run), integrated for
    a constant residual: ε = 1e-3 toward 1 gives a 1000 s time constant, so under a residual like
    Example 2's at 20 ms (0.012 /s here; its c_i stood at 13 after 1800 s) c_i creeps toward
    1 + r / ε = 13 for the whole hour (seen: 11.0 at 1800 s, 12.7 at 3600 s); scaled by 5 ms / τ it
    is at the bound before 1800 s. With no link delay (τ = 2.5 ms) the scale is 1: the paper's
    continuous variant."""
    from tvf_mesh.protocols.core import adapt_rate

    sc = load_scenario(str(ROOT / "topologies" / "example2.toml"))
    g = design(sc)
    norm_fc = build_params(sc, g, "continuous", dt=5e-3).norm_fc
    tau = exchange_age(0.02, 0.0, 5e-3)
    law = adaptation_for("projection", norm_fc, tau)

    def c_at(ad: Adaptation, t_end: float, r: float = 0.012) -> float:
        P = build_params(sc, g, "continuous", dt=5e-3, adaptation=ad)
        c = 1.0
        for _ in range(int(t_end)):  # 1 s Euler steps: the law's own time scale is minutes
            c = min(c + adapt_rate(P, c, r, 1.0), ad.c_bar)
        return c

    unscaled = Adaptation("projection", c_bar=law.c_bar)
    print(f"c_bar {law.c_bar:.2f}; at 1800 s: scaled {c_at(law, 1800):.2f}, unscaled {c_at(unscaled, 1800):.2f}")
    assert c_at(law, 1800) == pytest.approx(law.c_bar)
    assert c_at(unscaled, 1800) < law.c_bar / 1.05 and c_at(unscaled, 3600) > c_at(unscaled, 1800) * 1.05
    ideal = adaptation_for("projection", norm_fc, exchange_age(0.0, 0.0, 5e-3))
    assert ideal.eps_scale == 1.0 and c_at(ideal, 3600, r=0.002) == pytest.approx(c_at(unscaled, 3600, r=0.002))


@pytest.mark.parametrize("bad", [dict(mode="sigma"), dict(mode="leakage", sigma=-1.0), dict(mode="projection", c_bar=0.5),
                                 dict(mode="deadzone", dz=math.nan)])
def test_bad_laws_are_refused_with_what_was_expected(bad: dict[str, object]) -> None:
    with pytest.raises(DesignError, match="expected"):
        Adaptation(**bad)  # type: ignore[arg-type]
    with pytest.raises(DesignError, match="expected"):
        adaptation_for("projection", 1.0, -0.1)


def test_without_delay_the_default_law_is_the_papers(ex1: tuple[object, object]) -> None:
    """No delay, the agents' compensation: the projection's bound is far above any c_i reached, so
    the run is the paper's law's to the last digit."""
    sc, g = ex1
    paper = simulate(sc, g, duration=40.0, dt=1e-3, compensation="derivative", adaptation="paper",  # type: ignore[arg-type]
                     progress=False)
    proj = simulate(sc, g, duration=40.0, dt=1e-3, compensation="derivative", progress=False)  # type: ignore[arg-type]
    assert proj.summary["adaptation"]["mode"] == "projection" and proj.summary["adaptation"]["c_bar"] > 100
    np.testing.assert_array_equal(paper.c, proj.c)
    assert proj.summary["tracking_error_max_last_10s"] == paper.summary["tracking_error_max_last_10s"]


def test_an_hour_at_20ms_the_papers_law_drifts_the_projection_holds(ex1: tuple[object, object]) -> None:
    """Example 1, 20 ms on every link, derivative compensation, dt = 5 ms (the agents' tick; the
    discontinuous variant, which the paper's law drives to divergence at t ~ 800 s): the paper's c
    keeps growing over 600 s, the default law holds it flat for an hour with the error bounded."""
    sc, g = ex1
    link = Impairment(delay=0.02)
    paper = simulate(sc, g, duration=600.0, dt=5e-3, variant="discontinuous", link=link,  # type: ignore[arg-type]
                     compensation="derivative", adaptation="paper", progress=False).summary
    hour = simulate(sc, g, duration=3600.0, dt=5e-3, variant="discontinuous", link=link,  # type: ignore[arg-type]
                    compensation="derivative", progress=False).summary
    print(f"paper 600 s: c {paper['c_max_first_half']:.2f} -> {paper['c_max_second_half']:.2f}; default 3600 s: "
          f"c {hour['c_max_first_half']:.2f} -> {hour['c_max_second_half']:.2f}, error over the last 10 s "
          f"{hour['tracking_error_max_last_10s']:.3f}, last 10 % {hour['tracking_error_max_last_10pct']:.3f}")
    assert paper["c_growth"] > 1.1 and not paper["c_bounded"], paper
    assert hour["adaptation"]["mode"] == "projection"
    assert hour["c_bounded"] and hour["c_growth"] <= 1.05, hour
    assert hour["tracking_error_max_last_10s"] <= 0.7 and hour["tracking_error_max_last_10pct"] <= 0.7, hour


def test_the_summary_shows_the_drift_of_a_long_run(ex1: tuple[object, object]) -> None:
    sc, g = ex1
    s = simulate(sc, g, duration=20.0, dt=5e-3, progress=False).summary  # type: ignore[arg-type]
    assert s["c_max_first_half"] <= s["c_max"] and s["c_max_second_half"] <= s["c_max"]
    assert s["c_growth"] == pytest.approx(s["c_max_second_half"] / s["c_max_first_half"])
    assert s["tracking_error_max_last_10pct"] >= s["tracking_error_final"]


def test_the_lab_sizes_the_law_for_its_links_and_the_recorder_records_it() -> None:
    """The lab's agents are not told its netem delay: the plan passes it to every follower and to
    the recorder (which writes the law they run into the manifest)."""
    from tvf_mesh.deploy.lab import Netem, adaptation_age
    from tvf_mesh.deploy.plan import make_plan

    assert adaptation_age({}) is None
    age = adaptation_age({"follower-1": Netem(0.010, 0.002), "leader": Netem(0.010, 0.002), "router": Netem(0.005)})
    assert age == pytest.approx(0.012 + 0.005 + 0.0025)
    plan = make_plan(load_scenario(str(EX1)), EX1.name, adaptation_delay=age)
    for s in plan.services:
        if s.role in ("follower", "recorder"):
            i = s.args.index("--adaptation-delay")
            assert float(s.args[i + 1]) == pytest.approx(age, rel=1e-6), s.args
        else:
            assert "--adaptation-delay" not in s.args, s


def test_example2_past_its_old_divergence_at_20ms() -> None:
    """Example 2's leader accelerates for ever; at dt = 5 ms the unicycles' integration diverged at
    t ~ 300 s (130 m/s) with every law. 900 s (570 m/s) at 20 ms: finite, c climbing to its bound
    and no further (it reaches it at t ~ 450 s, so the halves differ here; over the hour they are
    equal, c_growth 1.00), the error as over the hour (0.60 at 3600 s, docs/delay.md). The hour's
    end speed, 2.3 km/s, is held by tests/unit/test_systems.py."""
    sc = load_scenario(str(ROOT / "topologies" / "example2.toml"))
    g = design(sc)
    s = simulate(sc, g, duration=900.0, dt=5e-3, variant="discontinuous", link=Impairment(delay=0.02),
                 compensation="derivative", progress=False).summary
    print(f"Example 2, 900 s at 20 ms: error over the last 10 s {s['tracking_error_max_last_10s']:.3f}, "
          f"c {s['c_max_first_half']:.2f} -> {s['c_max_second_half']:.2f}")
    assert s["adaptation"]["mode"] == "projection"
    assert np.isfinite(s["tracking_error_final"]) and s["c_max"] <= s["adaptation"]["c_bar"] + 1e-9, s
    assert s["tracking_error_max_last_10s"] <= 0.7, s
