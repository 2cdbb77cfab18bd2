#include "plan.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "crc32.h"
#include "proto.h"
#include "text.h"
#include "wire.h"

#define TS_RELATIVE_TOLERANCE 1e-9 /* section 3: Ts_s must equal the target's */

/* the fixed part (offsets of section 3) */
enum {
    OFF_N = 0, OFF_ND = 4, OFF_NC = 8, OFF_FLAGS = 12, OFF_SEED = 16, OFF_TS = 24, OFF_TAU = 32,
    OFF_U_BIAS = 40, OFF_U_GAIN = 48, OFF_U_HOLD = 56, OFF_JIT_AMP = 64, OFF_JIT_FREQ = 72, OFF_JIT_PHASE = 80,
    OFF_U_MIN = 88, OFF_U_MAX = 96, OFF_Y_MIN = 104, OFF_Y_MAX = 112, OFF_X0 = 120,
};

void plan_free(plan_t *plan) {
    if (!plan) return;
    free(plan->mem);
    free(plan);
}

unsigned plan_decode(const uint8_t *p, size_t len, plan_t **out, char *err, size_t errlen) {
    *out = NULL;
    if (len < LOAD_FIXED_BYTES) {
        snprintf(err, errlen, "LOAD: payload too short (%zu bytes)", len);
        return ERR_BAD_MESSAGE;
    }
    uint32_t n = rd_u32(p + OFF_N), nd = rd_u32(p + OFF_ND), nc = rd_u32(p + OFF_NC);
    if (n < 1 || n > PROTO_MAX_SAMPLES) {
        snprintf(err, errlen, "LOAD: n_samples = %u outside [1, %u]", n, PROTO_MAX_SAMPLES);
        return ERR_BAD_PLAN;
    }
    if (nc > PROTO_MAX_ORDER) {
        snprintf(err, errlen, "LOAD: controller order %u > %u", nc, PROTO_MAX_ORDER);
        return ERR_BAD_PLAN;
    }
    if (nd > PROTO_MAX_DELAY_SAMPLES) {
        snprintf(err, errlen, "LOAD: delay of %u samples > %u", nd, PROTO_MAX_DELAY_SAMPLES);
        return ERR_BAD_PLAN;
    }
    if (len < LOAD_FIXED_BYTES + 2u) {
        snprintf(err, errlen, "LOAD: payload too short (%zu bytes)", len);
        return ERR_BAD_MESSAGE;
    }
    size_t label_len = rd_u16(p + LOAD_FIXED_BYTES);
    if (len < LOAD_FIXED_BYTES + 2u + label_len) {
        snprintf(err, errlen, "LOAD: payload too short (%zu bytes)", len);
        return ERR_BAD_MESSAGE;
    }
    /* the arrays: A nc*nc, B nc*2, C nc, D 2, xc0 nc, r N, u_ff N, d N */
    uint64_t n_ctrl = (uint64_t)nc * nc + 2u * nc + nc + 2u + nc;
    uint64_t n_arrays = n_ctrl + 3u * (uint64_t)n;
    uint64_t expect = LOAD_FIXED_BYTES + 2u + label_len + 8u * n_arrays;
    if ((uint64_t)len != expect) {
        snprintf(err, errlen, "LOAD: %zu bytes, the layout for N = %u, nc = %u needs %llu", len, n, nc,
                 (unsigned long long)expect);
        return ERR_BAD_MESSAGE;
    }
    plan_t *pl = calloc(1, sizeof *pl);
    /* arrays + workspace: xc, xc_next (nc each), the delay line (nd + 1) */
    uint64_t n_doubles = n_arrays + 2u * nc + nd + 1u;
    double *mem = pl ? malloc((size_t)(n_doubles * sizeof(double))) : NULL;
    if (!pl || !mem) {
        free(pl);
        snprintf(err, errlen, "LOAD: out of memory for a plan of %u samples", n);
        return ERR_INTERNAL;
    }
    pl->mem = mem;
    pl->n = n;
    pl->nd = nd;
    pl->nc = nc;
    pl->flags = rd_u32(p + OFF_FLAGS);
    pl->seed = rd_u64(p + OFF_SEED);
    pl->Ts_s = rd_f64(p + OFF_TS);
    pl->tau_s = rd_f64(p + OFF_TAU);
    pl->u_bias_V = rd_f64(p + OFF_U_BIAS);
    pl->u_gain = rd_f64(p + OFF_U_GAIN);
    pl->u_hold_V = rd_f64(p + OFF_U_HOLD);
    pl->jitter_amplitude_V = rd_f64(p + OFF_JIT_AMP);
    pl->jitter_freq_rad_s = rd_f64(p + OFF_JIT_FREQ);
    pl->jitter_phase_rad = rd_f64(p + OFF_JIT_PHASE);
    pl->u_min_V = rd_f64(p + OFF_U_MIN);
    pl->u_max_V = rd_f64(p + OFF_U_MAX);
    pl->y_min_m = rd_f64(p + OFF_Y_MIN);
    pl->y_max_m = rd_f64(p + OFF_Y_MAX);
    rd_f64s(pl->x0, p + OFF_X0, 4);
    text_one_line(pl->label, sizeof pl->label, (const char *)p + LOAD_FIXED_BYTES + 2, label_len);
    const uint8_t *a = p + LOAD_FIXED_BYTES + 2 + label_len;
    double *m = mem;
    size_t sizes[8] = {(size_t)nc * nc, 2u * (size_t)nc, nc, 2u, nc, n, n, n};
    double **dst[8] = {&pl->A, &pl->B, &pl->C, &pl->D, &pl->xc0, &pl->r_m, &pl->u_ff_V, &pl->d_V};
    for (int i = 0; i < 8; i++) {
        *dst[i] = m;
        rd_f64s(m, a, sizes[i]);
        m += sizes[i];
        a += 8 * sizes[i];
    }
    pl->xc = m;
    pl->xc_next = m + nc;
    pl->dbuf_V = m + 2 * nc;
    pl->load_crc32 = crc32_update(0, p, len);
    *out = pl;
    return ERR_NONE;
}

static int all_finite(const double *x, size_t n) {
    for (size_t i = 0; i < n; i++)
        if (!isfinite(x[i])) return 0;
    return 1;
}

unsigned plan_check(plan_t *pl, const rig_params_t *rig, char *err, size_t errlen) {
    sbuf_t sb;
    sb_init(&sb, err, errlen);
    int problems = 0;
#define PROBLEM(...)                                                                                              \
    do {                                                                                                          \
        sb_printf(&sb, problems++ ? "; " : "plan refused: ");                                                     \
        sb_printf(&sb, __VA_ARGS__);                                                                              \
    } while (0)
    /* every float finite: the scalars, then the arrays, in wire order (Load.problems) */
    const struct {
        const char *name;
        double v;
    } scalars[] = {{"Ts_s", pl->Ts_s},
                   {"tau_s", pl->tau_s},
                   {"u_bias_V", pl->u_bias_V},
                   {"u_gain", pl->u_gain},
                   {"u_hold_V", pl->u_hold_V},
                   {"jitter_amplitude_V", pl->jitter_amplitude_V},
                   {"jitter_freq_rad_s", pl->jitter_freq_rad_s},
                   {"jitter_phase_rad", pl->jitter_phase_rad},
                   {"u_min_V", pl->u_min_V},
                   {"u_max_V", pl->u_max_V},
                   {"y_min_m", pl->y_min_m},
                   {"y_max_m", pl->y_max_m}};
    for (size_t i = 0; i < sizeof scalars / sizeof scalars[0]; i++)
        if (!isfinite(scalars[i].v)) PROBLEM("%s is not finite", scalars[i].name);
    size_t nc = pl->nc, n = pl->n;
    const struct {
        const char *name;
        const double *x;
        size_t n;
    } arrays[] = {{"x0", pl->x0, 4},   {"A", pl->A, nc * nc}, {"B", pl->B, 2 * nc},    {"C", pl->C, nc},
                  {"D", pl->D, 2},     {"xc0", pl->xc0, nc},  {"r_m", pl->r_m, n},     {"u_ff_V", pl->u_ff_V, n},
                  {"d_V", pl->d_V, n}};
    for (size_t i = 0; i < sizeof arrays / sizeof arrays[0]; i++)
        if (!all_finite(arrays[i].x, arrays[i].n)) PROBLEM("%s has non-finite entries", arrays[i].name);
    if (pl->flags) PROBLEM("unknown LOAD flags 0x%08x", pl->flags);
    /* the plan table's checks (PLAN_FIELDS order); NaN fails every check */
    if (!(pl->Ts_s > 0)) PROBLEM("Ts_s must be > 0");
    if (!(pl->jitter_amplitude_V >= 0)) PROBLEM("jitter_amplitude_V must be >= 0");
    if (!(pl->jitter_freq_rad_s >= 0)) PROBLEM("jitter_freq_rad_s must be >= 0");
    if (!(pl->u_min_V < pl->u_max_V)) PROBLEM("u_min_V must be < u_max_V");
    if (!(pl->y_min_m < pl->y_max_m)) PROBLEM("y_min_m must be < y_max_m");
    if (!problems && fabs(pl->Ts_s - rig->Ts_s) > TS_RELATIVE_TOLERANCE * rig->Ts_s) {
        char a[32], b[32];
        fmt_g(a, sizeof a, pl->Ts_s);
        fmt_g(b, sizeof b, rig->Ts_s);
        PROBLEM("plan Ts = %s s, this target runs at Ts = %s s", a, b);
    }
    /* section 7: the applied limits are the intersection of the plan's and the target's */
    double u_min = fmax(pl->u_min_V, rig->u_min_V), u_max = fmin(pl->u_max_V, rig->u_max_V);
    double y_min = fmax(pl->y_min_m, rig->y_min_m), y_max = fmin(pl->y_max_m, rig->y_max_m);
    if (!problems && !(u_min < u_max && y_min < y_max)) PROBLEM("the plan's limits do not overlap the target's");
#undef PROBLEM
    if (problems) return ERR_BAD_PLAN;
    pl->u_min_V = u_min;
    pl->u_max_V = u_max;
    pl->y_min_m = y_min;
    pl->y_max_m = y_max;
    pl->tau_s = pl->nd * pl->Ts_s; /* the delay realised */
    return ERR_NONE;
}
