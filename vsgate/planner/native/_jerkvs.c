/* Third-order velocity sinking: the kernel of vsgate/planner/third_order/jerk_vs.py (see its docstring for the method).
 *
 * State at the grid points: x_i = sdot^2, u_i = sddot; sddot linear in s inside each interior segment, so
 * x_{i+1} = x_i + h_i (u_i + u_{i+1}) and, at fraction f of segment i,
 *     sddot = (1-f) u_i + f u_{i+1},   x = x_i + f h (2-f) u_i + f^2 h u_{i+1},   k = (u_{i+1} - u_i) / h,
 * path jerk sdddot = sqrt(x) k.  The first and the last segment are a ramp of constant path jerk from/to rest
 * (vsgate/planner/third_order/jerk_trajectory.py); their rows are taken at their inner node's state (as the LP does).
 *
 * Rows (all hold at five points f = 0, 1/4, 1/2, 3/4, 1 of every segment, as in vsgate/planner/third_order/jerk.py):
 *   second order   lo <= a sddot + b x + e sqrt(x) <= hi      (node rows at the nodes, mid rows at f = 1/2,
 *                                                             kinematic rows at f = 1/4, 3/4)
 *   jerk           |sqrt(x) (q' k + 3 q'' sddot + q''' x)| <= J  per limited joint
 *   upper bound    x <= cap at the nodes (the second-order profile, and the end's braking curve), x <= the
 *                  second-order profile's chord at f = 1/2.
 * Every point's (sddot, x, k) is affine in the one unknown of a step (the next node's u), so a step's admissible
 * set is an interval, found with sqrt(x) frozen and refined, then checked exactly.
 *
 * The forward pass takes the largest admissible u at every node (greedy, as the paper's PMV integrates the largest
 * acceleration).  Where no u is admissible (the profile is too fast to follow the bound with bounded jerk) the
 * profile is sunk: the latest earlier node from which braking (the smallest admissible u at every step) passes
 * the failure is found by a backward doubling search and bisection, the profile is replaced by that braking arc
 * up to where braking is no longer needed, and the forward pass continues from there.
 *
 * Return codes: 0 ok, 1 out of memory, 2 infeasible (no braking departure works), 3 iteration limit (max_sinks
 * sinkings or max_steps steps, whichever comes first).
 */
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define NP 5
static const double F[NP] = {0.0, 0.25, 0.5, 0.75, 1.0};
#define TOL 1e-9
#define MAXPTS 12
#define SAFE_BISECTIONS 10
#define SINK_STEP 0.005  /* the paper's "slightly down" where no braking works */

typedef struct {
    int N, dof, m, mq;
    const double *h;                               /* N */
    const double *na, *nb, *ne, *nlo, *nhi;        /* node rows (N+1) x m */
    const double *ma, *mb, *me, *mlo, *mhi;        /* mid rows N x m */
    const double *qa, *qb, *qe, *qlo, *qhi;        /* quarter rows 2 x N x mq */
    const double *dq, *ddq, *dddq;                 /* 5 x N x dof, q''' from inside the segment */
    const double *J;                               /* dof; not finite or <= 0: no limit */
    double jend[2];                                /* the end ramps' largest path jerk */
    const double *xup;                             /* N+1: the second-order profile */
    double *cap;                                   /* N+1: node caps (xup and the end's braking curve) */
    double *ucap;                                  /* N+1: u of the end's braking curve where it is the cap, else inf */
    long *steps;                                   /* steps taken so far (the work budget's count) */
    long max_steps;                                /* the budget: past it braking fails and the solve gives up */
} Prob;

/* a point of a segment: (sddot, x, k) = (Uc + Uz z, Xc + Xz z, Kc + Kz z); which rows hold there */
typedef struct {
    double Uc, Uz, Xc, Xz, Kc, Kz;
    int rows;        /* 0 none, 1 node rows, 2 mid rows, 3 quarter rows */
    int ri;          /* row index (node, segment, or k*N + segment) */
    int jp, js;      /* jerk point p and segment (jp < 0: no jerk rows) */
    double jred;     /* end ramp's path jerk: J reduced by |q'| jred, and no k term */
    double xcap;     /* x <= xcap at this point (inf: none) */
} Pt;

static double row_viol(double v, double lo, double hi) {
    double w = -INFINITY;
    if (isfinite(hi)) w = (v - hi) / fmax(fabs(hi), 1e-300);
    if (isfinite(lo)) { double t = (lo - v) / fmax(fabs(lo), 1e-300); if (t > w) w = t; }
    return w;
}

static void rowset(const Prob *P, int kind, int idx, const double **a, const double **b, const double **e,
                   const double **lo, const double **hi, int *m) {
    if (kind == 1) { *a = P->na + (size_t)idx * P->m; *b = P->nb + (size_t)idx * P->m; *e = P->ne + (size_t)idx * P->m;
                     *lo = P->nlo + (size_t)idx * P->m; *hi = P->nhi + (size_t)idx * P->m; *m = P->m; }
    else if (kind == 2) { *a = P->ma + (size_t)idx * P->m; *b = P->mb + (size_t)idx * P->m; *e = P->me + (size_t)idx * P->m;
                          *lo = P->mlo + (size_t)idx * P->m; *hi = P->mhi + (size_t)idx * P->m; *m = P->m; }
    else if (kind == 3) { *a = P->qa + (size_t)idx * P->mq; *b = P->qb + (size_t)idx * P->mq; *e = P->qe + (size_t)idx * P->mq;
                          *lo = P->qlo + (size_t)idx * P->mq; *hi = P->qhi + (size_t)idx * P->mq; *m = P->mq; }
    else *m = 0;
}

/* largest relative violation of every row at the points for unknown z (<= TOL: admissible) */
static double viol(const Prob *P, const Pt *pts, int n, double z) {
    double w = -INFINITY;
    for (int k = 0; k < n; k++) {
        const Pt *p = &pts[k];
        double U = p->Uc + p->Uz * z, X = p->Xc + p->Xz * z, K = p->Kc + p->Kz * z;
        if (X < 0.0) { double t = -X / fmax(fabs(p->Xc), 1e-300); if (t > w) w = t; X = 0.0; }
        double r = sqrt(X);
        if (isfinite(p->xcap)) { double t = (X - p->xcap) / fmax(p->xcap, 1e-300); if (t > w) w = t; }
        const double *a, *b, *e, *lo, *hi; int m;
        rowset(P, p->rows, p->ri, &a, &b, &e, &lo, &hi, &m);
        for (int j = 0; j < m; j++) {
            double t = row_viol(a[j] * U + b[j] * X + e[j] * r, lo[j], hi[j]);
            if (t > w) w = t;
        }
        if (p->jp >= 0) {
            size_t o = ((size_t)p->jp * P->N + p->js) * P->dof;
            for (int j = 0; j < P->dof; j++) {
                double J = P->J[j];
                if (!(isfinite(J) && J > 0)) continue;
                double dq = P->dq[o + j], Jr = J - fabs(dq) * p->jred;
                double L = (p->jred > 0 ? 0.0 : dq * K) + 3.0 * P->ddq[o + j] * U + P->dddq[o + j] * X;
                double t = (fabs(r * L) - Jr) / J;
                if (t > w) w = t;
            }
        }
    }
    return w;
}

/* tighten [lo, hi] on z by c0 + c1 z <= bound (bound finite) */
static void half(double c0, double c1, double bound, double *lo, double *hi) {
    if (c1 > 0) { double z = (bound - c0) / c1; if (z < *hi) *hi = z; }
    else if (c1 < 0) { double z = (bound - c0) / c1; if (z > *lo) *lo = z; }
    else if (c0 > bound + TOL * fmax(fabs(bound), 1e-300)) { *lo = INFINITY; *hi = -INFINITY; }
}

/* the interval of z admissible with sqrt(x) frozen at its value for z = zr */
static void frozen(const Prob *P, const Pt *pts, int n, double zr, double *lo, double *hi) {
    for (int k = 0; k < n; k++) {
        const Pt *p = &pts[k];
        double r = sqrt(fmax(p->Xc + p->Xz * zr, 0.0));
        half(p->Xc, p->Xz, isfinite(p->xcap) ? p->xcap : INFINITY, lo, hi);
        half(-p->Xc, -p->Xz, 0.0, lo, hi);
        const double *a, *b, *e, *plo, *phi; int m;
        rowset(P, p->rows, p->ri, &a, &b, &e, &plo, &phi, &m);
        for (int j = 0; j < m; j++) {
            double c0 = a[j] * p->Uc + b[j] * p->Xc + e[j] * r, c1 = a[j] * p->Uz + b[j] * p->Xz;
            if (isfinite(phi[j])) half(c0, c1, phi[j], lo, hi);
            if (isfinite(plo[j])) half(-c0, -c1, -plo[j], lo, hi);
        }
        if (p->jp >= 0 && r > 0) {
            size_t o = ((size_t)p->jp * P->N + p->js) * P->dof;
            for (int j = 0; j < P->dof; j++) {
                double J = P->J[j];
                if (!(isfinite(J) && J > 0)) continue;
                double dq = P->dq[o + j], Jr = (J - fabs(dq) * p->jred) / r;
                double kc = p->jred > 0 ? 0.0 : dq;
                double c0 = kc * p->Kc + 3.0 * P->ddq[o + j] * p->Uc + P->dddq[o + j] * p->Xc;
                double c1 = kc * p->Kz + 3.0 * P->ddq[o + j] * p->Uz + P->dddq[o + j] * p->Xz;
                half(c0, c1, Jr, lo, hi);
                half(-c0, -c1, Jr, lo, hi);
            }
        }
    }
}

/* The admissible interval [lo, hi] of z inside [zmin, zmax]: 1 if non-empty (both ends checked exactly). */
static int interval(const Prob *P, const Pt *pts, int n, double zmin, double zmax, double zref, double *plo,
                    double *phi) {
    double lo = zmin, hi = zmax;
    frozen(P, pts, n, zref, &lo, &hi);
    if (!(lo <= hi)) {  /* empty by rounding (a one-point set) or by the frozen sqrt(x): the crossing, exactly */
        if (!(isfinite(lo) && isfinite(hi))) return 0;
        double z = fmin(fmax(0.5 * (lo + hi), zmin), zmax);
        if (!(viol(P, pts, n, z) <= TOL)) {
            double l2 = zmin, h2 = zmax;  /* once more with sqrt(x) at the crossing */
            frozen(P, pts, n, z, &l2, &h2);
            if (!(l2 <= h2)) return 0;
            lo = l2; hi = h2;
        } else { lo = hi = z; }
    }
    for (int it = 0; it < 3; it++) {  /* refine each end with sqrt(x) at that end */
        double l2 = zmin, h2 = zmax, l3 = zmin, h3 = zmax;
        frozen(P, pts, n, hi, &l2, &h2);
        frozen(P, pts, n, lo, &l3, &h3);
        if (h2 < hi) hi = h2;
        if (l3 > lo) lo = l3;
        if (!(lo <= hi)) break;
    }
    if (!(lo <= hi)) {
        double mid = 0.5 * (lo + hi);  /* a point may still be admissible: check it, the interval being narrow */
        if (!(viol(P, pts, n, mid) <= TOL)) return 0;
        lo = hi = mid;
    }
    double span = fmax(hi - lo, 1e-300);
    if (!(viol(P, pts, n, hi) <= TOL)) {  /* bisect for the largest admissible z from an admissible one */
        double good = lo, bad = hi;
        if (!(viol(P, pts, n, lo) <= TOL)) {
            good = 0.5 * (lo + hi);
            if (!(viol(P, pts, n, good) <= TOL)) return 0;
            for (int it = 0; it < 60 && bad - good > 1e-15 * span; it++) {
                double z = 0.5 * (good + bad);
                if (viol(P, pts, n, z) <= TOL) good = z; else bad = z;
            }
            hi = good;
            bad = lo;
            for (int it = 0; it < 60 && good - bad > 1e-15 * span; it++) {
                double z = 0.5 * (good + bad);
                if (viol(P, pts, n, z) <= TOL) good = z; else bad = z;
            }
            *plo = good; *phi = hi;
            return 1;
        }
        for (int it = 0; it < 60 && bad - good > 1e-15 * span; it++) {
            double z = 0.5 * (good + bad);
            if (viol(P, pts, n, z) <= TOL) good = z; else bad = z;
        }
        hi = good;
    }
    if (!(viol(P, pts, n, lo) <= TOL)) {
        double good = hi, bad = lo;
        for (int it = 0; it < 60 && good - bad > 1e-15 * span; it++) {
            double z = 0.5 * (good + bad);
            if (viol(P, pts, n, z) <= TOL) good = z; else bad = z;
        }
        lo = good;
    }
    *plo = lo; *phi = hi;
    return 1;
}

static void end_points(const Prob *P, int seg, double Xc, double Xz, Pt *pts, int *n) {
    /* the end segment seg (0 or N-1) at its inner node's state (sddot = z, x = Xc + Xz z), path jerk = the ramp's */
    int N = P->N;
    for (int p = 0; p < NP; p++) {
        if ((seg == 0 && p == 0) || (seg == N - 1 && p == NP - 1)) continue;  /* at rest */
        Pt *q = &pts[(*n)++];
        q->Uc = 0; q->Uz = 1; q->Xc = Xc; q->Xz = Xz; q->Kc = 0; q->Kz = 0;
        q->rows = p == 2 ? 2 : (p == 1 || p == 3) ? 3 : (p == 0 ? 1 : 0);
        q->ri = p == 2 ? seg : (p == 1 ? seg : (p == 3 ? N + seg : seg));
        if (p == 4) { q->rows = 1; q->ri = seg + 1; }  /* seg 0's f = 1: node 1 */
        if (q->rows == 3 && P->mq == 0) q->rows = 0;
        q->jp = p; q->js = seg; q->jred = P->jend[seg == 0 ? 0 : 1];
        q->xcap = INFINITY;
    }
}

/* The points of the forward step i -> i+1 from (x0, u0) at node i (unknown z = u_{i+1}), 1 <= i <= N-2. */
static int fwd_points(const Prob *P, int i, double x0, double u0, Pt *pts) {
    int n = 0, N = P->N;
    double h = P->h[i];
    for (int p = 0; p < NP; p++) {
        double f = F[p];
        Pt *q = &pts[n++];
        q->Uc = (1 - f) * u0; q->Uz = f;
        q->Xc = x0 + f * h * (2 - f) * u0; q->Xz = f * f * h;
        q->Kc = -u0 / h; q->Kz = 1.0 / h;
        q->rows = p == 1 || p == 3 ? 3 : (p == 2 ? 2 : (p == 4 ? 1 : 0));
        q->ri = p == 1 ? i : (p == 3 ? N + i : (p == 2 ? i : i + 1));
        if (q->rows == 3 && P->mq == 0) q->rows = 0;
        q->jp = p; q->js = i; q->jred = 0;
        q->xcap = p == 4 ? P->cap[i + 1] : (p == 2 && i > 0 ? 0.5 * (P->xup[i] + P->xup[i + 1]) : INFINITY);
    }
    if (i + 1 == N - 1) end_points(P, N - 1, x0 + h * u0, h, pts, &n);
    return n;
}

/* The points of the backward step i+1 -> i from (x1, u1) at node i+1 (unknown z = u_i), 2 <= i <= N-2. */
static int bwd_points(const Prob *P, int i, double x1, double u1, Pt *pts) {
    int n = 0, N = P->N;
    double h = P->h[i];
    for (int p = 0; p < NP; p++) {
        double f = F[p];
        Pt *q = &pts[n++];
        q->Uc = f * u1; q->Uz = 1 - f;
        q->Xc = x1 - h * (1 - f * f) * u1; q->Xz = -h * (1 - f) * (1 - f);
        q->Kc = u1 / h; q->Kz = -1.0 / h;
        q->rows = p == 1 || p == 3 ? 3 : (p == 2 ? 2 : (p == 0 ? 1 : 0));
        q->ri = p == 1 ? i : (p == 3 ? N + i : i);
        if (q->rows == 3 && P->mq == 0) q->rows = 0;
        q->jp = p; q->js = i; q->jred = 0;
        q->xcap = p == 0 ? P->xup[i] : (p == 2 ? 0.5 * (P->xup[i] + P->xup[i + 1]) : INFINITY);
    }
    return n;
}

/* scale of u at node i (for tolerances): sqrt(x)-free, the larger of |u| seen and x / h */
static double uscale(double x, double u, double h) { return fmax(fabs(u), fmax(x, 1e-300) / h); }

/* The end ramp's set at node N-1 for a step from (x0, u0) at N-2: u = -w, 1.5 he w <= x <= 2 he w - w^4/(12 j^2),
 * w <= (6 he j^2)^(1/3), x = x0 + h (u0 - w): the interval of z = u it allows (1 if non-empty). */
static int end_set(const Prob *P, double x0, double u0, double *zlo, double *zhi) {
    int N = P->N;
    double h = P->h[N - 2], he = P->h[N - 1], j = P->jend[1];
    double c = x0 + h * u0;  /* x = c - h w */
    if (!(c > 0)) return 0;
    double wcap = cbrt(6.0 * he * j * j);
    double wmax = fmin(wcap, c / (h + 1.5 * he));  /* x >= 1.5 he w */
    /* phi(w) = (2 he + h) w - w^4/(12 j^2) - c >= 0: concave, phi(0) < 0; its smallest root by bisection */
    double a = 0, b = wmax;
    double phib = (2 * he + h) * b - b * b * b * b / (12 * j * j) - c;
    if (!(phib >= -TOL * c)) return 0;  /* at w = wcap both ends of the set meet: rounding either way */
    if (phib < 0) { *zhi = *zlo = -b; return 1; }
    for (int it = 0; it < 100 && b - a > 1e-15 * b; it++) {
        double w = 0.5 * (a + b);
        if ((2 * he + h) * w - w * w * w * w / (12 * j * j) - c >= 0) b = w; else a = w;
    }
    *zhi = -b; *zlo = -wmax;
    return 1;
}

/* One step from node i to i+1; mode +1 (largest u) or -1 (smallest); returns 1 and sets *z if admissible. */
static int step(const Prob *P, int i, double x0, double u0, int mode, double *z, double *zlo_out) {
    Pt pts[MAXPTS];
    if (++*P->steps > P->max_steps) return 0;
    int n = fwd_points(P, i, x0, u0, pts);
    double zmin = -INFINITY, zmax = INFINITY, lo, hi;
    if (i + 1 == P->N - 1 && !end_set(P, x0, u0, &zmin, &zmax)) return 0;
    if (!interval(P, pts, n, zmin, zmax, u0, &lo, &hi)) return 0;
    *z = mode > 0 ? hi : lo;
    if (zlo_out) *zlo_out = lo;
    return 1;
}

/* The state at node 1 from rest: the largest u1 <= ucap whose ramp state (x1 = 2 h u - u^4/(12 j^2)) is admissible. */
static int start_state(const Prob *P, double umax, double *x1, double *u1) {
    double h = P->h[0], j = P->jend[0];
    double ucap = fmin(cbrt(6.0 * h * j * j), umax);
    Pt pts[MAXPTS];
    double good = 0, bad = ucap;
    for (int it = 0; it < 80; it++) {
        double u = it == 0 ? ucap : 0.5 * (good + bad);
        double x = 2 * h * u - u * u * u * u / (12 * j * j);
        int n = 0;
        end_points(P, 0, x, 0, pts, &n);
        int ok = x <= P->cap[1] * (1 + TOL) && viol(P, pts, n, u) <= TOL;
        if (it == 0 && ok) { good = u; break; }
        if (ok) good = u; else bad = u;
        if (bad - good <= 1e-14 * ucap) break;
    }
    if (!(good > 0)) return 0;
    *u1 = good;
    *x1 = fmin(2 * h * good - good * good * good * good / (12 * j * j), P->cap[1]);
    return 1;
}

/* The end's braking curve: backward from the end ramp's fastest state at node N-1, the smallest u (largest x) at
 * every node, while it stays below the second-order profile; it lowers cap there. */
static void end_curve(const Prob *P) {
    int N = P->N;
    double he = P->h[N - 1], j = P->jend[1];
    double w = cbrt(6.0 * he * j * j), x = 1.5 * he * w;
    Pt pts[MAXPTS];
    double good = 0, bad = w;
    for (int it = 0; it < 80; it++) {  /* the largest |u| whose state the end segment's rows admit */
        double ww = it == 0 ? w : 0.5 * (good + bad);
        double xx = 2 * he * ww - ww * ww * ww * ww / (12 * j * j);
        int n = 0;
        end_points(P, N - 1, xx, 0, pts, &n);
        int ok = viol(P, pts, n, -ww) <= TOL;
        if (it == 0 && ok) { good = ww; break; }
        if (ok) good = ww; else bad = ww;
        if (bad - good <= 1e-14 * w) break;
    }
    if (!(good > 0)) return;
    double u = -good;
    x = 2 * he * good - good * good * good * good / (12 * j * j);
    if (x < P->cap[N - 1]) { P->cap[N - 1] = x; P->ucap[N - 1] = u; }
    for (int i = N - 2; i >= 2; i--) {
        int n = bwd_points(P, i, x, u, pts);
        double lo, hi;
        if (!interval(P, pts, n, -INFINITY, INFINITY, u, &lo, &hi)) return;
        double xn = x - P->h[i] * (lo + u);
        if (!(xn < P->xup[i] * (1 - 1e-12))) return;  /* met the second-order profile: it bounds from here */
        u = lo; x = xn;
        P->cap[i] = x; P->ucap[i] = u;
    }
}

/* Whether braking can stop at node r of an arc: past it braking is no longer needed (u at most the bound's slope on
 * segment r, or no smaller u admissible there), and a step from it is admissible. */
static int braked(const Prob *P, int r, double x, double u) {
    double z, zlo;
    if (!step(P, r, x, u, -1, &z, &zlo)) return 0;
    /* on the end's braking curve: its own u (a state below it in x and u follows it); else the bound's slope */
    double slope = isfinite(P->ucap[r]) ? P->ucap[r] : (P->cap[r + 1] - P->cap[r]) / (2.0 * P->h[r]);
    double sc = uscale(x, u, P->h[r]);
    return u <= slope + 1e-12 * sc || zlo >= u - 1e-12 * sc;
}

/* Braking from node j (state x[j], u[j]) past node m: the smallest u at every step, until past m braking is no longer
 * needed (``braked``); the arc in bx, bu. Returns its last node, or -1 where a step has no admissible u. */
static int brake(const Prob *P, const double *x, const double *u, int j, int m, double *bx, double *bu) {
    int N = P->N;
    bx[j] = x[j]; bu[j] = u[j];
    for (int i = j;; i++) {
        if (i == N - 1) return i;
        if (i > m && braked(P, i, bx[i], bu[i])) return i;
        double z, zlo;
        if (!step(P, i, bx[i], bu[i], -1, &z, &zlo)) return -1;
        bu[i + 1] = z;
        bx[i + 1] = bx[i] + P->h[i] * (bu[i] + z);
    }
}

/* Whether the state (xn, un) at node n is safe: braking from it gets to where braking is no longer needed. */
/* Whether braking from the state (xn, un) at node n gets past node m to where braking is no longer needed. */
static int safe(const Prob *P, int n, double xn, double un, int m, double *bx, double *bu) {
    bx[n] = xn; bu[n] = un;
    return brake(P, bx, bu, n, m, bx, bu) >= 0;
}

int jvs_solve(int N, int dof, int m, int mq, const double *h,
              const double *na, const double *nb, const double *ne, const double *nlo, const double *nhi,
              const double *ma, const double *mb, const double *me, const double *mlo, const double *mhi,
              const double *qa, const double *qb, const double *qe, const double *qlo, const double *qhi,
              const double *dq, const double *ddq, const double *dddq, const double *J, double jend0, double jend1,
              const double *xup, double *cap, double *x, double *u, int max_sinks, long max_steps, int *stats) {
    Prob P = {N, dof, m, mq, h, na, nb, ne, nlo, nhi, ma, mb, me, mlo, mhi, qa, qb, qe, qlo, qhi, dq, ddq, dddq, J,
              {jend0, jend1}, xup, cap, NULL, NULL, max_steps};
    long steps = 0;
    P.steps = &steps;
    if (N < 3) return 2;
    double *bx = malloc(sizeof(double) * (N + 1)), *bu = malloc(sizeof(double) * (N + 1));
    P.ucap = malloc(sizeof(double) * (N + 1));
    if (!bx || !bu || !P.ucap) { free(bx); free(bu); free(P.ucap); return 1; }
    for (int i = 0; i <= N; i++) { cap[i] = xup[i]; x[i] = 0; u[i] = 0; P.ucap[i] = INFINITY; }
    int rc = 0, sinks = 0, trials = 0, i = 1;
    if (N >= 4) end_curve(&P);
    if (!start_state(&P, INFINITY, &x[1], &u[1])) { rc = 2; goto done; }
    while (i < N - 1) {
        double lo, hi;
        if (step(&P, i, x[i], u[i], +1, &hi, &lo)) {
            u[i + 1] = hi;
            x[i + 1] = x[i] + h[i] * (u[i] + hi);
            i++;
            continue;
        }
        if (++sinks > max_sinks || steps > max_steps) { rc = 3; break; }
        /* sink: the latest departure j <= i from which braking passes node i (doubling search back, then bisection) */
        int good = -1, bad = i + 1, r = -1;
        for (long back = 0;; back = 2 * back + 1) {  /* j = i, i-1, i-3, i-7, ... and node 1 last */
            int j = (long)i - back < 1 ? 1 : (int)((long)i - back);
            trials++;
            if (brake(&P, x, u, j, i, bx, bu) >= 0) { good = j; break; }
            bad = j;
            if (j == 1) break;
        }
        if (good < 0 && i > 1) {
            /* braking from no earlier node gets past: the profile must pass lower here (e.g. where the admissible
             * s̈ band pinches, at a touch of the maximum velocity curve, braking leaves s̈ too low to pass it).
             * The paper's step: sink the bound at the failure by SINK_STEP and run the pass again from before it. */
            for (int k = i; k <= i + 1 && k < N; k++) {
                double lower = (1.0 - SINK_STEP) * fmin(cap[k], k == i ? x[i] : cap[k]);
                if (lower < cap[k]) cap[k] = lower;
                P.ucap[k] = INFINITY;
            }
            i -= 1;
            continue;
        }
        if (good < 0) {
            /* even from node 1: start slower (a smaller u1), braking from there */
            double lo_u = 0, hi_u = u[1], ok_u = -1;
            for (int it = 0; it < 60; it++) {
                double uu = 0.5 * (lo_u + hi_u), xx, u1;
                if (!start_state(&P, uu, &xx, &u1)) { lo_u = uu; continue; }
                x[1] = xx; u[1] = u1;
                trials++;
                if (brake(&P, x, u, 1, i, bx, bu) >= 0) { ok_u = u1; lo_u = uu; } else hi_u = uu;
                if (hi_u - lo_u <= 1e-12 * hi_u) break;
            }
            if (ok_u < 0) { rc = 2; break; }
            start_state(&P, ok_u, &x[1], &u[1]);
            good = 1;
        } else {
            while (bad - good > 1) {
                int mid = (good + bad) / 2;
                trials++;
                if (brake(&P, x, u, mid, i, bx, bu) >= 0) good = mid; else bad = mid;
            }
        }
        /* between the latest departure and the next node: the largest u at good + 1 from which braking works
         * (bisection between braking there and the greedy step), so the arc leaves the profile between grid points */
        if (good + 1 < i + 1 && step(&P, good, x[good], u[good], +1, &hi, &lo)) {
            double zg = lo, zb = hi;
            for (int it = 0; it < SAFE_BISECTIONS; it++) {
                double zz = 0.5 * (zg + zb);
                trials++;
                if (safe(&P, good + 1, x[good] + h[good] * (u[good] + zz), zz, i, bx, bu)) zg = zz; else zb = zz;
            }
            if (zg > lo) {
                u[good + 1] = zg;
                x[good + 1] = x[good] + h[good] * (u[good] + zg);
                good++;
            }
        }
        r = brake(&P, x, u, good, i, bx, bu);
        if (r < 0) { rc = 2; break; }
        for (int k = good + 1; k <= r; k++) { x[k] = bx[k]; u[k] = bu[k]; }
        i = r;
    }
done:
    if (rc == 2 && steps > max_steps) rc = 3;  /* braking failed for want of budget, not of a departure */
    x[0] = x[N] = 0; u[0] = u[N] = 0;
    if (stats) { stats[0] = sinks; stats[1] = trials; stats[2] = i; stats[3] = (int)(steps < 2000000000L ? steps : 2000000000L); }
    free(bx); free(bu); free(P.ucap);
    return rc;
}

/* an importable module (the functions are called through ctypes, as _vskernel's) */
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_jerkvs",
                                    "third-order velocity sinking kernel (ctypes: jvs_solve)", -1, NULL};
PyMODINIT_FUNC PyInit__jerkvs(void) { return PyModule_Create(&module); }
