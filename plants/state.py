"""State and input layout of the nonlinear plant (one place, used by every layer).

State x (13), SI units, frames as in the vehicle file header:

==  ==================  =======  ==========================================================
 i  name                unit     meaning
==  ==================  =======  ==========================================================
 0  x                   m        O, world x (world z up, ground plane z = 0)
 1  y                   m        O, world y
 2  yaw                 rad      ψ, heading of body x projected on the ground, about world z
 3  theta               rad      θ, pitch: body z from vertical, + leaning toward body +x
 4  wheel_left_angle    rad      left wheel angle relative to the chassis, about body +y
 5  wheel_right_angle   rad      right wheel angle relative to the chassis, about body +y
 6  forward_speed       m/s      velocity of O along the heading
 7  lateral_speed       m/s      velocity of O along the axle (+ toward the left wheel)
 8  yaw_rate            rad/s    Ω = ψ̇
 9  theta_dot           rad/s    θ̇
10  flywheel_speed      rad/s    ω_f, rotor relative to the chassis, about body +z
11  wheel_left_speed    rad/s    left wheel relative to the chassis, about body +y
12  wheel_right_speed   rad/s    right wheel relative to the chassis, about body +y
==  ==================  =======  ==========================================================

Chassis orientation R = Rz(ψ)·Ry(θ); body angular velocity in body axes is
ω_b = (−Ω sinθ, θ̇, Ω cosθ).  Rolling without slip means
v − d Ω − r(θ̇ + ω_L) = 0, v + d Ω − r(θ̇ + ω_R) = 0 and lateral_speed = 0, so
pure counter-rotation (O fixed) has ω_R = −ω_L = Ω d / r.  With H = I'_1 ω_f,
a positive product Ω·ω_f lifts a body lying at θ = +π/2.

Input u (3), N m: torque of the left wheel motor on the left wheel (about body
+y; its reaction acts on the chassis), of the right wheel motor, and of the
flywheel motor on the rotor (about body +z).
"""
from __future__ import annotations

STATE_NAMES = (
    "x", "y", "yaw", "theta", "wheel_left_angle", "wheel_right_angle",
    "forward_speed", "lateral_speed", "yaw_rate", "theta_dot",
    "flywheel_speed", "wheel_left_speed", "wheel_right_speed",
)
STATE_UNITS = ("m", "m", "rad", "rad", "rad", "rad", "m/s", "m/s", "rad/s", "rad/s", "rad/s", "rad/s", "rad/s")
INPUT_NAMES = ("tau_wheel_left", "tau_wheel_right", "tau_flywheel")
INPUT_UNITS = ("N m", "N m", "N m")
NX = len(STATE_NAMES)
NU = len(INPUT_NAMES)
NQ = 6  # positions come first: x, y, yaw, theta, wheel angles

X, Y, YAW, THETA, WL_ANG, WR_ANG, V, VLAT, YAW_RATE, THETA_DOT, FW_SPEED, WL_SPEED, WR_SPEED = range(NX)
TAU_WL, TAU_WR, TAU_FW = range(NU)
