"""The verified handover set: a sublevel set of the balance LQR's Lyapunov function.

At each yaw-rate node Ω_j of the gain schedule (flywheel at its nominal speed) the balance loop
is the discrete linearisation x̃⁺ = A x̃ + B ũ with the saturated LQR ũ = sat(u_eq − K x̃) − u_eq
(sign convention of controllers/lqr.py).  Its Lyapunov function is V(x̃) = x̃ᵀ S x̃ with S the
DARE solution; without saturation V(x̃⁺) − V(x̃) = −x̃ᵀ(Q + KᵀRK)x̃ < 0.  The handover set is

    E_j = {x̃ : x̃ᵀ S_j x̃ ≤ ρ_j}

with ρ_j the largest value for which

1. the set lies inside |θ̃| < θ_max = :data:`HANDOVER_THETA_MAX` (9°): the largest |θ̃| on the
   ellipsoid is √(ρ (S⁻¹)_θθ), so ρ ≤ ρ_θ = θ_max² / (S⁻¹)_θθ (closed form), and
2. V decreases under saturation on sampled states: for N states drawn uniformly in E_j (uniform
   direction z/|z| mapped through S^{-1/2}, radius ρ^{1/2} w^{1/n}), V(x̃⁺) < V(x̃); ρ is found by
   bisection (V decreasing on the samples is monotone in ρ only approximately, so the bisection
   keeps the largest ρ whose whole sample passes).

The samples come from a seeded Generator, so the set is reproducible.  Between nodes, S and ρ
are interpolated linearly in Ω with ρ taken as the smaller neighbour's (conservative).

The guard is evaluated on the *estimated* balance state relative to the incoming controller's
reference (which starts at the current position, yaw rate and flywheel speed: bumpless), so in
practice it measures θ − θ_eq, v and θ̇ together, not the angle alone.  Because it reads the
estimate, the true state at the switch is the estimate plus its error, and during the fast rise
the tilt estimate lags (0.4–0.75° at the switch in the trials below).  So θ_max is
the 10° bound of the balance linearisation (:data:`LINEARISATION_BOUND`, also the campaigns'
tilt bound) less :data:`ESTIMATE_ALLOWANCE` = 1°, the error the estimator is verified to stay
within at the switch (the campaigns' ``estimation_error`` requirement): with the set reaching
10°, switches on the set's edge put the true θ at 10.0–10.3° (14 of 1,000 default-campaign trials
failed the tilt bound at the switch instant alone).
(θ_eq = 0 at every node of the reference vehicle's schedule.)

References: Khalil, *Nonlinear Systems*, 3rd ed., §8.2 (estimating the region of attraction by
Lyapunov sublevel sets); Hu & Lin, *Control Systems with Actuator Saturation*, 2001.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from plants.checks import InputError, as_array

__all__ = ["HandoverSet", "verify_level", "largest_level", "design_handover_set", "HANDOVER_THETA_MAX",
           "LINEARISATION_BOUND", "ESTIMATE_ALLOWANCE"]

THETA = 1   # index of θ in the balance state (plants/linearise.py)

LINEARISATION_BOUND = math.radians(10.0)   #: rad, |θ| below which the balance plant is linearised and verified
ESTIMATE_ALLOWANCE = math.radians(1.0)     #: rad, room left for the tilt estimate's error at the switch
HANDOVER_THETA_MAX = LINEARISATION_BOUND - ESTIMATE_ALLOWANCE   #: rad, |θ̃| bound of the handover set (9°)


class LevelCheck(NamedTuple):
    rho: float                 #: the level checked
    samples: int               #: states sampled
    violations: int            #: samples where V did not decrease
    worst_ratio: float         #: max V(x⁺)/V(x) over the sample


def _sample_ellipsoid(S, rho, n, rng):
    nx = S.shape[0]
    z = rng.standard_normal((n, nx))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    radius = rng.random(n) ** (1.0 / nx)
    # x = √ρ r L⁻ᵀ z with S = L Lᵀ, so xᵀ S x = ρ r²
    L = np.linalg.cholesky(S)
    return math.sqrt(rho) * radius[:, None] * np.linalg.solve(L.T, z.T).T


def verify_level(A, B, K, S, u_eq, u_max, rho, *, samples=4000, rng=None) -> LevelCheck:
    """Check V(x̃⁺) < V(x̃) under the saturated LQR on states sampled uniformly in {V ≤ ρ}."""
    rng = np.random.default_rng(np.random.SeedSequence(20261215)) if rng is None else rng
    x = _sample_ellipsoid(S, rho, samples, rng)
    u = np.clip(u_eq - x @ K.T, -u_max, u_max) - u_eq
    # x̃⁺ = A x̃ + B ũ
    xp = x @ A.T + u @ B.T
    V = np.einsum("ni,ij,nj->n", x, S, x)
    Vp = np.einsum("ni,ij,nj->n", xp, S, xp)
    ok = Vp < V
    return LevelCheck(float(rho), samples, int(np.count_nonzero(~ok)), float(np.max(Vp / V)))


def largest_level(A, B, K, S, u_eq, u_max, *, theta_max=HANDOVER_THETA_MAX, samples=4000, seed=20261215,
                  iterations=30) -> tuple[float, float]:
    """(ρ, ρ_θ): the largest verified level and the closed-form angle bound (module docstring)."""
    Sinv = np.linalg.inv(S)
    # max θ on {xᵀSx = ρ} is √(ρ (S⁻¹)_θθ)
    rho_theta = theta_max ** 2 / Sinv[THETA, THETA]
    rng_seed = np.random.SeedSequence(seed)
    check = lambda r: verify_level(A, B, K, S, u_eq, u_max, r, samples=samples,
                                   rng=np.random.default_rng(rng_seed)).violations == 0
    if check(rho_theta):
        return rho_theta, rho_theta
    lo, hi = 0.0, rho_theta
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if check(mid):
            lo = mid
        else:
            hi = mid
    return lo, rho_theta


@dataclass(frozen=True)
class HandoverSet:
    """{x̃ᵀ S(Ω) x̃ ≤ ρ(Ω)} over the schedule's yaw-rate nodes (flywheel at nominal speed)."""
    yaw_rate: np.ndarray      #: (m,) rad/s, nodes (ascending)
    S: np.ndarray             #: (m, nx, nx), Lyapunov matrices (balance-state units)
    rho: np.ndarray           #: (m,) 1, verified levels
    rho_theta: np.ndarray     #: (m,) 1, the |θ| < θ_max bound of each level
    theta_max: float          #: rad

    def __post_init__(self):
        m = self.yaw_rate.shape[0]
        if self.S.shape[0] != m or self.rho.shape != (m,):
            raise InputError(f"HandoverSet: {m} nodes but S {self.S.shape}, rho {self.rho.shape}")
        if not np.all(np.diff(self.yaw_rate) > 0):
            raise InputError("HandoverSet.yaw_rate: nodes must be strictly ascending")

    def _weights(self, yaw_rate):
        om = np.clip(yaw_rate, self.yaw_rate[0], self.yaw_rate[-1])
        j = np.clip(np.searchsorted(self.yaw_rate, om, side="right") - 1, 0, max(len(self.yaw_rate) - 2, 0))
        if len(self.yaw_rate) == 1:
            return j, j, np.zeros_like(om)
        w = (om - self.yaw_rate[j]) / (self.yaw_rate[j + 1] - self.yaw_rate[j])
        return j, j + 1, w

    def value(self, x_tilde, yaw_rate) -> tuple[np.ndarray, np.ndarray]:
        """(V, ρ) for deviations x̃ (n, nx) at yaw rates (n,): V = x̃ᵀ S x̃, S and ρ interpolated in Ω."""
        x = np.asarray(x_tilde, float)
        j0, j1, w = self._weights(np.asarray(yaw_rate, float))
        Sj = (1 - w)[:, None, None] * self.S[j0] + w[:, None, None] * self.S[j1]
        V = np.einsum("ni,nij,nj->n", x, Sj, x)
        return V, np.minimum(self.rho[j0], self.rho[j1])

    def contains(self, x_tilde, yaw_rate) -> np.ndarray:
        V, rho = self.value(x_tilde, yaw_rate)
        return V <= rho

    def to_dict(self) -> dict:
        return {"yaw_rate_rad_s": self.yaw_rate.tolist(), "S": self.S.tolist(), "rho": self.rho.tolist(),
                "rho_theta": self.rho_theta.tolist(), "theta_max_rad": self.theta_max}

    @classmethod
    def from_dict(cls, d) -> "HandoverSet":
        return cls(np.asarray(d["yaw_rate_rad_s"], float), np.asarray(d["S"], float), np.asarray(d["rho"], float),
                   np.asarray(d["rho_theta"], float), float(d["theta_max_rad"]))


def design_handover_set(models, *, u_max, theta_max=HANDOVER_THETA_MAX, samples=4000, seed=20261215) -> HandoverSet:
    """The handover set from per-node designs ``models``: a sequence of (yaw_rate, A, B, K, S, u_eq)."""
    rows = []
    for om, A, B, K, S, u_eq in models:
        A, B, K, S = (as_array(m, name) for m, name in ((A, "A"), (B, "B"), (K, "K"), (S, "S")))
        nx = S.shape[0]
        # the balance block of a delay-augmented design (the delayed inputs are not in the guard)
        A, B, K, S = A[:nx, :nx], B[:nx], K[:, :nx], S
        rho, rho_th = largest_level(A, B, K, S, np.asarray(u_eq, float), np.asarray(u_max, float),
                                    theta_max=theta_max, samples=samples, seed=seed)
        rows.append((om, S, rho, rho_th))
    rows.sort(key=lambda r: r[0])
    return HandoverSet(np.array([r[0] for r in rows]), np.stack([r[1] for r in rows]),
                       np.array([r[2] for r in rows]), np.array([r[3] for r in rows]), float(theta_max))
