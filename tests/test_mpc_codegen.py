"""Software-in-the-loop test of the MPC exported as OSQP-generated embedded C (controllers/mpc_codegen.py).

The generated solver and our C99 step are compiled with the system compiler (our files with
-std=c99 -Wall -Wextra -Werror), loaded through ctypes and driven with the same closed-loop state
sequence as the Python LinearMpc: the commands agree within 1e-9 relative in double (the same
ADMM iterations in the same order: identical status and iteration counts), within a stated
tolerance in float (1e-4 N m), and a failed solve falls back to the same saturated LQR in both.  Then the
C controller alone closes the loop and meets the limits.
"""
from __future__ import annotations

import numpy as np
import pytest

from controllers import mpc as M
from controllers import mpc_codegen as CG
from plants.linearise import linearise

VEH = "reference"
BRYSON = (1.0, 0.1, 0.5, 1.0, 1.0, 100.0)

pytestmark = pytest.mark.skipif(CG.compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def model():
    return M.DiscreteLinearModel.from_linearisation(linearise(VEH, None, delay_samples=0))


def make(model, form=None, **osqp):
    kw = {} if form is None else {"formulation": form}
    return M.LinearMpc.for_vehicle(VEH, model, M.MpcSettings(horizon=30, bryson_state_max=BRYSON, osqp=osqp, **kw))


def start(model):
    x = model.x_eq.copy()
    x[model.state_index("theta")] = 0.3      # saturates the wheel torques and the soft tilt bound
    x[model.state_index("theta_dot")] = 0.5
    return x


def plant(model, x, u):
    return model.x_eq + model.A @ (x - model.x_eq) + model.B @ (u - model.u_eq)


def compare(py, c, model, steps, drive="python", x_ref=None):
    """Both controllers see the same states; the plant is driven by ``drive``'s command."""
    x = start(model)
    py.reset()
    c.reset()
    rows = []
    for _ in range(steps):
        a, b = py.step(x, x_ref=x_ref), c.step(x, x_ref=x_ref)
        rows.append((a, b))
        x = plant(model, x, a.u if drive == "python" else b.u)
    return rows


@pytest.mark.parametrize("form", list(M.Formulation), ids=lambda f: f.value)
def test_c_double_equals_python(model, form, tmp_path):
    py = make(model, form)
    c = CG.compile_mpc(py, tmp_path, precision="double")
    rows = compare(py, c, model, 300)
    assert sum(a.status is M.SolverStatus.OSQP_SOLVED for a, _ in rows) > 250
    assert any(np.any(np.isclose(np.abs(a.u[:2]), 1.2, rtol=1e-6)) for a, _ in rows), "constraints should be active"
    for a, b in rows:
        assert a.status is b.status and a.fallback == b.fallback and a.iterations == b.iterations
        np.testing.assert_allclose(b.u, a.u, rtol=1e-9, atol=1e-9 * 1.2)
    assert c.fallbacks == py.stats.fallbacks and c.steps == py.stats.steps == 300


@pytest.mark.parametrize("form, ws", [(M.Formulation.PRESTABILISED, M.WarmStart.SHIFTED),
                                      (M.Formulation.CONDENSED, M.WarmStart.PREVIOUS)], ids=["prestab-shifted", "condensed-previous"])
def test_c_other_warm_starts_equal_python(model, form, ws, tmp_path):
    # the non-default warm start of each formulation: the same ADMM iterations in C
    py = M.LinearMpc.for_vehicle(VEH, model, M.MpcSettings(horizon=30, bryson_state_max=BRYSON, formulation=form,
                                                           warm_start=ws))
    assert py.warm_start is ws
    c = CG.compile_mpc(py, tmp_path)
    for a, b in compare(py, c, model, 150):
        assert a.status is b.status and a.iterations == b.iterations
        np.testing.assert_allclose(b.u, a.u, rtol=1e-9, atol=1e-9 * 1.2)


def test_c_reference_tracking_equals_python(model, tmp_path):
    # a constant reference (as the balance block's braking reference): s shifted, a yaw rate
    py = make(model)
    c = CG.compile_mpc(py, tmp_path)
    r = model.x_eq.copy()
    r[model.state_index("s")] = 0.2
    r[model.state_index("yaw_rate")] = 0.5
    rows = compare(py, c, model, 200, x_ref=r)
    for a, b in rows:
        assert a.status is b.status and a.iterations == b.iterations
        np.testing.assert_allclose(b.u, a.u, rtol=1e-9, atol=1e-9 * 1.2)


def test_c_float_within_tolerance(model, tmp_path):
    # float: the same ADMM iterations in single precision; the commands agree to a stated
    # tolerance, not bit for bit (a step where either falls back is compared by status only).
    py = make(model)
    c = CG.compile_mpc(py, tmp_path, precision="float")
    rows = compare(py, c, model, 300)
    both = [(a, b) for a, b in rows if not a.fallback and not b.fallback]
    assert len(both) > 250
    err = max(float(np.max(np.abs(a.u - b.u))) for a, b in both)
    # stated tolerance: 1e-4 N m (measured 6e-6 N m over this run; single precision carries ~1e-7
    # relative, amplified by the QP's conditioning)
    assert err <= 1e-4, f"float C vs double Python: {err:.3g} N m"


def test_c_fallback_equals_python_fallback(model, tmp_path):
    py = make(model, max_iter=1)
    c = CG.compile_mpc(py, tmp_path)
    rows = compare(py, c, model, 20)
    for a, b in rows:
        assert a.fallback and b.fallback and b.status is M.SolverStatus.OSQP_MAX_ITER_REACHED
        np.testing.assert_allclose(b.u, a.u, rtol=1e-12, atol=1e-12)
    assert c.fallbacks == 20 == py.stats.fallbacks


def test_c_in_the_loop_respects_limits(model, tmp_path):
    py = make(model)
    c = CG.compile_mpc(py, tmp_path)
    cons = py.qp.constraints
    x = x0 = start(model)
    c.reset()
    for _ in range(2500):                     # 5 s (the position loop's slowest pole is ~2 s)
        st = c.step(x)
        assert np.all(st.u <= cons.u_max) and np.all(st.u >= cons.u_min)
        x = plant(model, x, st.u)
        # torques hard; wheel speeds soft: within 1 % of their bound
        assert np.all(np.abs(cons.C_soft[1:] @ x) <= cons.soft_max[1:] * 1.01)
    P = py.qp.P_terminal
    assert (x - model.x_eq) @ P @ (x - model.x_eq) < 1e-2 * (x0 - model.x_eq) @ P @ (x0 - model.x_eq)
    assert c.fallbacks <= 0.01 * c.steps


def test_export_files_and_bad_arguments(model, tmp_path):
    py = make(model)
    exp = CG.export_mpc_c(py, tmp_path / "e", prefix="bal_")
    h = exp.header.read_text()
    assert "#define BAL_NX 6" in h and "u = u_eq - K (x - x_eq)" in h
    assert (exp.osqp_dir / "bal_workspace.c").exists()
    with pytest.raises(CG.CodegenError, match="precision"):
        CG.export_mpc_c(py, tmp_path / "f", precision="half")
    with pytest.raises(CG.CodegenError, match="C identifier"):
        CG.export_mpc_c(py, tmp_path / "g", prefix="1bad-")


def test_c_with_input_delay_states_equals_python(tmp_path):
    # one sample of input delay: the state carries u_{k-1} (plants.linearise.add_input_delay)
    m = M.DiscreteLinearModel.from_linearisation(linearise(VEH, None, delay_samples=1))
    py = M.LinearMpc.for_vehicle(VEH, m, M.MpcSettings(horizon=30, bryson_state_max=BRYSON))
    c = CG.compile_mpc(py, tmp_path)
    assert c.exp.nx == 9
    x = m.x_eq.copy()
    x[m.state_index("theta")] = 0.25
    py.reset()
    c.reset()
    for _ in range(100):
        a, b = py.step(x), c.step(x)
        assert a.status is b.status and a.iterations == b.iterations
        np.testing.assert_allclose(b.u, a.u, rtol=1e-9, atol=1e-9 * 1.2)
        x = m.x_eq + m.A @ (x - m.x_eq) + m.B @ (a.u - m.u_eq)
