"""Software in the loop: the exported C controller against the Python controller it was ported from.

Three pieces:

* :func:`build_library` writes the export (controllers/export.py: tiltup_params.h and the C step of
  controllers/c/) into a directory with the host helpers of ``controllers/c/tiltup_sil.c`` and
  compiles them with the system compiler, ``cc -std=c99 -Wall -Wextra -Werror -O2 -shared -fPIC``;
  :class:`CController` loads the result with ctypes (structs as numpy structured arrays whose
  sizes are checked against the library's ``tiltup_sizeof_*``, and the library's inputs hash
  against the artefact's).
* Replays (:func:`replay_python`, :func:`replay_c`): the same recorded sensor sequence
  (:class:`SensorLog`: ControlSample fields and the flywheel speed per control step) through a
  fresh Python estimator + supervisor (built by verification/system.build_system, exactly as the
  closed loop builds them) and through the C step; :func:`compare` reports the step-by-step
  command differences and the mode sequences.
* Closed loop with C in place of Python (:func:`controller_loop`): :class:`SensorTap` takes the
  estimator's slot of verification/closed_loop.ClosedLoop (it passes the ControlSample through and
  records it), :class:`ControllerDispatch` takes the supervisor's slot and routes each trial to a
  controller block — :class:`CBlock` (the C step) or :class:`PythonBlock` (Estimator then
  Supervisor) — with the same ``reset``/``step`` protocol.  Giving two trials the same seed and
  different blocks runs the C and the Python controller on identical plants and sensor noise.
"""
from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from controllers.estimators import TiltFilter, design_estimator
from controllers.export import PRECISIONS, c_files, export_controller, write_files
from controllers.supervisor import SupervisorOutput, SupervisorSettings
from plants.checks import InputError
from plants.sensors import ControlSample
from .closed_loop import ClosedLoop, LoopSettings

__all__ = ["CFLAGS", "SilError", "controller_artefact", "build_library", "CController", "SensorLog", "Replay",
           "replay_python", "replay_c", "compare", "scripted_log", "SensorTap", "CBlock", "PythonBlock", "ControllerDispatch",
           "controller_loop"]

#: compiler flags of the issue (plus -O2); the tests add stricter warnings on top
CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2")
SIL_SOURCE = "tiltup_sil.c"


class SilError(InputError):
    """The C controller could not be built or loaded, or does not match its artefact."""


def controller_artefact(design, *, supervisor: SupervisorSettings = SupervisorSettings(),
                        tilt_filter: TiltFilter = TiltFilter.KALMAN, compensate: bool = True) -> dict:
    """The export of ``design`` with the estimator verification/system.build_system would build."""
    est = design_estimator(design.vehicle, tilt=tilt_filter, compensate=compensate)
    return export_controller(design, est, supervisor)


def build_library(artefact: dict, out_dir, precision: str = "double", *, cc: str | None = None,
                  extra_flags: Sequence[str] = ()) -> Path:
    """Write the C export of ``artefact`` into ``out_dir`` and compile it to a shared library."""
    if precision not in PRECISIONS:
        raise SilError(f"precision = {precision!r}: expected one of {PRECISIONS}")
    out = Path(out_dir)
    files = c_files(artefact, precision)
    files[SIL_SOURCE] = (resources.files("controllers") / "c" / SIL_SOURCE).read_text(encoding="utf-8")
    write_files(out, files)
    compiler = cc or os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        raise SilError("no C compiler found (set CC)")
    lib = out / f"libtiltup_{precision}.so"
    cmd = [compiler, *CFLAGS, *extra_flags, "-shared", "-fPIC", "-o", str(lib),
           str(out / "tiltup_controller.c"), str(out / SIL_SOURCE), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 or res.stderr.strip():
        raise SilError(f"{' '.join(cmd)}: exit {res.returncode}: {res.stderr.strip()}")
    return lib


def _dtypes(real):
    inp = np.dtype([("gyro", real, (3,)), ("accel", real, (3,)), ("gyro_saturated", np.int32),
                    ("accel_saturated", np.int32), ("counts", np.int32, (2,)), ("flywheel_speed", real)], align=True)
    out = np.dtype([("command", real, (3,)), ("unclipped", real, (3,)), ("x_bal", real, (6,)), ("lyapunov", real),
                    ("level", real), ("yaw_rate_command", real), ("mode", np.int32), ("status", np.int32),
                    ("switched", np.int32), ("accel_rejected", np.int32)], align=True)
    return inp, out


class CController:
    """The compiled C step, loaded with ctypes (one state struct per trial, allocated here)."""

    def __init__(self, library, artefact: dict | None = None):
        self.path = Path(library)
        try:
            self.lib = ctypes.CDLL(str(self.path))
        except OSError as exc:
            raise SilError(f"{self.path}: cannot load: {exc}") from None
        L = self.lib
        for name in ("tiltup_sizeof_state", "tiltup_sizeof_input", "tiltup_sizeof_output", "tiltup_sizeof_real"):
            getattr(L, name).restype = ctypes.c_size_t
        L.tiltup_inputs_hash.restype = ctypes.c_char_p
        p = ctypes.c_void_p
        L.tiltup_init.argtypes = [p]
        L.tiltup_step.argtypes = [p, p, p]
        L.tiltup_step_many.argtypes = [p, p, p, ctypes.c_int32]
        L.tiltup_run.argtypes = [p, p, p, ctypes.c_int32]
        L.tiltup_bench.argtypes = [p, ctypes.c_int32, ctypes.c_int32, p, p]
        L.tiltup_bench.restype = ctypes.c_double
        rs = L.tiltup_sizeof_real()
        self.real = {4: np.float32, 8: np.float64}.get(rs)
        if self.real is None:
            raise SilError(f"{self.path}: sizeof(tiltup_real) = {rs}")
        self.precision = "float" if rs == 4 else "double"
        self.input_dtype, self.output_dtype = _dtypes(self.real)
        for what, dt, fn in (("input", self.input_dtype, L.tiltup_sizeof_input),
                             ("output", self.output_dtype, L.tiltup_sizeof_output)):
            if dt.itemsize != fn():
                raise SilError(f"{self.path}: sizeof(tiltup_{what}) = {fn()} but the loader's layout has {dt.itemsize}")
        self.state_size = int(L.tiltup_sizeof_state())
        self.inputs_hash = L.tiltup_inputs_hash().decode("ascii")
        if artefact is not None and artefact["inputs_hash"] != self.inputs_hash:
            raise SilError(f"{self.path}: built from {self.inputs_hash}, the artefact is {artefact['inputs_hash']}")
        self.states = None

    @staticmethod
    def _ptr(a: np.ndarray):
        return ctypes.c_void_p(a.ctypes.data)

    # -- batched step over trials (the closed-loop block protocol) --------------------------
    def reset(self, n: int) -> None:
        self.states = np.zeros((n, self.state_size), np.uint8)
        for i in range(n):
            self.lib.tiltup_init(self._ptr(self.states[i]))

    def step(self, inputs: np.ndarray) -> np.ndarray:
        """One control step of every trial: ``inputs`` (n,) of :attr:`input_dtype` → outputs (n,)."""
        inputs = np.ascontiguousarray(inputs, dtype=self.input_dtype)
        n = inputs.shape[0]
        if self.states is None or self.states.shape[0] != n:
            raise SilError(f"CController.step: reset({n}) first")
        out = np.zeros(n, self.output_dtype)
        self.lib.tiltup_step_many(self._ptr(self.states), self._ptr(inputs), self._ptr(out), n)
        return out

    # -- whole sequences -----------------------------------------------------------------
    def run(self, sequence: np.ndarray) -> np.ndarray:
        """A sequence (K,) of inputs through one freshly initialised controller → outputs (K,)."""
        seq = np.ascontiguousarray(sequence, dtype=self.input_dtype)
        state = np.zeros(self.state_size, np.uint8)
        out = np.zeros(seq.shape[0], self.output_dtype)
        self.lib.tiltup_run(self._ptr(state), self._ptr(seq), self._ptr(out), seq.shape[0])
        return out

    def bench(self, sequence: np.ndarray, repeats: int) -> tuple[np.ndarray, np.ndarray]:
        """(per-pass mean ns per step (repeats,), per-step ns (repeats, K)) timed in C (clock_gettime)."""
        seq = np.ascontiguousarray(sequence, dtype=self.input_dtype)
        loop = np.zeros(repeats)
        steps = np.zeros((repeats, seq.shape[0]))
        self.lib.tiltup_bench(self._ptr(seq), seq.shape[0], repeats, self._ptr(loop), self._ptr(steps))
        return loop, steps

    def inputs(self, sample: ControlSample, flywheel_speed) -> np.ndarray:
        """ControlSample (n trials) + flywheel speed (n,) → inputs (n,)."""
        n = np.asarray(sample.gyro).shape[0]
        a = np.zeros(n, self.input_dtype)
        a["gyro"] = sample.gyro
        a["accel"] = sample.accel
        a["gyro_saturated"] = np.asarray(sample.gyro_saturated, bool)
        a["accel_saturated"] = np.asarray(sample.accel_saturated, bool)
        counts = np.asarray(sample.counts)
        if np.any(np.abs(counts) > np.iinfo(np.int32).max):
            raise SilError("encoder counts beyond the firmware's int32 counters")
        a["counts"] = counts
        a["flywheel_speed"] = flywheel_speed
        return a


# --- recorded sensor sequences ------------------------------------------------------------------

class SensorLog(NamedTuple):
    """What a controller received per control step k (K steps, n trials), SI."""
    gyro: np.ndarray             #: (K, n, 3) rad/s
    accel: np.ndarray            #: (K, n, 3) m/s²
    gyro_saturated: np.ndarray   #: (K, n) bool
    accel_saturated: np.ndarray  #: (K, n) bool
    counts: np.ndarray           #: (K, n, 2) int64
    flywheel_speed: np.ndarray   #: (K, n) rad/s

    @classmethod
    def empty(cls, K: int, n: int) -> "SensorLog":
        return cls(np.zeros((K, n, 3)), np.zeros((K, n, 3)), np.zeros((K, n), bool), np.zeros((K, n), bool),
                   np.zeros((K, n, 2), np.int64), np.zeros((K, n)))

    def sample(self, k: int, trials=slice(None)) -> ControlSample:
        return ControlSample(self.gyro[k, trials], self.accel[k, trials], self.gyro_saturated[k, trials],
                             self.accel_saturated[k, trials], self.counts[k, trials])

    def trial(self, i: int) -> "SensorLog":
        """Trial i alone (n = 1)."""
        return SensorLog(*(a[:, i:i + 1] for a in self))

    @property
    def steps(self) -> int:
        return self.gyro.shape[0]


class Replay(NamedTuple):
    """Controller outputs over a replayed SensorLog, (K, n, …)."""
    command: np.ndarray
    unclipped: np.ndarray
    mode: np.ndarray
    status: np.ndarray
    x_bal: np.ndarray
    lyapunov: np.ndarray
    level: np.ndarray
    switched: np.ndarray


def _empty_replay(K, n) -> Replay:
    return Replay(np.zeros((K, n, 3)), np.zeros((K, n, 3)), np.zeros((K, n), np.int8), np.zeros((K, n), np.int8),
                  np.zeros((K, n, 6)), np.zeros((K, n)), np.zeros((K, n)), np.zeros((K, n), bool))


def replay_python(design, log: SensorLog, *, supervisor: SupervisorSettings = SupervisorSettings(),
                  tilt_filter: TiltFilter = TiltFilter.KALMAN, compensate: bool = True,
                  block: "PythonBlock | None" = None) -> Replay:
    """The Python controller (fresh Estimator + Supervisor of build_system, or ``block`` reset) over ``log``."""
    K, n = log.flywheel_speed.shape
    if block is None:
        block = PythonBlock(design, supervisor=supervisor, tilt_filter=tilt_filter, compensate=compensate, n=n)
    block.reset(n)
    rep = _empty_replay(K, n)
    for k in range(K):
        out = block.step(log.sample(k), log.flywheel_speed[k])
        for name in Replay._fields:
            getattr(rep, name)[k] = getattr(out, name)
    return rep


def replay_c(controller: CController, log: SensorLog) -> Replay:
    """The C step over ``log``, each trial's sequence in one call (tiltup_run)."""
    K, n = log.flywheel_speed.shape
    rep = _empty_replay(K, n)
    for i in range(n):
        seq = np.zeros(K, controller.input_dtype)
        seq["gyro"], seq["accel"] = log.gyro[:, i], log.accel[:, i]
        seq["gyro_saturated"], seq["accel_saturated"] = log.gyro_saturated[:, i], log.accel_saturated[:, i]
        seq["counts"], seq["flywheel_speed"] = log.counts[:, i], log.flywheel_speed[:, i]
        out = controller.run(seq)
        for name in Replay._fields:
            getattr(rep, name)[:, i] = out[name]
    return rep


@dataclass(frozen=True)
class Comparison:
    """C against Python over a replay."""
    steps: int
    max_abs_error: float          #: N m, max |u_C − u_Py| over steps, trials, motors
    max_rel_error: float          #: max |u_C − u_Py| / |u_Py| over entries with |u_Py| > abs_floor
    worst_excess: float           #: max (|Δu| − (rel |u_Py| + abs_floor)); ≤ 0 means within tolerance
    mode_mismatches: int          #: steps where the modes differ
    switch_mismatches: int        #: steps where the handover flags differ
    first_mode_mismatch: int | None
    x_bal_max_abs_error: np.ndarray  #: (6,) balance-state estimate differences
    rel: float
    abs_floor: float

    @property
    def passed(self) -> bool:
        return self.worst_excess <= 0 and self.mode_mismatches == 0 and self.switch_mismatches == 0


def compare(python: Replay, c: Replay, *, rel: float, abs_floor: float) -> Comparison:
    """Commands within rel·|u_Py| + abs_floor at every step, and identical mode sequences."""
    up, uc = python.command, c.command
    d = np.abs(uc - up)
    big = np.abs(up) > abs_floor
    rel_err = float(np.max(d[big] / np.abs(up[big]))) if np.any(big) else 0.0
    mm = np.flatnonzero(np.any(python.mode != c.mode, axis=1))
    return Comparison(steps=up.shape[0], max_abs_error=float(d.max()), max_rel_error=rel_err,
                      worst_excess=float(np.max(d - (rel * np.abs(up) + abs_floor))),
                      mode_mismatches=int(mm.size), switch_mismatches=int(np.count_nonzero(python.switched != c.switched)),
                      first_mode_mismatch=int(mm[0]) if mm.size else None,
                      x_bal_max_abs_error=np.max(np.abs(c.x_bal - python.x_bal), axis=(0, 1)), rel=rel,
                      abs_floor=abs_floor)


def _smoothstep(t, t0, t1):
    """0 before t0, 1 after t1, C¹ cubic in between."""
    x = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def scripted_log(vehicle, *, seed: int = 0) -> SensorLog:
    """Three scripted 10 s sensor sequences that drive the supervisor through every mode and guard.

    Trial 0: lying at θ = +π/2 while the flywheel spins up over 1.5 s; from 2 s the body rises to the
    upright in 2.5 s while yawing at up to 5 rad/s (TILT_UP → BALANCE); balances; tips over at 6 s
    (BALANCE → FALLEN beyond 30°), lies still from 7.5 s (FALLEN → LYING → SPIN_UP → TILT_UP); a
    saturated gyro (3.00–3.02 s), a clipped accelerometer (2.5–2.6 s) and a 3 m/s² jolt (5.00–5.05 s,
    rejected) on the way.  Trial 1: lying on the other side (θ = −π/2) with the flywheel at speed,
    never rises: TILT_UP times out (FALLEN), then LYING.  Trial 2: rises as trial 0, then the yaw
    rate runs away to 15 rad/s while upright (5–5.5 s: BALANCE → FALLEN by the runaway guard, yaw brake).

    The IMU reads the kinematics of a body turning about a fixed O: ω_b = (−Ω sinθ, θ̇, Ω cosθ) and
    f = g(−sinθ, 0, cosθ) + ω̇_b × p + ω_b × (ω_b × p), with white noise of the vehicle's densities
    averaged over a control period and a constant gyro bias; the encoders count the counter-rotating
    wheels, ω_{L,R} = ∓dΩ/r − θ̇.  Seeded (numpy Generator from ``seed``).
    """
    from plants.vehicle import load_vehicle
    v = load_vehicle(vehicle)
    dt = v.control_period
    K, n = int(round(10.0 / dt)), 3
    t = (np.arange(K) + 1) * dt
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    wf_nom = v.flywheel.nominal_speed
    half = np.pi / 2
    th = np.empty((K, n))
    om = np.zeros((K, n))
    wf = np.empty((K, n))
    # trial 0: rise 2–4.5 s, hold, tip over 6–6.5 s to 0.8 rad, fall to lying by 7.5 s
    th[:, 0] = (half * (1 - _smoothstep(t, 2.0, 4.5)) + 0.8 * _smoothstep(t, 6.0, 6.5)
                + (half - 0.8) * _smoothstep(t, 6.5, 7.5)) + 0.002 * np.sin(2 * np.pi * 1.3 * t) * (t > 4.5) * (t < 6)
    om[:, 0] = 5.0 * _smoothstep(t, 1.8, 2.3) * (1 - _smoothstep(t, 4.0, 4.6))
    wf[:, 0] = wf_nom * _smoothstep(t, 0.0, 1.5)
    th[:, 1] = -half
    wf[:, 1] = wf_nom
    th[:, 2] = half * (1 - _smoothstep(t, 2.0, 4.5))
    om[:, 2] = om[:, 0] + 15.0 * _smoothstep(t, 5.0, 5.5)
    wf[:, 2] = wf[:, 0]
    thd = np.gradient(th, dt, axis=0)
    thdd = np.gradient(thd, dt, axis=0)
    omd = np.gradient(om, dt, axis=0)
    s, c = np.sin(th), np.cos(th)
    w = np.stack([-om * s, thd, om * c], axis=-1)
    wdot = np.stack([-omd * s - om * c * thd, thdd, omd * c - om * s * thd], axis=-1)
    p = np.asarray(v.imu.position, float)
    f = (v.gravity * np.stack([-s, np.zeros_like(s), c], axis=-1) + np.cross(wdot, p)
         + np.cross(w, np.cross(w, p)))
    k = v.imu.rate / v.control.rate
    sg = v.imu.gyro_noise_density * np.sqrt(v.imu.rate / k)
    sa = v.imu.accel_noise_density * np.sqrt(v.imu.rate / k)
    log = SensorLog.empty(K, n)
    log.gyro[:] = w + sg * rng.standard_normal((K, n, 3)) + np.array([0.004, -0.006, 0.003])
    log.accel[:] = f + sa * rng.standard_normal((K, n, 3))
    log.gyro_saturated[(t >= 3.0) & (t < 3.02), 0] = True
    log.accel_saturated[(t >= 2.5) & (t < 2.6), 0] = True
    log.accel[(t >= 5.0) & (t < 5.05), 0, 0] += 3.0
    d, r = v.wheels.half_track, v.wheels.radius
    # wheels relative to the chassis with O fixed: ω_L,R = ∓ dΩ/r − θ̇; counts = floor(angle · cpr / 2π)
    wl, wr = -d * om / r - thd, d * om / r - thd
    ang = np.cumsum(np.stack([wl, wr], axis=-1), axis=0) * dt
    log.counts[:] = np.floor(ang * v.encoders.counts_per_rev / (2 * np.pi)).astype(np.int64)
    log.flywheel_speed[:] = wf
    return log


# --- closed loop with the C controller --------------------------------------------------------

class SensorTap:
    """Estimator slot of ClosedLoop: passes each ControlSample through and records it."""

    def __init__(self, steps: int):
        self.steps = steps
        self.log: SensorLog | None = None
        self.k = 0

    def reset(self, n: int, *, theta0=None) -> None:
        if theta0 is not None:
            raise SilError("SensorTap: the exported controller starts unprimed (theta from the accelerometer); "
                           "theta0 must be None")
        self.log = SensorLog.empty(self.steps, n)
        self.k = 0

    def step(self, sample: ControlSample) -> ControlSample:
        lg, k = self.log, self.k
        lg.gyro[k], lg.accel[k] = sample.gyro, sample.accel
        lg.gyro_saturated[k], lg.accel_saturated[k] = sample.gyro_saturated, sample.accel_saturated
        lg.counts[k] = sample.counts
        return sample

    def record_flywheel(self, flywheel_speed) -> None:
        self.log.flywheel_speed[self.k] = flywheel_speed
        self.k += 1


class PythonBlock:
    """The Python controller as one block: Estimator.step then Supervisor.step (as in ClosedLoop)."""

    def __init__(self, design, *, supervisor: SupervisorSettings = SupervisorSettings(),
                 tilt_filter: TiltFilter = TiltFilter.KALMAN, compensate: bool = True, n: int = 1):
        self.design, self.kw = design, dict(supervisor=supervisor, tilt_filter=tilt_filter, compensate=compensate)
        self._build(n)

    def _build(self, n):
        from .system import build_system
        sysm = build_system(self.design, n=n, **self.kw)
        self.estimator, self.supervisor, self.n = sysm.estimator, sysm.supervisor, n

    def reset(self, n: int) -> None:
        if n != self.n:
            self._build(n)
        self.estimator.reset(n, theta0=None)
        self.supervisor.reset(n)

    def step(self, sample: ControlSample, flywheel_speed) -> SupervisorOutput:
        return self.supervisor.step(self.estimator.step(sample), np.asarray(flywheel_speed, float))


class CBlock:
    """The C controller as one block with the same protocol."""

    def __init__(self, controller: CController):
        self.c = controller

    def reset(self, n: int) -> None:
        self.c.reset(n)

    def step(self, sample: ControlSample, flywheel_speed) -> SupervisorOutput:
        o = self.c.step(self.c.inputs(sample, flywheel_speed))
        f = np.float64
        return SupervisorOutput(o["command"].astype(f), o["unclipped"].astype(f), o["mode"].astype(np.int8),
                                o["status"].astype(np.int8), o["x_bal"].astype(f), o["lyapunov"].astype(f),
                                o["level"].astype(f), o["switched"].astype(bool))


class ControllerDispatch:
    """Supervisor slot of ClosedLoop: trial groups → blocks; ``groups`` is [(trial indices, block)]."""

    def __init__(self, groups, tap: SensorTap):
        self.groups = [(np.asarray(idx, int), blk) for idx, blk in groups]
        self.tap = tap

    def reset(self, n: int) -> None:
        seen = np.concatenate([idx for idx, _ in self.groups])
        if np.sort(seen).tolist() != list(range(n)):
            raise SilError(f"ControllerDispatch: the groups cover trials {sorted(seen.tolist())}, need 0..{n - 1} once")
        for idx, blk in self.groups:
            blk.reset(idx.size)
        self.n = n

    def step(self, sample: ControlSample, flywheel_speed) -> SupervisorOutput:
        n = self.n
        self.tap.record_flywheel(flywheel_speed)
        out = SupervisorOutput(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, np.int8), np.zeros(n, np.int8),
                               np.zeros((n, 6)), np.zeros(n), np.zeros(n), np.zeros(n, bool))
        for idx, blk in self.groups:
            sub = ControlSample(*(np.asarray(a)[idx] for a in sample))
            o = blk.step(sub, np.asarray(flywheel_speed)[idx])
            for name in SupervisorOutput._fields:
                getattr(out, name)[idx] = getattr(o, name)
        return out


def controller_loop(design, groups, *, n: int, loop: LoopSettings = LoopSettings(), **system_kw):
    """ClosedLoop of ``n`` trials with the controller of each trial group replaced by its block.

    Returns (loop, tap): run it with ``loop.run(x0, rngs)``; ``tap.log`` then holds every trial's
    sensor sequence.  ``system_kw`` goes to build_system (plant model, delays, sensor errors).
    """
    from .system import build_system
    base = build_system(design, n=n, loop=loop, **system_kw)
    steps = int(round(loop.duration / design.vehicle.control_period))
    tap = SensorTap(steps)
    dispatch = ControllerDispatch(groups, tap)
    cl = ClosedLoop(base.plant, tap, dispatch, loop)
    cl.delay = base.delay
    return cl, tap
