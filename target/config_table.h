/* The one table of configuration keys the target reads, with their defaults (mirroring
 * twomass/defaults.toml; tests/test_c_target.py checks the two agree) and checks. */
#ifndef TM_CONFIG_TABLE_H
#define TM_CONFIG_TABLE_H

#include <stddef.h>

#include "config.h"

typedef enum {
    CHECK_ANY,      /* any finite number */
    CHECK_POSITIVE, /* > 0 */
    CHECK_NONNEG,   /* >= 0 */
    CHECK_TS_RANGE, /* within CONFIG_TS_MIN_S..CONFIG_TS_MAX_S */
} config_check_t;

typedef struct {
    const char *table;         /* "plant", "rig", "actuator", "sim", "link" */
    const char *key;
    unsigned count;            /* 1: a number, U_SS_COEFFS: a list of that many */
    double def[U_SS_COEFFS];   /* default ([sim] u_ss_coeffs, k_m: [actuator]'s, see from_actuator) */
    size_t offset;             /* into target_config_t */
    config_check_t check;
    const char *unit;
    int from_actuator;         /* [sim] keys that default to [actuator]'s (TWIN_FROM_MODEL) */
} config_key_t;

extern const config_key_t CONFIG_KEYS[];
extern const size_t CONFIG_N_KEYS;

/* [plant] keys in declaration order (index = bit of sim_plant_set), their offsets in plant_params_t */
extern const char *const PLANT_KEYS[PLANT_PARAMS];
extern const size_t PLANT_OFFSETS[PLANT_PARAMS];

/* Tables of twomass's configuration that the target does not use: accepted and skipped. */
extern const char *const CONFIG_SKIPPED_TABLES[];
extern const size_t CONFIG_N_SKIPPED_TABLES;

/* Checks of twomass.config.schema that need numbers of their own */
#define CONFIG_TS_MIN_S 1e-6    /* TS_RANGE_S: real-time sample time 1 MHz .. 100 Hz */
#define CONFIG_TS_MAX_S 1e-2
#define CONFIG_MAX_RATE_TS 0.5  /* MAX_RATE_TS: spring frequencies times Ts */

typedef struct {
    const char *key;
    double lo, hi;
} plant_range_t;

extern const plant_range_t PLANT_RANGES[PLANT_PARAMS]; /* PLANT_RANGES: a plausible rig */

#endif
