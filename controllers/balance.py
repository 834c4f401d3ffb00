"""Balance controllers as runtime blocks: scheduled saturated LQR (batched) and linear MPC (per trial).

Both act on the balance state of plants/linearise.py,

    x_bal = [s, θ, v, θ̇, Ω, ω_f]     [m, rad, m/s, rad/s, rad/s, rad/s]

and follow the one sign convention of controllers/lqr.py, u = u_eq − K (x − x_eq).  The reference
(x_eq) of a trial is set when it enters BALANCE (:meth:`start`): the position and the flywheel speed
are held where they are and the yaw-rate reference starts at the current yaw rate (bumpless: the
incoming controller starts from the current state), then the yaw is braked to zero,

    Ω_ref ← sign(Ω_ref) max(|Ω_ref| − a_brake Δt, 0),

with the gains scheduled at (Ω_ref, ω_f,ref): K, x_eq, u_eq = schedule(Ω_ref, ω_f,ref) (bilinear
interpolation, controllers/schedule.py), x_eq's position replaced by the held position.

Protocol (shared by both): ``reset(n)``, ``start(mask, x_bal)``, ``step(x_bal) -> BalanceOutput``
(unclipped command, per-trial solver status; the supervisor clips and rate-limits).
"""
from __future__ import annotations

import enum
import math
from typing import NamedTuple, Sequence

import numpy as np

from plants.checks import InputError

__all__ = ["SolverStatus", "BalanceOutput", "ScheduledLqr", "MpcBalance"]


class SolverStatus(enum.IntEnum):
    """Per-step status of the balance controller (logged every step)."""
    OK = 0               #: LQR, or MPC solved
    FALLBACK = 1         #: MPC failed (infeasible, iteration cap, time limit, inaccurate); saturated LQR used
    INACTIVE = 2         #: not in BALANCE this step


class BalanceOutput(NamedTuple):
    command: np.ndarray      #: (n, 3) N m, unclipped
    status: np.ndarray       #: (n,) int8, SolverStatus
    x_ref: np.ndarray        #: (n, 6) reference x_eq used this step


class ScheduledLqr:
    """Gain-scheduled LQR, batched over trials."""

    def __init__(self, schedule, *, brake_rate: float, dt: float):
        if not (brake_rate > 0 and math.isfinite(brake_rate)):
            raise InputError(f"brake_rate = {brake_rate!r} rad/s²: must be > 0")
        self.schedule = schedule
        self.brake_rate = float(brake_rate)
        self.dt = float(dt)
        self.ref = None            # (n, 6): held s, Ω_ref, ω_f,ref (other entries unused)

    def reset(self, n: int) -> None:
        self.ref = np.zeros((n, 6))

    def start(self, mask, x_bal) -> None:
        self.ref[mask] = x_bal[mask]

    def _brake(self):
        om = self.ref[:, 4]
        # Ω_ref ← sign(Ω_ref) max(|Ω_ref| − a Δt, 0)
        self.ref[:, 4] = np.sign(om) * np.maximum(np.abs(om) - self.brake_rate * self.dt, 0.0)

    def reference(self):
        """(K (n,3,6), x_eq (n,6), u_eq (n,3)) at the current references."""
        K, x_eq, u_eq = self.schedule.gain(self.ref[:, 4], self.ref[:, 5])
        x_eq = np.array(x_eq, dtype=float, copy=True)
        x_eq[:, 0] = self.ref[:, 0]
        return K, x_eq, u_eq

    def step(self, x_bal, active=None) -> BalanceOutput:
        self._brake()
        K, x_eq, u_eq = self.reference()
        # u = u_eq − K (x − x_eq)
        u = u_eq - np.einsum("nij,nj->ni", K, x_bal - x_eq)
        n = x_bal.shape[0]
        status = np.full(n, SolverStatus.OK, np.int8)
        if active is not None:
            status[~active] = SolverStatus.INACTIVE
        return BalanceOutput(u, status, x_eq)


class MpcBalance:
    """Linear MPC per trial (controllers/mpc.py), re-linearised at the scheduled operating point.

    ``factory(yaw_rate, flywheel_speed)`` returns a ready ``LinearMpc`` for that operating point;
    the MPC of a trial is rebuilt only when the scheduled yaw-rate node changes (the OSQP set-up is
    kept between steps otherwise: set up once, update x₀ each step, warm start).  A failed solve
    returns the MPC's own saturated-LQR fallback and is reported as ``FALLBACK``.
    """

    def __init__(self, factory, schedule, *, brake_rate: float, dt: float, yaw_nodes: Sequence[float]):
        self.lqr = ScheduledLqr(schedule, brake_rate=brake_rate, dt=dt)
        self.factory = factory
        self.yaw_nodes = np.asarray(yaw_nodes, float)
        self.mpcs: list = []
        self.node: np.ndarray | None = None
        self.fallbacks = None

    def reset(self, n: int) -> None:
        self.lqr.reset(n)
        self.mpcs = [None] * n
        self.node = np.full(n, -1)
        self.fallbacks = np.zeros(n, np.int64)

    def start(self, mask, x_bal) -> None:
        self.lqr.start(mask, x_bal)

    def step(self, x_bal, active=None) -> BalanceOutput:
        self.lqr._brake()
        K, x_eq, u_eq = self.lqr.reference()
        n = x_bal.shape[0]
        u = u_eq - np.einsum("nij,nj->ni", K, x_bal - x_eq)
        status = np.full(n, SolverStatus.INACTIVE if active is not None else SolverStatus.OK, np.int8)
        idx = np.arange(n) if active is None else np.flatnonzero(active)
        for i in idx:
            node = int(np.argmin(np.abs(self.yaw_nodes - self.lqr.ref[i, 4])))
            if self.mpcs[i] is None or node != self.node[i]:
                self.mpcs[i] = self.factory(float(self.yaw_nodes[node]), float(self.lqr.ref[i, 5]))
                self.node[i] = node
            mpc = self.mpcs[i]
            # the MPC works in deviations from its own operating point; hold the trial's position
            xi = x_bal[i].copy()
            xi[0] -= self.lqr.ref[i, 0]
            # track the braking reference (Ω_ref between nodes), as the scheduled LQR does
            xr = x_eq[i].copy()
            xr[0] = 0.0
            res = mpc.step(xi, x_ref=xr)
            u[i] = res.u
            fb = bool(res.fallback)
            status[i] = SolverStatus.FALLBACK if fb else SolverStatus.OK
            self.fallbacks[i] += fb
        return BalanceOutput(u, status, x_eq)
