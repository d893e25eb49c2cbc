"""Zenoh key expressions of one swarm, all derived from its name.

Layout (``<id>`` is a non-negative agent id in canonical decimal, no sign, no leading zeros)::

    tvf/<swarm>/obs/<id>          observer output (w, v), the 200 Hz hot path
    tvf/<swarm>/obslog/<id>       the same samples a few ticks at a time, reliable, for the recorder
    tvf/<swarm>/telemetry/<id>    telemetry records
    tvf/<swarm>/stats/<id>        per-agent tick and per-link statistics
    tvf/<swarm>/alive/<id>        liveliness tokens of agents ...
    tvf/<swarm>/alive/recorder    ... and of the recorder
    tvf/<swarm>/epoch             the shared time origin of the run

:meth:`SwarmKeys.parse` accepts exactly the keys the builders produce, so ``parse(k)`` matching
``(kind, id)`` is equivalent to ``k == builder(id)``: the wire decoder relies on that to compare
strings instead of parsing on the hot path.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from tvf_mesh.errors import TopologyError

SEGMENT = re.compile(r"^[A-Za-z0-9_\-.]+$")
RECORDER = "recorder"

# Canonical decimal only: "03", "+3", " 3" or "3_0" (all accepted by int()) would alias "3".
_ID = re.compile(r"0|[1-9][0-9]*")
_PER_AGENT = frozenset({"obs", "obslog", "telemetry", "stats"})


def _agent_id(agent_id: object, what: str = "agent id") -> int:
    # bool is an int subclass but never a meaningful id.
    if not isinstance(agent_id, int) or isinstance(agent_id, bool):
        raise TopologyError(f"{what}: expected a non-negative int, got {agent_id!r}")
    if agent_id < 0:
        raise TopologyError(f"{what}: expected a non-negative int, got {agent_id}")
    return int(agent_id)


@dataclass(frozen=True)
class SwarmKeys:
    """Key expressions of the swarm ``swarm`` (validated against :data:`SEGMENT`)."""

    swarm: str
    _prefix: str = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # fullmatch: "$" alone would let a trailing newline through.
        if not isinstance(self.swarm, str) or SEGMENT.fullmatch(self.swarm) is None:
            raise TopologyError(f"swarm name: expected [A-Za-z0-9_.-]+, got {self.swarm!r}")
        object.__setattr__(self, "_prefix", f"tvf/{self.swarm}/")

    def obs(self, agent_id: int) -> str:
        return f"{self._prefix}obs/{_agent_id(agent_id)}"

    def obslog(self, agent_id: int) -> str:
        return f"{self._prefix}obslog/{_agent_id(agent_id)}"

    def telemetry(self, agent_id: int) -> str:
        return f"{self._prefix}telemetry/{_agent_id(agent_id)}"

    def stats(self, agent_id: int) -> str:
        return f"{self._prefix}stats/{_agent_id(agent_id)}"

    def alive(self, member: int | str) -> str:
        if member == RECORDER and isinstance(member, str):
            return f"{self._prefix}alive/{RECORDER}"
        if isinstance(member, str):
            raise TopologyError(f"alive member: expected an agent id or {RECORDER!r}, got {member!r}")
        return f"{self._prefix}alive/{_agent_id(member, 'alive member')}"

    @property
    def epoch(self) -> str:
        return f"{self._prefix}epoch"

    @property
    def everything(self) -> str:
        return f"{self._prefix}**"

    @property
    def recorded(self) -> tuple[str, ...]:
        """What the recorder subscribes to: everything but the 200 Hz ``obs/<id>`` streams, whose
        samples it takes from the observer logs (one message every few ticks instead of one a tick)."""
        p = self._prefix
        return (f"{p}obslog/*", f"{p}telemetry/*", f"{p}stats/*", f"{p}epoch")

    @property
    def alive_all(self) -> str:
        return f"{self._prefix}alive/*"

    def parse(self, key: str) -> tuple[str, int | str] | None:
        """``(kind, id)`` of a key of this swarm (epoch: ``("epoch", -1)``), None for any other key."""
        if not key.startswith(self._prefix):
            return None
        rest = key[len(self._prefix) :]
        if rest == "epoch":
            return ("epoch", -1)
        kind, sep, ident = rest.partition("/")
        if not sep:
            return None
        if kind == "alive" and ident == RECORDER:
            return ("alive", RECORDER)
        if (kind in _PER_AGENT or kind == "alive") and _ID.fullmatch(ident) is not None:
            return (kind, int(ident))
        return None
