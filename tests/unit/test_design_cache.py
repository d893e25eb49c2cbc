"""The design cache (tvf_mesh.model.design.design_cached): real files in a temporary cache directory."""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import TOPOLOGIES
from tvf_mesh.model.design import Gains, design, design_cache_dir, design_cached, design_key, gains_to_json
from tvf_mesh.model.scenario import Scenario, frozen_array
from tvf_mesh.model.topology import load_scenario


@pytest.fixture(scope="module")
def ex1() -> tuple[Scenario, Gains]:
    sc = load_scenario(TOPOLOGIES / "example1.toml")
    return sc, design(sc)


def _same(a: Gains, b: Gains) -> bool:
    return json.dumps(gains_to_json(a), default=float) == json.dumps(gains_to_json(b), default=float)


def test_a_hit_returns_the_very_gains_a_design_would(tmp_path: Path, ex1: tuple[Scenario, Gains]) -> None:
    sc, fresh = ex1
    first = design_cached(sc, tmp_path)
    (entry,) = tmp_path.glob("*.json")
    written = entry.stat().st_mtime_ns
    again = design_cached(sc, tmp_path)
    assert entry.stat().st_mtime_ns == written  # read, not designed and rewritten
    for g in (first, again):  # every matrix bit for bit, and the certificate recomputed from them
        assert _same(g, fresh)
        for k in ("K1", "K2", "F", "Gamma", "Q", "S"):
            assert np.array_equal(getattr(g, k), getattr(fresh, k)), k
        assert g.certificate == fresh.certificate
    # and what is read is what the entry holds: a marked entry comes back marked
    doc = json.loads(entry.read_text())
    doc["gains"]["source"] = "marked"
    entry.write_text(json.dumps(doc))
    assert design_cached(sc, tmp_path).source == "marked"


def test_changed_dynamics_or_options_miss(tmp_path: Path, ex1: tuple[Scenario, Gains]) -> None:
    sc, fresh = ex1
    design_cached(sc, tmp_path)
    A = np.array(sc.dynamics.A)
    A[0, 0] -= 0.5
    other = replace(sc, dynamics=replace(sc.dynamics, A=frozen_array(A)))
    g = design_cached(other, tmp_path)
    assert len(list(tmp_path.glob("*.json"))) == 2
    assert _same(g, design(other)) and not np.array_equal(g.K2, fresh.K2)
    opts = replace(sc, design=replace(sc.design, s_rhs=2.0))
    assert design_key(opts, fresh.K1) != design_key(sc, fresh.K1)
    # what the design never reads does not enter the key: the graph, the run's name
    assert design_key(replace(sc, name="elsewhere", graph=replace(sc.graph, edges=())), fresh.K1) == design_key(sc, fresh.K1)


def test_a_corrupt_entry_is_logged_ignored_and_designed_again(
    tmp_path: Path, ex1: tuple[Scenario, Gains], caplog: pytest.LogCaptureFixture,
) -> None:
    sc, fresh = ex1
    design_cached(sc, tmp_path)
    (entry,) = tmp_path.glob("*.json")
    for bad in ("{not json", json.dumps({"key": "another", "gains": {}}), json.dumps({"key": entry.stem, "gains": 3})):
        entry.write_text(bad)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="tvf_mesh.model.design"):
            g = design_cached(sc, tmp_path)
        assert _same(g, fresh)
        assert any("corrupt" in r.getMessage() and str(entry) in r.getMessage() for r in caplog.records), bad
        assert json.loads(entry.read_text())["key"] == entry.stem  # rewritten whole


def test_an_unwritable_cache_only_logs(tmp_path: Path, ex1: tuple[Scenario, Gains],
                                       caplog: pytest.LogCaptureFixture) -> None:
    sc, fresh = ex1
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with caplog.at_level(logging.WARNING, logger="tvf_mesh.model.design"):
        g = design_cached(sc, blocker / "gains")  # its parent is a file: no directory can be made
    assert _same(g, fresh)
    assert any("cannot write" in r.getMessage() for r in caplog.records)


def test_the_cache_lives_under_xdg_cache_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert design_cache_dir() == tmp_path / "tvf_mesh" / "gains"
