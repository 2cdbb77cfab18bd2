/* HAL "template": the skeleton of a HAL for a DAQ card. Copy this file to hal_mycard.c, rename
 * HAL_TEMPLATE and "template", fill in the five functions, add &HAL_MYCARD to HALS in hal.c and
 * declare it in hal.h, add the file to SRC in the Makefile, and run with --hal mycard.
 *
 * As it stands, open() refuses, so `--hal template` ends with a one-line error: this file is
 * compiled with every build only so that it keeps matching hal.h.
 *
 * What each function must do on a real rig (the example calls are of a Comedi-style driver;
 * use your card's API):
 *
 *   open           open the device, configure one analogue input (the load's position sensor)
 *                  and one analogue output (the amplifier), their ranges and references, and set
 *                  the output to [rig] safe_output_V at once. Convert once here what the loop
 *                  needs (counts per metre, volts per count) so that the loop does arithmetic only.
 *   begin_run      before sample 0: nothing, or zero an incremental encoder. A hardware HAL has
 *                  no use for the plan's x0 and seed (HELLO does not set SIMULATED for it).
 *   read_measurement  one conversion of the position input, as metres. It runs in the real-time
 *                  loop at every sample: a single register read or a non-blocking driver call;
 *                  no allocation, no locks, no printf. On an I/O error return -1: the run ends
 *                  failed (cause TARGET_FAULT) with the safe output.
 *   write_command  write v [V] (already clipped to the limits) to the output; same rules.
 *   apply_safe_output  write [rig] safe_output_V; called at the end of every run and connection
 *                  and at shutdown (SIGINT, SIGTERM), from the network thread when no run is going.
 *   close          the safe output once more, then release the device.
 *
 * Latency: the loop measures the time from each sample's release to the end of write_command
 * (DONE's max_lateness_s; p99 and the count over Ts/2 in DONE's statistics tail), so a slow card
 * driver shows there. Check it with a paced run (target/README.md, "checking latency"). */
#include <stdio.h>
#include <stdlib.h>

#include "hal.h"

struct hal {
    int fd;              /* the device (e.g. from comedi_open("/dev/comedi0")) */
    double m_per_count;  /* position input scale [m per ADC count] */
    double offset_m;     /* position input offset [m] */
    double counts_per_V; /* output scale [DAC counts per V] */
    double safe_V;       /* [rig] safe_output_V */
};

static int template_open(hal_t **out, const target_config_t *cfg, char *err, size_t errlen) {
    (void)out;
    (void)cfg;
    /* hal_t *h = calloc(1, sizeof *h);
     * h->fd = open the card; configure AI channel 0 (range, reference) and AO channel 0;
     * h->m_per_count = ...; h->offset_m = ...; h->counts_per_V = ...;
     * h->safe_V = cfg->rig.safe_output_V; write it to AO 0 now;
     * *out = h; return 0; */
    snprintf(err, errlen, "hal template: this is the skeleton of a DAQ HAL (target/hal_template.c); "
                          "implement it for your card, or use --hal twin");
    return -1;
}

static int template_begin_run(hal_t *h, const double x0[4], uint64_t seed, char *err, size_t errlen) {
    (void)h;
    (void)x0;
    (void)seed;
    (void)err;
    (void)errlen;
    return 0; /* zero an incremental encoder here if the rig has one */
}

static int template_read(hal_t *h, double *y_m) {
    /* unsigned counts; if (read AI 0 into counts fails) return -1; */
    unsigned counts = 0;
    *y_m = h->offset_m + h->m_per_count * (double)counts;
    return 0;
}

static int template_write(hal_t *h, double v_V) {
    /* the limits are applied already; rounding to the DAC's counts is the HAL's */
    long counts = (long)(v_V * h->counts_per_V + 0.5);
    (void)counts; /* if (write counts to AO 0 fails) return -1; */
    return 0;
}

static int template_safe(hal_t *h, double safe_V) {
    h->safe_V = safe_V;
    return template_write(h, safe_V);
}

static const char *template_describe(hal_t *h) {
    (void)h;
    return "{\"card\": \"template\"}";
}

static void template_close(hal_t *h) {
    if (!h) return;
    template_safe(h, h->safe_V);
    /* close the device */
    free(h);
}

const hal_ops_t HAL_TEMPLATE = {
    .name = "template",
    .simulated = 0,
    .open = template_open,
    .begin_run = template_begin_run,
    .read_measurement = template_read,
    .write_command = template_write,
    .apply_safe_output = template_safe,
    .describe = template_describe,
    .close = template_close,
};
