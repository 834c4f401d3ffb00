"""Build the per-trial linear MPC of the balance phase at a scheduled operating point.

:func:`mpc_factory` returns ``make(yaw_rate, flywheel_speed) -> LinearMpc``: the vehicle is
linearised at the steady spinning upright (plants/linearise.py) and the MPC of controllers/mpc.py is
set up there (OSQP set up once per operating point; updated and warm-started every step).  The MPC's
stage weights are the balance design's Bryson weights, so with no constraint active its first move
is the scheduled LQR's at that node (tests/test_mpc.py checks MPC = LQR).
"""
from __future__ import annotations

from controllers.mpc import LinearMpc, MpcSettings
from plants.linearise import linearise, operating_point
from plants.vehicle import load_vehicle

__all__ = ["mpc_factory"]


def mpc_factory(vehicle, balance_design=None, settings: MpcSettings | None = None):
    v = load_vehicle(vehicle)
    if settings is None:
        # the balance design's Bryson weights (controllers/design.py), so MPC = LQR when unconstrained
        sm = None if balance_design is None else balance_design.state_max
        im = None if balance_design is None else balance_design.input_max
        settings = MpcSettings(bryson_state_max=None if sm is None else tuple(float(x) for x in sm),
                               bryson_input_max=None if im is None else tuple(float(x) for x in im))

    def make(yaw_rate: float, flywheel_speed: float) -> LinearMpc:
        lm = linearise(v, operating_point(v, float(yaw_rate), float(flywheel_speed)))
        mpc = LinearMpc.for_vehicle(v, lm, settings)
        mpc.reset()
        return mpc

    return make
