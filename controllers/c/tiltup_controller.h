/*
 * tiltup_controller.h -- portable C99 controller step of the tiltup self-righting pendulum.
 *
 * One control period:  sensor input -> estimator update -> supervisor -> scheduled LQR ->
 * saturation and rate limits -> motor commands.  It is a line-by-line port of the Python
 * controller that was verified (controllers/estimators.py, controllers/supervisor.py,
 * controllers/tiltup.py, controllers/balance.py, controllers/schedule.py,
 * controllers/handover.py); the software-in-the-loop tests (tests/test_sil.py) compare the two
 * step by step.
 *
 * Rules: no heap, no mutable globals; everything the step remembers is in one tiltup_state the
 * caller owns.  Numbers come from the generated tiltup_params.h (tiltup export --format c),
 * which also selects float or double (TILTUP_USE_FLOAT, overridable with -DTILTUP_USE_FLOAT=0/1).
 *
 * Units SI: rad, rad/s, m/s^2, N m.  Sign convention: u = u_eq - K (x - x_eq).
 * Balance state x = [s, theta, v, theta_dot, yaw_rate, flywheel_speed] (m, rad, m/s, rad/s, rad/s, rad/s).
 * Motor order: (left wheel, right wheel, flywheel); frames as in plants/state.py.
 */
#ifndef TILTUP_CONTROLLER_H
#define TILTUP_CONTROLLER_H

#include <stddef.h>
#include <stdint.h>

#include "tiltup_params.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Sensor input of one control period. */
typedef struct {
    tiltup_real gyro[3];          /* rad/s, body axes, mean of the period's IMU samples */
    tiltup_real accel[3];         /* m/s^2, specific force, body axes, mean of the period's samples */
    int32_t gyro_saturated;       /* 1 if any IMU sample of the period hit a gyro rail */
    int32_t accel_saturated;      /* 1 if any IMU sample of the period hit an accelerometer rail */
    int32_t counts[2];            /* wheel encoder counts (left, right) at the end of the period */
    tiltup_real flywheel_speed;   /* rad/s, flywheel motor speed sensor, relative to the chassis */
} tiltup_sensor_input;

/* Everything the step remembers (the one state struct). */
typedef struct {
    int32_t primed;               /* 0 until the first sample: theta starts from the accelerometer */
    /* accelerometer front end */
    tiltup_real fe_prev_gyro[3];  /* rad/s, last bias-corrected gyro */
    tiltup_real fe_alpha[3];      /* rad/s^2, low-passed angular acceleration */
    tiltup_real fe_prev_speed;    /* m/s */
    tiltup_real fe_fwd_accel;     /* m/s^2, low-passed forward acceleration */
    tiltup_real fe_mean_gyro[3];  /* rad/s, running mean for the rest detector */
    tiltup_real fe_mean_accel[3]; /* m/s^2 */
    int32_t fe_quiet_steps;       /* consecutive quiet steps, capped at still_steps */
    int32_t fe_mean_count;        /* samples in the running means since the level bounds failed (capped) */
    /* tilt filter: Kalman (theta, theta_dot, bias) + covariance, or complementary */
    tiltup_real kf_x[3];
    tiltup_real kf_P[9];
    tiltup_real cf_theta, cf_bias, cf_last_rate;
    /* wheels (left, right, rolling angle) and yaw */
    tiltup_real wh_angle[3];      /* rad */
    tiltup_real wh_speed[3];      /* rad/s */
    tiltup_real yaw_offset;       /* rad/s */
    tiltup_real gyro_pitch;       /* rad, gyro-only pitch for the rolling angle */
    uint32_t n_accel_rejected;    /* steps run without the accelerometer (fallback count) */
    uint32_t n_gyro_saturated;    /* steps with a saturated gyro (fallback count) */
    /* supervisor */
    int32_t mode;                 /* TILTUP_MODE_* */
    int32_t mode_steps;           /* control steps since the last mode change (capped) */
    int32_t rest_steps;           /* control steps at rest beyond the lying angle (capped) */
    int32_t still_steps;          /* control steps the estimator has reported the body still, in a row (capped) */
    tiltup_real s_hat;            /* m, integrated forward speed */
    tiltup_real u_prev[3];        /* N m, last command sent */
    tiltup_real yaw_integral;     /* rad, tilt-up law yaw-error integral */
    tiltup_real pitch_integral;   /* rad, tilt-up law integral of theta_dot - theta_dot_ref */
    tiltup_real yaw_rate_ref;     /* rad/s, slew-limited yaw-rate command of the previous step */
    tiltup_real ref[6];           /* balance reference: held s, yaw-rate reference, flywheel reference */
} tiltup_state;

/* Outputs of one step. */
typedef struct {
    tiltup_real command[3];       /* N m, to the motors (clipped, rate limited) */
    tiltup_real unclipped[3];     /* N m, before the torque limits */
    tiltup_real x_bal[6];         /* estimated balance state */
    tiltup_real lyapunov;         /* V of the handover guard */
    tiltup_real level;            /* rho of the handover guard at the current yaw rate */
    tiltup_real yaw_rate_command; /* rad/s, tilt-up law */
    int32_t mode;                 /* TILTUP_MODE_* after this step */
    int32_t status;               /* TILTUP_STATUS_* of the balance controller */
    int32_t switched;             /* 1 on the step of a handover to BALANCE */
    int32_t accel_rejected;       /* 1 if the accelerometer was not used this step */
} tiltup_output;

/* Reset to power-on: mode LYING, estimator unprimed. */
void tiltup_init(tiltup_state *s);

/* One control period. */
void tiltup_step(tiltup_state *s, const tiltup_sensor_input *in, tiltup_output *out);

/* The design's inputs hash (same as TILTUP_INPUTS_HASH), for a load-time check. */
const char *tiltup_inputs_hash(void);

/* sizeof of the API structs and of tiltup_real, for foreign-function loaders. */
size_t tiltup_sizeof_state(void);
size_t tiltup_sizeof_input(void);
size_t tiltup_sizeof_output(void);
size_t tiltup_sizeof_real(void);

#ifdef __cplusplus
}
#endif

#endif /* TILTUP_CONTROLLER_H */
