/* The planner's constraint rows on its grid: the joint-torque path coefficients by recursive Newton-Euler
 * (vs_rnea_coeffs) and the rows of the planner's own constraint list, velocity, acceleration and torque, at the
 * grid points and segment midpoints in one call (vs_standard_rows). Part of the _vskernel extension (setup.py),
 * called through ctypes; the Python reference is vsgate/planner/vs/grid_rows.py (_standard_rows, may_bind). */
#include <math.h>
#include <stddef.h>

/* ---- path coefficients of the joint torques by one recursive Newton-Euler sweep per point ----
 * For a chain of revolute joints about a local x, y or z axis (Pinocchio's JointModelRX/RY/RZ, local
 * convention), per point q = q(s): g = RNEA(q, 0, 0), d = RNEA(q, 0, q') - g = M q' and
 * c = RNEA(q, q', q'') - g = M q'' + C(q, q') q' (paper eqs. 5-7), the three sharing the joint transforms.
 * Joint j: parent[j] (-1: the base), axis[j] in 0..2, placement R (row-major 3x3) and p in the parent frame,
 * inertia (mass, lever c, rotational inertia about the centre of mass, row-major 3x3), armature.
 * q, dq, ddq, d, c, g: n x nj row-major. The reference is Pinocchio's rnea (tests compare them). */
#define VS_MAXJ 64
typedef struct { double v[3], w[3]; } vs_sv;  /* spatial vector: linear, angular */

static void cross3(const double *a, const double *b, double *o) {
    o[0] = a[1] * b[2] - a[2] * b[1]; o[1] = a[2] * b[0] - a[0] * b[2]; o[2] = a[0] * b[1] - a[1] * b[0];
}
static void rt_mul(const double *R, const double *x, double *o) {  /* o = R^T x */
    for (int r = 0; r < 3; r++) o[r] = R[r] * x[0] + R[3 + r] * x[1] + R[6 + r] * x[2];
}
static void r_mul(const double *R, const double *x, double *o) {   /* o = R x */
    for (int r = 0; r < 3; r++) o[r] = R[3 * r] * x[0] + R[3 * r + 1] * x[1] + R[3 * r + 2] * x[2];
}
static vs_sv act_inv(const double *R, const double *p, vs_sv m) {  /* motion from the parent frame */
    vs_sv o; double t[3], u[3];
    cross3(p, m.w, t);
    for (int k = 0; k < 3; k++) u[k] = m.v[k] - t[k];
    rt_mul(R, u, o.v); rt_mul(R, m.w, o.w);
    return o;
}
static void act_force(const double *R, const double *p, const vs_sv *f, vs_sv *acc) {  /* acc += X* f */
    double fl[3], fa[3], t[3];
    r_mul(R, f->v, fl); r_mul(R, f->w, fa); cross3(p, fl, t);
    for (int k = 0; k < 3; k++) { acc->v[k] += fl[k]; acc->w[k] += fa[k] + t[k]; }
}
static vs_sv inertia_mul(double m, const double *c, const double *I, vs_sv x) {  /* I x */
    vs_sv o; double t[3];
    cross3(c, x.w, t);
    for (int k = 0; k < 3; k++) o.v[k] = m * (x.v[k] - t[k]);
    r_mul(I, x.w, o.w); cross3(c, o.v, t);
    for (int k = 0; k < 3; k++) o.w[k] += t[k];
    return o;
}

/* d, c, g (nj each) at one point from q, q', q'' (nj each); R and the spatial work arrays are the caller's. */
static void rnea_point(int nj, const int *parent, const int *axis, const double *Rp, const double *pp,
                       const double *mass, const double *lever, const double *inertia, const double *armature,
                       const double *gravity, const double *qi, const double *dqi, const double *ddqi,
                       double *d, double *c, double *g) {
    double R[VS_MAXJ][9];
    vs_sv ag[VS_MAXJ], ad[VS_MAXJ], vc[VS_MAXJ], ac[VS_MAXJ], fg[VS_MAXJ], fd[VS_MAXJ], fc[VS_MAXJ];
    for (int j = 0; j < nj; j++) {
        int ax = axis[j], a1 = (ax + 1) % 3, a2 = (ax + 2) % 3;
        double cs = cos(qi[j]), sn = sin(qi[j]), t[3];
        const double *P = Rp + 9 * j, *pj = pp + 3 * j;
        vs_sv zero = {{0, 0, 0}, {0, 0, 0}}, base_g = {{-gravity[0], -gravity[1], -gravity[2]}, {0, 0, 0}};
        vs_sv pg = parent[j] < 0 ? base_g : ag[parent[j]], pd = parent[j] < 0 ? zero : ad[parent[j]];
        vs_sv pv = parent[j] < 0 ? zero : vc[parent[j]], pa = parent[j] < 0 ? zero : ac[parent[j]];
        /* R = P * rotation about the axis by q: column ax kept, columns a1, a2 turned */
        for (int r = 0; r < 3; r++) {
            double x1 = P[3 * r + a1], x2 = P[3 * r + a2];
            R[j][3 * r + ax] = P[3 * r + ax];
            R[j][3 * r + a1] = cs * x1 + sn * x2;
            R[j][3 * r + a2] = cs * x2 - sn * x1;
        }
        ag[j] = act_inv(R[j], pj, pg);
        ad[j] = act_inv(R[j], pj, pd); ad[j].w[ax] += dqi[j];
        vc[j] = act_inv(R[j], pj, pv); vc[j].w[ax] += dqi[j];
        ac[j] = act_inv(R[j], pj, pa); ac[j].w[ax] += ddqi[j];
        /* + v x (S q'): linear v x e, angular w x e, times q' */
        t[0] = t[1] = t[2] = 0.0; t[ax] = dqi[j];
        { double u[3], w[3]; cross3(vc[j].v, t, u); cross3(vc[j].w, t, w);
          for (int k = 0; k < 3; k++) { ac[j].v[k] += u[k]; ac[j].w[k] += w[k]; } }
        {
            double m = mass[j]; const double *cl = lever + 3 * j, *I = inertia + 9 * j;
            vs_sv h = inertia_mul(m, cl, I, vc[j]);
            double u[3], w[3], w2[3];
            fg[j] = inertia_mul(m, cl, I, ag[j]);
            fd[j] = inertia_mul(m, cl, I, ad[j]);
            fc[j] = inertia_mul(m, cl, I, ac[j]);
            cross3(vc[j].w, h.v, u); cross3(vc[j].w, h.w, w); cross3(vc[j].v, h.v, w2);
            for (int k = 0; k < 3; k++) { fc[j].v[k] += u[k]; fc[j].w[k] += w[k] + w2[k]; }
        }
    }
    for (int j = nj - 1; j >= 0; j--) {
        int ax = axis[j];
        g[j] = fg[j].w[ax];
        d[j] = fd[j].w[ax] + armature[j] * dqi[j];
        c[j] = fc[j].w[ax] + armature[j] * ddqi[j];
        if (parent[j] >= 0) {
            const double *pj = pp + 3 * j;
            act_force(R[j], pj, &fg[j], &fg[parent[j]]);
            act_force(R[j], pj, &fd[j], &fd[parent[j]]);
            act_force(R[j], pj, &fc[j], &fc[parent[j]]);
        }
    }
}

int vs_rnea_coeffs(int n, int nj, const int *parent, const int *axis, const double *Rp, const double *pp,
                   const double *mass, const double *lever, const double *inertia, const double *armature,
                   const double *gravity, const double *q, const double *dq, const double *ddq,
                   double *d, double *c, double *g) {
    if (nj > VS_MAXJ) return 5;
    for (int pt = 0; pt < n; pt++) {
        size_t o = (size_t)pt * nj;
        rnea_point(nj, parent, axis, Rp, pp, mass, lever, inertia, armature, gravity, q + o, dq + o, ddq + o,
                   d + o, c + o, g + o);
    }
    return 0;
}


/* ---- the planner's rows: the C twin of grid_rows._standard_rows + may_bind (same arithmetic, same order) ----
 * Layout of every row block: columns [velocity (dof) | acceleration (dof) | torque (dof)], rows = points.
 *   velocity:     a = 0,   b = q'^2,  e = 0,        lo = -inf,                 hi = vmax^2
 *   acceleration: a = q',  b = q'',   e = 0,        lo = -amax,                hi = amax
 *   torque:       a = d,   b = c,     e = F_v q',   lo = -tau - g - F_c sgn',  hi = tau - g - F_c sgn
 * (sgn, sgn': sign(q'), with 0 taken as +1 for hi and -1 for lo). */

static void torque_row(int dof, const double *dq, const double *d, const double *c, const double *g,
                       const double *tau, const double *coulomb, const double *viscous,
                       double *a, double *b, double *e, double *lo, double *hi) {
    for (int j = 0; j < dof; j++) {
        double s_hi = dq[j] > 0 ? 1.0 : (dq[j] < 0 ? -1.0 : 1.0), s_lo = dq[j] > 0 ? 1.0 : (dq[j] < 0 ? -1.0 : -1.0);
        a[j] = d[j]; b[j] = c[j]; e[j] = viscous[j] * dq[j];
        hi[j] = tau[j] - g[j] - coulomb[j] * s_hi;
        lo[j] = -tau[j] - g[j] - coulomb[j] * s_lo;
    }
}

static double nan_max(double x, double y) { return (isnan(x) || isnan(y)) ? NAN : (x > y ? x : y); }
static double nan_min(double x, double y) { return (isnan(x) || isnan(y)) ? NAN : (x < y ? x : y); }

/* may_bind's reach of each torque row at grid point i (x_max, u_max from the kinematic rows there). */
static void reach_at(int dof, const double *dq, const double *ddq, const double *vmax2, const double *amax,
                     const unsigned char *acc_col, const double *a, const double *b, const double *e, double *reach) {
    double x_max = INFINITY, u_max = INFINITY;
    for (int j = 0; j < dof; j++) {
        double bj = dq[j] * dq[j], x = bj > 0 ? vmax2[j] / bj : INFINITY;
        x_max = nan_min(x_max, x);
    }
    for (int j = 0; j < dof; j++) {
        double aa, u;
        if (!acc_col[j]) continue;
        aa = fabs(dq[j]);
        u = aa > 0 ? (amax[j] + fabs(ddq[j]) * x_max) / aa : INFINITY;
        u_max = nan_min(u_max, u);
    }
    for (int j = 0; j < dof; j++)
        reach[j] = fabs(a[j]) * u_max + fabs(b[j]) * x_max + fabs(e[j]) * sqrt(x_max);
}

/* n: N segments; q, dq, ddq: (2N+1) x dof, grid points at even rows, midpoints at odd ones; the model as for
 * vs_rnea_coeffs; vmax2, amax, tau, coulomb, viscous: dof each; margin: grid_rows.MARGIN. Outputs: the point rows
 * a..hi ((N+1) x 3dof), the midpoint rows am..him (N x 3dof; the torque rows neutral where they cannot bind),
 * need (N): 1 where a midpoint's torque rows were made; work: 2 (N+1) dof doubles + dof bytes. */
int vs_standard_rows(int n, int dof, const int *parent, const int *axis, const double *Rp, const double *pp,
                     const double *mass, const double *lever, const double *inertia, const double *armature,
                     const double *gravity, const double *q, const double *dq, const double *ddq,
                     const double *vmax2, const double *amax, const double *tau, const double *coulomb,
                     const double *viscous, double margin,
                     double *a, double *b, double *e, double *lo, double *hi,
                     double *am, double *bm, double *em, double *lom, double *him,
                     unsigned char *need, double *work, unsigned char *acc_col) {
    int m = 3 * dof;
    double *reach = work, *room = work + (size_t)(n + 1) * dof;
    double dg[VS_MAXJ], cg[VS_MAXJ], gg[VS_MAXJ];
    if (dof > VS_MAXJ) return 5;
    for (int j = 0; j < dof; j++) {  /* an acceleration column counts where q'_j is nonzero anywhere (may_bind) */
        acc_col[j] = 0;
        for (int p = 0; p <= 2 * n; p += 2) if (fabs(dq[(size_t)p * dof + j]) > 0) { acc_col[j] = 1; break; }
    }
    for (int i = 0; i <= n; i++) {
        size_t src = (size_t)(2 * i) * dof, o = (size_t)i * m;
        const double *qi = q + src, *dqi = dq + src, *ddqi = ddq + src;
        for (int j = 0; j < dof; j++) {
            a[o + j] = 0.0; b[o + j] = dqi[j] * dqi[j]; e[o + j] = 0.0; lo[o + j] = -INFINITY; hi[o + j] = vmax2[j];
            a[o + dof + j] = dqi[j]; b[o + dof + j] = ddqi[j]; e[o + dof + j] = 0.0;
            lo[o + dof + j] = -amax[j]; hi[o + dof + j] = amax[j];
        }
        rnea_point(dof, parent, axis, Rp, pp, mass, lever, inertia, armature, gravity, qi, dqi, ddqi, dg, cg, gg);
        torque_row(dof, dqi, dg, cg, gg, tau, coulomb, viscous, a + o + 2 * dof, b + o + 2 * dof, e + o + 2 * dof,
                   lo + o + 2 * dof, hi + o + 2 * dof);
    }
    for (int i = 0; i <= n; i++) {
        size_t src = (size_t)(2 * i) * dof, o = (size_t)i * m + 2 * dof;
        reach_at(dof, dq + src, ddq + src, vmax2, amax, acc_col, a + o, b + o, e + o, reach + (size_t)i * dof);
        for (int j = 0; j < dof; j++) room[(size_t)i * dof + j] = nan_min(hi[o + j], -lo[o + j]);
    }
    for (int i = 0; i < n; i++) {
        size_t src = (size_t)(2 * i + 1) * dof, o = (size_t)i * m;
        const double *r0 = reach + (size_t)i * dof, *r1 = r0 + dof, *w0 = room + (size_t)i * dof, *w1 = w0 + dof;
        need[i] = 0;
        for (int j = 0; j < dof; j++) {
            double change = fabs(r1[j] - r0[j]) + fabs(w1[j] - w0[j]);
            double worst = nan_max(r0[j], r1[j]) * (1.0 + margin) + change;
            if (!(worst < nan_min(w0[j], w1[j])) || !isfinite(worst)) need[i] = 1;
        }
        for (int j = 0; j < dof; j++) {
            const double *dqm = dq + src, *ddqm = ddq + src;
            am[o + j] = 0.0; bm[o + j] = dqm[j] * dqm[j]; em[o + j] = 0.0; lom[o + j] = -INFINITY; him[o + j] = vmax2[j];
            am[o + dof + j] = dqm[j]; bm[o + dof + j] = ddqm[j]; em[o + dof + j] = 0.0;
            lom[o + dof + j] = -amax[j]; him[o + dof + j] = amax[j];
            am[o + 2 * dof + j] = 0.0; bm[o + 2 * dof + j] = 0.0; em[o + 2 * dof + j] = 0.0;
            lom[o + 2 * dof + j] = -INFINITY; him[o + 2 * dof + j] = INFINITY;
        }
        if (need[i]) {
            rnea_point(dof, parent, axis, Rp, pp, mass, lever, inertia, armature, gravity, q + src, dq + src,
                       ddq + src, dg, cg, gg);
            torque_row(dof, dq + src, dg, cg, gg, tau, coulomb, viscous, am + o + 2 * dof, bm + o + 2 * dof,
                       em + o + 2 * dof, lom + o + 2 * dof, him + o + 2 * dof);
        }
    }
    return 0;
}

/* ---- a cubic spline's q, q', q'' at many s (JointSplinePath.derivatives) ----
 * c: scipy's PPoly coefficients (4 x pieces x dof, row-major; c[0] multiplies t^3), knots (pieces + 1),
 * ss (n, increasing or not). At a knot the piece to its right, outside the knots the end pieces extended
 * (as scipy evaluates). q, dq, ddq: n x dof. */
int vs_spline_eval(int pieces, int dof, const double *c, const double *knots, int n, const double *ss,
                   double *q, double *dq, double *ddq) {
    size_t stride = (size_t)pieces * dof;
    for (int p = 0; p < n; p++) {
        double s = ss[p], t;
        int lo = 0, hi = pieces;  /* the last k with knots[k] <= s, clipped to [0, pieces - 1] */
        while (hi - lo > 1) { int mid = (lo + hi) / 2; if (knots[mid] <= s) lo = mid; else hi = mid; }
        t = s - knots[lo];
        for (int j = 0; j < dof; j++) {
            size_t o = (size_t)lo * dof + j;
            double c3 = c[o], c2 = c[stride + o], c1 = c[2 * stride + o], c0 = c[3 * stride + o];
            q[(size_t)p * dof + j] = ((c3 * t + c2) * t + c1) * t + c0;
            dq[(size_t)p * dof + j] = (3.0 * c3 * t + 2.0 * c2) * t + c1;
            ddq[(size_t)p * dof + j] = 6.0 * c3 * t + 2.0 * c2;
        }
    }
    return 0;
}

/* ---- a quintic Hermite interpolant's q, q', q'' at many s (CartesianPath.derivatives) ----
 * c: coefficients of t^i, i = 0..5, per interval ((pieces) x 6 x dof, row-major) in t = (s - knots[k]) / h[k];
 * ss already inside [knots[0], knots[pieces]]. q, dq, ddq: n x dof. */
int vs_quintic_eval(int pieces, int dof, const double *c, const double *knots, const double *h, int n,
                    const double *ss, double *q, double *dq, double *ddq) {
    for (int p = 0; p < n; p++) {
        double s = ss[p], t, ih, ih2;
        int lo = 0, hi = pieces;  /* the last k with knots[k] <= s, clipped to [0, pieces - 1] */
        while (hi - lo > 1) { int mid = (lo + hi) / 2; if (knots[mid] <= s) lo = mid; else hi = mid; }
        t = (s - knots[lo]) / h[lo];
        ih = 1.0 / h[lo]; ih2 = ih * ih;
        for (int j = 0; j < dof; j++) {
            const double *k = c + (size_t)lo * 6 * dof + j;
            double c0 = k[0], c1 = k[dof], c2 = k[2 * dof], c3 = k[3 * dof], c4 = k[4 * dof], c5 = k[5 * dof];
            q[(size_t)p * dof + j] = c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * c5))));
            dq[(size_t)p * dof + j] = (c1 + t * (2 * c2 + t * (3 * c3 + t * (4 * c4 + t * 5 * c5)))) * ih;
            ddq[(size_t)p * dof + j] = (2 * c2 + t * (6 * c3 + t * (12 * c4 + t * 20 * c5))) * ih2;
        }
    }
    return 0;
}
