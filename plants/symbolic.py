"""The plant's dynamics as CasADi Functions, from the same generated equations as the numpy plant.

``rolling_dynamics(vehicle)`` returns ``f(x, u) -> ẋ`` for both wheels rolling without slip
(the balance and tilt-up regime), with the hull contact optional.  The linear system of
plants/multibody.py is built and solved symbolically, so Jacobians from it are exact:
``casadi.jacobian(f(x, u), x)`` is what plants/linearise.py uses, and the tilt-up trajectory
optimiser uses the same Function.  Motor torques are taken as given (no saturation inside:
optimisers and linearisation treat limits as constraints).

``ground_forces(vehicle)`` gives the wheel normal loads and ground forces of the rolling solution,
so an optimiser can impose the friction cone.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import state as S
from .generated import dynamics as dyn
from .multibody import ContactSettings, hull_corners, plant_parameters
from .vehicle import load_vehicle


class _CasadiBackend:
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)


CASADI = _CasadiBackend()
_F = [0, 1, 4, 5, 6, 7, 8]
_C = [2, 3]


def _solve_rolling(x, u, p, corners=None, contact: ContactSettings | None = None, mu=None):
    """Symbolic accelerations of the 7 free speeds, normal loads (2) and ground forces (xL, xR, y)."""
    th = x[S.THETA]
    u9 = ca.vertcat(x[S.V], x[S.VLAT], 0, 0, x[S.YAW_RATE], x[S.THETA_DOT], x[S.FW_SPEED],
                    x[S.WL_SPEED], x[S.WR_SPEED])
    pl = [p[i] for i in range(len(dyn.PARAM_NAMES))]
    Mflat = dyn.mass_matrix(th, pl, CASADI)
    M = ca.reshape(ca.vertcat(*[ca.SX(e) if not isinstance(e, ca.SX) else e for e in Mflat]), 9, 9).T
    f = ca.vertcat(*dyn.forcing(th, *[u9[i] for i in range(9)], pl, CASADI))
    if corners is not None:
        f = f + _hull_generalised_force(th, u9, pl, corners, contact, mu)
    r, d = pl[dyn.PARAM_NAMES.index("r")], pl[dyn.PARAM_NAMES.index("d")]
    tau = ca.SX.zeros(9)
    tau[7] = u[S.TAU_WL]
    tau[8] = u[S.TAU_WR]
    tau[6] = u[S.TAU_FW]
    f = f + tau
    # Contact rows (9 columns): xL, xR, y, zL, zR.
    J = ca.SX.zeros(5, 9)
    J[0, 0] = 1; J[0, 4] = -d; J[0, 5] = -r; J[0, 7] = -r
    J[1, 0] = 1; J[1, 4] = d; J[1, 5] = -r; J[1, 8] = -r
    J[2, 1] = 1; J[2, 3] = r
    J[3, 2] = 1; J[3, 3] = d
    J[4, 2] = 1; J[4, 3] = -d
    # Unknowns: u̇_F (7), λ (xL, xR, y), N (L, R).  Rows: F dynamics, C dynamics, 3 rolling rows.
    A = ca.SX.zeros(12, 12)
    b = ca.SX.zeros(12)
    A[0:7, 0:7] = M[_F, _F]
    A[7:9, 0:7] = M[_C, _F]
    A[0:7, 7:10] = -J[0:3, _F].T
    A[7:9, 7:10] = -J[0:3, _C].T
    A[7:9, 10:12] = -J[3:5, _C].T
    A[9:12, 0:7] = J[0:3, _F]
    b[0:7] = f[_F]
    b[7:9] = f[_C]
    z = ca.solve(A, b)
    return z[0:7], z[10:12], z[7:10]


def _hull_generalised_force(th, u9, pl, corners, contact, mu):
    c = contact or ContactSettings()
    r = pl[dyn.PARAM_NAMES.index("r")]
    Q = ca.SX.zeros(9)
    for px, py, pz in corners:
        h = r + dyn.point_height(th, px, py, pz, pl, CASADI)[0]
        Jl = dyn.point_jacobian(th, px, py, pz, pl, CASADI)
        J = ca.reshape(ca.vertcat(*[ca.SX(e) if not isinstance(e, ca.SX) else e for e in Jl]), 9, 3).T
        vel = J @ u9
        pen = -h
        # Smooth one-sided contact (softplus of the spring force) so gradients exist.
        k_pen = c.hull_stiffness * pen - c.hull_damping * vel[2]
        w = 2e-4 * c.hull_stiffness
        Fn = w * ca.log1p(ca.exp(k_pen / w)) * ca.if_else(pen > -1e-3, 1, 0)
        vt2 = vel[0] ** 2 + vel[1] ** 2
        scale = mu * Fn / ca.sqrt(vt2 + c.slip_velocity**2)
        F = ca.vertcat(-vel[0] * scale, -vel[1] * scale, Fn)
        Q = Q + J.T @ F
    return Q


def _xdot(x, udot_F):
    psi = x[S.YAW]
    return ca.vertcat(
        x[S.V] * ca.cos(psi) - x[S.VLAT] * ca.sin(psi),
        x[S.V] * ca.sin(psi) + x[S.VLAT] * ca.cos(psi),
        x[S.YAW_RATE], x[S.THETA_DOT], x[S.WL_SPEED], x[S.WR_SPEED], udot_F)


def rolling_dynamics(vehicle, *, hull: bool = False, contact: ContactSettings | None = None,
                     parametric: bool = False) -> ca.Function:
    """CasADi Function ``f(x[13], u[3]) -> xdot[13]`` (or ``f(x, u, p)`` if ``parametric``)."""
    v = load_vehicle(vehicle)
    x = ca.SX.sym("x", S.NX)
    u = ca.SX.sym("u", S.NU)
    p = ca.SX.sym("p", len(dyn.PARAM_NAMES)) if parametric else ca.DM(plant_parameters(v))
    corners = hull_corners(v) if hull else None
    pe = p if parametric else ca.SX(p)
    udot, N, lam = _solve_rolling(x, u, pe, corners, contact, v.ground.friction)
    xdot = _xdot(x, udot)
    args = [x, u, p] if parametric else [x, u]
    names = ["x", "u", "p"] if parametric else ["x", "u"]
    return ca.Function("rolling_dynamics", args, [xdot], names, ["xdot"])


def ground_forces(vehicle, *, hull: bool = False) -> ca.Function:
    """CasADi Function ``g(x, u) -> (normal[2], ground[3])``: wheel normal loads (N) and the ground
    forces xL, xR, lateral total (N) that rolling requires."""
    v = load_vehicle(vehicle)
    x = ca.SX.sym("x", S.NX)
    u = ca.SX.sym("u", S.NU)
    p = ca.SX(ca.DM(plant_parameters(v)))
    corners = hull_corners(v) if hull else None
    _, N, lam = _solve_rolling(x, u, p, corners, None, v.ground.friction)
    return ca.Function("ground_forces", [x, u], [N, lam], ["x", "u"], ["normal", "ground"])


def numpy_rolling(vehicle):
    """Convenience: a numpy callable x (13,), u (3,) -> ẋ (13,) through CasADi."""
    f = rolling_dynamics(vehicle)
    return lambda x, u: np.asarray(f(x, u)).ravel()
