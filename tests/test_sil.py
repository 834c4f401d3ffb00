"""Software in the loop: the exported C controller against the Python controller (issue 9).

One module-scoped closed-loop run on the nonlinear plant (reference vehicle, flywheel pre-spun, 6 s)
with two trials on identical plants and identical sensor noise (the same seed): trial 0 is controlled
by the Python estimator + supervisor, trial 1 by the compiled C step.  Then:

* the sensor sequences each controller received (ControlSample + flywheel speed) are replayed into a
  fresh Python controller and into the C step, and the commands compared step by step:
  double within 1e-9 relative with an absolute floor of 1e-12 N m (for commands near zero, where
  u = u_eq − K(x − x_eq) cancels terms of ~1 N m), float within 1e-3 relative + 2e-4 N m
  (measured: ≤ 1e-13 N m in double, ≤ 1e-4 N m in float); the mode sequences must be identical;
* a scripted sequence drives both through every mode and guard (FALLEN, timeout, clipped sensors,
  accelerometer rejection, the other side) and a second design variant (complementary filter,
  angle rule) through the same;
* the C-controlled trial passes the requirements (verification/requirements.py margins), as the
  Python-controlled one does.
"""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from controllers.estimators import TiltFilter
from controllers.supervisor import HandoverRule, Mode, SupervisorSettings
from plants.scenario import resting_state
from verification import sil
from verification.closed_loop import LoopSettings
from verification.metrics import mode_timeline, trial_metrics
from verification.requirements import Requirements, margins
from verification.system import controller_design

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None,
                                reason="needs a C compiler")

DOUBLE_TOL = dict(rel=1e-9, abs_floor=1e-12)      # N m floor
FLOAT_TOL = dict(rel=1e-3, abs_floor=2e-4)        # N m floor
STRICT = ("-Wpedantic", "-Wshadow", "-Wconversion", "-Wdouble-promotion", "-Wstrict-prototypes",
          "-Wmissing-prototypes", "-Wcast-qual", "-Wundef")
DURATION = 6.0
SEED = 2024


@pytest.fixture(scope="module")
def design():
    return controller_design("reference")


@pytest.fixture(scope="module")
def artefact(design):
    return sil.controller_artefact(design)


@pytest.fixture(scope="module")
def controllers(design, artefact, tmp_path_factory):
    root = tmp_path_factory.mktemp("sil")
    return {p: sil.CController(sil.build_library(artefact, root / p, p), artefact) for p in ("double", "float")}


@pytest.fixture(scope="module")
def run(design, controllers):
    """Trial 0: Python controller; trial 1: C (double); same plant, same noise."""
    v = design.vehicle
    loop, tap = sil.controller_loop(design, [([0], sil.PythonBlock(design)), ([1], sil.CBlock(controllers["double"]))],
                                    n=2, loop=LoopSettings(duration=DURATION))
    x0 = np.repeat(resting_state(v, flywheel_speed=v.flywheel.nominal_speed)[None], 2, axis=0)
    rngs = [np.random.default_rng(np.random.SeedSequence(SEED)) for _ in range(2)]
    log = loop.run(x0, rngs)
    return log, tap.log


@pytest.fixture(scope="module")
def replays(design, run, controllers):
    """Each trial's recorded sensors through a fresh Python controller (n = 1, as in the loop) and the C step."""
    _, slog = run
    out = {}
    for i in (0, 1):
        tr = slog.trial(i)
        out[i] = {"python": sil.replay_python(design, tr), "double": sil.replay_c(controllers["double"], tr),
                  "float": sil.replay_c(controllers["float"], tr)}
    return out


@pytest.fixture(scope="module")
def scripted(design):
    return sil.scripted_log(design.vehicle, seed=3)


def _modes(rep, i=0):
    m = rep.mode[:, i]
    return [int(m[0])] + [int(x) for x in m[np.flatnonzero(np.diff(m)) + 1]]


def test_library_matches_its_artefact(controllers, artefact):
    for prec, c in controllers.items():
        assert c.precision == prec
        assert c.inputs_hash == artefact["inputs_hash"]
        assert c.input_dtype.itemsize == c.lib.tiltup_sizeof_input()


def test_recorded_sensors_reproduce_the_python_loop(run, replays):
    """The tap records exactly what the controller got: replaying it reproduces the logged commands bit for bit."""
    log, _ = run
    py = replays[0]["python"]
    np.testing.assert_array_equal(py.command[:, 0], log.command[:, 0])
    np.testing.assert_array_equal(py.mode[:, 0], log.mode[:, 0])
    np.testing.assert_array_equal(py.x_bal[:, 0], log.x_bal_hat[:, 0])


@pytest.mark.parametrize("trial", [0, 1])
def test_c_double_matches_python_step_by_step(replays, trial):
    r = replays[trial]
    cmp = sil.compare(r["python"], r["double"], **DOUBLE_TOL)
    assert cmp.mode_mismatches == 0 and cmp.switch_mismatches == 0
    assert cmp.worst_excess <= 0, cmp
    assert cmp.max_abs_error < 1e-12
    assert np.all(cmp.x_bal_max_abs_error < 1e-12)
    # the run covers the handover: the whole mode sequence, one switch
    assert _modes(r["python"]) == [Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE]
    assert int(r["double"].switched.sum()) == 1
    np.testing.assert_array_equal(r["python"].status, r["double"].status)


@pytest.mark.parametrize("trial", [0, 1])
def test_c_float_matches_python_within_stated_tolerance(replays, trial):
    r = replays[trial]
    cmp = sil.compare(r["python"], r["float"], **FLOAT_TOL)
    assert cmp.passed, cmp
    # float really is float (not silently double)
    assert cmp.max_abs_error > 1e-9


def test_scripted_sequence_every_mode_and_guard(design, controllers, scripted):
    block = sil.PythonBlock(design, n=3)
    py = sil.replay_python(design, scripted, block=block)
    for prec, tol in (("double", DOUBLE_TOL), ("float", FLOAT_TOL)):
        c = sil.replay_c(controllers[prec], scripted)
        cmp = sil.compare(py, c, **tol)
        assert cmp.passed, (prec, cmp)
        np.testing.assert_array_equal(py.mode, c.mode)
    L, S, T, B, F = Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE, Mode.FALLEN
    assert _modes(py, 0) == [L, S, T, B, F, L, S, T]        # rise, balance, fall, lie still, start again
    assert _modes(py, 1) == [L, S, T, F, L]                 # tilt-up timeout on the other side
    assert _modes(py, 2) == [L, S, T, B, F]                 # runaway yaw rate while balancing
    assert np.any(np.abs(c.command[py.mode[:, 2] == F, 2, :2]) > 0.1)   # the yaw brake acts
    # the fallback paths ran: the clipped accelerometer and gyro, the jolt
    fb = block.estimator.fallbacks
    assert fb["gyro_saturated"][0] > 0 and fb["accel_rejected"][0] > fb["gyro_saturated"][0]
    out = controllers["double"].run(np.zeros(0, controllers["double"].input_dtype))
    assert out.shape == (0,)


def test_variant_complementary_filter_and_angle_rule(design, scripted, tmp_path):
    sup = SupervisorSettings(handover_rule=HandoverRule.ANGLE)
    art = sil.controller_artefact(design, supervisor=sup, tilt_filter=TiltFilter.COMPLEMENTARY)
    c = sil.CController(sil.build_library(art, tmp_path, "double", extra_flags=STRICT), art)
    log = scripted.trial(0)
    py = sil.replay_python(design, log, supervisor=sup, tilt_filter=TiltFilter.COMPLEMENTARY)
    cmp = sil.compare(py, sil.replay_c(c, log), **DOUBLE_TOL)
    assert cmp.passed, cmp
    assert Mode.BALANCE in _modes(py) and Mode.FALLEN in _modes(py)


def test_closed_loop_with_c_controller_passes_the_requirements(design, run):
    log, _ = run
    v = design.vehicle
    req = Requirements()
    sup = SupervisorSettings()
    m = {i: trial_metrics(log, i, req, torque_limit=v.motors.wheel.torque_limit,
                          torque_rate_limit=sup.torque_rate_limit) for i in (0, 1)}
    mg = {i: margins(m[i], req) for i in (0, 1)}
    # stands up, hands over once, balances without falling
    assert m[1]["handover_count"] == 1 and m[1]["fell_in_balance"] == 0
    assert [md for _, md in mode_timeline(log, 1)] == [Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE]
    # every applicable margin >= 0 (the same requirements as the Python-controlled trial)
    for name, val in mg[1].items():
        assert val is None or val >= 0, (name, val)
    # the C-controlled trial and the Python-controlled one (same plant, same noise) agree
    assert mode_timeline(log, 0) == mode_timeline(log, 1)
    for name in mg[0]:
        assert mg[0][name] == pytest.approx(mg[1][name], abs=1e-3), name


@pytest.mark.parametrize("variant", ["kalman-double", "kalman-float", "cf-encoder-accel-float"])
def test_exported_c_compiles_warning_free_with_strict_flags(design, artefact, tmp_path, variant):
    """The firmware files alone (no host helpers), with the issue's flags and stricter ones; no heap, no
    mutable globals (nm: no data/bss symbols, no malloc)."""
    from controllers.estimators import design_estimator
    from controllers.export import c_files, export_controller, write_files
    art = artefact
    if variant.startswith("cf"):
        est = design_estimator(design.vehicle, tilt=TiltFilter.COMPLEMENTARY, encoder_accel=True)
        art = export_controller(design, est, SupervisorSettings())
    prec = variant.rsplit("-", 1)[1]
    write_files(tmp_path, c_files(art, prec))
    obj = tmp_path / "tiltup_controller.o"
    cc = shutil.which("gcc") or shutil.which("cc")
    res = subprocess.run([cc, *sil.CFLAGS, *STRICT, "-c", "-o", str(obj), str(tmp_path / "tiltup_controller.c")],
                         capture_output=True, text=True)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    if shutil.which("nm"):
        lines = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout.splitlines()
        syms = {(p[-2], p[-1]) for p in (ln.split() for ln in lines) if len(p) >= 2}
        assert not {(k, n) for k, n in syms if k in "BbDdCGgSs"}, syms          # no mutable data
        undefined = {n for k, n in syms if k == "U"}
        assert undefined <= {"sin", "cos", "atan2", "sqrt", "tanh", "fabs", "sinf", "cosf", "atan2f", "sqrtf",
                             "tanhf", "fabsf", "sincos", "sincosf"}, undefined    # libm only: no malloc
