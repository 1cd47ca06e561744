/*
 * The discrete TDC + TDO of docs/algorithm.md, written the way a firmware engineer would write it by hand:
 * the equations as printed, loops over the observer states, two ring buffers of N = max(d, ds)
 * entries. No input limits. With -DHAND_GUARD it also does what the generated step does with
 * non-finite values: a NaN or infinite y, r or new value drops the sample (the state is left
 * as it was, the last applied input is returned).
 */
#include "hand.h"

static const hand_real_t a_m[HAND_R] = HAND_A_M;     /* reference model a_m1 ... a_mr */
static const hand_real_t k[HAND_R] = HAND_K;         /* observer gains K_1 ... K_r */

void hand_init(hand_state_t *s)
{
    unsigned i;
    for (i = 0; i < HAND_R; ++i) s->zhat[i] = 0;
    for (i = 0; i < HAND_N; ++i) { s->u[i] = 0; s->w[i] = 0; }
    s->head = 0;
}

#ifdef HAND_GUARD
/* v - v is 0 for a finite v, NaN otherwise; NaN is the one value not equal to itself */
static int finite(hand_real_t v) { return v - v == v - v; }
#define LAST_INPUT (s->u[s->head == 0 ? HAND_N - 1 : s->head - 1])
#endif

hand_real_t hand_step(hand_state_t *s, hand_real_t y, hand_real_t r)
{
    unsigned i;
    unsigned at_d = s->head + (HAND_N - HAND_D);     /* ring slot of u_{k-d}, w_{k-d} */
    unsigned at_ds = s->head + (HAND_N - HAND_DS);   /* ring slot of u_{k-ds}, w_{k-ds} */
    hand_real_t e, v, u, w, zhat_next[HAND_R];
    if (at_d >= HAND_N) at_d -= HAND_N;
    if (at_ds >= HAND_N) at_ds -= HAND_N;
#ifdef HAND_GUARD
    if (!finite(y) || !finite(r)) return LAST_INPUT;
#endif

    e = s->zhat[0] - y;
    /* (30) u_k = u_{k-d} + (1/b_hat) (-w_{k-d} + sum_i a_mi zhat_i + b_m r_k) */
    v = -s->w[at_d];
    for (i = 0; i < HAND_R; ++i) v += a_m[i] * s->zhat[i];
    v += HAND_B_M * r;
    u = s->u[at_d] + v * (1 / HAND_B_HAT);
    /* (29) w_k = alpha (w_{k-ds} - b_hat u_{k-ds} + b_hat u_k) + K_r e_k */
    w = HAND_ALPHA * (s->w[at_ds] - HAND_B_HAT * s->u[at_ds] + HAND_B_HAT * u) + k[HAND_R - 1] * e;
    /* zhat_i,k+1 = zhat_i + Ts (zhat_i+1 + K_i e), zhat_r,k+1 = zhat_r + Ts w */
    for (i = 0; i + 1 < HAND_R; ++i) zhat_next[i] = s->zhat[i] + HAND_TS * (s->zhat[i + 1] + k[i] * e);
    zhat_next[HAND_R - 1] = s->zhat[HAND_R - 1] + HAND_TS * w;
#ifdef HAND_GUARD
    if (!finite(u) || !finite(w)) return LAST_INPUT;
    for (i = 0; i < HAND_R; ++i) if (!finite(zhat_next[i])) return LAST_INPUT;
#endif

    for (i = 0; i < HAND_R; ++i) s->zhat[i] = zhat_next[i];
    s->u[s->head] = u;
    s->w[s->head] = w;
    if (++s->head == HAND_N) s->head = 0;
    return u;
}
