/* The twin's plant, shared by hal_twin.c and --print-config. */
#ifndef TM_TWIN_H
#define TM_TWIN_H

#include "config.h"

#define TWIN_STATES 4

/* The continuous plant of paper eq. (1) for `p`, discretised exactly (zero-order hold over Ts_s)
 * for the effective actuator input (model volts) and a force on the active mass:
 * x[k+1] = Ad x[k] + Bd u_eff + Ed F. Returns 0, or -1 if the matrix exponential fails. */
int twin_discretize(const plant_params_t *p, double Ts_s, double Ad[TWIN_STATES * TWIN_STATES],
                    double Bd[TWIN_STATES], double Ed[TWIN_STATES]);

/* The continuous A (row 1 is what the friction model needs) and B[1]. */
void twin_state_matrices(const plant_params_t *p, double A[TWIN_STATES * TWIN_STATES], double *b1);

#endif
