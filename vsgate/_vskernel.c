/* Velocity sinking kernels: the sequential passes (PMV) and the exact sinking iteration.
 *
 * Segment inequalities, row-major (N segments x K rows):
 *     p2*x_i + p1*sqrt(x_i) + q2*x_{i+1} + q1*sqrt(x_{i+1}) <= W
 * These functions are the C twins of forward_pass / backward_pass / sink in vsgate/vs.py
 * (the Python versions are the reference and the fallback; tests compare both).
 * Built as a CPython extension module only so that setuptools compiles and installs it;
 * it is called through ctypes.
 */
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define VIOLATION_TOL 1e-9

/* Largest x = y^2 with rho - delta*y - gamma*y^2 >= 0 on [0, y]; rho >= 0. */
static double max_x(double rho, double gamma, double delta) {
    double y;
    if (gamma > 0) {
        double sq = sqrt(delta * delta + 4.0 * gamma * rho);
        if (delta >= 0) y = rho > 0 ? 2.0 * rho / (delta + sq) : 0.0;
        else y = (sq - delta) / (2.0 * gamma);
    } else if (gamma < 0) {
        double disc;
        if (delta <= 0) return INFINITY;
        disc = delta * delta + 4.0 * gamma * rho;
        if (disc < 0) return INFINITY;
        y = 2.0 * rho / (delta + sqrt(disc));
    } else {
        if (delta > 0) y = rho / delta;
        else return INFINITY;
    }
    return y * y;
}

/* Largest value of one end of a segment given the other end x_fixed: the inequalities read
 * f2*x_fixed + f1*sqrt(x_fixed) + g2*x_free + g1*sqrt(x_free) <= W. Forward: (f, g) = (p, q);
 * backward: (f, g) = (q, p). Rows with no budget left at x_free = 0 are the other end's to fix. */
static double end_bound(int K, const double *f2, const double *f1, const double *g2, const double *g1,
                        const double *W, double x_fixed, int viscous) {
    double y_fixed = viscous ? sqrt(x_fixed) : 0.0, best = INFINITY;
    for (int k = 0; k < K; k++) {
        double rho = W[k] - f2[k] * x_fixed - f1[k] * y_fixed;
        if (rho >= 0) {
            double b = max_x(rho, g2[k], g1[k]);
            if (b < best) best = b;
        }
    }
    return best;
}

/* x (N+1) holds the cap on entry; x[0] = x0 is set by the caller. With stop_at_cap the
 * integration ends where it first meets the cap (the paper's V1), else it runs to the end. */
int vs_forward_pass(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
                    const double *W, int viscous, double *x, int stop_at_cap) {
    for (int i = 0; i < N; i++) {
        size_t o = (size_t)i * K;
        double b = end_bound(K, p2 + o, p1 + o, q2 + o, q1 + o, W + o, x[i], viscous);
        if (b < x[i + 1]) x[i + 1] = b;
        else if (stop_at_cap) break;
    }
    return 0;
}

int vs_backward_pass(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
                     const double *W, int viscous, double *x, int stop_at_cap) {
    for (int i = N - 1; i >= 0; i--) {
        size_t o = (size_t)i * K;
        double b = end_bound(K, q2 + o, q1 + o, p2 + o, p1 + o, W + o, x[i + 1], viscous);
        if (b < x[i]) x[i] = b;
        else if (stop_at_cap) break;
    }
    return 0;
}

/* Exact sinking, Jacobi iterations over the active segments.
 * Returns 0 on success, 1 if a violated row cannot be fixed by lowering (stuck_* set),
 * 2 if max_iter was exceeded, 3 on allocation failure. */
int vs_sink(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
            const double *W, const unsigned char *upper, int viscous, double *x, int max_iter,
            int *iterations, int *sunk, int *stuck_seg, int *stuck_row) {
    int *active = malloc(sizeof(int) * (size_t)N), *next = malloc(sizeof(int) * (size_t)N);
    unsigned char *mark = calloc((size_t)N, 1), *low = calloc((size_t)N + 1, 1);
    double *xn = malloc(sizeof(double) * (size_t)(N + 1));
    int n_active = N, iters = 0, status = 0;
    if (!active || !next || !mark || !low || !xn) { status = 3; goto done; }
    for (int i = 0; i < N; i++) active[i] = i;
    while (n_active > 0) {
        int any = 0, n_next = 0;
        memcpy(xn, x, sizeof(double) * (size_t)(N + 1));
        for (int a = 0; a < n_active; a++) {
            int i = active[a];
            size_t o = (size_t)i * K;
            double xi = x[i], xj = x[i + 1];
            double yi = viscous ? sqrt(xi) : 0.0, yj = viscous ? sqrt(xj) : 0.0;
            double bf = INFINITY, bb = INFINITY;
            for (int k = 0; k < K; k++) {
                double P2 = p2[o + k], Q2 = q2[o + k], w = W[o + k];
                double lhs = P2 * xi + p1[o + k] * yi + Q2 * xj + q1[o + k] * yj;
                double scale = fabs(w) + fabs(P2) * xi + fabs(Q2) * xj;
                if (!(lhs - w > VIOLATION_TOL * scale)) continue;
                {
                    double rho_b = w - Q2 * xj - q1[o + k] * yj;
                    double rho_f = w - P2 * xi - p1[o + k] * yi;
                    int can_b = P2 > 0 && rho_b >= 0, can_f = Q2 > 0;
                    int use_f = can_f && (upper[k] || !can_b);
                    any = 1;
                    if (use_f) {
                        double b = rho_f >= 0 ? max_x(rho_f, Q2, q1[o + k]) : 0.0;
                        if (b < bf) bf = b;
                    } else if (can_b) {
                        double b = max_x(rho_b, P2, p1[o + k]);
                        if (b < bb) bb = b;
                    } else {
                        *stuck_seg = i; *stuck_row = k; status = 1; goto done;
                    }
                }
            }
            if (bf < xn[i + 1]) xn[i + 1] = bf;
            if (bb < xn[i]) xn[i] = bb;
        }
        if (!any) break;
        if (++iters > max_iter) { status = 2; goto done; }
        for (int p = 0; p <= N; p++) {
            if (xn[p] < x[p]) {
                low[p] = 1;
                if (p - 1 >= 0 && !mark[p - 1]) { mark[p - 1] = 1; next[n_next++] = p - 1; }
                if (p < N && !mark[p]) { mark[p] = 1; next[n_next++] = p; }
                x[p] = xn[p];
            }
        }
        for (int a = 0; a < n_next; a++) mark[next[a]] = 0;
        { int *t = active; active = next; next = t; }
        n_active = n_next;
    }
done:
    *iterations = iters;
    { int c = 0; if (low) for (int p = 0; p <= N; p++) c += low[p]; *sunk = c; }
    free(active); free(next); free(mark); free(low); free(xn);
    return status;
}

/* AVC^2 and ATC^2 per grid point from two-sided rows lo <= a*sdd + b*x + e*sd <= hi, (n x m).
 * Rows with a ~ 0 bound x alone; is_vel marks the velocity rows (they make the AVC).
 * work: 4*m doubles. The C twin of avc_atc_exact in vsgate/vs.py. */
int vs_avc_atc(int n, int m, const double *a, const double *b, const double *e, const double *lo,
               const double *hi, const unsigned char *is_vel, double *avc, double *atc, double *work) {
    double *L = work, *H = work + m, *beta = work + 2 * m, *eps = work + 3 * m;
    for (int i = 0; i < n; i++) {
        double v_best = INFINITY, t_best = INFINITY;
        int nr = 0;
        size_t o = (size_t)i * m;
        for (int r = 0; r < m; r++) {
            double A = a[o + r], B = b[o + r], E = e[o + r], lo_ = lo[o + r], hi_ = hi[o + r];
            if (fabs(A) <= 1e-12 * (1.0 + fabs(B) + fabs(E))) {
                double up = isfinite(hi_) ? max_x(hi_ > 0 ? hi_ : 0.0, B, E) : INFINITY;
                double dn = isfinite(lo_) ? max_x(-lo_ > 0 ? -lo_ : 0.0, -B, -E) : INFINITY;
                double bound = up < dn ? up : dn;
                if (is_vel[r]) { if (bound < v_best) v_best = bound; }
                else if (bound < t_best) t_best = bound;
            } else if (!is_vel[r]) {
                beta[nr] = B / A; eps[nr] = E / A;
                if (A > 0) { L[nr] = lo_ / A; H[nr] = hi_ / A; } else { L[nr] = hi_ / A; H[nr] = lo_ / A; }
                nr++;
            }
        }
        for (int j = 0; j < nr; j++) {
            for (int k = 0; k < nr; k++) {
                double rho, bound;
                if (j == k) continue;
                rho = H[j] - L[k];
                if (!isfinite(rho)) continue;
                bound = max_x(rho > 0 ? rho : 0.0, beta[j] - beta[k], eps[j] - eps[k]);
                if (bound < t_best) t_best = bound;
            }
        }
        avc[i] = v_best;
        atc[i] = t_best;
    }
    return 0;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_vskernel",
                                    "C kernels of the velocity sinking planner (called through ctypes).", -1, NULL};

PyMODINIT_FUNC PyInit__vskernel(void) { return PyModule_Create(&module); }
