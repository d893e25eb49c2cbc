"""Plants: exact zero-order-hold discretisation of the LTI agent model, and the unicycle of
Example 2 with hand-position feedback linearisation (Lawton et al.), all pure.

Unicycle state q = [r_x, r_y, theta, vbar, wbar]. The hand s = r + L (cos th, sin th) obeys
s'' = u exactly when the linearising force/torque is recomputed continuously from the vehicle's own
state (an inner loop that needs nothing but the vehicle's own sensors); `unicycle_step` integrates
it with RK4 sub-steps over a tick with the commanded hand acceleration u held.

The heading is the linearisation's internal dynamics: at forward speed v it settles onto the hand's
direction of travel at the rate v / L, so it stiffens as the vehicle speeds up (Example 2's leader
accelerates for ever: 0.64 m/s^2 on average, 2.3 km/s after an hour, v / L = 1.9e4 /s). A fixed
number of sub-steps leaves RK4's stability region (h v / L < 2.8) at some speed (about 130 m/s at a
5 ms tick with two), so the sub-step count grows with the speed: h (|v| + L |w|) / L <= 1/2.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

from tvf_mesh.jit import jit
from tvf_mesh.model.scenario import FloatArray


def zoh(A: FloatArray, B: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact discretisation x+ = Phi x + Gam u for u held over dt."""
    n, p = B.shape
    M = np.zeros((n + p, n + p))
    M[:n, :n] = A
    M[:n, n:] = B
    E = sla.expm(M * dt)
    return np.ascontiguousarray(E[:n, :n]), np.ascontiguousarray(E[:n, n:])


@jit
def unicycle_rhs(q: FloatArray, u: FloatArray, m: float, J: float, L: float, dq: FloatArray) -> None:
    th = q[2]
    vb = q[3]
    wb = q[4]
    c = math.cos(th)
    s = math.sin(th)
    # Drift of the hand acceleration, then solve [c/m, -L s/J; s/m, L c/J] [F; tau] = u - drift.
    d0 = -vb * wb * s - L * wb * wb * c
    d1 = vb * wb * c - L * wb * wb * s
    r0 = u[0] - d0
    r1 = u[1] - d1
    # inverse of [[c/m, -L s/J], [s/m, L c/J]] (det = L/(m J))
    F = m * (c * r0 + s * r1)
    tau = J / L * (-s * r0 + c * r1)
    dq[0] = vb * c
    dq[1] = vb * s
    dq[2] = wb
    dq[3] = F / m
    dq[4] = tau / J


# h * (|vbar| + L |wbar|) / L per RK4 sub-step: well inside RK4's stability region (2.8), local error
# of the heading's settling ~ 0.5^5 / 120 relative
UNICYCLE_STEP_RATE = 0.5


@jit
def unicycle_step(q: FloatArray, u: FloatArray, m: float, J: float, L: float, dt: float, sub: int) -> None:
    """Advance q by dt in at least `sub` RK4 sub-steps, more as the speed makes the heading stiff."""
    need = dt * (abs(q[3]) + L * abs(q[4])) / (UNICYCLE_STEP_RATE * L)
    if need > sub:
        sub = int(math.ceil(need))
    k1 = np.empty(5)
    k2 = np.empty(5)
    k3 = np.empty(5)
    k4 = np.empty(5)
    qt = np.empty(5)
    hs = dt / sub
    for _ in range(sub):
        unicycle_rhs(q, u, m, J, L, k1)
        for i in range(5):
            qt[i] = q[i] + 0.5 * hs * k1[i]
        unicycle_rhs(qt, u, m, J, L, k2)
        for i in range(5):
            qt[i] = q[i] + 0.5 * hs * k2[i]
        unicycle_rhs(qt, u, m, J, L, k3)
        for i in range(5):
            qt[i] = q[i] + hs * k3[i]
        unicycle_rhs(qt, u, m, J, L, k4)
        for i in range(5):
            q[i] += hs / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@jit
def unicycle_hand(q: FloatArray, L: float, x: FloatArray) -> None:
    """Linearised state x = [s_x, s_y, sdot_x, sdot_y] of the hand."""
    c = math.cos(q[2])
    s = math.sin(q[2])
    x[0] = q[0] + L * c
    x[1] = q[1] + L * s
    x[2] = q[3] * c - L * q[4] * s
    x[3] = q[3] * s + L * q[4] * c


def unicycle_from_hand(x: FloatArray, theta: float, L: float) -> FloatArray:
    """Vehicle state whose hand state is x (4,) at heading theta."""
    c, s = math.cos(theta), math.sin(theta)
    rx, ry = x[0] - L * c, x[1] - L * s
    # [sdot] = [[c, -L s], [s, L c]] [vbar, wbar]
    vb = c * x[2] + s * x[3]
    wb = (-s * x[2] + c * x[3]) / L
    return np.array([rx, ry, theta, vb, wb], dtype=np.float64)
