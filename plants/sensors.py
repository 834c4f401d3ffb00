"""Sensor models: the chassis IMU (gyro + accelerometer) and the wheel encoders.

What the controllers see of the plant.  Everything is batched over Monte Carlo
trials (leading axis n) and every random draw comes from the trial's own
``numpy.random.Generator`` (one stream per trial: trial i's noise never depends
on which other trials share the batch).

Truth (:func:`imu_truth`)
-------------------------
Chassis orientation R = Rz(ψ)·Ry(θ) (plants/state.py).  In the *heading frame*
(world axes turned by ψ about z; a change of basis, not a moving frame):

    ω = (0, θ̇, Ω)                     world angular velocity
    α = dω/dt = (−Ω θ̇, θ̈, Ω̇)          world angular acceleration (the ψ̇ × term gives −Ω θ̇)
    a_O = (v̇ − Ω v_lat, v̇_lat + Ω v, 0)  O moves with Rz(ψ)(v, v_lat, 0)
    ρ = Ry(θ) p_imu                    lever arm from O to the IMU
    a_P = a_O + α × ρ + ω × (ω × ρ)    rigid-body acceleration of the IMU point
    f_b = Ry(θ)ᵀ (a_P − g⃗),  g⃗ = (0, 0, −g)       specific force, body axes
    ω_b = Ry(θ)ᵀ ω = (−Ω sinθ, θ̇, Ω cosθ)          body rate, body axes

At rest f_b = (−g sinθ, 0, g cosθ), so θ = atan2(−f_x, f_z).

Gyro (:func:`imu_step`), per sample at the IMU rate f_s (Δt = 1/f_s), per axis:

    b_rw ← b_rw + σ_rrw √Δt n₁                         rate random walk (rad/s/√s)
    b_gm ← φ b_gm + σ_bi √(1 − φ²) n₂,  φ = e^(−Δt/τ)   bias instability as Gauss–Markov, std σ_bi
    b = b_on + b_rw + b_gm                              b_on: turn-on bias, drawn at reset
    y = (1 + s) ω_b + b + N_g √f_s n₃                   N_g: noise density (rad/s/√Hz); s: scale error
    code = clip(round(y / lsb), −2^(B−1), 2^(B−1) − 1),  lsb = range / 2^(B−1)
    saturated = any axis at a rail code;  output = code · lsb

The white-noise standard deviation per sample, N √f_s, is the usual discrete
equivalent of a density N (Kalibr / MATLAB ``imuSensor`` convention).
Accelerometer: the same with f_b, a constant bias (drawn at reset, default 0:
assumed calibrated; an uncalibrated bias b_a gives a pitch error b_a/g rad that
no filter can see), N_a and its range.  The scale error s (default 0: not in the
vehicle file) is drawn at reset with std ``gyro_scale_error``.

Per-trial parameters: the noise/bias fields of :class:`ImuParams` listed in
:data:`PER_TRIAL_FIELDS` accept an (n,) array, one value per trial, so one
:class:`Imu` serves a Monte Carlo batch whose trials draw different IMUs.
Random numbers: at reset each trial's Generator gives 9 normals (turn-on bias,
accel bias, scale), then 12 per IMU sample (drawn in blocks), always in that order,
so trial i's noise depends only on its own Generator.

Encoders (:class:`Encoders`) count the wheel angle relative to the chassis:
counts = floor((φ − φ₀) · cpr / 2π + phase), phase ∈ [0, 1) per wheel, drawn at
reset after the IMU's power-on draws.

Control-rate samples (:class:`SensorSuite`): the IMU runs at ``vehicle.imu.rate``,
the controller at ``vehicle.control.rate`` (an integer ratio k); a control sample
averages the k IMU samples of its period, ORs their saturation flags, and reads
the encoders at the end of the period.  A closed loop calls either
``SensorSuite.step(omega (k, n, 3), f (k, n, 3), wheel_angles (n, 2))`` once per
control period, or ``Imu.step`` per IMU sample and :func:`average_samples`.  The
truths come from :func:`imu_truth` with ẋ from the plant's own derivative
(``Plant.derivative(command)[0]``, which uses the current contact modes; ẋ from
``rhs`` with both wheels forced to stick is wrong while a wheel slips).

Truth trajectories: :func:`plant_truth` runs the full multibody plant on a
scenario (the tilt-up case of issue 6); :func:`tiltup_truth` (reduced model, O
held fixed) and :func:`balancing_truth` (planar wheeled pendulum) are synthetic;
:func:`still_truth` is rest.  :func:`sense` turns any truth (t, x, ẋ at the IMU
rate) into a :class:`SensorRecord`.

Checked in tests/test_sensors.py: the specific force against second differences
of the IMU point's world position on a multibody trajectory, the body rate
against Rᵀ Ṙ, noise statistics against χ², and batch independence.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple, Sequence

import numpy as np
from scipy.integrate import cumulative_trapezoid, solve_ivp
from scipy.optimize import brentq

from .checks import InputError, as_array
from .reduced import SWITCH_ANGLE, composite_inertias, eq22_rhs
from .state import (NX, THETA, THETA_DOT, V, VLAT, WL_ANG, WL_SPEED, WR_ANG, WR_SPEED, X, Y, YAW,
                    YAW_RATE, FW_SPEED)
from .vehicle import load_vehicle

_N_NOISE = 12  # standard normals per trial per IMU sample: gyro walk, gyro GM, gyro white, accel white
_N_NOISE0 = 9  # standard normals per trial at power-on: gyro turn-on bias, accel bias, gyro scale


# --- truth -------------------------------------------------------------------------------

def imu_truth(x, xdot, position, g: float):
    """Body rate and specific force at the IMU point, from the 13-state and its derivative.

    x, xdot: (n, 13) state and time derivative (plants/state.py); position: (3,) m, IMU
    lever arm from O in body axes; g: m/s².  Returns ``(omega_body, specific_force_body)``,
    both (n, 3), in rad/s and m/s², body axes.  Equations in the module docstring.
    """
    x = as_array(x, "x", (None, NX))
    xdot = as_array(xdot, "xdot", (x.shape[0], NX))
    p = as_array(position, "position", (3,))
    g = float(g)
    if not g > 0:
        raise InputError(f"g: must be > 0, got {g}")
    th, Om, thd, v, vl = x[:, THETA], x[:, YAW_RATE], x[:, THETA_DOT], x[:, V], x[:, VLAT]
    Omd, thdd, vd, vld = xdot[:, YAW_RATE], xdot[:, THETA_DOT], xdot[:, V], xdot[:, VLAT]
    s, c = np.sin(th), np.cos(th)
    # ρ = Ry(θ) p   (heading frame)
    rho = np.stack([c * p[0] + s * p[2], np.full_like(th, p[1]), -s * p[0] + c * p[2]], axis=1)
    w = np.stack([np.zeros_like(th), thd, Om], axis=1)
    # α = (−Ω θ̇, θ̈, Ω̇)
    alpha = np.stack([-Om * thd, thdd, Omd], axis=1)
    # a_O = (v̇ − Ω v_lat, v̇_lat + Ω v, 0)
    a_o = np.stack([vd - Om * vl, vld + Om * v, np.zeros_like(th)], axis=1)
    # a_P = a_O + α × ρ + ω × (ω × ρ)
    a_p = a_o + np.cross(alpha, rho) + np.cross(w, np.cross(w, rho))
    # f = a_P − g⃗, then body axes: f_b = Ry(θ)ᵀ f
    f1, f2, f3 = a_p[:, 0], a_p[:, 1], a_p[:, 2] + g
    f_b = np.stack([c * f1 - s * f3, f2, s * f1 + c * f3], axis=1)
    omega_b = np.stack([-Om * s, thd, Om * c], axis=1)
    return omega_b, f_b


def imu_position_world(x, position) -> np.ndarray:
    """World position (n, 3) of the IMU point: (x, y, 0) + Rz(ψ)Ry(θ) p (m; O on z = 0)."""
    x = as_array(x, "x", (None, NX))
    p = as_array(position, "position", (3,))
    th, psi = x[:, THETA], x[:, YAW]
    s, c = np.sin(th), np.cos(th)
    rho_h = np.stack([c * p[0] + s * p[2], np.full_like(th, p[1]), -s * p[0] + c * p[2]], axis=1)
    cp, sp = np.cos(psi), np.sin(psi)
    return np.stack([x[:, X] + cp * rho_h[:, 0] - sp * rho_h[:, 1],
                     x[:, Y] + sp * rho_h[:, 0] + cp * rho_h[:, 1], rho_h[:, 2]], axis=1)


# --- IMU ---------------------------------------------------------------------------------

#: ImuParams fields that may be given per trial, as (n,) arrays (Monte Carlo draws them per trial).
PER_TRIAL_FIELDS = ("gyro_noise_density", "gyro_bias_instability", "accel_noise_density",
                    "gyro_bias_correlation_time", "gyro_rate_random_walk", "gyro_turn_on_bias", "accel_bias",
                    "gyro_scale_error")
_NONNEG = ("gyro_rate_random_walk", "gyro_turn_on_bias", "accel_bias", "gyro_bias_instability",
           "gyro_noise_density", "accel_noise_density", "gyro_scale_error")


@dataclass(frozen=True, eq=False)
class ImuParams:
    """IMU error model.  The first seven fields come from the vehicle file's [imu] table.

    The fields in :data:`PER_TRIAL_FIELDS` take a number (every trial) or an (n,) array (one
    value per trial, stored read-only); :attr:`n_trials` is that n (None if all are scalars).
    Position, rate, ranges and word lengths are the same for every trial of one IMU.
    """
    position: tuple[float, float, float]   #: m, lever arm from O, body axes
    rate: float                            #: Hz, sample rate
    gyro_noise_density: float              #: rad/s/√Hz, white rate noise (angle random walk)
    gyro_bias_instability: float           #: rad/s, std of the Gauss–Markov bias term
    gyro_range: float                      #: rad/s, ± full scale
    accel_noise_density: float             #: m/s²/√Hz
    accel_range: float                     #: m/s², ± full scale
    gyro_bias_correlation_time: float = 100.0   #: s, correlation time τ of the Gauss–Markov term
    gyro_rate_random_walk: float = 2.4e-6       #: rad/s/√s, bias random walk (default σ_bi/√(100 s))
    gyro_turn_on_bias: float = 8.7e-3           #: rad/s, std of the bias drawn at power-on (0.5 °/s)
    accel_bias: float = 0.0                     #: m/s², std of the constant accel bias drawn at power-on
    gyro_scale_error: float = 0.0               #: 1, std of the per-axis gyro scale-factor error s (drawn at power-on)
    gyro_bits: int = 16                         #: ADC word length (sign included)
    accel_bits: int = 16                        #: ADC word length (sign included)

    def __post_init__(self):
        p = self.position
        if len(p) != 3 or not all(math.isfinite(float(v)) for v in p):
            raise InputError(f"ImuParams.position = {p!r}: must be 3 finite numbers (m)")
        object.__setattr__(self, "position", tuple(float(v) for v in p))
        sizes = set()
        for f in fields(self):
            if f.name == "position":
                continue
            val = getattr(self, f.name)
            if f.name.endswith("_bits"):
                if isinstance(val, bool) or not isinstance(val, int) or not 2 <= val <= 32:
                    raise InputError(f"ImuParams.{f.name} = {val!r}: must be an integer in [2, 32]")
                continue
            if f.name in PER_TRIAL_FIELDS and np.ndim(val) == 1 and not isinstance(val, (str, bytes)):
                arr = np.array(val, dtype=float)
                if arr.size < 1 or not np.all(np.isfinite(arr)):
                    raise InputError(f"ImuParams.{f.name} = {val!r}: must be finite numbers, one per trial")
                bad = arr < 0 if f.name in _NONNEG else arr <= 0
                if np.any(bad):
                    raise InputError(f"ImuParams.{f.name} = {arr[bad][0]!r} (trial {int(np.argmax(bad))}): must be "
                                     f"{'>= 0' if f.name in _NONNEG else '> 0'}")
                arr.setflags(write=False)
                object.__setattr__(self, f.name, arr)
                sizes.add(arr.size)
                continue
            if isinstance(val, bool) or not (isinstance(val, (int, float, np.floating, np.integer))
                                             and math.isfinite(val)):
                raise InputError(f"ImuParams.{f.name} = {val!r}: must be a finite number"
                                 + (" or an (n,) array" if f.name in PER_TRIAL_FIELDS else ""))
            if (val < 0) if f.name in _NONNEG else (val <= 0):
                raise InputError(f"ImuParams.{f.name} = {val!r}: must be {'>= 0' if f.name in _NONNEG else '> 0'}")
            object.__setattr__(self, f.name, float(val))
        if len(sizes) > 1:
            raise InputError(f"ImuParams: per-trial fields have different lengths {sorted(sizes)}")
        object.__setattr__(self, "_n_trials", sizes.pop() if sizes else None)

    @property
    def n_trials(self) -> int | None:
        """Number of trials the per-trial arrays describe, or None when every field is a scalar."""
        return self._n_trials

    def column(self, name: str) -> np.ndarray:
        """Field ``name`` as a (1, 1) or (n, 1) array, to broadcast against (n, 3) samples."""
        return np.reshape(np.asarray(getattr(self, name), dtype=float), (-1, 1))

    def scalar(self, name: str) -> float:
        """Field ``name`` as one float; InputError if it is given per trial."""
        val = getattr(self, name)
        if np.ndim(val):
            raise InputError(f"ImuParams.{name}: given per trial; a design needs one nominal value "
                             f"(pass nominal ImuParams to the design function)")
        return float(val)

    @classmethod
    def from_vehicle(cls, vehicle, **overrides) -> "ImuParams":
        """The vehicle file's [imu] table plus defaults for what it does not give; overrides win."""
        v = load_vehicle(vehicle)
        base = {f.name: getattr(v.imu, f.name) for f in fields(v.imu)}
        unknown = set(overrides) - {f.name for f in fields(cls)}
        if unknown:
            raise InputError(f"ImuParams: unknown field(s) {', '.join(sorted(unknown))}")
        return cls(**{**base, **overrides})

    @property
    def dt(self) -> float:
        """s, one IMU sample."""
        return 1.0 / self.rate

    @property
    def gyro_lsb(self) -> float:
        """rad/s per count."""
        return self.gyro_range / 2 ** (self.gyro_bits - 1)

    @property
    def accel_lsb(self) -> float:
        """m/s² per count."""
        return self.accel_range / 2 ** (self.accel_bits - 1)

    @property
    def gyro_sample_std(self):
        """rad/s, white-noise standard deviation of one sample, N_g √f_s (float or (n,))."""
        return self.gyro_noise_density * math.sqrt(self.rate)

    @property
    def accel_sample_std(self):
        """m/s², white-noise standard deviation of one sample, N_a √f_s (float or (n,))."""
        return self.accel_noise_density * math.sqrt(self.rate)

    @property
    def gyro_bias_psd(self):
        """rad²/s³, low-frequency PSD of the bias drift: σ_rrw² + 2 σ_bi² / τ (float or (n,))."""
        return self.gyro_rate_random_walk ** 2 + 2 * self.gyro_bias_instability ** 2 / self.gyro_bias_correlation_time


class ImuSample(NamedTuple):
    """One IMU sample for n trials."""
    gyro: np.ndarray             #: (n, 3) rad/s, body axes, quantised
    accel: np.ndarray            #: (n, 3) m/s², specific force, body axes, quantised
    gyro_saturated: np.ndarray   #: (n,) bool, some gyro axis at a rail code
    accel_saturated: np.ndarray  #: (n,) bool, some accel axis at a rail code


class ImuState(NamedTuple):
    """Hidden (truth-side) state of the IMU error model, per trial."""
    gyro_turn_on: np.ndarray     #: (n, 3) rad/s
    gyro_scale: np.ndarray       #: (n, 3) 1, scale-factor error s per axis
    gyro_walk: np.ndarray        #: (n, 3) rad/s
    gyro_markov: np.ndarray      #: (n, 3) rad/s
    accel_bias: np.ndarray       #: (n, 3) m/s²

    @property
    def gyro_bias(self) -> np.ndarray:
        """(n, 3) rad/s, total gyro bias."""
        return self.gyro_turn_on + self.gyro_walk + self.gyro_markov


def _quantise(value, lsb, bits):
    top = 2 ** (bits - 1)
    # code = clip(round(y / lsb), −2^(B−1), 2^(B−1) − 1)
    code = np.clip(np.rint(value / lsb), -top, top - 1)
    saturated = np.any((code <= -top) | (code >= top - 1), axis=-1)
    return code * lsb, saturated


def _check_trials(params: ImuParams, n: int) -> None:
    if params.n_trials is not None and params.n_trials != n:
        raise InputError(f"ImuParams: per-trial fields describe {params.n_trials} trials, the batch has {n}")


def imu_initial_state(noise0, params: ImuParams) -> ImuState:
    """Power-on state from (n, 9) standard normals (gyro turn-on bias, accel bias, gyro scale)."""
    noise0 = as_array(noise0, "noise0", (None, _N_NOISE0))
    _check_trials(params, noise0.shape[0])
    z = np.zeros((noise0.shape[0], 3))
    # b_on = σ_on n ;  b_a = σ_a n ;  s = σ_s n   (per trial: σ may be an (n,) array)
    return ImuState(params.column("gyro_turn_on_bias") * noise0[:, 0:3],
                    params.column("gyro_scale_error") * noise0[:, 6:9], z.copy(), z.copy(),
                    params.column("accel_bias") * noise0[:, 3:6])


def imu_step(state: ImuState, omega_true, f_true, noise, params: ImuParams):
    """Pure IMU step: ``(state, sample)`` from true rate/specific force (n, 3) and (n, 12) normals.

    ``noise`` columns: 0–2 bias random walk, 3–5 Gauss–Markov, 6–8 gyro white, 9–11 accel white.
    """
    dt = params.dt
    col = params.column   # (1, 1) or (n, 1): per-trial parameters broadcast over the 3 axes
    phi = np.exp(-dt / col("gyro_bias_correlation_time"))
    # b_rw ← b_rw + σ_rrw √Δt n₁
    walk = state.gyro_walk + col("gyro_rate_random_walk") * math.sqrt(dt) * noise[:, 0:3]
    # b_gm ← φ b_gm + σ_bi √(1 − φ²) n₂
    markov = phi * state.gyro_markov + col("gyro_bias_instability") * np.sqrt(1 - phi * phi) * noise[:, 3:6]
    new = state._replace(gyro_walk=walk, gyro_markov=markov)
    # y = (1 + s) ω + b + N_g √f_s n₃
    gyro_raw = (1.0 + state.gyro_scale) * omega_true + new.gyro_bias + col("gyro_noise_density") * math.sqrt(params.rate) * noise[:, 6:9]
    # f_m = f + b_a + N_a √f_s n₄
    accel_raw = f_true + state.accel_bias + col("accel_noise_density") * math.sqrt(params.rate) * noise[:, 9:12]
    gyro, gsat = _quantise(gyro_raw, params.gyro_lsb, params.gyro_bits)
    accel, asat = _quantise(accel_raw, params.accel_lsb, params.accel_bits)
    return new, ImuSample(gyro, accel, gsat, asat)


def trial_generators(seed, n: int) -> list[np.random.Generator]:
    """n independent Generators, one per trial, spawned from ``seed`` (int or SeedSequence)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n: must be a positive integer, got {n!r}")
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return [np.random.default_rng(s) for s in ss.spawn(int(n))]


def _as_generators(rngs) -> list[np.random.Generator]:
    if isinstance(rngs, np.random.Generator):
        return [rngs]
    rngs = list(rngs)
    if not rngs or not all(isinstance(g, np.random.Generator) for g in rngs):
        raise InputError("rngs: expected a numpy.random.Generator or a non-empty sequence of them "
                         "(one per trial; see trial_generators)")
    return rngs


class _TrialNoise:
    """Standard normals drawn block-wise from each trial's own Generator (no growth per step)."""

    def __init__(self, rngs, width: int, block: int):
        self.rngs, self.width, self.block = rngs, width, block
        self.buf = np.empty((len(rngs), block, width))
        self.i = block

    def next(self) -> np.ndarray:
        if self.i == self.block:
            for k, g in enumerate(self.rngs):
                self.buf[k] = g.standard_normal((self.block, self.width))
            self.i = 0
        out = self.buf[:, self.i, :]
        self.i += 1
        return out


class Imu:
    """Batched IMU on the chassis: ``reset(rngs)`` then ``step(omega_true, f_true)`` once per IMU sample."""

    def __init__(self, vehicle_or_params, *, block: int = 1024):
        self.params = (vehicle_or_params if isinstance(vehicle_or_params, ImuParams)
                       else ImuParams.from_vehicle(vehicle_or_params))
        self._block = int(block)
        self.state: ImuState | None = None
        self._noise: _TrialNoise | None = None

    @property
    def n(self) -> int:
        return 0 if self.state is None else self.state.gyro_turn_on.shape[0]

    @property
    def gyro_bias(self) -> np.ndarray:
        """(n, 3) rad/s, the true gyro bias after the last step (truth, for evaluation only)."""
        return self.state.gyro_bias

    def reset(self, rngs) -> None:
        """Power on: one Generator per trial (a list), or one Generator for a single trial."""
        gens = _as_generators(rngs)
        noise0 = np.stack([g.standard_normal(_N_NOISE0) for g in gens])
        self.state = imu_initial_state(noise0, self.params)
        self._noise = _TrialNoise(gens, _N_NOISE, self._block)

    def step(self, omega_true, f_true) -> ImuSample:
        if self.state is None:
            raise InputError("Imu.step: call reset(rngs) first")
        n = self.n
        w = as_array(omega_true, "omega_true", (n, 3))
        f = as_array(f_true, "f_true", (n, 3))
        self.state, sample = imu_step(self.state, w, f, self._noise.next(), self.params)
        return sample


# --- encoders ----------------------------------------------------------------------------

def encoder_counts(wheel_angles, origin, phase, counts_per_rev: int) -> np.ndarray:
    """Pure encoder read-out: counts (n, 2) int64 = floor((φ − φ₀) cpr / 2π + phase)."""
    return np.floor((wheel_angles - origin) * (counts_per_rev / (2 * math.pi)) + phase).astype(np.int64)


class Encoders:
    """The two wheel encoders (angle relative to the chassis, rad), quantised to counts."""

    def __init__(self, vehicle):
        v = load_vehicle(vehicle)
        self.counts_per_rev = int(v.encoders.counts_per_rev)
        self.origin = None
        self.phase = None

    @property
    def resolution(self) -> float:
        """rad per count."""
        return 2 * math.pi / self.counts_per_rev

    def reset(self, initial_angles, rngs=None) -> None:
        """Zero the counters at ``initial_angles`` (n, 2) rad; sub-count phase from rngs, else 0."""
        a0 = as_array(initial_angles, "initial_angles", (None, 2))
        self.origin = a0.copy()
        if rngs is None:
            self.phase = np.zeros_like(a0)
        else:
            gens = _as_generators(rngs)
            if len(gens) != a0.shape[0]:
                raise InputError(f"rngs: expected {a0.shape[0]} generators, got {len(gens)}")
            self.phase = np.stack([g.random(2) for g in gens])

    def step(self, wheel_angles) -> np.ndarray:
        if self.origin is None:
            raise InputError("Encoders.step: call reset(initial_angles) first")
        a = as_array(wheel_angles, "wheel_angles", self.origin.shape)
        return encoder_counts(a, self.origin, self.phase, self.counts_per_rev)


# --- control-rate samples ----------------------------------------------------------------

class ControlSample(NamedTuple):
    """What the estimator gets once per control period, for n trials."""
    gyro: np.ndarray             #: (n, 3) rad/s, mean of the period's IMU samples
    accel: np.ndarray            #: (n, 3) m/s², mean of the period's IMU samples
    gyro_saturated: np.ndarray   #: (n,) bool, any IMU sample of the period at a gyro rail
    accel_saturated: np.ndarray  #: (n,) bool, any IMU sample of the period at an accel rail
    counts: np.ndarray           #: (n, 2) int64, encoder counts (left, right) at the period's end


def average_samples(samples: Sequence[ImuSample], counts) -> ControlSample:
    """Average k IMU samples into one control sample; saturation flags are ORed."""
    k = len(samples)
    gyro = sum(s.gyro for s in samples) / k
    accel = sum(s.accel for s in samples) / k
    gs = np.logical_or.reduce([s.gyro_saturated for s in samples])
    as_ = np.logical_or.reduce([s.accel_saturated for s in samples])
    return ControlSample(gyro, accel, gs, as_, np.asarray(counts, dtype=np.int64))


def imu_per_control(vehicle) -> int:
    """Integer number of IMU samples per control period (InputError if not an integer)."""
    v = load_vehicle(vehicle)
    k = v.imu.rate / v.control.rate
    if abs(k - round(k)) > 1e-9:
        raise InputError(f"imu.rate / control.rate = {v.imu.rate} / {v.control.rate} = {k}: must be an integer")
    return int(round(k))


class SensorSuite:
    """IMU + encoders, producing one :class:`ControlSample` per control period."""

    def __init__(self, vehicle, imu_params: ImuParams | None = None):
        self.vehicle = load_vehicle(vehicle)
        self.imu = Imu(imu_params if imu_params is not None else self.vehicle)
        self.encoders = Encoders(self.vehicle)
        self.k = imu_per_control(self.vehicle)

    def reset(self, rngs, initial_wheel_angles) -> None:
        gens = _as_generators(rngs)
        self.imu.reset(gens)
        # Encoder phase comes from the trials' generators after the IMU's power-on draws.
        self.encoders.reset(initial_wheel_angles, gens)

    def step(self, omega_true, f_true, wheel_angles) -> ControlSample:
        """omega_true, f_true: (k, n, 3) at the period's k IMU instants; wheel_angles (n, 2) at its end."""
        n = self.imu.n
        w = as_array(omega_true, "omega_true", (self.k, n, 3))
        f = as_array(f_true, "f_true", (self.k, n, 3))
        samples = [self.imu.step(w[j], f[j]) for j in range(self.k)]
        return average_samples(samples, self.encoders.step(wheel_angles))


# --- truth trajectories from the reduced model -------------------------------------------

class Truth(NamedTuple):
    """A truth trajectory sampled at the IMU rate."""
    t: np.ndarray        #: (m,) s, t[j] = j / imu.rate
    x: np.ndarray        #: (m, 13) state (plants/state.py)
    xdot: np.ndarray     #: (m, 13) its time derivative
    events: dict         #: s, named instants (e.g. yaw_start, liftoff, handover, end)


def _grid(rate, t_end, period):
    # Whole control periods, so every control step has its k IMU samples.
    n_per = int(round(period * rate))
    n_ctrl = int(math.ceil(t_end / period - 1e-9))
    return np.arange(n_ctrl * n_per + 1) / rate


def _cos_ramp(t, t0, T, top):
    """Ω(t) = top (1 − cos πτ)/2 on τ = (t − t0)/T ∈ [0, 1]; returns Ω, Ω̇, ∫Ω from t0."""
    tau = np.clip((t - t0) / T, 0.0, 1.0)
    om = top * (1 - np.cos(np.pi * tau)) / 2
    omd = np.where((t > t0) & (t < t0 + T), top * np.pi / (2 * T) * np.sin(np.pi * tau), 0.0)
    integ = top / 2 * (tau * T - T / np.pi * np.sin(np.pi * tau)) + top * np.maximum(t - t0 - T, 0.0)
    return om, omd, integ


def tiltup_truth(vehicle="reference", *, yaw_rate: float = 5.6, ramp_time: float = 0.5,
                 still_time: float = 2.0, duration: float | None = None,
                 flywheel_speed: float | None = None, holding: bool = True,
                 handover_angle: float = SWITCH_ANGLE) -> Truth:
    """Reduced-model tilt-up: lying still, then Ω ramped to ``yaw_rate`` (rad/s) with O fixed.

    The body lies at θ = π/2 for ``still_time`` s, then Ω follows a cosine ramp over
    ``ramp_time`` s and is held.  It stays on the floor until the eq. 22 pitch
    acceleration at π/2 turns negative (H Ω > m g h + r m h Ω² with ``holding``), then θ
    follows eq. 22 (plants/reduced.eq22_rhs with the Ω of the moment).  Wheels roll
    without slip with O fixed: ω_L = −dΩ/r − θ̇, ω_R = dΩ/r − θ̇.  ``duration`` (s after
    the yaw starts) defaults to the first θ ≤ ``handover_angle``.  Events: yaw_start,
    liftoff, handover (first θ ≤ handover_angle, NaN if never), end.
    """
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    wf = v.flywheel.nominal_speed if flywheel_speed is None else float(flywheel_speed)
    H = ci.I1p * wf
    rate, period = v.imu.rate, v.control_period
    t0 = float(still_time)

    def omega(t):
        return float(_cos_ramp(np.asarray(t), t0, ramp_time, yaw_rate)[0])

    def lift_moment(t):  # J θ̈ at θ = π/2 (N m); negative lifts the body
        om = omega(t)
        return ci.mh * ci.g - H * om + (ci.r * ci.mh * om * om if holding else 0.0)

    t_hi = t0 + ramp_time
    if lift_moment(t_hi) >= 0:
        raise InputError(f"tiltup_truth: yaw_rate = {yaw_rate} rad/s does not lift {v.name} off the floor")
    t_lift = brentq(lift_moment, t0, t_hi, xtol=1e-12) if lift_moment(t0) > 0 else t0

    def rhs(t, y):
        return eq22_rhs(ci, omega(t), wf, holding=holding)(t, y)

    def crossing(t, y):
        return y[0] - handover_angle
    crossing.direction = -1
    crossing.terminal = duration is None
    t_stop = t0 + (duration if duration is not None else ramp_time + 30.0)
    sol = solve_ivp(rhs, (t_lift, t_stop), [math.pi / 2, 0.0], method="DOP853", rtol=1e-10, atol=1e-12,
                    dense_output=True, events=crossing, max_step=1e-3)
    t_handover = float(sol.t_events[0][0]) if len(sol.t_events[0]) else float("nan")
    t_end = t_handover if duration is None else t_stop
    if duration is None and not math.isfinite(t_handover):
        raise InputError(f"tiltup_truth: {v.name} never reaches {math.degrees(handover_angle):.1f} deg")
    t = _grid(rate, t_end, period)
    m = t.size
    om, omd, psi = _cos_ramp(t, t0, ramp_time, yaw_rate)
    th = np.full(m, math.pi / 2)
    thd = np.zeros(m)
    thdd = np.zeros(m)
    up = t > t_lift
    if np.any(up):
        # Past the integration end (rounding to a whole control period) dense output extrapolates
        # by < one period; fine for truth.
        y = sol.sol(t[up])
        th[up], thd[up] = y[0], y[1]
        thdd[up] = [rhs(tt, (a, b))[1] for tt, a, b in zip(t[up], y[0], y[1])]
    d, r = ci.d, ci.r
    x = np.zeros((m, NX))
    xd = np.zeros((m, NX))
    x[:, YAW], x[:, THETA], x[:, YAW_RATE], x[:, THETA_DOT], x[:, FW_SPEED] = psi, th, om, thd, wf
    # Rolling with O fixed: ω_L = −dΩ/r − θ̇, ω_R = dΩ/r − θ̇ (angles from the closed-form integrals).
    x[:, WL_SPEED], x[:, WR_SPEED] = -d * om / r - thd, d * om / r - thd
    x[:, WL_ANG], x[:, WR_ANG] = -d * psi / r - (th - math.pi / 2), d * psi / r - (th - math.pi / 2)
    xd[:, YAW], xd[:, THETA], xd[:, WL_ANG], xd[:, WR_ANG] = om, thd, x[:, WL_SPEED], x[:, WR_SPEED]
    xd[:, YAW_RATE], xd[:, THETA_DOT] = omd, thdd
    xd[:, WL_SPEED], xd[:, WR_SPEED] = -d * omd / r - thdd, d * omd / r - thdd
    events = {"yaw_start": t0, "liftoff": float(t_lift), "handover": t_handover, "end": float(t[-1])}
    return Truth(t, x, xd, events)


def _smootherstep(tau):
    """e = 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1] (C²), with e', e'' per unit τ."""
    tau = np.clip(tau, 0.0, 1.0)
    e = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
    e1 = 30 * tau ** 2 * (1 - tau) ** 2
    e2 = 60 * tau * (1 - tau) * (1 - 2 * tau)
    return e, e1, e2


def balancing_truth(vehicle="reference", *, amplitude: float = math.radians(1.0), frequency: float = 1.5,
                    duration: float = 10.0, still_time: float = 2.0, envelope_time: float = 1.0,
                    yaw_rate: float = 0.0) -> Truth:
    """Balancing near upright: θ = A e(t) sin 2πf(t − t_s), O moving as the wheeled pendulum demands.

    Upright and still (held) for ``still_time`` s, then the pitch oscillation grows over
    ``envelope_time`` s (C² envelope e) and lasts ``duration`` s in all.  The forward
    acceleration of O is the one the planar wheeled pendulum needs for that pitch motion
    (body about O, wheels rolling, motor torque eliminated):

        a (m h cosθ + 2 I_w / r + r M) = m h g sinθ − (J + r m h cosθ) θ̈ + r m h θ̇² sinθ

    with J, m h from plants/reduced.composite_inertias, I_w the wheel axial inertia and M
    the total mass.  This a is what an uncompensated accelerometer mistakes for tilt; at
    1.5 Hz it is ≈ 17 θ m/s² on the reference vehicle (more than g θ: the accelerometer
    tilt has the wrong sign).  ``yaw_rate`` (rad/s) is an optional steady turn ramped in
    with the same envelope.  Events: start (end of the still period), end.
    """
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    rate, period = v.imu.rate, v.control_period
    t = _grid(rate, still_time + duration, period)
    ts = float(still_time)
    e, e1, e2 = _smootherstep((t - ts) / envelope_time)
    e1, e2 = e1 / envelope_time, e2 / envelope_time ** 2
    w = 2 * math.pi * frequency
    ph = w * np.maximum(t - ts, 0.0)
    sn, cs = np.sin(ph), np.cos(ph)
    th = amplitude * e * sn
    thd = amplitude * (e1 * sn + e * w * cs)
    thdd = amplitude * (e2 * sn + 2 * e1 * w * cs - e * w * w * sn)
    s, c = np.sin(th), np.cos(th)
    Iw, M, mh, r, d = v.wheels.axial_inertia, ci.mass_total, ci.mh, ci.r, ci.d
    a = (mh * ci.g * s - (ci.J + r * mh * c) * thdd + r * mh * thd ** 2 * s) / (mh * c + 2 * Iw / r + r * M)
    vel = cumulative_trapezoid(a, t, initial=0.0)
    travel = cumulative_trapezoid(vel, t, initial=0.0)
    om = yaw_rate * e
    omd = yaw_rate * e1
    psi = cumulative_trapezoid(om, t, initial=0.0)
    m = t.size
    x = np.zeros((m, NX))
    xd = np.zeros((m, NX))
    x[:, X] = cumulative_trapezoid(np.cos(psi) * vel, t, initial=0.0)
    x[:, Y] = cumulative_trapezoid(np.sin(psi) * vel, t, initial=0.0)
    x[:, YAW], x[:, THETA], x[:, V], x[:, YAW_RATE], x[:, THETA_DOT] = psi, th, vel, om, thd
    x[:, FW_SPEED] = v.flywheel.nominal_speed
    # Rolling: ω_L = (v − dΩ)/r − θ̇, ω_R = (v + dΩ)/r − θ̇.
    x[:, WL_SPEED] = (vel - d * om) / r - thd
    x[:, WR_SPEED] = (vel + d * om) / r - thd
    x[:, WL_ANG] = (travel - d * psi) / r - th
    x[:, WR_ANG] = (travel + d * psi) / r - th
    xd[:, X], xd[:, Y] = np.cos(psi) * vel, np.sin(psi) * vel
    xd[:, YAW], xd[:, THETA], xd[:, WL_ANG], xd[:, WR_ANG] = om, thd, x[:, WL_SPEED], x[:, WR_SPEED]
    xd[:, V], xd[:, YAW_RATE], xd[:, THETA_DOT] = a, omd, thdd
    xd[:, WL_SPEED] = (a - d * omd) / r - thdd
    xd[:, WR_SPEED] = (a + d * omd) / r - thdd
    return Truth(t, x, xd, {"start": ts, "end": float(t[-1])})


def still_truth(vehicle="reference", *, theta: float = math.pi / 2, duration: float = 10.0) -> Truth:
    """The body at rest at pitch ``theta`` (rad) for ``duration`` s (start-up, bias calibration)."""
    v = load_vehicle(vehicle)
    t = _grid(v.imu.rate, duration, v.control_period)
    x = np.zeros((t.size, NX))
    x[:, THETA] = theta
    return Truth(t, x, np.zeros_like(x), {"end": float(t[-1])})


def plant_truth(scenario, *, still_time: float = 0.0, handover_angle: float = SWITCH_ANGLE,
                settings=None) -> Truth:
    """Truth from the full multibody plant (plants/multibody.Plant) running a scenario open loop.

    ``scenario``: a :class:`plants.scenario.Scenario` or the path of a scenario file.  The plant is
    stepped at the IMU rate and ẋ is the plant's own derivative at each sample
    (``Plant.derivative``, with the contact modes the integrator is using), so the specific force
    is exact up to the RK4 step, not a finite difference.  ``still_time`` s of the initial state
    are prepended (start-up lying still; the initial state must then be at rest, as a ``lying``
    scenario's rest pose is, else InputError).  Events: yaw_start (= still_time), handover (first
    θ ≤ ``handover_angle`` after the start, NaN if never), end.
    """
    from .multibody import Plant, PlantModel, PlantSettings, rhs
    from .scenario import Scenario, initial_state, load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    v = sc.vehicle
    rate, period = v.imu.rate, v.control_period
    model = PlantModel.from_vehicle(v, 1)
    plant = Plant(model, settings if settings is not None else PlantSettings(), servo=(sc.servo,) * 3)
    x0 = initial_state(sc)
    plant.reset(x0)
    cmd = np.array([sc.command], float)
    n_still = int(round(float(still_time) * rate / round(period * rate))) * int(round(period * rate))
    t = _grid(rate, n_still / rate + sc.duration, period)
    m = t.size
    x, xd = np.empty((m, NX)), np.empty((m, NX))
    if n_still:
        # Lying still with the motors idle (zero torque) the state is constant: check that it is a
        # rest (no speeds, no accelerations), then hold it.
        xd0 = rhs(x0[None], np.zeros((1, 3)), np.ones((1, 2), bool), model)[0][0]
        moving = np.max(np.abs(x0[V:])) if not sc.lying else np.max(np.abs(x0[[V, VLAT, YAW_RATE, THETA_DOT]]))
        if moving > 0 or np.max(np.abs(xd0[V:])) > 1e-6:
            raise InputError(f"plant_truth: still_time = {still_time}: the initial state of {sc.source} is not at "
                             f"rest (max speed {moving:.3g}, max acceleration {np.max(np.abs(xd0[V:])):.3g} SI)")
        x[:n_still], xd[:n_still] = x0, 0.0
    for j in range(n_still, m):
        x[j] = plant.x[0]
        xd[j] = plant.derivative(cmd)[0][0]
        if j + 1 < m:
            plant.step(cmd, 1.0 / rate)
    after = (t >= n_still / rate) & (x[:, THETA] <= handover_angle)
    t_h = float(t[np.argmax(after)]) if after.any() else float("nan")
    return Truth(t, x, xd, {"yaw_start": n_still / rate, "handover": t_h, "end": float(t[-1])})


# --- sensing a whole trajectory ----------------------------------------------------------

class SensorRecord(NamedTuple):
    """Control-rate sensor output over a trajectory, for n trials, with the truth beside it."""
    t: np.ndarray                #: (K,) s, control instants (end of each period)
    x: np.ndarray                #: (K, 13) true state at t
    gyro: np.ndarray             #: (K, n, 3) rad/s
    accel: np.ndarray            #: (K, n, 3) m/s²
    gyro_saturated: np.ndarray   #: (K, n) bool
    accel_saturated: np.ndarray  #: (K, n) bool
    counts: np.ndarray           #: (K, n, 2) int64
    gyro_bias: np.ndarray        #: (K, n, 3) rad/s, true gyro bias at t (truth)
    specific_force: np.ndarray   #: (K, 3) m/s², true specific force at t (truth)
    events: dict                 #: s, from the truth trajectory

    def sample(self, k: int) -> ControlSample:
        return ControlSample(self.gyro[k], self.accel[k], self.gyro_saturated[k], self.accel_saturated[k],
                             self.counts[k])


def sense(truth: Truth, vehicle, rngs, *, imu_params: ImuParams | None = None) -> SensorRecord:
    """Run the sensor suite along ``truth`` (sampled at the IMU rate from t = 0) for each trial."""
    v = load_vehicle(vehicle)
    gens = _as_generators(rngs)
    n = len(gens)
    suite = SensorSuite(v, imu_params)
    k = suite.k
    t = as_array(truth.t, "truth.t", (None,))
    x = as_array(truth.x, "truth.x", (t.size, NX))
    if abs((t[1] - t[0]) * v.imu.rate - 1) > 1e-6:
        raise InputError(f"truth.t: expected spacing 1/imu.rate = {1 / v.imu.rate} s, got {t[1] - t[0]}")
    K = (t.size - 1) // k
    if K < 1:
        raise InputError("truth: shorter than one control period")
    omega, f = imu_truth(x, truth.xdot, suite.imu.params.position, v.gravity)
    suite.reset(gens, np.broadcast_to(x[0, [WL_ANG, WR_ANG]], (n, 2)))
    out = SensorRecord(
        t=t[k::k][:K].copy(), x=x[k::k][:K].copy(),
        gyro=np.empty((K, n, 3)), accel=np.empty((K, n, 3)),
        gyro_saturated=np.empty((K, n), bool), accel_saturated=np.empty((K, n), bool),
        counts=np.empty((K, n, 2), np.int64), gyro_bias=np.empty((K, n, 3)),
        specific_force=f[k::k][:K].copy(), events=dict(truth.events))
    for i in range(K):
        j = slice(i * k + 1, (i + 1) * k + 1)
        w = np.broadcast_to(omega[j, None, :], (k, n, 3))
        ff = np.broadcast_to(f[j, None, :], (k, n, 3))
        cs = suite.step(w, ff, np.broadcast_to(x[(i + 1) * k, [WL_ANG, WR_ANG]], (n, 2)))
        out.gyro[i], out.accel[i], out.gyro_saturated[i], out.accel_saturated[i], out.counts[i] = cs
        out.gyro_bias[i] = suite.imu.gyro_bias
    return out
