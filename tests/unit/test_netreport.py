"""tvf_mesh.netreport.measured_links: the digital twin's per-link delay and hold probability from
the receivers' final age histograms (synthetic RunData)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tvf_mesh.netreport import measured_links
from tvf_mesh.recording import RunData

PERIOD = 0.005


def link(src: int, age_steps: dict[str, int]) -> dict[str, Any]:
    return {"src": src, "received": sum(age_steps.values()), "lost": 0, "delivery": 1.0, "age_steps": age_steps}


def run_with(stats: dict[int, list[dict[str, Any]]]) -> RunData:
    return RunData(path=Path("synthetic.mcap"), manifest={}, agents={}, counts={}, stats=stats)


def final(links: dict[str, dict[str, Any]], **extra: Any) -> dict[str, Any]:
    return {"final": True, "seq": 9, "links": links, **extra}


def test_mode_is_the_delay_and_older_samples_the_hold_probability() -> None:
    run = run_with({
        2: [final({"1": link(1, {"0": 90, "1": 10})})],
        3: [final({"2": link(2, {"0": 10, "1": 90})})],
        4: [final({"0": link(0, {"1": 70, "2": 20, "4": 10}), "3": link(3, {"0": 100})})],
    })
    got = measured_links(run, PERIOD)
    assert got == (
        (0, 4, 1 * PERIOD, 0.3),
        (1, 2, 0.0, 0.1),
        (2, 3, 1 * PERIOD, 0.0),  # younger samples are not holds
        (3, 4, 0.0, 0.0),
    )
    assert got[1][3] == 10 / 100
    assert got[0][2] == PERIOD


def test_ties_go_to_the_smaller_delay() -> None:
    run = run_with({
        5: [final({"1": link(1, {"1": 50, "0": 50}), "2": link(2, {"3": 40, "2": 40, "5": 20})})],
    })
    assert measured_links(run, PERIOD) == (
        (1, 5, 0.0, 0.5),
        (2, 5, 2 * PERIOD, 0.6),
    )


def test_hold_probability_is_capped() -> None:
    hist = {str(k): 1 for k in range(200)}  # all tied: delay 0, 199/200 older
    run = run_with({1: [final({"0": link(0, hist)})]})
    assert measured_links(run, PERIOD) == ((0, 1, 0.0, 0.99),)


def test_the_final_stats_message_is_used_and_empty_histograms_skipped() -> None:
    early = {"final": False, "seq": 1, "links": {"1": link(1, {"2": 5})}}
    last = final({"1": link(1, {"0": 8, "1": 2}), "3": link(3, {})})
    later_nonfinal = {"seq": 12, "links": {"1": link(1, {"4": 99})}}
    run = run_with({2: [early, last, later_nonfinal]})
    assert measured_links(run, PERIOD) == ((1, 2, 0.0, 0.2),)
    # without a final message the latest one counts
    run = run_with({2: [early, later_nonfinal]})
    assert measured_links(run, PERIOD) == ((1, 2, 4 * PERIOD, 0.0),)
    # agents without links (the leader) and no stats at all
    assert measured_links(run_with({0: [final({})], 1: [{"final": True}]}), PERIOD) == ()
    assert measured_links(run_with({}), PERIOD) == ()
