"""Swarm key expressions: every form, parse round trips and every rejection."""

from __future__ import annotations

import dataclasses

import pytest

from tvf_mesh.errors import TopologyError
from tvf_mesh.net.keys import SEGMENT, SwarmKeys


@pytest.fixture
def keys() -> SwarmKeys:
    return SwarmKeys("ex-1.a_B")


def test_every_key_form(keys: SwarmKeys) -> None:
    assert keys.obs(3) == "tvf/ex-1.a_B/obs/3"
    assert keys.telemetry(0) == "tvf/ex-1.a_B/telemetry/0"
    assert keys.stats(12) == "tvf/ex-1.a_B/stats/12"
    assert keys.alive(7) == "tvf/ex-1.a_B/alive/7"
    assert keys.alive("recorder") == "tvf/ex-1.a_B/alive/recorder"
    assert keys.epoch == "tvf/ex-1.a_B/epoch"
    assert keys.everything == "tvf/ex-1.a_B/**"
    assert keys.alive_all == "tvf/ex-1.a_B/alive/*"


def test_parse_round_trip(keys: SwarmKeys) -> None:
    for agent_id in (0, 1, 9, 10, 123456789, 2**63):
        assert keys.parse(keys.obs(agent_id)) == ("obs", agent_id)
        assert keys.parse(keys.telemetry(agent_id)) == ("telemetry", agent_id)
        assert keys.parse(keys.stats(agent_id)) == ("stats", agent_id)
        assert keys.parse(keys.alive(agent_id)) == ("alive", agent_id)
    assert keys.parse(keys.alive("recorder")) == ("alive", "recorder")
    assert keys.parse(keys.epoch) == ("epoch", -1)


@pytest.mark.parametrize(
    "key",
    [
        "tvf/other/obs/3",  # foreign swarm
        "tvf/ex-1.a_B2/obs/3",  # swarm name with our name as prefix
        "tvf/ex-1.a/obs/3",
        "tvx/ex-1.a_B/obs/3",
        "ex-1.a_B/obs/3",
        "tvf/ex-1.a_B/obs/3/x",  # extra segments
        "tvf/ex-1.a_B/obs/3/",
        "tvf/ex-1.a_B/epoch/1",
        "tvf/ex-1.a_B/alive/recorder/x",
        "tvf/ex-1.a_B/obs",  # missing id
        "tvf/ex-1.a_B/obs/",
        "tvf/ex-1.a_B/",
        "tvf/ex-1.a_B",
        "",
        "tvf/ex-1.a_B/obs/-1",  # negative id
        "tvf/ex-1.a_B/alive/-3",
        "tvf/ex-1.a_B/obs/a",  # non-integer ids
        "tvf/ex-1.a_B/obs/1.5",
        "tvf/ex-1.a_B/obs/1e3",
        "tvf/ex-1.a_B/stats/03",  # non-canonical spellings int() would accept
        "tvf/ex-1.a_B/telemetry/+3",
        "tvf/ex-1.a_B/obs/ 3",
        "tvf/ex-1.a_B/obs/3_0",
        "tvf/ex-1.a_B/obs/٣",  # a non-ASCII digit
        "tvf/ex-1.a_B/alive/recorder2",
        "tvf/ex-1.a_B/alive/*",
        "tvf/ex-1.a_B/**",
        "tvf/ex-1.a_B/link/3",  # unknown kind
        "tvf/ex-1.a_B/recorder/3",
        "tvf/ex-1.a_B/epochs",
    ],
)
def test_parse_rejects(keys: SwarmKeys, key: str) -> None:
    assert keys.parse(key) is None


@pytest.mark.parametrize("name", ["", "a/b", "a b", "a*", "**", "$*", "ünï", "a\n", "tvf/x", "a?b"])
def test_bad_swarm_names(name: str) -> None:
    with pytest.raises(TopologyError) as exc:
        SwarmKeys(name)
    assert str(exc.value) == f"swarm name: expected [A-Za-z0-9_.-]+, got {name!r}"


def test_swarm_name_must_be_a_string() -> None:
    with pytest.raises(TopologyError, match=r"swarm name: expected \[A-Za-z0-9_.-\]\+, got 3"):
        SwarmKeys(3)  # type: ignore[arg-type]


def test_segment_pattern() -> None:
    assert SEGMENT.match("A-z_0.9")
    assert not SEGMENT.match("a/b")


@pytest.mark.parametrize("builder", ["obs", "telemetry", "stats", "alive"])
def test_negative_and_non_int_ids_rejected(keys: SwarmKeys, builder: str) -> None:
    build = getattr(keys, builder)
    what = "alive member" if builder == "alive" else "agent id"
    with pytest.raises(TopologyError) as exc:
        build(-1)
    assert str(exc.value) == f"{what}: expected a non-negative int, got -1"
    with pytest.raises(TopologyError) as exc:
        build(True)
    assert str(exc.value) == f"{what}: expected a non-negative int, got True"
    with pytest.raises(TopologyError) as exc:
        build(1.0)
    assert str(exc.value) == f"{what}: expected a non-negative int, got 1.0"


def test_alive_rejects_other_names(keys: SwarmKeys) -> None:
    with pytest.raises(TopologyError) as exc:
        keys.alive("3")
    assert str(exc.value) == "alive member: expected an agent id or 'recorder', got '3'"


def test_frozen_and_hashable() -> None:
    a, b = SwarmKeys("s"), SwarmKeys("s")
    assert a == b and hash(a) == hash(b) and a != SwarmKeys("t")
    assert repr(a) == "SwarmKeys(swarm='s')"
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.swarm = "t"  # type: ignore[misc]
