/* Velocity sinking kernels: the sequential passes (PMV) and the exact sinking iteration.
 *
 * Segment inequalities, row-major (N segments x K rows):
 *     p2*x_i + p1*sqrt(x_i) + q2*x_{i+1} + q1*sqrt(x_{i+1}) <= W
 * These functions are the C twins of forward_pass / backward_pass (vsgate/planner/vs/pmv.py) and sink
 * (vsgate/planner/vs/sink.py) (the Python versions are the reference and the fallback; tests compare both).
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
    if (delta == 0) {  /* no viscous term: rho - gamma*x >= 0 (the reference's own branch for it) */
        if (gamma > 0) return rho > 0 ? rho / gamma : 0.0;
        return INFINITY;
    }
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

/* AVC^2 and ATC^2 per grid point from two-sided rows lo <= a*sdd + b*x + e*sd <= hi, (n x m).
 * Rows with a ~ 0 bound x alone; is_vel marks the velocity rows (they make the AVC).
 * work: 4*m doubles. The C twin of avc_atc in vsgate/planner/vs/limit_curves.py. */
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

/* ---- the segment inequalities compacted: neutral entries dropped, each pass sees only the entries that
 * bound its free end (forward: q2 > 0 or q1 > 0; backward: p2 > 0 or p1 > 0), the sinking every
 * non-neutral one. A dropped entry is one the full-width row scan would skip (it bounds nothing), so the
 * results are those of the Python reference on the full-width layout, entry for entry. */
typedef struct { double f2, f1, g2, g1, w; } vs_ent;
typedef struct { double p2, p1, q2, q1, w; int k; } vs_sent;
typedef struct {
    int *fo, *bo, *so;          /* offsets, N + 1 each */
    vs_ent *fw, *bw;            /* forward and backward entries */
    vs_sent *se;                /* sinking entries */
    void *mem;
} vs_compact;

/* A compact form with room for every entry of N x K (built alongside vs_build); NULL without memory. */
static vs_compact *compact_alloc(int N, int K) {
    size_t NK = (size_t)N * K, head = (sizeof(vs_compact) + 7) / 8 * 8;
    char *mem = malloc(head + sizeof(vs_ent) * 2 * (NK + 1) + sizeof(vs_sent) * (NK + 1) + sizeof(int) * 3 * (size_t)(N + 1));
    vs_compact *c = (vs_compact *)mem;
    if (!mem) return NULL;
    c->mem = mem;
    c->fw = (vs_ent *)(mem + head); c->bw = c->fw + NK + 1; c->se = (vs_sent *)(c->bw + NK + 1);
    c->fo = (int *)(c->se + NK + 1); c->bo = c->fo + N + 1; c->so = c->bo + N + 1;
    return c;
}

/* Append one finished entry of segment i, column k (vs_build), unless it is neutral; counts in n[0..2]. */
static void compact_add(vs_compact *c, size_t *n, int k, double P2, double P1, double Q2, double Q1, double w) {
    if (P2 == 0 && P1 == 0 && Q2 == 0 && Q1 == 0 && w >= 0) return;
    { vs_sent s = {P2, P1, Q2, Q1, w, k}; c->se[n[2]++] = s; }
    if (Q2 > 0 || Q1 > 0) { vs_ent f = {P2, P1, Q2, Q1, w}; c->fw[n[0]++] = f; }
    if (P2 > 0 || P1 > 0) { vs_ent g = {Q2, Q1, P2, P1, w}; c->bw[n[1]++] = g; }
}

/* Free a compact form made by vs_build (NULL is fine). */
void vs_compact_free(void *compact) {
    if (compact) free(((vs_compact *)compact)->mem);
}

/* ṡ²-only bound of point row r at grid point pt, on the upper or lower side (+inf if none; 0 if
 * the side is unbounded, which the caller treats as "no estimate"). Twin of SegmentRows._own_bound. */
static double own_bound(int m, const double *b, const double *e, const double *lo, const double *hi,
                        int pt, int r, int up) {
    size_t o = (size_t)pt * m + r;
    if (up) {
        double h = isfinite(hi[o]) ? hi[o] : 0.0;
        return b[o] > 0 ? max_x(h > 0 ? h : 0.0, b[o], e[o]) : INFINITY;
    } else {
        double l = isfinite(lo[o]) ? -lo[o] : 0.0;
        return b[o] < 0 ? max_x(l > 0 ? l : 0.0, -b[o], -e[o]) : INFINITY;
    }
}

/* Segment inequalities from point rows ((N+1) x m) and midpoint rows (N x m, or NULL), decoupled:
 * the C twin of SegmentRows._build + SegmentRows.decouple in vsgate/planner/vs/segments.py (same column layout).
 * Outputs: p2, p1, q2, q1, W (N x K; all NULL: not made), upper and row (K), caps (N+1, set to +inf by the
 * caller), the coupled entries (at most c_capacity are written) and their count (all of them: if it exceeds
 * c_capacity the caller calls again with room for all) in n_coupled[0], whether any row has a viscous term
 * (e != 0) in n_coupled[1], and with compact_out the compact form (vs_solve's). */
int vs_build(int N, int m, const double *a, const double *b, const double *e, const double *lo, const double *hi,
             const double *am, const double *bm, const double *em, const double *lom, const double *him,
             const unsigned char *is_vel, const double *ds, int interpolation, const double *mmv, int K,
             double *p2, double *p1, double *q2, double *q1, double *W, unsigned char *upper, int *row,
             double *caps, int c_capacity, int *c_seg, double *c_W, double *c_p2, double *c_q2, double *c_p1,
             double *c_q1, int *n_coupled, void **compact_out) {
    int nv = 0, k = 0, nc = 0;
    size_t cn[3] = {0, 0, 0};
    int *idx = malloc(sizeof(int) * (size_t)(m > 0 ? m : 1));
    vs_compact *cmp = compact_out ? compact_alloc(N, K) : NULL;
    if (compact_out) *compact_out = NULL;
    if (!idx || (compact_out && !cmp)) { free(idx); vs_compact_free(cmp); return 3; }
    for (int r = 0; r < m; r++) if (!is_vel[r]) idx[nv++] = r;
    /* column layout */
    for (int blk = 0; blk < 6; blk++) {
        int rows_in = blk < 4 ? nv : m;
        if ((blk == 2 || blk == 3) && !interpolation) continue;
        if (blk >= 4 && am == NULL) continue;
        for (int c = 0; c < rows_in; c++, k++) {
            upper[k] = (blk % 2 == 0);
            row[k] = blk < 4 ? idx[c] : c;
        }
    }
    if (k != K) { free(idx); vs_compact_free(cmp); return 4; }
    for (int i = 0; i < N; i++) {
        double two_d = 2.0 * ds[i], half = ds[i];
        size_t oi = (size_t)i * m, oj = (size_t)(i + 1) * m, orow = (size_t)i * K;
        k = 0;
        if (cmp) { cmp->fo[i] = (int)cn[0]; cmp->bo[i] = (int)cn[1]; cmp->so[i] = (int)cn[2]; }
        for (int blk = 0; blk < 6; blk++) {
            if ((blk == 2 || blk == 3) && !interpolation) continue;
            if (blk >= 4 && am == NULL) continue;
            int rows_in = blk < 4 ? nv : m;
            for (int c = 0; c < rows_in; c++, k++) {
                double P2, P1, Q2, Q1, w;
                if (blk < 2) {          /* left point, (u_i, x_i) */
                    int r = idx[c];
                    double A = a[oi + r], B = b[oi + r], E = e[oi + r];
                    if (blk == 0) { P2 = two_d * B - A; P1 = two_d * E; Q2 = A; Q1 = 0.0; w = two_d * hi[oi + r]; }
                    else { P2 = A - two_d * B; P1 = -two_d * E; Q2 = -A; Q1 = 0.0; w = -two_d * lo[oi + r]; }
                } else if (blk < 4) {   /* right point, (u_i, x_{i+1}) */
                    int r = idx[c];
                    double A = a[oj + r], B = b[oj + r], E = e[oj + r];
                    if (blk == 2) { P2 = -A; P1 = 0.0; Q2 = A + two_d * B; Q1 = two_d * E; w = two_d * hi[oj + r]; }
                    else { P2 = A; P1 = 0.0; Q2 = -A - two_d * B; Q1 = -two_d * E; w = -two_d * lo[oj + r]; }
                } else {                /* midpoint, (u_i, (x_i + x_{i+1}) / 2) */
                    double A = am[oi + c], B = bm[oi + c], E = em[oi + c];
                    double bound = blk == 4 ? him[oi + c] : lom[oi + c];
                    if (!isfinite(bound)) { P2 = P1 = Q2 = Q1 = 0.0; w = 1.0; }
                    else if (blk == 4) { P2 = half * B - A; Q2 = A + half * B; P1 = Q1 = half * E; w = two_d * bound; }
                    else { P2 = A - half * B; Q2 = -A - half * B; P1 = Q1 = -half * E; w = -two_d * bound; }
                }
                if (P2 > 0 && Q2 > 0) {  /* coupled: replace by caps (SegmentRows.decouple) */
                    double wc = w > 0 ? w : 0.0, Mi = mmv[i], Mj = mmv[i + 1], Xi, Xj, lam;
                    int ok = isfinite(Mi) && isfinite(Mj) && Mi > 0 && Mj > 0;
                    if (!ok) Mi = Mj = 1.0;
                    Xi = own_bound(m, b, e, lo, hi, i, row[k], upper[k]);
                    Xj = own_bound(m, b, e, lo, hi, i + 1, row[k], upper[k]);
                    if (isfinite(Xi) && isfinite(Xj) && Xi > 0 && Xj > 0) {
                        Mi = ok ? (Xi < Mi ? Xi : Mi) : Xi;
                        Mj = ok ? (Xj < Mj ? Xj : Mj) : Xj;
                    }
                    lam = max_x(wc, P2 * Mi + Q2 * Mj, P1 * sqrt(Mi) + Q1 * sqrt(Mj));
                    if (lam * Mi < caps[i]) caps[i] = lam * Mi;
                    if (lam * Mj < caps[i + 1]) caps[i + 1] = lam * Mj;
                    if (nc < c_capacity) {
                        c_seg[nc] = i; c_W[nc] = wc; c_p2[nc] = P2; c_q2[nc] = Q2; c_p1[nc] = P1; c_q1[nc] = Q1;
                    }
                    nc++;
                    P2 = P1 = Q2 = Q1 = 0.0; w = 1.0;
                } else if (P2 <= 0 && Q2 <= 0 && P1 <= 0 && Q1 <= 0 && w >= 0) {  /* never violated */
                    P2 = P1 = Q2 = Q1 = 0.0; w = 1.0;
                }
                if (p2) { p2[orow + k] = P2; p1[orow + k] = P1; q2[orow + k] = Q2; q1[orow + k] = Q1; W[orow + k] = w; }
                if (cmp) compact_add(cmp, cn, k, P2, P1, Q2, Q1, w);
            }
        }
    }
    if (cmp) { cmp->fo[N] = (int)cn[0]; cmp->bo[N] = (int)cn[1]; cmp->so[N] = (int)cn[2]; *compact_out = cmp; }
    n_coupled[0] = nc;
    n_coupled[1] = 0;
    for (size_t o = 0; o < (size_t)(N + 1) * m; o++) if (e[o] != 0) { n_coupled[1] = 1; break; }
    if (em) for (size_t o = 0; !n_coupled[1] && o < (size_t)N * m; o++) if (em[o] != 0) n_coupled[1] = 1;
    free(idx);
    return 0;
}

static int compact_build(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
                         const double *W, vs_compact *c) {
    size_t nf = 0, nb = 0, ns = 0, NK = (size_t)N * K;
    for (size_t e = 0; e < NK; e++) {
        int neutral = p2[e] == 0 && p1[e] == 0 && q2[e] == 0 && q1[e] == 0 && W[e] >= 0;
        if (neutral) continue;
        ns++;
        if (q2[e] > 0 || q1[e] > 0) nf++;
        if (p2[e] > 0 || p1[e] > 0) nb++;
    }
    c->mem = malloc(sizeof(int) * 3 * (size_t)(N + 1) + sizeof(vs_ent) * (nf + nb + 1) + sizeof(vs_sent) * (ns + 1));
    if (!c->mem) return 3;
    c->fw = (vs_ent *)c->mem; c->bw = c->fw + nf; c->se = (vs_sent *)(c->bw + nb);
    c->fo = (int *)(c->se + ns + 1); c->bo = c->fo + N + 1; c->so = c->bo + N + 1;
    nf = nb = ns = 0;
    for (int i = 0; i < N; i++) {
        c->fo[i] = (int)nf; c->bo[i] = (int)nb; c->so[i] = (int)ns;
        for (int k = 0; k < K; k++) {
            size_t e = (size_t)i * K + k;
            if (p2[e] == 0 && p1[e] == 0 && q2[e] == 0 && q1[e] == 0 && W[e] >= 0) continue;
            c->se[ns].p2 = p2[e]; c->se[ns].p1 = p1[e]; c->se[ns].q2 = q2[e]; c->se[ns].q1 = q1[e];
            c->se[ns].w = W[e]; c->se[ns].k = k; ns++;
            if (q2[e] > 0 || q1[e] > 0) {
                vs_ent t = {p2[e], p1[e], q2[e], q1[e], W[e]}; c->fw[nf++] = t;
            }
            if (p2[e] > 0 || p1[e] > 0) {
                vs_ent t = {q2[e], q1[e], p2[e], p1[e], W[e]}; c->bw[nb++] = t;
            }
        }
    }
    c->fo[N] = (int)nf; c->bo[N] = (int)nb; c->so[N] = (int)ns;
    return 0;
}

static double c_end_bound(const vs_ent *e, int n, double x_fixed, int viscous) {
    double best = INFINITY;
    if (!viscous) {
        for (int k = 0; k < n; k++) {
            double rho = e[k].w - e[k].f2 * x_fixed;
            if (rho >= 0 && e[k].g2 > 0 && rho < best * e[k].g2) {  /* divide only where it improves */
                double b = rho > 0 ? rho / e[k].g2 : 0.0;
                if (b < best) best = b;
            }
        }
        return best;
    }
    {
        double y = sqrt(x_fixed);
        for (int k = 0; k < n; k++) {
            double rho = e[k].w - e[k].f2 * x_fixed - e[k].f1 * y;
            if (rho >= 0) {
                double b = max_x(rho, e[k].g2, e[k].g1);
                if (b < best) best = b;
            }
        }
    }
    return best;
}

static void c_forward(int N, const vs_compact *c, int viscous, double *x, int stop_at_cap) {
    for (int i = 0; i < N; i++) {
        double b = c_end_bound(c->fw + c->fo[i], c->fo[i + 1] - c->fo[i], x[i], viscous);
        if (b < x[i + 1]) x[i + 1] = b;
        else if (stop_at_cap) break;
    }
}

static void c_backward(int N, const vs_compact *c, int viscous, double *v2, int stop_at_cap) {
    for (int i = N - 1; i >= 0; i--) {
        double b = c_end_bound(c->bw + c->bo[i], c->bo[i + 1] - c->bo[i], v2[i + 1], viscous);
        if (b < v2[i]) v2[i] = b;
        else if (stop_at_cap) break;
    }
}

/* Exact sinking, Jacobi iterations over the active segments, on the compacted entries.
 * Returns 0 on success, 1 if a violated row cannot be fixed by lowering (stuck_* set),
 * 2 if max_iter was exceeded, 3 on allocation failure. */
static int c_sink(int N, const vs_compact *c, const unsigned char *upper, int viscous, double *x, int max_iter,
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
            double xi = x[i], xj = x[i + 1];
            double yi = viscous ? sqrt(xi) : 0.0, yj = viscous ? sqrt(xj) : 0.0;
            double bf = INFINITY, bb = INFINITY;
            for (int e = c->so[i]; e < c->so[i + 1]; e++) {
                const vs_sent *t = c->se + e;
                double lhs = t->p2 * xi + t->p1 * yi + t->q2 * xj + t->q1 * yj;
                double scale = fabs(t->w) + fabs(t->p2) * xi + fabs(t->q2) * xj;
                if (!(lhs - t->w > VIOLATION_TOL * scale)) continue;
                {
                    double rho_b = t->w - t->q2 * xj - t->q1 * yj;
                    double rho_f = t->w - t->p2 * xi - t->p1 * yi;
                    int can_b = t->p2 > 0 && rho_b >= 0, can_f = t->q2 > 0;
                    int use_f = can_f && (upper[t->k] || !can_b);
                    any = 1;
                    if (use_f) {
                        double b = rho_f >= 0 ? max_x(rho_f, t->q2, t->q1) : 0.0;
                        if (b < bf) bf = b;
                    } else if (can_b) {
                        double b = max_x(rho_b, t->p2, t->p1);
                        if (b < bb) bb = b;
                    } else {
                        *stuck_seg = i; *stuck_row = t->k; status = 1; goto done;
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
    { int cnt = 0; if (low) for (int p = 0; p <= N; p++) cnt += low[p]; *sunk = cnt; }
    free(active); free(next); free(mark); free(low); free(xn);
    return status;
}

/* ---- the stage functions on the full-width (N x K) layout, for the backend's single stages: each compacts
 * the inequalities once and runs the same code as vs_solve. x (N+1) holds the cap on entry; x[0] (forward) or
 * x[N] (backward) is set by the caller. With stop_at_cap a pass ends where it first meets the cap (the paper's
 * V1, V2), else it runs to the end. */
static int one_pass(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
                    const double *W, int viscous, double *x, int stop_at_cap, int backward) {
    vs_compact cmp;
    if (compact_build(N, K, p2, p1, q2, q1, W, &cmp)) return 3;
    if (backward) c_backward(N, &cmp, viscous, x, stop_at_cap);
    else c_forward(N, &cmp, viscous, x, stop_at_cap);
    free(cmp.mem);
    return 0;
}

int vs_forward_pass(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
                    const double *W, int viscous, double *x, int stop_at_cap) {
    return one_pass(N, K, p2, p1, q2, q1, W, viscous, x, stop_at_cap, 0);
}

int vs_backward_pass(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
                     const double *W, int viscous, double *x, int stop_at_cap) {
    return one_pass(N, K, p2, p1, q2, q1, W, viscous, x, stop_at_cap, 1);
}

int vs_sink(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1,
            const double *W, const unsigned char *upper, int viscous, double *x, int max_iter,
            int *iterations, int *sunk, int *stuck_seg, int *stuck_row) {
    vs_compact cmp;
    int status;
    if (compact_build(N, K, p2, p1, q2, q1, W, &cmp)) return 3;
    status = c_sink(N, &cmp, upper, viscous, x, max_iter, iterations, sunk, stuck_seg, stuck_row);
    free(cmp.mem);
    return status;
}

/* Duration of a grid profile, constant s-acceleration per segment: sum 2*ds / (sqrt(x_i) + sqrt(x_{i+1})). */
static double grid_duration(int N, const double *ds, const double *x) {
    double t = 0.0;
    for (int i = 0; i < N; i++) {
        double d = sqrt(x[i] > 0 ? x[i] : 0.0) + sqrt(x[i + 1] > 0 ? x[i + 1] : 0.0);
        if (!(d > 0)) return INFINITY;
        t += 2.0 * ds[i] / d;
    }
    return t;
}

/* The caps replacing the coupled entries, split in the ratio of the profile x (SegmentRows.refined_caps). */
static void refined_caps(int N, int nc, const int *c_seg, const double *c_W, const double *c_p2, const double *c_q2,
                         const double *c_p1, const double *c_q1, const double *x, double *caps) {
    for (int p = 0; p <= N; p++) caps[p] = INFINITY;
    for (int c = 0; c < nc; c++) {
        int i = c_seg[c];
        double Mi = x[i], Mj = x[i + 1];
        double lam = max_x(c_W[c], c_p2[c] * Mi + c_q2[c] * Mj, c_p1[c] * sqrt(Mi) + c_q1[c] * sqrt(Mj));
        double ci = Mi > 0 ? lam * Mi : 0.0, cj = Mj > 0 ? lam * Mj : 0.0;
        if (ci < caps[i]) caps[i] = ci;
        if (cj < caps[i + 1]) caps[i + 1] = cj;
    }
}

/* Refuse a profile at rest inside the path (VelocitySinking._check_moving); rest: interior rest points. */
static int is_moving(int N, const double *x, const unsigned char *rest, double duration) {
    double scale = 1e-300, lo = INFINITY;
    for (int p = 0; p <= N; p++) if (x[p] > scale) scale = x[p];
    for (int p = 1; p < N; p++) if (!(rest && rest[p]) && x[p] < lo) lo = x[p];
    return !(lo <= 1e-12 * scale) && isfinite(duration);
}

/* One run: V1, V2 from the cap mmv, PMV = min(mmv, V1, V2), exact sinking; x and pmv out (N+1). */
static int run_once(int N, const vs_compact *c, const unsigned char *upper, int viscous, const double *mmv,
                    double x_start, double x_end, int stop_at_cap, int max_iter, double *x, double *pmv, double *work,
                    int *info) {
    double *v2 = work;
    memcpy(x, mmv, sizeof(double) * (size_t)(N + 1));
    memcpy(v2, mmv, sizeof(double) * (size_t)(N + 1));
    if (x_start < x[0]) x[0] = x_start;
    if (x_end < v2[N]) v2[N] = x_end;
    c_forward(N, c, viscous, x, stop_at_cap);
    c_backward(N, c, viscous, v2, stop_at_cap);
    for (int p = 0; p <= N; p++) {
        double v = mmv[p];
        if (x[p] < v) v = x[p];
        if (v2[p] < v) v = v2[p];
        x[p] = pmv[p] = v;
    }
    return c_sink(N, c, upper, viscous, x, max_iter, info, info + 1, info + 3, info + 4);
}

/* The whole solve of VelocitySinking.run (exact sinking): a run from min(base, caps), then re-splits of the
 * coupled caps by the solution while they gain (refine_rounds, refine_tol). Outputs the best x, its pmv and cap;
 * info = [iterations, sunk points, refine rounds, stuck segment, stuck row]. Returns vs_sink's status, or 4
 * if a run comes to rest inside the path (x holds that run, for the caller's message), 3 on no memory. */
int vs_solve(int N, int K, const double *p2, const double *p1, const double *q2, const double *q1, const double *W,
             const unsigned char *upper, int viscous, const double *ds, const double *base, const double *caps,
             const unsigned char *rest, double x_start, double x_end, int stop_at_cap, int max_iter, int nc,
             const int *c_seg, const double *c_W, const double *c_p2, const double *c_q2, const double *c_p1,
             const double *c_q1, int refine_rounds, double refine_tol, double *x, double *pmv, double *cap_out, int *info,
             const void *compact) {
    size_t n1 = (size_t)(N + 1);
    double *buf = malloc(sizeof(double) * n1 * 4), t_best = INFINITY;
    double *cap = buf, *cx = buf + n1, *cpmv = buf + 2 * n1, *work = buf + 3 * n1;
    int status, cinfo[5];
    vs_compact own, *cmp = (vs_compact *)compact;
    if (!buf) return 3;
    own.mem = NULL;
    if (!cmp) {  /* no compact form from vs_build: make one from the full-width rows */
        if (compact_build(N, K, p2, p1, q2, q1, W, &own)) { free(buf); return 3; }
        cmp = &own;
    }
    for (size_t p = 0; p < n1; p++) cap[p] = caps[p] < base[p] ? caps[p] : base[p];
    info[2] = 0;
    status = run_once(N, cmp, upper, viscous, cap, x_start, x_end, stop_at_cap, max_iter, x, pmv, work, info);
    memcpy(cap_out, cap, sizeof(double) * n1);
    t_best = status ? INFINITY : grid_duration(N, ds, x);
    if (!status && !is_moving(N, x, rest, t_best)) status = 4;
    for (int r = 1; !status && nc > 0 && r <= refine_rounds; r++) {
        double t, gain;
        refined_caps(N, nc, c_seg, c_W, c_p2, c_q2, c_p1, c_q1, x, cap);
        for (size_t p = 0; p < n1; p++) if (base[p] < cap[p]) cap[p] = base[p];
        status = run_once(N, cmp, upper, viscous, cap, x_start, x_end, stop_at_cap, max_iter, cx, cpmv, work,
                          cinfo);
        if (status) { info[3] = cinfo[3]; info[4] = cinfo[4]; break; }
        t = grid_duration(N, ds, cx);
        if (!is_moving(N, cx, rest, t)) { memcpy(x, cx, sizeof(double) * n1); status = 4; break; }
        if (!(t < t_best * (1 - 1e-9))) break;
        gain = 1 - t / t_best;
        memcpy(x, cx, sizeof(double) * n1);
        memcpy(pmv, cpmv, sizeof(double) * n1);
        memcpy(cap_out, cap, sizeof(double) * n1);
        memcpy(info, cinfo, sizeof(int) * 2);
        info[2] = r;
        t_best = t;
        if (gain < refine_tol) break;
    }
    free(buf);
    free(own.mem);
    return status;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_vskernel",
                                    "C kernels of the velocity sinking planner (called through ctypes).", -1, NULL};

PyMODINIT_FUNC PyInit__vskernel(void) { return PyModule_Create(&module); }
