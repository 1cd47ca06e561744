/*
 * Step-cost harness for benchmarks/step_bench.py. One of three steps, chosen at compile time,
 * each compiled in its own translation unit so that nothing is inlined into the loop:
 *   -DSTEP_GENERATED  tdc.h / tdc.c from iol-gen
 *   -DSTEP_HAND       hand.h / hand.c, written by hand
 *   -DSTEP_CASADI     casadi_law.h / casadi_law.c from casadi.CodeGenerator (state ping-pong)
 *   -DSTEP_MIMO       tdc.h / tdc.c from iol-gen for a plant with TDC_NUM_OUTPUTS = m outputs
 *                     (benchmarks/mimo_step_bench.py): output i gets y and (i + 1) r; u[0] is returned
 * and -DREAL=float or double. Inputs: a fixed table of y (a linear-congruential sequence in
 * [-0.5, 0.5), exact in float) and r (a unit step at sample 100), cycled.
 *
 *   harness count STEPS          run STEPS steps (for callgrind), print the last u
 *   harness time STEPS REPEATS   best wall time of STEPS steps over REPEATS runs [ns per step]
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define INPUTS 1000

#if defined(STEP_GENERATED)
#include "tdc.h"
static tdc_state_t state;
static void reset(void) { tdc_init(&state); }
static REAL step(REAL y, REAL r) { return tdc_step(&state, y, r); }
#elif defined(STEP_HAND)
#include "hand.h"
static hand_state_t state;
static void reset(void) { hand_init(&state); }
static REAL step(REAL y, REAL r) { return hand_step(&state, y, r); }
#elif defined(STEP_CASADI)
#include "casadi_law.h"
static casadi_real law_state[2][LAW_STATE_SIZE];   /* this sample's and the next one's */
static int current;
static const casadi_real *law_arg[LAW_SZ_ARG];
static casadi_real *law_res[LAW_SZ_RES];
static casadi_int law_iw[LAW_SZ_IW + 1];
static casadi_real law_w[LAW_SZ_W + 1];
static void reset(void) { memset(law_state, 0, sizeof law_state); current = 0; }
static REAL step(REAL y, REAL r)
{
    casadi_real u;
    law_arg[0] = law_state[current];
    law_arg[1] = &y;
    law_arg[2] = &r;
    law_res[0] = &u;
    law_res[1] = law_state[1 - current];
    casadi_law(law_arg, law_res, law_iw, law_w, 0);
    current = 1 - current;
    return u;
}
#elif defined(STEP_MIMO)
#include "tdc.h"
static tdc_state_t state;
static void reset(void) { tdc_init(&state); }
static REAL step(REAL y, REAL r)
{
    REAL y_vector[TDC_NUM_OUTPUTS], r_vector[TDC_NUM_OUTPUTS], u[TDC_NUM_OUTPUTS];
    unsigned i;
    for (i = 0u; i < TDC_NUM_OUTPUTS; ++i) {
        y_vector[i] = y;
        r_vector[i] = (REAL)(i + 1u) * r;
    }
    tdc_step(&state, y_vector, r_vector, u);
    return u[0];
}
#else
#error "define STEP_GENERATED, STEP_HAND, STEP_CASADI or STEP_MIMO"
#endif

static REAL ys[INPUTS], rs[INPUTS];

static void make_inputs(void)
{
    unsigned long seed = 12345u;
    int k;
    for (k = 0; k < INPUTS; ++k) {
        seed = (1103515245u * seed + 12345u) & 0x7fffffffu;
        ys[k] = (REAL)((long)(seed >> 7) - (1L << 23)) / (REAL)(1L << 24);
        rs[k] = (k < 100) ? (REAL)0 : (REAL)1;
    }
}

static REAL run(long steps)
{
    REAL u = 0;
    long k;
    int i = 0;
    for (k = 0; k < steps; ++k) {
        u = step(ys[i], rs[i]);
        if (++i == INPUTS) i = 0;
    }
    return u;
}

static double seconds(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

int main(int argc, char **argv)
{
    long steps;
    if (argc < 3) return 2;
    steps = atol(argv[2]);
    make_inputs();
    reset();
    if (strcmp(argv[1], "count") == 0) {
        printf("%.17g\n", (double)run(steps));
        return 0;
    }
    if (strcmp(argv[1], "time") == 0 && argc == 4) {
        double best = 1e300;
        int repeat, repeats = atoi(argv[3]);
        for (repeat = 0; repeat < repeats; ++repeat) {
            double start, elapsed;
            volatile REAL sink;
            reset();
            start = seconds();
            sink = run(steps);
            elapsed = seconds() - start;
            (void)sink;
            if (elapsed < best) best = elapsed;
        }
        printf("%.4f\n", 1e9 * best / (double)steps);
        return 0;
    }
    return 2;
}
