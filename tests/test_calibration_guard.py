"""The supervisor's gyro-calibration guard (SPIN_UP → TILT_UP only after calibration_s of "still").

A scripted sensor sequence (verification/sil.scripted_log, trial 1: lying at −π/2 with the flywheel
already at speed, so only the dwell times and the calibration can hold SPIN_UP) is replayed through
the Python controller and the exported C step with a calibration time long enough to bind (2 s):

* TILT_UP starts on the first step at which the estimator has reported the body still for
  calibration_s in a row (counted independently from the estimator's own flag);
* a body that keeps rocking (a 1.5 Hz, 0.05 rad/s pitch oscillation on the gyro: never still)
  stays in SPIN_UP;
* the C step takes the same mode sequence step by step.
"""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from controllers.estimators import Estimator, design_estimator
from controllers.supervisor import Mode, SupervisorSettings
from verification import sil
from verification.system import controller_design

CAL = 2.0   # s, longer than the dwell times (0.5 s LYING + 0.5 s SPIN_UP) and the detector's 0.25 s


@pytest.fixture(scope="module")
def design():
    return controller_design("reference")


@pytest.fixture(scope="module")
def logs(design):
    calm = sil.scripted_log(design.vehicle, seed=11).trial(1)
    rocking = sil.scripted_log(design.vehicle, seed=11).trial(1)
    t = (np.arange(rocking.steps) + 1) * design.vehicle.control_period
    rocking.gyro[:, 0, 1] += 0.05 * np.sin(2 * np.pi * 1.5 * t)
    return calm, rocking


def _still(design, log):
    est = Estimator(design_estimator(design.vehicle))
    est.reset(1)
    return np.array([bool(est.step(log.sample(k)).still[0]) for k in range(log.steps)])


def test_tilt_up_waits_for_the_calibration_time(design, logs):
    calm, rocking = logs
    dt = design.vehicle.control_period
    st = SupervisorSettings(calibration_s=CAL)
    still = _still(design, calm)
    mode = sil.replay_python(design, calm, supervisor=st).mode[:, 0]
    k_tu = int(np.flatnonzero(mode == Mode.TILT_UP)[0])
    # the step at which `still` has held for CAL in a row (t accumulated as the supervisor does)
    t, k_cal = 0.0, None
    for k, s in enumerate(still):
        t = t + dt if s else 0.0
        if t >= CAL:
            k_cal = k
            break
    assert k_cal is not None and still[:k_cal + 1].sum() > 0
    assert k_tu == k_cal                                  # the guard fires on that very step
    assert np.all(mode[:k_tu] != Mode.TILT_UP)
    # with the default 0.5 s the dwell times bind instead: TILT_UP earlier
    k_def = int(np.flatnonzero(sil.replay_python(design, calm).mode[:, 0] == Mode.TILT_UP)[0])
    assert k_def < k_tu
    # never still: never tilts up
    assert not _still(design, rocking).any()
    assert not np.any(sil.replay_python(design, rocking, supervisor=st).mode[:, 0] == Mode.TILT_UP)


@pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None, reason="needs a C compiler")
def test_c_step_takes_the_same_modes(design, logs, tmp_path):
    st = SupervisorSettings(calibration_s=CAL)
    lib = sil.build_library(sil.controller_artefact(design, supervisor=st), tmp_path, "double")
    c = sil.CController(lib)
    for log in logs:
        py = sil.replay_python(design, log, supervisor=st)
        cr = sil.replay_c(c, log)
        np.testing.assert_array_equal(cr.mode, py.mode)
        cmp = sil.compare(py, cr, rel=1e-9, abs_floor=1e-12)
        assert cmp.worst_excess <= 0, cmp
