#include "expm.h"

#include <math.h>
#include <string.h>

#define N_MAX EXPM_MAX_N
#define NN (N_MAX * N_MAX)

static void matmul(const double *a, const double *b, double *c, int n) {
    double t[NN];
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double s = 0.0;
            for (int k = 0; k < n; k++) s += a[i * n + k] * b[k * n + j];
            t[i * n + j] = s;
        }
    memcpy(c, t, sizeof(double) * (size_t)(n * n));
}

static double norm1(const double *a, int n) {
    double best = 0.0;
    for (int j = 0; j < n; j++) {
        double s = 0.0;
        for (int i = 0; i < n; i++) s += fabs(a[i * n + j]);
        if (s > best) best = s;
    }
    return best;
}

/* Solve p X = q (n x n, q overwritten by X) by LU with partial pivoting. */
static int solve(double *p, double *q, int n) {
    for (int c = 0; c < n; c++) {
        int piv = c;
        for (int r = c + 1; r < n; r++)
            if (fabs(p[r * n + c]) > fabs(p[piv * n + c])) piv = r;
        if (p[piv * n + c] == 0.0) return -1;
        if (piv != c) {
            for (int j = 0; j < n; j++) {
                double t = p[c * n + j];
                p[c * n + j] = p[piv * n + j];
                p[piv * n + j] = t;
                t = q[c * n + j];
                q[c * n + j] = q[piv * n + j];
                q[piv * n + j] = t;
            }
        }
        for (int r = c + 1; r < n; r++) {
            double f = p[r * n + c] / p[c * n + c];
            if (f == 0.0) continue;
            for (int j = c; j < n; j++) p[r * n + j] -= f * p[c * n + j];
            for (int j = 0; j < n; j++) q[r * n + j] -= f * q[c * n + j];
        }
    }
    for (int c = n - 1; c >= 0; c--) {
        for (int j = 0; j < n; j++) {
            double s = q[c * n + j];
            for (int k = c + 1; k < n; k++) s -= p[c * n + k] * q[k * n + j];
            q[c * n + j] = s / p[c * n + c];
        }
    }
    return 0;
}

/* Pade coefficients b_0..b_m (Higham 2005, table 10.4) and the norm bounds theta_m */
static const double B3[] = {120.0, 60.0, 12.0, 1.0};
static const double B5[] = {30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0};
static const double B7[] = {17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0};
static const double B9[] = {17643225600.0, 8821612800.0, 2075673600.0, 302702400.0, 30270240.0,
                            2162160.0,     110880.0,     3960.0,       90.0,        1.0};
static const double B13[] = {64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
                             129060195264000.0,   10559470521600.0,    670442572800.0,     33522128640.0,
                             1323241920.0,        40840800.0,          960960.0,           16380.0,
                             182.0,               1.0};
static const double THETA[] = {1.495585217958292e-2, 2.539398330063230e-1, 9.504178996162932e-1,
                               2.097847961257068e0, 5.371920351148152e0};

static void identity(double *a, int n) {
    memset(a, 0, sizeof(double) * (size_t)(n * n));
    for (int i = 0; i < n; i++) a[i * n + i] = 1.0;
}

static void axpy(double *y, double alpha, const double *x, int nn) {
    for (int i = 0; i < nn; i++) y[i] += alpha * x[i];
}

int expm(const double *a_in, int n, double *out) {
    int nn = n * n;
    double a[NN], a2[NN], a4[NN], a6[NN], u[NN], v[NN], t[NN], id[NN];
    if (n < 1 || n > N_MAX) return -1;
    for (int i = 0; i < nn; i++)
        if (!isfinite(a_in[i])) return -1;
    memcpy(a, a_in, sizeof(double) * (size_t)nn);
    identity(id, n);
    double nrm = norm1(a, n);
    int s = 0;
    const double *b = NULL;
    int m = 0;
    static const double *const BS[] = {B3, B5, B7, B9};
    static const int MS[] = {3, 5, 7, 9};
    for (int i = 0; i < 4; i++) {
        if (nrm <= THETA[i]) {
            b = BS[i];
            m = MS[i];
            break;
        }
    }
    if (b) {
        /* U = A sum_odd b_j A^(j-1), V = sum_even b_j A^j */
        double pw[NN];
        matmul(a, a, a2, n);
        memset(u, 0, sizeof(double) * (size_t)nn);
        memset(v, 0, sizeof(double) * (size_t)nn);
        memcpy(pw, id, sizeof(double) * (size_t)nn);
        for (int j = 0; j <= m; j += 2) {
            axpy(u, b[j + 1], pw, nn);
            axpy(v, b[j], pw, nn);
            matmul(pw, a2, pw, n);
        }
        matmul(a, u, u, n);
    } else {
        if (nrm > THETA[4]) s = (int)ceil(log2(nrm / THETA[4]));
        if (s < 0) s = 0;
        double scale = ldexp(1.0, -s);
        for (int i = 0; i < nn; i++) a[i] *= scale;
        matmul(a, a, a2, n);
        matmul(a2, a2, a4, n);
        matmul(a4, a2, a6, n);
        const double *c = B13;
        for (int i = 0; i < nn; i++) t[i] = c[13] * a6[i] + c[11] * a4[i] + c[9] * a2[i];
        matmul(a6, t, t, n);
        for (int i = 0; i < nn; i++) t[i] += c[7] * a6[i] + c[5] * a4[i] + c[3] * a2[i] + c[1] * id[i];
        matmul(a, t, u, n);
        for (int i = 0; i < nn; i++) t[i] = c[12] * a6[i] + c[10] * a4[i] + c[8] * a2[i];
        matmul(a6, t, t, n);
        for (int i = 0; i < nn; i++) v[i] = t[i] + c[6] * a6[i] + c[4] * a4[i] + c[2] * a2[i] + c[0] * id[i];
    }
    /* (V - U) R = (V + U) */
    double p[NN], q[NN];
    for (int i = 0; i < nn; i++) {
        p[i] = v[i] - u[i];
        q[i] = v[i] + u[i];
    }
    if (solve(p, q, n)) return -1;
    for (int i = 0; i < s; i++) matmul(q, q, q, n);
    memcpy(out, q, sizeof(double) * (size_t)nn);
    return 0;
}
