"""Shared fixtures: shipped scenarios and their designed gains (designed once per session)."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import pytest

from tvf_mesh.model.design import Gains, design
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.model.topology import load_scenario

ROOT = Path(__file__).resolve().parent.parent
TOPOLOGIES = ROOT / "topologies"


@cache
def scenario_and_gains(name: str) -> tuple[Scenario, Gains]:
    sc = load_scenario(TOPOLOGIES / f"{name}.toml")
    return sc, design(sc)


@pytest.fixture(scope="session")
def example1() -> tuple[Scenario, Gains]:
    return scenario_and_gains("example1")


@pytest.fixture(scope="session")
def example2() -> tuple[Scenario, Gains]:
    return scenario_and_gains("example2")
