/* The hardware abstraction layer: what the control loop needs from the rig's I/O.
 *
 * The control loop (loop.c) calls, per sample k at its release time t0 + k Ts:
 *
 *     read_measurement(&y)   the load position y[k] [m], sampled now
 *     ... controller, pre-compensation, jitter, limits, delay, disturbance ...
 *     write_command(v)       the amplifier input v[k] [V] for the period [t, t + Ts)
 *
 * and apply_safe_output() whenever a run ends, a connection ends, or the target stops.
 *
 * Threading: during a run only the control thread calls the HAL; outside a run only the network
 * thread does (safe output on STOP/ABORT and at a connection's end). The two never overlap.
 * read_measurement and write_command run in the real-time loop: they must not allocate, block
 * for longer than a fraction of Ts, or take locks another thread may hold.
 *
 * A new HAL (a DAQ card): copy hal_template.c, fill in its functions, add its ops to HALS in
 * hal.c and select it with --hal NAME (see target/README.md). */
#ifndef TM_HAL_H
#define TM_HAL_H

#include <stddef.h>
#include <stdint.h>

#include "config.h"

typedef struct hal hal_t; /* a HAL's own state */

typedef struct {
    const char *name; /* --hal NAME */
    int simulated;    /* 1: uses the plan's x0 and seed (HELLO flag SIMULATED) */

    /* Open the device; the configuration gives Ts and the limits (and a twin its truth).
     * Returns 0, or -1 with a one-line `err`. */
    int (*open)(hal_t **hal, const target_config_t *cfg, char *err, size_t errlen);
    /* Before sample 0 of a run: a simulated rig starts at x0 [m, m/s, m, m/s] with noise from
     * `seed`; a hardware HAL may zero its encoders here, or do nothing. Not in the loop. */
    int (*begin_run)(hal_t *hal, const double x0[4], uint64_t seed, char *err, size_t errlen);
    /* The measured load position [m]. Returns 0, or -1 on an I/O failure (the run then ends:
     * DONE failed, cause TARGET_FAULT, safe output). A non-finite value ends the run as diverged. */
    int (*read_measurement)(hal_t *hal, double *y_m);
    /* Drive the amplifier with v [V] (already within the limits) until the next write. 0 or -1. */
    int (*write_command)(hal_t *hal, double v_V);
    /* Apply the safe output [V] now (the run's or the connection's end, shutdown). 0 or -1. */
    int (*apply_safe_output)(hal_t *hal, double safe_V);
    /* A JSON object describing the HAL (HELLO info "hal"), or NULL. */
    const char *(*describe)(hal_t *hal);
    void (*close)(hal_t *hal);
} hal_ops_t;

extern const hal_ops_t HAL_TWIN;     /* hal_twin.c: the nonlinear twin of the rig */
extern const hal_ops_t HAL_TEMPLATE; /* hal_template.c: the skeleton of a DAQ card (open fails) */

/* The HAL called `name`, or NULL. */
const hal_ops_t *hal_find(const char *name);
/* "twin, template" */
const char *hal_names(void);

#endif
