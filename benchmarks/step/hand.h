/*
 * A TDC + TDO step written by hand from docs/algorithm.md, for benchmarks/step_bench.py: the
 * yardstick the generated step is measured against. The design numbers come from
 * hand_design.h, which step_bench.py writes (HAND_R, HAND_D, HAND_DS, HAND_N = max(d, ds),
 * HAND_TS, HAND_B_HAT, HAND_B_M, HAND_ALPHA, HAND_A_M, HAND_K, hand_real_t).
 */
#ifndef HAND_H
#define HAND_H

#include "hand_design.h"

typedef struct {
    hand_real_t zhat[HAND_R];      /* observer state zhat_1 ... zhat_r */
    hand_real_t u[HAND_N];         /* ring: applied inputs, u[head] is u_{k-N} */
    hand_real_t w[HAND_N];         /* ring: observer estimates w, w[head] is w_{k-N} */
    unsigned head;
} hand_state_t;

void hand_init(hand_state_t *s);
hand_real_t hand_step(hand_state_t *s, hand_real_t y, hand_real_t r);

#endif /* HAND_H */
