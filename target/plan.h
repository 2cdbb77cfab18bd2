/* The plan a LOAD carries (docs/protocol.md section 3, LOAD), as the control loop runs it. */
#ifndef TM_PLAN_H
#define TM_PLAN_H

#include <stddef.h>
#include <stdint.h>

#include "config.h"

#define PLAN_LABEL_MAX 256 /* bytes of the label kept for the log */

typedef struct {
    uint32_t n;  /* N: samples */
    uint32_t nd; /* input delay [samples] */
    uint32_t nc; /* controller order */
    uint32_t flags;
    uint64_t seed;
    double Ts_s, tau_s, u_bias_V, u_gain, u_hold_V;
    double jitter_amplitude_V, jitter_freq_rad_s, jitter_phase_rad;
    double u_min_V, u_max_V, y_min_m, y_max_m; /* after plan_check: the intersection with the target's */
    double x0[4];
    char label[PLAN_LABEL_MAX];
    /* the arrays (row-major), in one allocation */
    double *A, *B, *C, *D, *xc0, *r_m, *u_ff_V, *d_V;
    /* the loop's workspace, allocated with the plan: nothing is allocated while it runs */
    double *xc, *xc_next, *dbuf_V; /* dbuf_V: nd + 1 commands */
    uint32_t load_crc32;           /* CRC-32 of the LOAD payload as received (READY) */
    void *mem;
} plan_t;

/* Decode a LOAD payload into a new plan (*out; free with plan_free). Returns ERR_NONE, or
 * ERR_BAD_MESSAGE (a size that does not match the layout), ERR_BAD_PLAN (N, nc or nd beyond the
 * protocol's bounds), ERR_INTERNAL (out of memory), with the reference implementation's text. */
unsigned plan_decode(const uint8_t *payload, size_t len, plan_t **out, char *err, size_t errlen);

/* The checks of section 3 against this target's [rig] (as the emulator's plan_from_load): every
 * number finite, flags 0, Ts_s > 0, jitter >= 0, u_min < u_max, y_min < y_max, Ts equal to the
 * target's (relative 1e-9), limits overlapping the target's. ERR_NONE (and the plan's limits set
 * to the intersection) or ERR_BAD_PLAN with "plan refused: ...". */
unsigned plan_check(plan_t *plan, const rig_params_t *rig, char *err, size_t errlen);

void plan_free(plan_t *plan);

#endif
