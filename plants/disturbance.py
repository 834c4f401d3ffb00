"""External disturbances on the rolling vehicle: an impulsive push on the chassis.

A push of impulse P (N s, heading-frame components) at a point p of the chassis (body frame, m)
changes the speeds instantly.  With both wheels rolling, the 9 speeds are u = T ν on the rolling
manifold (ν = (v, Ω, θ̇, ω_f), T as in plants/derive.py ``rolling_basis``), and the contact
impulses do no work along T, so projecting the impulse equations M Δu = J_pᵀ P + J_cᵀ Λ onto T gives

    (Tᵀ M T) Δν = Tᵀ J_pᵀ P

(J_p the heading-frame velocity Jacobian of the point, plants/generated/dynamics.py).  The
post-push state is again consistent with rolling (the wheel speeds follow ν).  Friction is
assumed to hold during the impulse; the plant's slip model takes over afterwards.
"""
from __future__ import annotations

import numpy as np

from . import state as S
from .checks import as_array
from .generated import dynamics as dyn
from .multibody import NUMPY, PlantModel, _pget


def _rolling_basis(p) -> np.ndarray:
    """T (n, 9, 4): u = T ν with ν = (v, Ω, θ̇, ω_f)."""
    n = p.shape[0]
    r, d = _pget(p, "r"), _pget(p, "d")
    T = np.zeros((n, 9, 4))
    T[:, 0, 0] = 1
    T[:, 4, 1] = 1
    T[:, 5, 2] = 1
    T[:, 6, 3] = 1
    # ω_L = (v − dΩ)/r − θ̇,  ω_R = (v + dΩ)/r − θ̇
    T[:, 7, 0], T[:, 7, 1], T[:, 7, 2] = 1 / r, -d / r, -1
    T[:, 8, 0], T[:, 8, 1], T[:, 8, 2] = 1 / r, d / r, -1
    return T


def push_velocity_change(x, impulse, point, model: PlantModel) -> np.ndarray:
    """Δν (n, 4) = (Δv, ΔΩ, Δθ̇, Δω_f) from impulses (n, 3) N s at body points (3,) or (n, 3) m."""
    x = as_array(x, "x", (model.n, S.NX))
    P = as_array(impulse, "impulse", (model.n, 3))
    pt = np.broadcast_to(as_array(point, "point"), (model.n, 3))
    th = x[:, S.THETA]
    pp = model.p.T
    M = np.stack(np.broadcast_arrays(*dyn.mass_matrix(th, pp, NUMPY)), axis=1).reshape(model.n, 9, 9)
    Jl = dyn.point_jacobian(th, pt[:, 0], pt[:, 1], pt[:, 2], pp, NUMPY)
    J = np.stack(np.broadcast_arrays(*Jl), axis=1).reshape(model.n, 3, 9)
    T = _rolling_basis(model.p)
    Mr = np.einsum("nia,nij,njb->nab", T, M, T)
    # (Tᵀ M T) Δν = Tᵀ J_pᵀ P
    rhs = np.einsum("nia,nki,nk->na", T, J, P)
    return np.linalg.solve(Mr, rhs[..., None])[..., 0]


def apply_push(x, impulse, point, model: PlantModel) -> np.ndarray:
    """State (n, 13) right after the push; rows with zero impulse are returned unchanged."""
    x = as_array(x, "x", (model.n, S.NX)).copy()
    dnu = push_velocity_change(x, impulse, point, model)
    r, d = _pget(model.p, "r"), _pget(model.p, "d")
    x[:, S.V] += dnu[:, 0]
    x[:, S.YAW_RATE] += dnu[:, 1]
    x[:, S.THETA_DOT] += dnu[:, 2]
    x[:, S.FW_SPEED] += dnu[:, 3]
    # wheel speeds follow the rolling constraint: Δω_L = (Δv − dΔΩ)/r − Δθ̇, Δω_R = (Δv + dΔΩ)/r − Δθ̇
    x[:, S.WL_SPEED] += (dnu[:, 0] - d * dnu[:, 1]) / r - dnu[:, 2]
    x[:, S.WR_SPEED] += (dnu[:, 0] + d * dnu[:, 1]) / r - dnu[:, 2]
    return x
