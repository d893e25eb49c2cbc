"""Seeded receive-path impairments, one model for the simulator and the networked agents.

An :class:`Impairment` describes what happens to each observer sample on a link j -> i: a constant
delay, a jitter (uniform in ±jitter around the delay, like netem's default), loss (Bernoulli, or
bursty Gilbert–Elliott with a mean burst length), and reordering (a fraction of samples held back by
an extra delay so that later ones overtake them). ``exchange_period`` thins the exchange itself: only
samples on that period's grid are sent (the simulator drops the others; an agent publishes only on
the grid), so neighbour data is refreshed every period and held between.

Each link draws from its own generator seeded by ``(seed, src, dst)``, sample after sample, so a link's
sequence of fates is the same whatever the chunking of the caller (simulator chunks, one message at a
time in an agent) and whichever other links exist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from tvf_mesh.errors import SimulationError
from tvf_mesh.model.scenario import FloatArray


@dataclass(frozen=True)
class Impairment:
    delay: float = 0.0  # s, constant, added to every sample
    jitter: float = 0.0  # s, uniform in [-jitter, +jitter] around the delay (clipped at 0)
    loss: float = 0.0  # stationary probability that a sample is lost
    burst: float = 1.0  # mean length of a loss burst in samples: 1 = Bernoulli, > 1 = Gilbert–Elliott
    reorder: float = 0.0  # probability a sample is held back by reorder_delay (later ones overtake it)
    reorder_delay: float = 0.01  # s
    exchange_period: float = 0.0  # s; 0: every sample is exchanged
    seed: int = 0
    links: tuple[tuple[int, int], ...] = ()  # (src, dst) the profile applies to; empty: every link
    # per-link overrides (src, dst, delay s, loss) on top of the profile: the digital twin replays
    # each measured link with its own delay and hold probability
    per_edge: tuple[tuple[int, int, float, float], ...] = ()

    def __post_init__(self) -> None:
        checks = [
            ("delay", self.delay >= 0, "a delay >= 0 s"),
            ("jitter", self.jitter >= 0, "a jitter >= 0 s"),
            ("loss", 0 <= self.loss < 1, "a loss fraction in [0, 1)"),
            ("burst", self.burst >= 1, "a mean burst length >= 1 sample"),
            ("reorder", 0 <= self.reorder < 1, "a reorder fraction in [0, 1)"),
            ("reorder_delay", self.reorder_delay >= 0, "a reorder delay >= 0 s"),
            ("exchange_period", self.exchange_period >= 0, "an exchange period >= 0 s"),
        ]
        for name, ok, want in checks:
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and ok):
                raise SimulationError(f"impairment {name}: expected {want}, got {val!r}")
        for src, dst, d, p in self.per_edge:
            if not (math.isfinite(d) and d >= 0 and 0 <= p < 1):
                raise SimulationError(
                    f"impairment of link {src} -> {dst}: expected delay >= 0 and 0 <= loss < 1, got {d}, {p}"
                )

    def active(self) -> bool:
        return self.receive_active() or self.exchange_period > 0

    def receive_active(self) -> bool:
        """Anything to do on the receive path (the exchange period acts at the sender)."""
        return (self.delay > 0 or self.jitter > 0 or self.loss > 0 or self.reorder > 0
                or any(d > 0 or p > 0 for _, _, d, p in self.per_edge))

    def applies(self, src: int, dst: int) -> bool:
        return not self.links or (src, dst) in self.links

    def for_link(self, src: int, dst: int) -> Impairment:
        """The profile one link sees: the shared one (if it applies), then its per-edge override."""
        base = self if self.applies(src, dst) else Impairment(seed=self.seed, exchange_period=self.exchange_period)
        for s, d_, delay, loss in self.per_edge:
            if (s, d_) == (src, dst):
                base = replace(base, delay=delay, loss=loss)
        return replace(base, links=(), per_edge=())

    def sampler(self, src: int, dst: int) -> LinkSampler:
        return LinkSampler(self.for_link(src, dst), src, dst)

    def max_delay(self) -> float:
        """Longest delay any sample can get (sizes the simulator's history ring)."""
        d = [self.delay + self.jitter + (self.reorder_delay if self.reorder > 0 else 0.0)]
        d += [x + self.jitter for _, _, x, _ in self.per_edge]
        return max(d)

    def to_json(self) -> dict[str, Any]:
        return {
            "delay": self.delay, "jitter": self.jitter, "loss": self.loss, "burst": self.burst,
            "reorder": self.reorder, "reorder_delay": self.reorder_delay,
            "exchange_period": self.exchange_period, "seed": self.seed,
            "links": [list(x) for x in self.links], "per_edge": [list(x) for x in self.per_edge],
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Impairment:
        known = {"delay", "jitter", "loss", "burst", "reorder", "reorder_delay", "exchange_period", "seed",
                 "links", "per_edge"}
        extra = sorted(set(d) - known)
        if extra:
            raise SimulationError(f"impairment: expected fields {sorted(known)}, got unknown {extra}")
        kw: dict[str, Any] = {k: v for k, v in d.items() if k not in ("links", "per_edge")}
        kw["links"] = tuple((int(a), int(b)) for a, b in d.get("links", []))
        kw["per_edge"] = tuple((int(a), int(b), float(x), float(y)) for a, b, x, y in d.get("per_edge", []))
        return Impairment(**kw)


@dataclass
class LinkSampler:
    """The fate of each successive sample on one link: a delay in seconds, or NaN when lost."""

    prof: Impairment
    src: int
    dst: int
    rng: np.random.Generator = field(init=False)
    bad: bool = field(init=False, default=False)  # Gilbert–Elliott state

    def __post_init__(self) -> None:
        # src may be the leader id; offset keeps seeds non-negative for any id
        self.rng = np.random.default_rng([int(self.prof.seed), int(self.src) + 1_000_000, int(self.dst) + 1_000_000])

    def draw(self, count: int) -> FloatArray:
        p = self.prof
        out = np.full(count, p.delay, dtype=np.float64)
        if count == 0:
            return out
        # fixed number of draws per sample, whatever is enabled: streams stay aligned across profiles
        u = self.rng.random((count, 4))
        if p.jitter > 0:
            out += (2.0 * u[:, 0] - 1.0) * p.jitter
            np.maximum(out, 0.0, out=out)
        if p.reorder > 0:
            out[u[:, 1] < p.reorder] += p.reorder_delay
        if p.loss > 0:
            out[self._losses(u[:, 2])] = np.nan
        return out

    def _losses(self, u: FloatArray) -> np.ndarray:
        p = self.prof
        if p.burst <= 1.0:
            return np.asarray(u < p.loss)
        # Gilbert model: every sample in the bad state is lost; the stationary loss is p.loss and
        # a bad run lasts burst samples on average (leave with 1/burst).
        p_bg = 1.0 / p.burst
        p_gb = p.loss * p_bg / (1.0 - p.loss)
        lost = np.zeros(u.shape[0], dtype=np.bool_)
        bad = self.bad
        for k in range(u.shape[0]):
            bad = (u[k] >= p_bg) if bad else (u[k] < p_gb)
            lost[k] = bad
        self.bad = bool(bad)
        return lost


def on_exchange_grid(k: int, dt: float, period: float) -> bool:
    """Is the sample of tick k (time k dt) one that the exchange at ``period`` sends?"""
    if period <= 0:
        return True
    m = max(1, int(round(period / dt)))
    return k % m == 0


__all__ = ["Impairment", "LinkSampler", "on_exchange_grid"]
