/*
 * tiltup_controller.c -- the controller step (see tiltup_controller.h).
 *
 * Each block follows its Python original equation by equation and in the same order of
 * floating-point operations, so that in double precision the two agree to rounding
 * (tests/test_sil.py).  The equations are repeated as comments above the lines that compute
 * them; the derivations are in the Python modules named in each section.
 *
 * Timers are integer step counters: the Python supervisor accumulates t += dt in double and
 * compares with the thresholds; the exporter converts each threshold to the first step count
 * at which that accumulated sum reaches it (TILTUP_SUPERVISOR_*_STEPS), which reproduces the
 * Python guards exactly in either precision and cannot drift.
 */
#include "tiltup_controller.h"

#include <math.h>

#if TILTUP_USE_FLOAT
#define R_SIN sinf
#define R_COS cosf
#define R_ATAN2 atan2f
#define R_SQRT sqrtf
#define R_FABS fabsf
#define R_TANH tanhf
#else
#define R_SIN sin
#define R_COS cos
#define R_ATAN2 atan2
#define R_SQRT sqrt
#define R_FABS fabs
#define R_TANH tanh
#endif

#define R(x) ((tiltup_real)(x))
#define NX TILTUP_NX
#define NU TILTUP_NU

#if TILTUP_NX != 6 || TILTUP_NU != 3
#error "tiltup_controller.c: the balance state has 6 entries and 3 inputs (no delay augmentation)"
#endif

/* np.clip(x, lo, hi) */
static tiltup_real clip(tiltup_real x, tiltup_real lo, tiltup_real hi)
{
    if (x < lo) x = lo;
    if (x > hi) x = hi;
    return x;
}

static tiltup_real rmax(tiltup_real a, tiltup_real b) { return a > b ? a : b; }
static tiltup_real rmin(tiltup_real a, tiltup_real b) { return a < b ? a : b; }

/* wrap(a) = atan2(sin a, cos a), in (-pi, pi] */
static tiltup_real wrap(tiltup_real a) { return R_ATAN2(R_SIN(a), R_COS(a)); }

/* c = a x b, in numpy.cross's order of operations */
static void cross3(const tiltup_real a[3], const tiltup_real b[3], tiltup_real c[3])
{
    tiltup_real c0 = a[1] * b[2] - a[2] * b[1];
    tiltup_real c1 = a[2] * b[0] - a[0] * b[2];
    tiltup_real c2 = a[0] * b[1] - a[1] * b[0];
    c[0] = c0; c[1] = c1; c[2] = c2;
}

static tiltup_real norm3(const tiltup_real a[3]) { return R_SQRT(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]); }

static int32_t step_count(int32_t k) { return k < TILTUP_SUPERVISOR_STEP_CAP ? k + 1 : TILTUP_SUPERVISOR_STEP_CAP; }

/* Node index i, i1 and weight a of query q on ascending nodes (n), clamped to the grid:
 * q* = clip(q, x_0, x_{n-1}), i: x_i <= q* (searchsorted right - 1, clipped to [0, n-2]),
 * a = (q* - x_i)/(x_{i+1} - x_i).  One node: i = i1 = 0, a = 0. */
static void grid_weight(const tiltup_real *nodes, int n, tiltup_real q, int *i, int *i1, tiltup_real *a)
{
    int k = 0;
    tiltup_real qc;
    if (n == 1) {
        *i = 0; *i1 = 0; *a = R(0.0);
        return;
    }
    qc = clip(q, nodes[0], nodes[n - 1]);
    while (k < n - 2 && nodes[k + 1] <= qc) k++;
    *i = k;
    *i1 = k + 1;
    *a = (qc - nodes[k]) / (nodes[k + 1] - nodes[k]);
}

/* ---- 1. estimator (controllers/estimators.py) ------------------------------------------ */

#if TILTUP_ESTIMATOR_TILT_FILTER == TILTUP_TILT_KALMAN
/* P <- F P F^T + Q;  x <- F x */
static void kf_predict(tiltup_real x[3], tiltup_real P[9])
{
    const tiltup_real *F = TILTUP_KALMAN_F;
    tiltup_real xn[3], FP[9];
    int i, j, k;
    for (i = 0; i < 3; i++)
        xn[i] = x[0] * F[3 * i] + x[1] * F[3 * i + 1] + x[2] * F[3 * i + 2];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            tiltup_real acc = R(0.0);
            for (k = 0; k < 3; k++) acc += F[3 * i + k] * P[3 * k + j];
            FP[3 * i + j] = acc;
        }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            tiltup_real acc = R(0.0);
            for (k = 0; k < 3; k++) acc += FP[3 * i + k] * F[3 * j + k];
            P[3 * i + j] = acc + TILTUP_KALMAN_Q[3 * i + j];
        }
    for (i = 0; i < 3; i++) x[i] = xn[i];
}

/* Sequential scalar update (Joseph form):
 * y = z - h x (wrapped for the tilt), s = h P h^T + r, k = P h^T / s, x = x + k y,
 * P = (I - k h) P (I - k h)^T + r k k^T */
static void kf_update(tiltup_real x[3], tiltup_real P[9], tiltup_real z, const tiltup_real h[3], tiltup_real r,
                      int do_wrap)
{
    tiltup_real y, s, Ph[3], k[3], IKH[9], T[9];
    int i, j, m;
    y = z - (x[0] * h[0] + x[1] * h[1] + x[2] * h[2]);
    if (do_wrap) y = wrap(y);
    for (i = 0; i < 3; i++) Ph[i] = P[3 * i] * h[0] + P[3 * i + 1] * h[1] + P[3 * i + 2] * h[2];
    s = (Ph[0] * h[0] + Ph[1] * h[1] + Ph[2] * h[2]) + r;
    for (i = 0; i < 3; i++) k[i] = Ph[i] / s;
    for (i = 0; i < 3; i++) x[i] = x[i] + k[i] * y;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) IKH[3 * i + j] = (i == j ? R(1.0) : R(0.0)) - k[i] * h[j];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            tiltup_real acc = R(0.0);
            for (m = 0; m < 3; m++) acc += IKH[3 * i + m] * P[3 * m + j];
            T[3 * i + j] = acc;
        }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            tiltup_real acc = R(0.0);
            for (m = 0; m < 3; m++) acc += T[3 * i + m] * IKH[3 * j + m];
            P[3 * i + j] = acc + r * k[i] * k[j];
        }
}
#endif

typedef struct {
    tiltup_real theta, theta_dot, yaw_rate, forward_speed;
    int32_t accel_rejected;
    int32_t still;                /* the rest detector's flag (gyro-bias calibration) */
} estimate;

static void estimator_step(tiltup_state *s, const tiltup_sensor_input *in, estimate *e)
{
    const tiltup_real dt = TILTUP_CONTROL_DT;
    const tiltup_real *p = TILTUP_FRONT_END_LEVER_ARM;
    tiltup_real theta_post, bias, gyro_c[3], theta_prior, theta_gyro, m[3], v_hat;
    tiltup_real alpha_raw[3], vd_raw, f[3], a1[3], a2[3], a3[3], theta_acc, mag_err, rate_norm, dg[3], da[3];
    tiltup_real th, thd, om_g, om_e, c_m;
    int32_t gsat = in->gyro_saturated != 0, asat = in->accel_saturated != 0, rejected, level, quiet;
    int32_t still;
    int i;
    (void)theta_prior;

#if TILTUP_ESTIMATOR_TILT_FILTER == TILTUP_TILT_KALMAN
    theta_post = s->kf_x[0];
    bias = s->kf_x[2];
#else
    theta_post = s->cf_theta;
    bias = s->cf_bias;
#endif
    /* gyro corrected with the current y-bias estimate (x, z biases are not estimated) */
    gyro_c[0] = in->gyro[0] - R(0.0);
    gyro_c[1] = in->gyro[1] - bias;
    gyro_c[2] = in->gyro[2] - R(0.0);
    /* theta_prior = theta + dt (w_y - b): pitch at this sample's time (direction of a_O) */
    theta_prior = theta_post + dt * gyro_c[1];
    /* theta_g = theta_g + dt (w_y - b): gyro-only pitch for the rolling angle */
    theta_gyro = s->gyro_pitch + dt * gyro_c[1];

    /* wheels: m = counts 2 pi / cpr; rolling angle phi = theta_g + (m_L + m_R)/2 */
    m[0] = (tiltup_real)in->counts[0] * TILTUP_WHEELS_COUNT_TO_RAD;
    m[1] = (tiltup_real)in->counts[1] * TILTUP_WHEELS_COUNT_TO_RAD;
    m[2] = theta_gyro + R(0.5) * (m[0] + m[1]);
    for (i = 0; i < 3; i++) {
        /* first sample: a = m, w = 0;  a- = a + dt w;  e = m - a-;  a = a- + alpha e;  w = w + (beta/dt) e */
        tiltup_real a0 = s->primed ? s->wh_angle[i] : m[i];
        tiltup_real a_p = a0 + dt * s->wh_speed[i];
        tiltup_real err = m[i] - a_p;
        s->wh_angle[i] = a_p + TILTUP_WHEELS_ALPHA * err;
        s->wh_speed[i] = s->wh_speed[i] + (TILTUP_WHEELS_BETA / dt) * err;
    }
    /* v = r phi_dot (rolling without slip) */
    v_hat = TILTUP_WHEELS_WHEEL_RADIUS * s->wh_speed[2];

    /* front end: alpha_raw = (w_k - w_{k-1})/dt (0 on the first sample); alpha <- alpha + c_a (alpha_raw - alpha) */
    for (i = 0; i < 3; i++) {
        alpha_raw[i] = s->primed ? (gyro_c[i] - s->fe_prev_gyro[i]) / dt : R(0.0);
        s->fe_alpha[i] = s->fe_alpha[i] + TILTUP_FRONT_END_ALPHA_COEFF * (alpha_raw[i] - s->fe_alpha[i]);
    }
    /* vd_raw = (v_k - v_{k-1})/dt;  vd <- vd + c_v (vd_raw - vd) */
    vd_raw = s->primed ? (v_hat - s->fe_prev_speed) / dt : R(0.0);
    s->fe_fwd_accel = s->fe_fwd_accel + TILTUP_FRONT_END_ACCEL_COEFF * (vd_raw - s->fe_fwd_accel);
    for (i = 0; i < 3; i++) f[i] = in->accel[i];
#if TILTUP_FRONT_END_COMPENSATE
    /* a_rot = alpha x p + w x (w x p);  f = f - a_rot */
    cross3(s->fe_alpha, p, a1);
    cross3(gyro_c, p, a2);
    cross3(gyro_c, a2, a3);
    for (i = 0; i < 3; i++) f[i] = f[i] - (a1[i] + a3[i]);
#if TILTUP_FRONT_END_ENCODER_ACCEL
    {
        /* a_O (body) = vd (cos theta-, 0, sin theta-) */
        tiltup_real sp = R_SIN(theta_prior), cp = R_COS(theta_prior);
        f[0] = f[0] - s->fe_fwd_accel * cp;
        f[1] = f[1] - s->fe_fwd_accel * R(0.0);
        f[2] = f[2] - s->fe_fwd_accel * sp;
    }
#endif
#else
    (void)p; (void)a1; (void)a2; (void)a3;
#endif
    /* theta_acc = atan2(-f_x, f_z);  e_g = |f| - g */
    theta_acc = R_ATAN2(-f[0], f[2]);
    mag_err = norm3(f) - TILTUP_FRONT_END_GRAVITY;
    /* rejected = accel clipped or (reject and |e_g| > e_max) or (compensate and gyro clipped) */
    rejected = asat;
#if TILTUP_FRONT_END_REJECT
    if (R_FABS(mag_err) > TILTUP_FRONT_END_REJECT_THRESHOLD) rejected = 1;
#endif
#if TILTUP_FRONT_END_COMPENSATE
    if (gsat) rejected = 1;
#endif
    /* running means since the body was last moving (n samples; n = 0 on the first sample and after a
     * level violation):  c = max(c_s, 1/(n + 1));  mean <- mean + c (value - mean) */
    c_m = rmax(TILTUP_FRONT_END_STILL_MEAN_COEFF, R(1.0) / (tiltup_real)(s->fe_mean_count + 1));
    for (i = 0; i < 3; i++) {
        s->fe_mean_gyro[i] = s->fe_mean_gyro[i] + c_m * (gyro_c[i] - s->fe_mean_gyro[i]);
        s->fe_mean_accel[i] = s->fe_mean_accel[i] + c_m * (in->accel[i] - s->fe_mean_accel[i]);
        dg[i] = gyro_c[i] - s->fe_mean_gyro[i];
        da[i] = in->accel[i] - s->fe_mean_accel[i];
    }
    rate_norm = norm3(gyro_c);
    /* level = |w| < w_still and |e_g| < e_still and not rejected;
     * quiet = level and |w - mean| < dw and |f - mean| < df */
    level = rate_norm < TILTUP_FRONT_END_STILL_RATE && R_FABS(mag_err) < TILTUP_FRONT_END_STILL_ACCEL && !rejected;
    quiet = level && norm3(dg) < TILTUP_FRONT_END_STILL_RATE_DEV && norm3(da) < TILTUP_FRONT_END_STILL_ACCEL_DEV;
    /* n_q = quiet ? min(n_q + 1, N_still) : 0;  still = n_q >= N_still */
    s->fe_quiet_steps = quiet ? (s->fe_quiet_steps + 1 < TILTUP_FRONT_END_STILL_STEPS
                                 ? s->fe_quiet_steps + 1 : TILTUP_FRONT_END_STILL_STEPS) : 0;
    still = s->fe_quiet_steps >= TILTUP_FRONT_END_STILL_STEPS;
    /* n = level ? min(n + 1, n_cap) : 0  (moving restarts the means) */
    s->fe_mean_count = level ? (s->fe_mean_count + 1 < TILTUP_FRONT_END_STILL_MEAN_CAP
                                ? s->fe_mean_count + 1 : TILTUP_FRONT_END_STILL_MEAN_CAP) : 0;
    for (i = 0; i < 3; i++) s->fe_prev_gyro[i] = gyro_c[i];
    s->fe_prev_speed = v_hat;

#if TILTUP_ESTIMATOR_TILT_FILTER == TILTUP_TILT_KALMAN
    {
        /* unprimed: theta starts from the accelerometer tilt */
        tiltup_real r_a, s_u;
        if (!s->primed) s->kf_x[0] = theta_acc;
        /* r_a = R_still if still, else R_still + ((s_u0 + kappa |w|)/g)^2 */
        s_u = (TILTUP_KALMAN_UNMODELLED_ACCEL + TILTUP_KALMAN_UNMODELLED_ACCEL_PER_RATE * rate_norm)
              / TILTUP_KALMAN_GRAVITY;
        r_a = still ? TILTUP_KALMAN_R_ACCEL_STILL : TILTUP_KALMAN_R_ACCEL_STILL + s_u * s_u;
        kf_predict(s->kf_x, s->kf_P);
        /* gyro update z_g = theta_dot + b (skipped while saturated) */
        if (!gsat) kf_update(s->kf_x, s->kf_P, in->gyro[1], TILTUP_KALMAN_H_GYRO, TILTUP_KALMAN_R_GYRO, 0);
        /* accelerometer-tilt update z_a = theta (skipped when rejected) */
        if (!rejected) kf_update(s->kf_x, s->kf_P, theta_acc, TILTUP_KALMAN_H_ACCEL, r_a, 1);
        /* zero-rate update z_0 = theta_dot = 0 while still (variance R_0; R_0 = 0: off) */
        if (still && TILTUP_KALMAN_R_ZERO_RATE > R(0.0))
            kf_update(s->kf_x, s->kf_P, R(0.0), TILTUP_KALMAN_H_ZERO_RATE, TILTUP_KALMAN_R_ZERO_RATE, 0);
        th = s->kf_x[0];
        thd = s->kf_x[1];
    }
#else
    {
        tiltup_real rate, th_p, err, k_th, k_b;
        if (!s->primed) s->cf_theta = theta_acc;
        /* w = w_y, or the last unsaturated w_y while the gyro is at a rail */
        rate = gsat ? s->cf_last_rate : in->gyro[1];
        /* theta- = theta + dt (w - b) */
        th_p = s->cf_theta + dt * (rate - s->cf_bias);
        /* e = wrap(theta_acc - theta-) if accepted, else 0 */
        err = rejected ? R(0.0) : wrap(theta_acc - th_p);
        k_th = still ? TILTUP_COMPLEMENTARY_K_THETA_STILL : TILTUP_COMPLEMENTARY_K_THETA;
        k_b = still ? TILTUP_COMPLEMENTARY_K_BIAS_STILL : TILTUP_COMPLEMENTARY_K_BIAS;
        /* theta = theta- + k_th e;  b = b - k_b e;  theta_dot = w - b */
        s->cf_theta = th_p + k_th * err;
        s->cf_bias = s->cf_bias - k_b * err;
        s->cf_last_rate = rate;
        th = s->cf_theta;
        thd = rate - s->cf_bias;
    }
#endif
    /* yaw: Omega_g = -sin(theta) w_x + cos(theta) w_z;  Omega_e = r (w_R - w_L)/(2d) */
    om_g = -R_SIN(th) * in->gyro[0] + R_COS(th) * in->gyro[2];
    om_e = TILTUP_WHEELS_WHEEL_RADIUS * (s->wh_speed[1] - s->wh_speed[0]) / (R(2.0) * TILTUP_WHEELS_HALF_TRACK);
    /* c <- c + k_Omega ((Omega_g - Omega_e) - c);  Omega = Omega_g - c */
    s->yaw_offset = s->yaw_offset + TILTUP_WHEELS_K_YAW * ((om_g - om_e) - s->yaw_offset);
    s->gyro_pitch = theta_gyro;
    s->primed = 1;
    s->n_accel_rejected += (uint32_t)rejected;
    s->n_gyro_saturated += (uint32_t)gsat;

    e->theta = th;
    e->theta_dot = thd;
    e->yaw_rate = om_g - s->yaw_offset;
    e->forward_speed = v_hat;
    e->accel_rejected = rejected;
    e->still = still;
}

/* ---- 2. tilt-up law (controllers/tiltup.py) ---------------------------------------------- */

/* flywheel servo: tau_f = clip(k_f (w_f* - w_f), +-tau_f,max) */
static tiltup_real flywheel_servo(tiltup_real wf)
{
    return clip(TILTUP_LAW_FLYWHEEL_GAIN * (TILTUP_LAW_FLYWHEEL_SPEED - wf), -TILTUP_LAW_TORQUE_LIMIT[2],
                TILTUP_LAW_TORQUE_LIMIT[2]);
}

/* e = theta - theta_t (theta_t on the side the body lies on);
 * theta_dot_ref = -theta_dot_max tanh(w_n e / theta_dot_max) */
static tiltup_real rate_reference(tiltup_real th)
{
    tiltup_real side = th >= R(0.0) ? R(1.0) : R(-1.0);
    tiltup_real e = th - side * TILTUP_LAW_TARGET_ANGLE;
    return -TILTUP_LAW_RISE_RATE_MAX * R_TANH(TILTUP_LAW_K_E * e / TILTUP_LAW_RISE_RATE_MAX);
}

/* the yaw rate that gives the shaped pitch acceleration (unclamped) */
static tiltup_real yaw_rate_command(tiltup_real th, tiltup_real thd, tiltup_real pint, tiltup_real wf)
{
    tiltup_real H = TILTUP_LAW_I_FLY * wf;
    tiltup_real side = th >= R(0.0) ? R(1.0) : R(-1.0);
    /* a = -k_v (theta_dot - theta_dot_ref) - k_i int(theta_dot - theta_dot_ref) */
    tiltup_real a = -TILTUP_LAW_KD * (thd - rate_reference(th)) - TILTUP_LAW_KI * pint;
    tiltup_real sn = side * rmax(R_FABS(R_SIN(th)), TILTUP_LAW_SIN_FLOOR);
    /* c cos(theta) Omega^2 - H Omega + M = 0,  M = m g h - J a / sin(theta) */
    tiltup_real M = TILTUP_LAW_MGH - TILTUP_LAW_J * a / sn;
    tiltup_real cc = TILTUP_LAW_C * R_COS(th);
    tiltup_real disc = H * H - R(4.0) * cc * M;
    if (R_FABS(cc) < R(1e-12)) return M / rmax(H, R(1e-12));
    /* smaller root (H - sqrt(disc))/(2 c cos) written as 2M/(H + sqrt(disc));
     * no real root: the lift is at its maximum, Omega = H/(2 c cos) */
    if (disc >= R(0.0)) return R(2.0) * M / (H + R_SQRT(disc));
    return H / (R(2.0) * cc);
}

/* raw (unclipped) law command; updates the law's state (yaw integral, pitch integral, Omega_c) */
static void tiltup_law(tiltup_state *st, const estimate *e, tiltup_real wf, tiltup_real raw[3], tiltup_real *om_c_out)
{
    const tiltup_real dt = TILTUP_CONTROL_DT;
    const tiltup_real slew = TILTUP_LAW_YAW_SLEW * dt;
    tiltup_real om_raw = yaw_rate_command(e->theta, e->theta_dot, st->pitch_integral, wf);
    tiltup_real om_sat = clip(om_raw, R(0.0), TILTUP_LAW_YAW_RATE_MAX);
    /* Omega_c = Omega_c,prev + clip(Omega* - Omega_c,prev, +-alpha dt) */
    tiltup_real om_c = st->yaw_rate_ref + clip(om_sat - st->yaw_rate_ref, -TILTUP_LAW_YAW_SLEW * dt, slew);
    /* the pitch integral runs only while Omega_c is not limited */
    int free_ = (om_raw == om_c) || ((R_FABS(om_raw - om_c) < slew) && (om_raw == om_sat));
    tiltup_real err, s, c, Jz, dJz, H, Mz, td, tc, tf;
    st->pitch_integral = clip(st->pitch_integral + (free_ ? (e->theta_dot - rate_reference(e->theta)) * dt : R(0.0)),
                              -TILTUP_LAW_PITCH_INTEGRAL_LIMIT, TILTUP_LAW_PITCH_INTEGRAL_LIMIT);
    err = om_c - e->yaw_rate;
    /* integral <- clip(integral + e dt, +-limit)  (anti-windup) */
    st->yaw_integral = clip(st->yaw_integral + err * dt, -TILTUP_LAW_YAW_INTEGRAL_LIMIT, TILTUP_LAW_YAW_INTEGRAL_LIMIT);
    st->yaw_rate_ref = om_c;
    s = R_SIN(e->theta);
    c = R_COS(e->theta);
    /* J_z = J_lying sin^2 + J_upright cos^2;  J_z' = 2 sin cos (J_lying - J_upright) */
    Jz = TILTUP_LAW_J_YAW_LYING * s * s + TILTUP_LAW_J_YAW_UPRIGHT * c * c;
    dJz = R(2.0) * s * c * (TILTUP_LAW_J_YAW_LYING - TILTUP_LAW_J_YAW_UPRIGHT);
    H = TILTUP_LAW_I_FLY * wf;
    /* M_z = J_z (k_Omega e + k_i int e) - H sin(theta) theta_dot + J_z' theta_dot Omega */
    Mz = Jz * (TILTUP_LAW_K_YAW * err + TILTUP_LAW_K_YAW_I * st->yaw_integral) - H * s * e->theta_dot
         + dJz * e->theta_dot * e->yaw_rate;
    /* tau_d = r M_z / (2d);  tau_c = -k_v v;  tau_f = k_f (w_f* - w_f) */
    td = TILTUP_LAW_R_OVER_2D * Mz;
    tc = -TILTUP_LAW_DRIFT_GAIN * e->forward_speed;
    tf = TILTUP_LAW_FLYWHEEL_GAIN * (TILTUP_LAW_FLYWHEEL_SPEED - wf);
    raw[0] = tc - td;
    raw[1] = tc + td;
    raw[2] = tf;
    *om_c_out = om_c;
}

/* ---- 3. handover set (controllers/handover.py) ------------------------------------------- */

/* V = x^T S(Omega) x with S interpolated linearly in Omega (clamped); rho = min of the neighbours' */
static void handover_value(const tiltup_real x[NX], tiltup_real yaw_rate, tiltup_real *V, tiltup_real *rho)
{
    int j0, j1, i, k;
    tiltup_real w, acc = R(0.0);
    grid_weight(TILTUP_HANDOVER_YAW_RATE, TILTUP_HANDOVER_YAW_RATE_LEN, yaw_rate, &j0, &j1, &w);
    for (i = 0; i < NX; i++) {
        tiltup_real row = R(0.0);
        for (k = 0; k < NX; k++) {
            /* S_ik = (1 - w) S0_ik + w S1_ik */
            tiltup_real Sik = (R(1.0) - w) * TILTUP_HANDOVER_S[(j0 * NX + i) * NX + k]
                              + w * TILTUP_HANDOVER_S[(j1 * NX + i) * NX + k];
            row += Sik * x[k];
        }
        acc += x[i] * row;
    }
    *V = acc;
    *rho = rmin(TILTUP_HANDOVER_RHO[j0], TILTUP_HANDOVER_RHO[j1]);
}

/* ---- 4. scheduled LQR (controllers/balance.py, controllers/schedule.py) ------------------- */

static void balance_command(tiltup_state *st, const tiltup_real xb[NX], tiltup_real u[NU])
{
    int i0, i1, j0, j1, r, c;
    tiltup_real a, b, w00, w10, w01, w11;
    tiltup_real x_eq[NX], dx[NX];
    /* bilinear weights at the reference (Omega_ref, w_f,ref), clamped to the grid */
    grid_weight(TILTUP_SCHEDULE_YAW_RATE, TILTUP_SCHEDULE_YAW_RATE_LEN, st->ref[4], &i0, &i1, &a);
    grid_weight(TILTUP_SCHEDULE_FLYWHEEL_SPEED, TILTUP_SCHEDULE_FLYWHEEL_SPEED_LEN, st->ref[5], &j0, &j1, &b);
    a = clip(a, R(0.0), R(1.0));
    b = clip(b, R(0.0), R(1.0));
    /* T = (1-a)(1-b) T_ij + a(1-b) T_i+1,j + (1-a) b T_i,j+1 + a b T_i+1,j+1 */
    w00 = (R(1.0) - a) * (R(1.0) - b);
    w10 = a * (R(1.0) - b);
    w01 = (R(1.0) - a) * b;
    w11 = a * b;
#define NB TILTUP_SCHEDULE_FLYWHEEL_SPEED_LEN
#define BILIN(T, n, e) (w00 * T[(i0 * NB + j0) * (n) + (e)] + w10 * T[(i1 * NB + j0) * (n) + (e)] \
                        + w01 * T[(i0 * NB + j1) * (n) + (e)] + w11 * T[(i1 * NB + j1) * (n) + (e)])
    for (c = 0; c < NX; c++) x_eq[c] = BILIN(TILTUP_SCHEDULE_X_EQ, NX, c);
    /* the held position replaces x_eq's */
    x_eq[0] = st->ref[0];
    for (c = 0; c < NX; c++) dx[c] = xb[c] - x_eq[c];
    for (r = 0; r < NU; r++) {
        /* u = u_eq - K (x - x_eq) */
        tiltup_real acc = R(0.0);
        for (c = 0; c < NX; c++) acc += BILIN(TILTUP_SCHEDULE_K, NU * NX, r * NX + c) * dx[c];
        u[r] = BILIN(TILTUP_SCHEDULE_U_EQ, NU, r) - acc;
    }
#undef BILIN
#undef NB
}

/* ---- 5. supervisor (controllers/supervisor.py) ------------------------------------------- */

void tiltup_init(tiltup_state *s)
{
    int i;
    s->primed = 0;
    for (i = 0; i < 3; i++) {
        s->fe_prev_gyro[i] = R(0.0);
        s->fe_alpha[i] = R(0.0);
        s->fe_mean_gyro[i] = R(0.0);
        s->fe_mean_accel[i] = R(0.0);
        s->wh_angle[i] = R(0.0);
        s->wh_speed[i] = R(0.0);
        s->u_prev[i] = R(0.0);
        s->kf_x[i] = R(0.0);
    }
    s->fe_prev_speed = R(0.0);
    s->fe_fwd_accel = R(0.0);
    s->fe_quiet_steps = 0;
    s->fe_mean_count = 0;
#if TILTUP_ESTIMATOR_TILT_FILTER == TILTUP_TILT_KALMAN
    for (i = 0; i < 9; i++) s->kf_P[i] = TILTUP_KALMAN_P0[i];
#else
    for (i = 0; i < 9; i++) s->kf_P[i] = R(0.0);
#endif
    s->cf_theta = R(0.0);
    s->cf_bias = R(0.0);
    s->cf_last_rate = R(0.0);
    s->yaw_offset = R(0.0);
    s->gyro_pitch = R(0.0);
    s->n_accel_rejected = 0;
    s->n_gyro_saturated = 0;
    s->mode = TILTUP_MODE_LYING;
    s->mode_steps = 0;
    s->rest_steps = 0;
    s->still_steps = 0;
    s->s_hat = R(0.0);
    s->yaw_integral = R(0.0);
    s->pitch_integral = R(0.0);
    s->yaw_rate_ref = R(0.0);
    for (i = 0; i < NX; i++) s->ref[i] = R(0.0);
}

void tiltup_step(tiltup_state *s, const tiltup_sensor_input *in, tiltup_output *out)
{
    const tiltup_real dt = TILTUP_CONTROL_DT;
    estimate e;
    tiltup_real wf = in->flywheel_speed, xb[NX], xt[NX], V, rho, law_raw[NU], om_c, raw[NU], cmd[NU];
    int32_t mode, next, dwell, at_rest, guard, spun, handover, changed, in_bal, calibrated;
    int i;

    estimator_step(s, in, &e);

    /* s_hat = integral of v dt */
    s->s_hat = s->s_hat + e.forward_speed * dt;
    xb[0] = s->s_hat; xb[1] = e.theta; xb[2] = e.forward_speed; xb[3] = e.theta_dot; xb[4] = e.yaw_rate; xb[5] = wf;
    mode = s->mode;
    dwell = s->mode_steps >= TILTUP_SUPERVISOR_DWELL_STEPS;
    at_rest = R_FABS(e.theta_dot) < TILTUP_SUPERVISOR_REST_RATE;
    /* handover guard on the state relative to the reference BALANCE would start from:
     * position, yaw rate and flywheel speed held where they are, so only theta, v, theta_dot */
    for (i = 0; i < NX; i++) xt[i] = (i >= 1 && i <= 3) ? xb[i] : R(0.0);
    handover_value(xt, e.yaw_rate, &V, &rho);
#if TILTUP_SUPERVISOR_HANDOVER_RULE == TILTUP_HANDOVER_RULE_LYAPUNOV
    guard = V <= rho;
#else
    guard = R_FABS(e.theta) <= TILTUP_SUPERVISOR_SWITCH_ANGLE;
#endif
    s->rest_steps = (at_rest && R_FABS(e.theta) > TILTUP_SUPERVISOR_LYING_ANGLE) ? step_count(s->rest_steps) : 0;
    /* steps the estimator has reported the body still, in a row (gyro-bias calibration) */
    s->still_steps = e.still ? step_count(s->still_steps) : 0;
    calibrated = s->still_steps >= TILTUP_SUPERVISOR_CALIBRATION_STEPS;

    /* transitions, all on the mode before this step (mutually exclusive) */
    next = mode;
    spun = wf >= TILTUP_SUPERVISOR_SPIN_UP_FRACTION * TILTUP_LAW_FLYWHEEL_SPEED;
    handover = mode == TILTUP_MODE_TILT_UP && dwell && guard;
    if (mode == TILTUP_MODE_LYING && dwell) next = TILTUP_MODE_SPIN_UP;
    if (mode == TILTUP_MODE_SPIN_UP && dwell && spun && at_rest && calibrated) next = TILTUP_MODE_TILT_UP;
    if (handover) next = TILTUP_MODE_BALANCE;
    if (mode == TILTUP_MODE_TILT_UP && s->mode_steps >= TILTUP_SUPERVISOR_TILT_TIMEOUT_STEPS && !guard)
        next = TILTUP_MODE_FALLEN;
    /* BALANCE -> FALLEN: beyond the fall angle, or yawing away (the wheels lost their grip) */
    if (mode == TILTUP_MODE_BALANCE && (R_FABS(e.theta) > TILTUP_SUPERVISOR_FALL_ANGLE
                                        || R_FABS(e.yaw_rate) > TILTUP_SUPERVISOR_RUNAWAY_YAW_RATE))
        next = TILTUP_MODE_FALLEN;
    if (mode == TILTUP_MODE_FALLEN && dwell && s->rest_steps >= TILTUP_SUPERVISOR_REST_DWELL_STEPS)
        next = TILTUP_MODE_LYING;
    changed = next != mode;
    s->mode_steps = changed ? 0 : step_count(s->mode_steps);
    /* entering TILT_UP: fresh law integrals, yaw-rate command from the current yaw rate;
     * entering BALANCE: position reset, references held */
    if (changed && next == TILTUP_MODE_TILT_UP) {
        s->yaw_integral = R(0.0);
        s->pitch_integral = R(0.0);
        s->yaw_rate_ref = e.yaw_rate;
    }
    if (handover) {
        s->s_hat = R(0.0);
        xb[0] = s->s_hat;
        for (i = 0; i < NX; i++) s->ref[i] = xb[i];
    }
    s->mode = next;
    in_bal = next == TILTUP_MODE_BALANCE;

    /* the law runs every step (its state is reset on entering TILT_UP) */
    tiltup_law(s, &e, wf, law_raw, &om_c);
    {
        /* yaw braking of the reference: Omega_ref <- sign(Omega_ref) max(|Omega_ref| - a dt, 0) */
        tiltup_real om = s->ref[4];
        tiltup_real sg = om > R(0.0) ? R(1.0) : (om < R(0.0) ? R(-1.0) : R(0.0));
        s->ref[4] = sg * rmax(R_FABS(om) - TILTUP_SUPERVISOR_BRAKE_RATE * dt, R(0.0));
    }
    if (next == TILTUP_MODE_LYING) {
        for (i = 0; i < NU; i++) raw[i] = R(0.0);
    } else if (next == TILTUP_MODE_SPIN_UP) {
        /* flywheel servo, wheels damp O's drift */
        raw[0] = -TILTUP_LAW_DRIFT_GAIN * e.forward_speed;
        raw[1] = -TILTUP_LAW_DRIFT_GAIN * e.forward_speed;
        raw[2] = flywheel_servo(wf);
    } else if (next == TILTUP_MODE_TILT_UP) {
        for (i = 0; i < NU; i++) raw[i] = law_raw[i];
    } else if (next == TILTUP_MODE_BALANCE) {
        tiltup_real u_bal[NU];
        /* blend into BALANCE: u = (1 - lambda) u_tilt + lambda u_bal, lambda = t/blend */
        tiltup_real lam = clip(((tiltup_real)s->mode_steps * dt + dt) / TILTUP_SUPERVISOR_BLEND_S, R(0.0), R(1.0));
        balance_command(s, xb, u_bal);
        for (i = 0; i < NU; i++) raw[i] = (R(1.0) - lam) * law_raw[i] + lam * u_bal[i];
    } else {
        /* FALLEN: yaw brake tau_d = (r/2d) J_z,upright k_Omega (0 - Omega), common mode off;
         * flywheel speed held */
        tiltup_real td = -TILTUP_LAW_R_OVER_2D * TILTUP_LAW_J_YAW_UPRIGHT * TILTUP_LAW_K_YAW * e.yaw_rate;
        raw[0] = -td;
        raw[1] = td;
        raw[2] = flywheel_servo(wf);
    }
    for (i = 0; i < NU; i++) {
        cmd[i] = clip(raw[i], -TILTUP_LAW_TORQUE_LIMIT[i], TILTUP_LAW_TORQUE_LIMIT[i]);
    }
    /* rate limit after the switch: u = u_prev + clip(u - u_prev, +-r dt (1 - 1e-9)), strictly inside
     * the limit despite rounding; the window includes the step at t = rate_window_s
     * (TILTUP_SUPERVISOR_RATE_WINDOW_STEPS counts to rate_window_s + 1.5 dt, as the Python does) */
    if (in_bal && s->mode_steps < TILTUP_SUPERVISOR_RATE_WINDOW_STEPS) {
        const tiltup_real step = TILTUP_SUPERVISOR_TORQUE_RATE_LIMIT * dt * (R(1.0) - R(1e-9));
        for (i = 0; i < NU; i++) {
            tiltup_real du = clip(cmd[i] - s->u_prev[i], -step, step);
            cmd[i] = s->u_prev[i] + du;
        }
    }
    for (i = 0; i < NU; i++) {
        s->u_prev[i] = cmd[i];
        out->command[i] = cmd[i];
        out->unclipped[i] = raw[i];
    }
    for (i = 0; i < NX; i++) out->x_bal[i] = xb[i];
    out->lyapunov = V;
    out->level = rho;
    out->yaw_rate_command = om_c;
    out->mode = next;
    out->status = in_bal ? TILTUP_STATUS_OK : TILTUP_STATUS_INACTIVE;
    out->switched = handover;
    out->accel_rejected = e.accel_rejected;
}

const char *tiltup_inputs_hash(void) { return TILTUP_INPUTS_HASH; }
size_t tiltup_sizeof_state(void) { return sizeof(tiltup_state); }
size_t tiltup_sizeof_input(void) { return sizeof(tiltup_sensor_input); }
size_t tiltup_sizeof_output(void) { return sizeof(tiltup_output); }
size_t tiltup_sizeof_real(void) { return sizeof(tiltup_real); }
