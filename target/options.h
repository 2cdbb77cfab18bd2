/* The command line: the flags and defaults of `twomass rig serve` (twomass/cli/rig_cmd.py),
 * plus --hal and --print-config. */
#ifndef TM_OPTIONS_H
#define TM_OPTIONS_H

#include <stddef.h>
#include <stdint.h>

#include "config.h"

/* defaults of `twomass rig serve` */
#define OPT_DEFAULT_HOST "127.0.0.1"
#define OPT_DEFAULT_PORT 7700
#define OPT_DEFAULT_BLOCK_MS 10.0  /* samples per SAMPLES frame, as a duration */
#define OPT_DEFAULT_RT_PRIORITY 10 /* SCHED_FIFO priority with --realtime (0: normal scheduling) */
#define OPT_DEFAULT_HAL "twin"
#define OPT_MAX_FAULTS 16
#define OPT_MAX_PORT 65535
#define OPT_MAX_RT_PRIORITY 99

enum fault_kind { FAULT_DROP_AFTER, FAULT_STALL_AFTER, FAULT_CORRUPT_AFTER, FAULT_BAD_VERSION };

typedef struct {
    int kind;       /* enum fault_kind */
    uint32_t after; /* samples (run-relative) */
    int fired;      /* each fires once, in the first run that reaches it */
} fault_t;

typedef struct {
    const char *host;
    int port;
    int realtime;
    int rt_priority;
    double block_ms;
    const char *config_paths[CONFIG_MAX_FILES];
    int n_config;
    fault_t faults[OPT_MAX_FAULTS];
    int n_faults;
    long max_sessions;  /* 0: no limit */
    double idle_exit_s; /* 0: never */
    const char *hal;
    int print_config;
} options_t;

/* "drop-after=3000" etc. into a fault_t; 0, or -1 with a one-line err */
int fault_parse(const char *spec, fault_t *f, char *err, size_t errlen);
/* "drop-after=3000", "bad-version" */
void fault_spec(const fault_t *f, char *buf, size_t len);

#endif
