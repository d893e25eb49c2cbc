"""Delay compensation: a receiver's estimate of neighbour j's [w_j, v_j] *now* from a late sample.

Every observer sample carries its sample time, so its age at the receiver's tick is known. Modes:

* ``none``: use the sample as it is (sample-and-hold).
* ``derivative``: first-order extrapolation by the age, with the sender's derivative estimated from
  its last two received samples: m_j(t) ≈ m_j(t_s) + age · (m_j(t_s) − m_j(t_p)) / (t_s − t_p).
* ``align`` (default): align the sample with the receiver's own observer at the same sample time.
  Every observer of the swarm estimates the same leader (w_i − h-free terms → x_0 for all i), so the
  receiver's own motion since t_s is the best model it has of how the neighbour's estimate moved:
  m_j(t) ≈ m_i(t) − [(m_i − m_j)(t_s) + age · d/dt (m_i − m_j)(t_s)].
  The common motion (the leader's, however it accelerates) cancels exactly; only the relative
  motion over the age is extrapolated, first order, from the last two samples. It assumes the
  relative signal is smooth over one age (true once the formation has formed; after a shape switch
  the relative jumps and the extrapolation is wrong for one age) and needs the receiver's own
  messages over the last ``stale`` seconds, which it keeps in a ring.

Beyond the staleness limit a sample is no longer extrapolated: the edge is left out of the sums, as
an edge that never delivered. The leader's v_0 is 0 by the protocol and is never predicted.

Pure and compiled: the simulator's kernel and an agent's tick call the same function.
"""

from __future__ import annotations

import numpy as np

from tvf_mesh.protocols.core import jit
from tvf_mesh.scenario import FloatArray

NONE = 0
DERIVATIVE = 1
ALIGN = 2
MODES = {"none": NONE, "derivative": DERIVATIVE, "align": ALIGN}
DEFAULT_MODE = "align"
DEFAULT_STALE = 0.5  # s: longer than any delay or loss burst of the experiments, short vs. the shapes


@jit
def predict(
    mode: int, n: int, leader: bool, age: float, span: float,
    mj: FloatArray, mj_prev: FloatArray, mi: FloatArray, mi_s: FloatArray, mi_prev: FloatArray,
    out: FloatArray, rate_out: FloatArray,
) -> None:
    """out (2n,) = neighbour j's message extrapolated from its sample time t_s to now (age = now − t_s);
    rate_out (2n,) = its rate of change now (for the tick's first-order hold; 0 in mode none).

    mj, mj_prev: j's last two received samples (t_s and t_p, span = t_s − t_p; span <= 0: no
    previous sample); mi: the receiver's own message now; mi_s, mi_prev: its own at t_s and t_p."""
    m = 2 * n
    top = n if leader else m  # the leader's v_0 = 0 stays as sent
    for k in range(m):
        rate_out[k] = 0.0
    if mode != NONE and span > 0.0:
        for k in range(top):
            rate_out[k] = (mj[k] - mj_prev[k]) / span
    if mode == NONE or age <= 0.0:
        for k in range(m):
            out[k] = mj[k]
        return
    rate = age / span if span > 0.0 else 0.0
    if mode == DERIVATIVE:
        for k in range(top):
            out[k] = mj[k] + rate * (mj[k] - mj_prev[k])
    else:
        for k in range(top):
            rel = mi_s[k] - mj[k]
            rel_prev = mi_prev[k] - mj_prev[k]
            out[k] = mi[k] - (rel + rate * (rel - rel_prev))
    for k in range(top, m):
        out[k] = mj[k]


def mode_code(name: str) -> int:
    from tvf_mesh.errors import SimulationError

    if name not in MODES:
        raise SimulationError(f"--compensation: expected one of {', '.join(MODES)}, got {name!r}")
    return MODES[name]


def predict_np(mode: int, n: int, leader: bool, age: float, span: float, mj: FloatArray, mj_prev: FloatArray,
               mi: FloatArray, mi_s: FloatArray, mi_prev: FloatArray) -> FloatArray:
    """Allocating wrapper (tests, tools)."""
    out = np.empty(2 * n)
    predict(mode, n, leader, age, span, mj, mj_prev, mi, mi_s, mi_prev, out, np.empty(2 * n))
    return out


__all__ = ["ALIGN", "DEFAULT_MODE", "DEFAULT_STALE", "DERIVATIVE", "MODES", "NONE", "mode_code", "predict",
           "predict_np"]
