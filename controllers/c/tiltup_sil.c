/*
 * tiltup_sil.c -- host-side helpers for software-in-the-loop tests and the benchmark.
 * Not firmware: it uses clock_gettime (POSIX) to time the step.
 */
#define _POSIX_C_SOURCE 199309L
#include <time.h>

#include "tiltup_controller.h"

void tiltup_step_many(tiltup_state *states, const tiltup_sensor_input *inputs, tiltup_output *outputs, int32_t n);
void tiltup_run(tiltup_state *s, const tiltup_sensor_input *seq, tiltup_output *outputs, int32_t steps);
double tiltup_bench(const tiltup_sensor_input *seq, int32_t steps, int32_t repeats, double *loop_ns, double *step_ns);

/* One step for n independent controllers (states[i] <- inputs[i]). */
void tiltup_step_many(tiltup_state *states, const tiltup_sensor_input *inputs, tiltup_output *outputs, int32_t n)
{
    int32_t i;
    for (i = 0; i < n; i++) tiltup_step(&states[i], &inputs[i], &outputs[i]);
}

/* A whole recorded sequence through one controller (state initialised first). */
void tiltup_run(tiltup_state *s, const tiltup_sensor_input *seq, tiltup_output *outputs, int32_t steps)
{
    int32_t k;
    tiltup_init(s);
    for (k = 0; k < steps; k++) tiltup_step(s, &seq[k], &outputs[k]);
}

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

/* Time the step over `repeats` passes of a sequence.
 * loop_ns[r]: wall time of pass r divided by the steps (the loop timed as a whole);
 * step_ns[r * steps + k]: step k of pass r timed alone (includes one clock_gettime, ~20-30 ns).
 * Returns the checksum of the commands (so that nothing is optimised away). */
double tiltup_bench(const tiltup_sensor_input *seq, int32_t steps, int32_t repeats, double *loop_ns, double *step_ns)
{
    tiltup_state s;
    tiltup_output out;
    double sum = 0.0, t0, t1;
    int32_t r, k;
    for (r = 0; r < repeats; r++) {
        tiltup_init(&s);
        t0 = now_ns();
        for (k = 0; k < steps; k++) {
            tiltup_step(&s, &seq[k], &out);
            sum += (double)out.command[0];
        }
        t1 = now_ns();
        loop_ns[r] = (t1 - t0) / (double)steps;
    }
    for (r = 0; r < repeats; r++) {
        tiltup_init(&s);
        for (k = 0; k < steps; k++) {
            t0 = now_ns();
            tiltup_step(&s, &seq[k], &out);
            t1 = now_ns();
            step_ns[(long)r * steps + k] = t1 - t0;
            sum += (double)out.command[1];
        }
    }
    return sum;
}
