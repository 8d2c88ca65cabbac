/* pathmod: the two passes of TOPP-RA (Pham and Pham, "A New Approach to Time-Optimal Path
 * Parameterization based on Reachability Analysis", IEEE T-RO 2018) for constraints linear in
 * (u, x) = (s-ddot, s-dot^2), as toppra runs them (pathmod/topp.py says what is passed).
 *
 * Why C: toppra's passes are Python loops, about 20 us a grid point here, and a 60 s
 * recording's replaced stretches take thousands of grid points. Each stage's problem has two
 * variables, so Fourier-Motzkin elimination of u gives the exact range of x in O(rows^2): no LP
 * solver, no allocation. Built on first use like _collide.c; no MuJoCo call. */
#include <math.h>

#define TP_MAXROWS 512 /* one-sided rows per stage */
#define TP_MAXDIM 64   /* spline coordinates */

/* Rows of stage i, one-sided: a*u + b*x <= h. Stage i holds its own rows (lo <= a u + b x <= hi
 * per constraint) and, with interpolation, the rows of stage i+1 written in (u_i, x_i) through
 * x_{i+1} = x_i + 2 d_i u_i; then the controllable set of stage i+1. */
static int stage_rows(int i, int n, int m, int interp, const double* s, const double* A, const double* B,
                      const double* lo, const double* hi, double klo, double khi,
                      double* ra, double* rb, double* rh) {
  int k = 0;
  double d = s[i + 1] - s[i];
  for (int j = 0; j < m; j++) {
    double a = A[i * m + j], b = B[i * m + j];
    ra[k] = a; rb[k] = b; rh[k] = hi[j]; k++;
    ra[k] = -a; rb[k] = -b; rh[k] = -lo[j]; k++;
  }
  if (interp && i + 1 < n) {
    for (int j = 0; j < m; j++) {
      double a = A[(i + 1) * m + j] + 2.0 * d * B[(i + 1) * m + j], b = B[(i + 1) * m + j];
      ra[k] = a; rb[k] = b; rh[k] = hi[j]; k++;
      ra[k] = -a; rb[k] = -b; rh[k] = -lo[j]; k++;
    }
  }
  ra[k] = 2.0 * d; rb[k] = 1.0; rh[k] = khi; k++;
  ra[k] = -2.0 * d; rb[k] = -1.0; rh[k] = -klo; k++;
  return k;
}

/* The range [*xl, *xh] of x over the stage's polygon within [xl0, xh0]; 0 when empty. */
static int x_range(int nr, const double* ra, const double* rb, const double* rh, double xl0, double xh0,
                   double* xl, double* xh) {
  double lo = xl0, hi = xh0;
  for (int p = 0; p < nr; p++) {
    double ap = ra[p];
    if (ap == 0.0) { /* a row on x alone */
      double bp = rb[p];
      if (bp > 0) hi = fmin(hi, rh[p] / bp);
      else if (bp < 0) lo = fmax(lo, rh[p] / bp);
      else if (rh[p] < -1e-12) return 0;
      continue;
    }
    if (ap < 0) continue;
    for (int q = 0; q < nr; q++) { /* an upper bound on u (p) against a lower one (q) */
      double aq = ra[q];
      if (aq >= 0) continue;
      double wp = -aq, wq = ap; /* positive weights that cancel u */
      double c = wp * rb[p] + wq * rb[q], r = wp * rh[p] + wq * rh[q];
      double scale = fabs(wp * rb[p]) + fabs(wq * rb[q]);
      if (fabs(c) <= 1e-13 * scale) {
        if (r < -1e-9 * (fabs(wp * rh[p]) + fabs(wq * rh[q]) + 1e-300)) return 0;
      } else if (c > 0) {
        hi = fmin(hi, r / c);
      } else {
        lo = fmax(lo, r / c);
      }
    }
  }
  if (lo > hi) {
    if (lo - hi > 1e-9 * fmax(1e-12, fabs(hi))) return 0;
    lo = hi; /* rounding */
  }
  *xl = lo; *xh = hi;
  return 1;
}

/* Grid s (n points), m two-sided constraints per point: lo[j] <= A[i,j] u + B[i,j] x <= hi[j];
 * x in [0, xmax[i]]; x_0 = x0 and x_{n-1} = xn. Out: K (n x 2, the controllable sets), x (n),
 * u (n - 1). Returns 0 when solved, 1 when a controllable set is empty at *where, 2 when x0 is
 * outside K_0, 3 when there are too many rows. */
int pathmod_topp(int n, int m, int interp, const double* s, const double* A, const double* B, const double* lo,
                 const double* hi, const double* xmax, double x0, double xn, double* K, double* x, double* u,
                 int* where) {
  double ra[TP_MAXROWS], rb[TP_MAXROWS], rh[TP_MAXROWS];
  if (4 * m + 2 > TP_MAXROWS) return 3;
  if (xn > xmax[n - 1] * (1 + 1e-9) + 1e-12) { *where = n - 1; return 1; }
  K[2 * (n - 1)] = xn; K[2 * (n - 1) + 1] = xn;
  for (int i = n - 2; i >= 0; i--) {
    int nr = stage_rows(i, n, m, interp, s, A, B, lo, hi, K[2 * (i + 1)], K[2 * (i + 1) + 1], ra, rb, rh);
    double xl, xh;
    if (!x_range(nr, ra, rb, rh, 0.0, xmax[i], &xl, &xh)) { *where = i; return 1; }
    K[2 * i] = xl; K[2 * i + 1] = xh;
  }
  if (x0 + 1e-5 < K[0] || K[1] + 1e-5 < x0) { *where = 0; return 2; }
  x[0] = fmin(fmax(x0, K[0]), K[1]);
  for (int i = 0; i + 1 < n; i++) {
    int nr = stage_rows(i, n, m, interp, s, A, B, lo, hi, K[2 * (i + 1)], K[2 * (i + 1) + 1], ra, rb, rh);
    double up = INFINITY;
    for (int p = 0; p < nr; p++) { /* the largest u the rows allow at this x */
      if (ra[p] <= 0) continue;
      double rem = rh[p] - rb[p] * x[i];
      /* x_i on a row's boundary, a rounding past it: u <= 0 there, not -rounding / a (which a
       * nearly vanishing a turns into a huge braking) */
      if (rem < 0 && rem > -1e-9 * (fabs(rh[p]) + fabs(rb[p] * x[i]))) rem = 0;
      up = fmin(up, rem / ra[p]);
    }
    double d = s[i + 1] - s[i], xnext = x[i] + 2.0 * d * up;
    /* rounding can leave x_i a hair outside K_i: stay inside the next set */
    xnext = fmin(fmax(xnext, K[2 * (i + 1)]), K[2 * (i + 1) + 1]);
    if (i + 2 == n) xnext = xn;
    x[i + 1] = xnext;
    u[i] = (xnext - x[i]) / (2.0 * d);
  }
  return 0;
}

/* --- sampling: x(sigma) = g(S(sigma)) and its time derivatives at many samples ------------ */

/* The interval of a sorted breakpoint array bp[0..nb] holding v (clamped to the ends). */
static int interval(const double* bp, int nb, double v, int hint) {
  if (v <= bp[0]) return 0;
  if (v >= bp[nb]) return nb - 1;
  int lo = 0, hi = nb; /* bp[lo] <= v < bp[hi] */
  if (hint >= 0 && hint < nb && bp[hint] <= v) { /* samples mostly move forward a little */
    if (v < bp[hint + 1]) return hint;
    if (hint + 2 <= nb && v < bp[hint + 2]) return hint + 1;
    lo = hint + 1;
  } else if (hint > 0 && hint < nb) {
    hi = hint;
  }
  while (hi - lo > 1) {
    int mid = (lo + hi) / 2;
    if (bp[mid] <= v) lo = mid; else hi = mid;
  }
  return lo;
}

static void qmul(const double* a, const double* b, double* o) {
  o[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
  o[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
  o[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
  o[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
}

/* For each sample k: sigma sig[k] with time derivatives sigd[k], sigdd[k]; S is a piecewise
 * cubic over sigma (nS intervals, breakpoints Sx[nS+1], scipy's PPoly coefficients Sc[4][nS]),
 * g a piecewise cubic over s (ng intervals on gx[ng+1], coefficients gc[4][ng][D]) clamped to
 * [glo, ghi]. Out: s[k], q[k][D] (SE(3): the quaternion normalised), qd and qdd [k][Dt] (joints:
 * dq/dt; SE(3): world-frame (v, omega) and (a, alpha), as pathmod.trajectory._twist), and the
 * largest fraction of the velocity and acceleration limits used at each sample (vmax/amax: D
 * values, or (linear, angular) for SE(3)). */
void pathmod_sample(int nt, const double* sig, const double* sigd, const double* sigdd, int nS, const double* Sx,
                    const double* Sc, int ng, const double* gx, const double* gc, int D, int se3, double glo,
                    double ghi, const double* vmax, const double* amax, double* s_out, double* q, double* qd,
                    double* qdd, double* vr, double* ar) {
  int hs = 0, hg = 0, Dt = se3 ? 6 : D;
  double x[TP_MAXDIM], x1[TP_MAXDIM], x2[TP_MAXDIM];
  for (int k = 0; k < nt; k++) {
    /* S and its sigma derivatives */
    double v = sig[k];
    hs = interval(Sx, nS, v, hs);
    double h = v - Sx[hs];
    double c0 = Sc[hs], c1 = Sc[nS + hs], c2 = Sc[2 * nS + hs], c3 = Sc[3 * nS + hs];
    double S = ((c0 * h + c1) * h + c2) * h + c3, S1 = (3 * c0 * h + 2 * c1) * h + c2, S2 = 6 * c0 * h + 2 * c1;
    double sd = S1 * sigd[k], sdd = S2 * sigd[k] * sigd[k] + S1 * sigdd[k];
    /* g at S, clamped like GeometricPath.__call__ */
    double sv = fmin(fmax(S, glo), ghi);
    s_out[k] = S;
    hg = interval(gx, ng, sv, hg);
    double hh = sv - gx[hg];
    for (int j = 0; j < D; j++) {
      double e0 = gc[(0 * ng + hg) * D + j], e1 = gc[(1 * ng + hg) * D + j], e2 = gc[(2 * ng + hg) * D + j],
             e3 = gc[(3 * ng + hg) * D + j];
      x[j] = ((e0 * hh + e1) * hh + e2) * hh + e3;
      double d1 = (3 * e0 * hh + 2 * e1) * hh + e2, d2 = 6 * e0 * hh + 2 * e1;
      x1[j] = d1 * sd;                   /* dx/dt */
      x2[j] = d2 * sd * sd + d1 * sdd;   /* d2x/dt2 */
    }
    double* qk = q + (long)k * D;
    double* vk = qd + (long)k * Dt;
    double* ak = qdd + (long)k * Dt;
    if (!se3) {
      double rv = 0, ra = 0;
      for (int j = 0; j < D; j++) {
        qk[j] = x[j]; vk[j] = x1[j]; ak[j] = x2[j];
        rv = fmax(rv, fabs(x1[j]) / vmax[j]);
        ra = fmax(ra, fabs(x2[j]) / amax[j]);
      }
      vr[k] = rv; ar[k] = ra;
      continue;
    }
    /* SE(3): the normalised quaternion's rates (pathmod.trajectory._twist) */
    const double *p = x + 3, *pd = x1 + 3, *pdd = x2 + 3;
    double n = sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3]);
    double u[4], ud[4], udd[4], conj[4], w[4], al[4];
    for (int j = 0; j < 4; j++) u[j] = p[j] / n;
    double a1 = u[0] * pd[0] + u[1] * pd[1] + u[2] * pd[2] + u[3] * pd[3];
    for (int j = 0; j < 4; j++) ud[j] = pd[j] / n - u[j] * a1 / n;
    double b1 = ud[0] * pd[0] + ud[1] * pd[1] + ud[2] * pd[2] + ud[3] * pd[3];
    double b2 = u[0] * pdd[0] + u[1] * pdd[1] + u[2] * pdd[2] + u[3] * pdd[3];
    for (int j = 0; j < 4; j++) udd[j] = (pdd[j] - ud[j] * a1 - u[j] * (b1 + b2)) / n - ud[j] * a1 / n;
    conj[0] = u[0]; conj[1] = -u[1]; conj[2] = -u[2]; conj[3] = -u[3];
    qmul(ud, conj, w);
    qmul(udd, conj, al);
    for (int j = 0; j < 3; j++) {
      qk[j] = x[j]; vk[j] = x1[j]; ak[j] = x2[j];
      vk[3 + j] = 2 * w[1 + j]; ak[3 + j] = 2 * al[1 + j];
    }
    double sg = u[0] < 0 ? -1.0 : 1.0; /* w >= 0, as pathmod.space.quat_normalize */
    for (int j = 0; j < 4; j++) qk[3 + j] = sg * u[j];
    double lv = sqrt(vk[0] * vk[0] + vk[1] * vk[1] + vk[2] * vk[2]), av = sqrt(vk[3] * vk[3] + vk[4] * vk[4] + vk[5] * vk[5]);
    double la = sqrt(ak[0] * ak[0] + ak[1] * ak[1] + ak[2] * ak[2]), aa = sqrt(ak[3] * ak[3] + ak[4] * ak[4] + ak[5] * ak[5]);
    vr[k] = fmax(lv / vmax[0], av / vmax[1]);
    ar[k] = fmax(la / amax[0], aa / amax[1]);
  }
}
