"""The unicycle plant of Example 2: the hand obeys s'' = u at any speed. The heading's internal
dynamics stiffen as v / L; a fixed two sub-steps per 5 ms tick left RK4's stability region near
130 m/s, which Example 2's accelerating leader passes ~200 s into a run (an hour reaches 2.3 km/s)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvf_mesh.model.systems import unicycle_from_hand, unicycle_hand, unicycle_step

M, J, L = 10.1, 0.13, 0.12


@pytest.mark.parametrize("speed", [1.0, 150.0, 2300.0])
@pytest.mark.parametrize("heading_off", [0.0, 0.2])
def test_hand_follows_the_double_integrator_and_the_heading_settles(speed: float, heading_off: float) -> None:
    dt, ticks = 5e-3, 400
    u = np.array([0.3, -0.7])
    x0 = np.array([5.0, -2.0, speed, 0.5])
    q = unicycle_from_hand(x0, math.atan2(x0[3], x0[2]) + heading_off, L)
    for _ in range(ticks):
        unicycle_step(q, u, M, J, L, dt, 2)
    assert np.all(np.isfinite(q)), q
    T = dt * ticks
    want = np.concatenate([x0[:2] + x0[2:] * T + 0.5 * u * T * T, x0[2:] + u * T])
    x = np.empty(4)
    unicycle_hand(q, L, x)
    scale = np.array([speed * T + 1.0] * 2 + [speed + 1.0] * 2)  # distance travelled, speed
    rel = float(np.max(np.abs(x - want) / scale))
    # aligned: exact to rounding (seen 1e-11 m); a 0.2 rad heading error at 2300 m/s is a 3800 rad/s
    # turn, integrated to 2e-5 of the distance travelled (0.08 m in 4.6 km)
    assert rel < (1e-9 if heading_off == 0.0 or speed < 10.0 else 1e-4), (speed, heading_off, x - want)
    # the heading settles onto the direction of travel up to the lag of following the turn that u
    # commands (|u| / v rad/s over the settling time L / v)
    travel = math.atan2(x[3], x[2])
    off = (q[2] - travel + math.pi) % (2 * math.pi) - math.pi
    lag = float(np.linalg.norm(u)) / speed * L / speed
    assert abs(off) < 2.0 * lag + 1e-9, (speed, heading_off, off, lag)
