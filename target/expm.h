/* The matrix exponential (scaling and squaring with Pade approximants, Higham 2005), for the
 * exact zero-order-hold discretisation of the twin's plant. */
#ifndef TM_EXPM_H
#define TM_EXPM_H

#define EXPM_MAX_N 8

/* out = expm(a) for an n x n row-major matrix, n <= EXPM_MAX_N. Returns 0, or -1 if a is not
 * finite or the Pade denominator is singular. */
int expm(const double *a, int n, double *out);

#endif
