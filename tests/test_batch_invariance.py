"""A trial's numbers must not depend on which other trials share its batch (reproducibility).

Campaign trials run in batches whose composition depends on the batch size and the worker count;
a replay runs one trial alone.  The tilt-up is sensitive (contact, slip, guard crossings), so even
round-off that depends on the batch (BLAS kernels picked by shape) grows into a different handover
step.  Every batched block is therefore checked bit for bit: one trial alone against the same
trial as row 1 of a batch of 3 identical rows.
"""
from __future__ import annotations

import numpy as np

from controllers.balance import ScheduledLqr
from controllers.estimators import Estimator, design_estimator
from controllers.supervisor import Supervisor, SupervisorSettings
from plants import multibody as mb
from plants.scenario import resting_state
from plants.sensors import ControlSample
from verification.system import controller_design


def test_estimator_is_bitwise_batch_invariant():
    d = design_estimator("reference")
    rng = np.random.default_rng(0)
    e1, e3 = Estimator(d), Estimator(d)
    e1.reset(1)
    e3.reset(3)
    for k in range(2000):
        g = rng.normal(0, 1, 3)
        a = rng.normal([0, 0, 9.81], 0.3 if k < 500 else 3.0)
        c = rng.integers(-100, 100, 2)
        s1 = ControlSample(g[None], a[None], np.zeros(1, bool), np.zeros(1, bool), c[None])
        s3 = ControlSample(np.tile(g, (3, 1)), np.tile(a, (3, 1)), np.zeros(3, bool), np.zeros(3, bool),
                           np.tile(c, (3, 1)))
        o1, o3 = e1.step(s1), e3.step(s3)
        for f in ("theta", "theta_dot", "gyro_bias", "yaw_rate", "forward_speed"):
            assert getattr(o1, f)[0] == getattr(o3, f)[1], (k, f)


def test_plant_is_bitwise_batch_invariant():
    x0 = resting_state("reference", flywheel_speed=1047.2)
    p1 = mb.Plant(mb.PlantModel.from_vehicle("reference", 1))
    p3 = mb.Plant(mb.PlantModel.from_vehicle("reference", 3))
    p1.reset(x0[None])
    p3.reset(np.tile(x0, (3, 1)))
    for k in range(400):
        u = np.array([[-0.5 + 0.2 * np.sin(k / 30), 0.5, 0.01]])
        p1.step(u, 0.002)
        p3.step(np.tile(u, (3, 1)), 0.002)
        assert np.array_equal(p1.x[0], p3.x[1]), k


class _Est:
    pass


def test_supervisor_and_scheduled_lqr_are_bitwise_batch_invariant():
    d = controller_design("reference")
    mk = lambda: Supervisor(SupervisorSettings(), d.tiltup, ScheduledLqr(d.balance.schedule, brake_rate=0.4, dt=0.002),
                            d.handover)
    s1, s3 = mk(), mk()
    s1.reset(1)
    s3.reset(3)
    rng = np.random.default_rng(1)
    modes = set()
    for k in range(3000):
        vals = dict(theta=1.6 * np.exp(-k / 700.0) + 0.01 * rng.normal(), theta_dot=rng.normal(0, 0.1),
                    yaw_rate=2.5 + rng.normal(0, 0.1), forward_speed=rng.normal(0, 0.05), still=k < 700)
        e1, e3 = _Est(), _Est()
        for key, v in vals.items():
            setattr(e1, key, np.array([v]))
            setattr(e3, key, np.full(3, v))
        wf = 1047.0 + rng.normal()
        o1, o3 = s1.step(e1, np.array([wf])), s3.step(e3, np.full(3, wf))
        assert np.array_equal(o1.command[0], o3.command[1]) and o1.lyapunov[0] == o3.lyapunov[1], k
        modes.add(int(o1.mode[0]))
    assert 3 in modes          # the run reached BALANCE, so the LQR path was compared too
