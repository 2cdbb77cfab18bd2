/* HAL "twin": the nonlinear twin of the rig, the same equations as the numba kernel
 * (twomass/drivers/kernel.py, twomass/drivers/sim.py) from the actuator on:
 *
 *   measurement   y = x3 + n,  n ~ N(0, sensor_noise_std_m^2) white (its own generator, see below)
 *   actuator      holds the load at u_ss(x1) = c0 + c1 x1 + c2 x1^2; incremental gain k_m k_u(x1):
 *                 u_eff = k_m u_d (v / u_ss(x1) - 1), u_d = (m + M) g R / Psi   [model V]
 *   friction      optional Karnopp stiction / Coulomb friction on the active mass
 *   mechanics     exact ZOH discretisation of paper eq. (1) for [sim.plant] over [plant]
 *   end stops     of the active mass at [rig] x1_min_m, x1_max_m (inelastic)
 *
 * The signal chain before the plant input (controller, pre-compensation, jitter, limits, delay,
 * disturbance) is the control loop's (loop.c), so a hardware HAL gets it unchanged.
 *
 * Sensor noise: xoshiro256** seeded by splitmix64 from the plan's seed, normals by Marsaglia's
 * polar method. numpy's generator differs, so with noise on a run equals `--driver sim` only in
 * distribution (tests/test_c_target.py checks the noise level); with sensor_noise_std_m = 0 it
 * equals it to rounding. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "config_table.h"
#include "expm.h"
#include "hal.h"
#include "text.h"
#include "twin.h"

#define NOISE_STREAM 0x5E750ULL /* the emulator's stream key: default_rng([seed, 0x5E750]) */
#define TWIN_INPUTS 2            /* u_eff and the friction force */
#define TWIN_DESC_BYTES 2048

typedef struct {
    uint64_t s[4];
    int have_spare;
    double spare;
} rng_t;

struct hal {
    double Ad[TWIN_STATES * TWIN_STATES], Bd[TWIN_STATES], Ed[TWIN_STATES];
    double c0, c1, c2;   /* true u_ss polynomial [V, V/m, V/m^2] */
    double km_ud_V;      /* k_m u_d [V] */
    double F_static_N, F_coulomb_N, v_stick_m_s, mass_m_kg;
    double a1[TWIN_STATES], b1; /* row 1 of the continuous A, B[1]: the force balance on the active mass */
    double x1_min_m, x1_max_m;
    int friction;
    double noise_std_m;
    rng_t rng;
    double xp[TWIN_STATES]; /* [x1, x1', x3, x3'] */
    double output_V;
    char desc[TWIN_DESC_BYTES];
};

/* ------------------------------------------------------------------ plant */

void twin_state_matrices(const plant_params_t *p, double A[TWIN_STATES * TWIN_STATES], double *b1) {
    double k = p->k, m = p->m, M = p->M, eta = p->eta, zeta = p->zeta;
    const double a[TWIN_STATES * TWIN_STATES] = {
        0.0,    1.0,               0.0,    0.0,       /* */
        -k / m, -(eta + zeta) / m, k / m,  zeta / m,  /* */
        0.0,    0.0,               0.0,    1.0,       /* */
        k / M,  zeta / M,          -k / M, -zeta / M, /* */
    };
    memcpy(A, a, sizeof a);
    *b1 = p->Psi / (p->R * m);
}

int twin_discretize(const plant_params_t *p, double Ts_s, double Ad[TWIN_STATES * TWIN_STATES],
                    double Bd[TWIN_STATES], double Ed[TWIN_STATES]) {
    enum { N = TWIN_STATES + TWIN_INPUTS };
    double A[TWIN_STATES * TWIN_STATES], b1;
    twin_state_matrices(p, A, &b1);
    /* M = [[A, B, E0], [0, 0, 0]] Ts;  expm(M) = [[Ad, Bd, Ed], [0, I]] */
    double mat[N * N] = {0};
    for (int i = 0; i < TWIN_STATES; i++)
        for (int j = 0; j < TWIN_STATES; j++) mat[i * N + j] = A[i * TWIN_STATES + j] * Ts_s;
    mat[1 * N + TWIN_STATES] = b1 * Ts_s;            /* B = [0, Psi / (R m), 0, 0] */
    mat[1 * N + TWIN_STATES + 1] = 1.0 / p->m * Ts_s; /* E[:, 0] = [0, 1 / m, 0, 0]: a force on the active mass */
    double e[N * N];
    if (expm(mat, N, e)) return -1;
    for (int i = 0; i < TWIN_STATES; i++) {
        for (int j = 0; j < TWIN_STATES; j++) Ad[i * TWIN_STATES + j] = e[i * N + j];
        Bd[i] = e[i * N + TWIN_STATES];
        Ed[i] = e[i * N + TWIN_STATES + 1];
    }
    return 0;
}

/* ------------------------------------------------------------------ noise */

static uint64_t splitmix64(uint64_t *x) {
    uint64_t z = (*x += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static void rng_seed(rng_t *r, uint64_t seed) {
    uint64_t x = seed ^ (NOISE_STREAM << 40);
    for (int i = 0; i < 4; i++) r->s[i] = splitmix64(&x);
    r->have_spare = 0;
}

static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

static uint64_t xoshiro(rng_t *r) { /* xoshiro256** (Blackman, Vigna) */
    uint64_t *s = r->s;
    uint64_t out = rotl(s[1] * 5, 7) * 9;
    uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return out;
}

static double uniform_pm1(rng_t *r) { return (double)(xoshiro(r) >> 11) * 0x1.0p-52 - 1.0; } /* [-1, 1) */

static double normal(rng_t *r) { /* Marsaglia's polar method: 4/pi tries per pair on average */
    if (r->have_spare) {
        r->have_spare = 0;
        return r->spare;
    }
    double u, v, s;
    do {
        u = uniform_pm1(r);
        v = uniform_pm1(r);
        s = u * u + v * v;
    } while (s >= 1.0 || s == 0.0);
    double f = sqrt(-2.0 * log(s) / s);
    r->spare = v * f;
    r->have_spare = 1;
    return u * f;
}

/* ------------------------------------------------------------------ HAL */

static int twin_open(hal_t **out, const target_config_t *cfg, char *err, size_t errlen) {
    hal_t *h = calloc(1, sizeof *h);
    if (!h) {
        snprintf(err, errlen, "hal twin: out of memory");
        return -1;
    }
    const plant_params_t *p = &cfg->sim_plant;
    if (twin_discretize(p, cfg->rig.Ts_s, h->Ad, h->Bd, h->Ed)) {
        snprintf(err, errlen, "hal twin: cannot discretise the plant of [sim.plant] at Ts = %g s", cfg->rig.Ts_s);
        free(h);
        return -1;
    }
    double A[TWIN_STATES * TWIN_STATES];
    twin_state_matrices(p, A, &h->b1);
    memcpy(h->a1, A + TWIN_STATES, sizeof h->a1);
    h->c0 = cfg->sim.u_ss_coeffs[0];
    h->c1 = cfg->sim.u_ss_coeffs[1];
    h->c2 = cfg->sim.u_ss_coeffs[2];
    h->km_ud_V = cfg->sim.k_m * config_gravity_feedforward_V(p);
    h->F_static_N = cfg->sim.static_friction_N;
    h->F_coulomb_N = cfg->sim.coulomb_friction_N;
    h->v_stick_m_s = cfg->sim.stick_velocity_m_s;
    h->mass_m_kg = p->m;
    h->friction = h->F_static_N > 0.0 || h->F_coulomb_N > 0.0;
    h->x1_min_m = cfg->rig.x1_min_m;
    h->x1_max_m = cfg->rig.x1_max_m;
    h->noise_std_m = cfg->sim.sensor_noise_std_m;
    h->output_V = cfg->rig.safe_output_V;
    sbuf_t sb;
    sb_init(&sb, h->desc, sizeof h->desc);
    sb_printf(&sb, "{\"u_ss_coeffs\": [");
    for (int i = 0; i < U_SS_COEFFS; i++) {
        if (i) sb_printf(&sb, ", ");
        sb_json_number(&sb, cfg->sim.u_ss_coeffs[i]);
    }
    sb_printf(&sb, "], \"k_m\": ");
    sb_json_number(&sb, cfg->sim.k_m);
    sb_printf(&sb, ", \"sensor_noise_std_m\": ");
    sb_json_number(&sb, h->noise_std_m);
    sb_printf(&sb, ", \"static_friction_N\": ");
    sb_json_number(&sb, h->F_static_N);
    sb_printf(&sb, ", \"coulomb_friction_N\": ");
    sb_json_number(&sb, h->F_coulomb_N);
    sb_printf(&sb, ", \"plant\": {");
    int first = 1;
    for (int i = 0; i < PLANT_PARAMS; i++) {
        if (!(cfg->sim_plant_set & (1u << i))) continue;
        double v = *(const double *)(const void *)((const char *)&cfg->sim_plant_over + PLANT_OFFSETS[i]);
        sb_printf(&sb, "%s\"%s\": ", first ? "" : ", ", PLANT_KEYS[i]);
        sb_json_number(&sb, v);
        first = 0;
    }
    sb_printf(&sb, "}, \"noise_generator\": \"xoshiro256** + polar normals\"}");
    *out = h;
    return 0;
}

static int twin_begin_run(hal_t *h, const double x0[4], uint64_t seed, char *err, size_t errlen) {
    (void)err;
    (void)errlen;
    memcpy(h->xp, x0, sizeof h->xp);
    rng_seed(&h->rng, seed);
    return 0;
}

static int twin_read(hal_t *h, double *y_m) {
    double n = h->noise_std_m > 0.0 ? h->noise_std_m * normal(&h->rng) : 0.0;
    *y_m = h->xp[2] + n;
    return 0;
}

/* One sample period [t, t + Ts) under the plant input v (kernel.step_block, from "actuator" on). */
static int twin_write(hal_t *h, double v) {
    double *xp = h->xp;
    h->output_V = v;
    double x1 = xp[0];
    double us = h->c0 + x1 * (h->c1 + h->c2 * x1);
    double ueff = h->km_ud_V * (v / us - 1.0);
    double ff = 0.0;
    if (h->friction) {
        double fnet = h->mass_m_kg * (h->a1[0] * xp[0] + h->a1[1] * xp[1] + h->a1[2] * xp[2] + h->a1[3] * xp[3] +
                                      h->b1 * ueff);
        if (fabs(xp[1]) < h->v_stick_m_s) {
            if (fabs(fnet) <= h->F_static_N) {
                ff = -fnet;
                xp[1] = 0.0;
            } else {
                ff = fnet > 0.0 ? -h->F_coulomb_N : h->F_coulomb_N;
            }
        } else {
            ff = xp[1] > 0.0 ? -h->F_coulomb_N : h->F_coulomb_N;
        }
    }
    double x[TWIN_STATES];
    for (int i = 0; i < TWIN_STATES; i++) {
        double acc = h->Bd[i] * ueff + h->Ed[i] * ff;
        for (int j = 0; j < TWIN_STATES; j++) acc += h->Ad[i * TWIN_STATES + j] * xp[j];
        x[i] = acc;
    }
    if (x[0] < h->x1_min_m) {
        x[0] = h->x1_min_m;
        if (x[1] < 0.0) x[1] = 0.0;
    } else if (x[0] > h->x1_max_m) {
        x[0] = h->x1_max_m;
        if (x[1] > 0.0) x[1] = 0.0;
    }
    memcpy(xp, x, sizeof x);
    return 0;
}

static int twin_safe(hal_t *h, double safe_V) {
    h->output_V = safe_V; /* the twin is not stepped between runs: it holds its state */
    return 0;
}

static const char *twin_describe(hal_t *h) { return h->desc; }

static void twin_close(hal_t *h) { free(h); }

const hal_ops_t HAL_TWIN = {
    .name = "twin",
    .simulated = 1,
    .open = twin_open,
    .begin_run = twin_begin_run,
    .read_measurement = twin_read,
    .write_command = twin_write,
    .apply_safe_output = twin_safe,
    .describe = twin_describe,
    .close = twin_close,
};
