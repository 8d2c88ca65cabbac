/* pathmod: one haptic feedback frame (the algorithm is described in pathmod/feedback.py).
 *
 * Built on first use like pathmod/validity/_collide.c (cc against the MuJoCo headers and library
 * of the installed mujoco wheel) and called through ctypes, which releases the GIL. Why C: the
 * frame is a few dozen small MuJoCo calls and vector operations; from Python their fixed costs
 * (about 1 us each, several times that on a loaded machine) add up to more than the 200 us a
 * 1 kHz haptic loop can spend. Nothing here allocates. */
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <mujoco/mujoco.h>

#define FB_MAXDOF 32   /* agent degrees of freedom */
#define FB_MAXROWS 48  /* constraint rows per frame */
#define FB_MAXCAND 64  /* distance candidates per frame */

typedef struct {
  int ndof;                  /* agent dofs */
  int nbound;                /* bounded coordinates (SE(3): x y z; joints: all) */
  int se3;                   /* 1: one free joint (dofs: linear world, angular body frame) */
  int quat_adr;              /* qpos index of the free joint's quaternion */
  int max_searches, bisect_steps, pgs_sweeps, npair;
  double rot_weight, substep, max_travel, margin;
  const int32_t* dofs;       /* qvel index of each agent dof */
  const int32_t* bound_qadr; /* qpos index of each bounded coordinate */
  const int32_t* bound_dof;  /* index (into dofs) of the same coordinate */
  const double* bound_lo;
  const double* bound_hi;
  const double* minv;        /* inverse metric weights per dof */
  const int32_t* pair_world; /* agent-world pairs that can touch */
  const int32_t* pair_agent;
  const double* pair_center; /* world geom's box (world frame), npair x 3 */
  const double* pair_half;
  const double* pair_reach;  /* agent geom's bounding radius + margin */
  const uint8_t* is_agent;   /* per geom */
  double* work;              /* scratch: 4 nq + 2 nv + 3 nv doubles */
} fb_cfg;

typedef struct {
  double depth, distance;
  double normal[3];
  int32_t in_contact, searches, checks, device_free, at_device;
} fb_out;

typedef struct {
  const mjModel* m;
  mjData* d;
  const fb_cfg* c;
  double *q, *start, *first, *tmp, *v, *jacp;
  const double* last;  /* the configuration the last valid() call looked at */
  int checks, oob;
} ctx_t;

static int valid(ctx_t* x, const double* q) {
  const fb_cfg* c = x->c;
  x->last = q;
  for (int b = 0; b < c->nbound; b++) {
    double v = q[c->bound_qadr[b]];
    if (!(v >= c->bound_lo[b] && v <= c->bound_hi[b])) { x->oob = 1; x->d->ncon = 0; return 0; }
  }
  x->oob = 0;
  x->checks++;
  mju_copy(x->d->qpos, q, x->m->nq);
  mj_kinematics(x->m, x->d);
  mj_collision(x->m, x->d);
  return x->d->ncon == 0;
}

/* q = base moved by s * dq (tangent of the agent dofs) */
static double* at(ctx_t* x, double* q, const double* base, const double* dq, double s) {
  mju_copy(q, base, x->m->nq);
  mju_zero(x->v, x->m->nv);
  for (int i = 0; i < x->c->ndof; i++) x->v[x->c->dofs[i]] = dq[i];
  mj_integratePos(x->m, q, x->v, s);
  return q;
}

static void diff(ctx_t* x, const double* a, const double* b, double* dq) {
  mj_differentiatePos(x->m, x->v, 1.0, a, b);
  for (int i = 0; i < x->c->ndof; i++) dq[i] = x->v[x->c->dofs[i]];
}

static double length(const fb_cfg* c, const double* dq) {
  if (c->se3) return mju_norm3(dq) + c->rot_weight * mju_norm3(dq + 3);
  return mju_norm(dq, c->ndof);
}

/* the deepest contact left in d: index, depth (>= 0), normal out of the obstacle */
static int deepest(ctx_t* x, double* depth, double normal[3]) {
  const mjData* d = x->d;
  int k = -1;
  for (int i = 0; i < d->ncon; i++)
    if (k < 0 || d->contact[i].dist < d->contact[k].dist) k = i;
  if (k < 0) return -1;
  const mjContact* con = d->contact + k;
  double sgn = (con->geom[0] >= 0 && x->c->is_agent[con->geom[0]]) ? -1.0 : 1.0;  /* frame: geom 0 -> 1 */
  for (int j = 0; j < 3; j++) normal[j] = sgn * con->frame[j];
  *depth = con->dist < 0 ? -con->dist : 0.0;
  return k;
}

/* constraint rows (row . dq >= 0) of the blocked state last checked; returns how many were
 * written (at most cap); *deep: the row of the deepest contact (-1 for bounds) */
static int rows(ctx_t* x, double* J, int cap, int* deep) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  mjData* d = x->d;
  int k = 0;
  *deep = -1;
  if (x->oob) {
    for (int b = 0; b < c->nbound && k < cap; b++) {
      double v = x->last[c->bound_qadr[b]];
      if (v >= c->bound_lo[b] && v <= c->bound_hi[b]) continue;
      mju_zero(J + k * c->ndof, c->ndof);
      J[k * c->ndof + c->bound_dof[b]] = v < c->bound_lo[b] ? 1.0 : -1.0;
      k++;
    }
    return k;
  }
  double depth, n[3];
  int kd = deepest(x, &depth, n);
  mj_comPos(m, d);  /* mj_jac needs cdof and subtree_com */
  for (int i = 0; i < d->ncon && k < cap; i++) {
    const mjContact* con = d->contact + i;
    int g0 = con->geom[0], g1 = con->geom[1];
    if (g0 < 0 || g1 < 0) continue;
    int first = c->is_agent[g0];
    double sgn = first ? -1.0 : 1.0;
    for (int j = 0; j < 3; j++) n[j] = sgn * con->frame[j];
    mj_jac(m, d, x->jacp, NULL, con->pos, m->geom_bodyid[first ? g0 : g1]);
    double* row = J + k * c->ndof;
    for (int j = 0; j < c->ndof; j++) {
      int col = c->dofs[j];
      row[j] = n[0] * x->jacp[col] + n[1] * x->jacp[m->nv + col] + n[2] * x->jacp[2 * m->nv + col];
    }
    if (i == kd) *deep = k;
    k++;
  }
  return k;
}

/* dq: the motion nearest r (metric diag(1/minv)) with J dq >= 0, by projected Gauss-Seidel on
 * the multipliers (bounded work; validity never rests on it: every motion is checked) */
static void project(const fb_cfg* c, const double* r, const double* J, int k, double* dq) {
  double lam[FB_MAXROWS], diag[FB_MAXROWS];
  int nd = c->ndof;
  mju_copy(dq, r, nd);
  for (int i = 0; i < k; i++) {
    lam[i] = 0.0;
    diag[i] = 1e-300;
    for (int j = 0; j < nd; j++) diag[i] += J[i * nd + j] * J[i * nd + j] * c->minv[j];
  }
  for (int s = 0; s < c->pgs_sweeps; s++) {
    double change = 0.0;
    for (int i = 0; i < k; i++) {
      const double* row = J + i * nd;
      double g = mju_dot(row, dq, nd);
      double nl = lam[i] - g / diag[i];
      if (nl < 0) nl = 0;
      double dl = nl - lam[i];
      if (dl != 0.0) {
        for (int j = 0; j < nd; j++) dq[j] += dl * c->minv[j] * row[j];
        lam[i] = nl;
        change += fabs(dl) * sqrt(diag[i]);
      }
    }
    if (change <= 1e-12 * (1.0 + length(c, r))) break;
  }
}

/* move p along dq (length len) as far as it stays valid, checking at the strict spacing; a blocked
 * motion stops just before the contact and appends its rows. Returns the fraction moved. */
static double advance(ctx_t* x, double* p, const double* dq, double len, double* J, int* k, int* blocked,
                      double normal[3], int* have_normal) {
  const fb_cfg* c = x->c;
  int n = (int)ceil(len / c->substep - 1e-9);
  if (n < 1) n = 1;
  double lo = 0.0;
  *blocked = 0;
  for (int i = 1; i <= n; i++) {
    double s = (double)i / n;
    if (valid(x, at(x, x->q, p, dq, s))) { lo = s; continue; }
    double hi = s, depth = 0.0, nn[3];
    int oob = x->oob;
    if (!oob && deepest(x, &depth, nn) >= 0) { mju_copy3(normal, nn); *have_normal = 1; }
    int deep, added = rows(x, J + (*k) * c->ndof, FB_MAXROWS - *k, &deep);
    /* where the deepest contact began if it approached linearly (conservative advancement);
     * bisection when that guess is not free */
    double rate = (!oob && deep >= 0) ? -mju_dot(J + (*k + deep) * c->ndof, dq, c->ndof) : 0.0;
    double guess = rate > 0 ? hi - depth / rate - 0.01 * (hi - lo) : 0.5 * (lo + hi);
    *k += added;
    *blocked = 1;
    for (int b = 0; b < c->bisect_steps; b++) {
      if (guess <= lo) break;  /* already touching: stay */
      if (valid(x, at(x, x->q, p, dq, guess))) { lo = guess; break; }
      hi = guess;
      guess = 0.5 * (lo + hi);
    }
    if (lo > 0.0) mju_copy(p, at(x, x->q, p, dq, lo), x->m->nq);
    return lo;
  }
  mju_copy(p, x->q, x->m->nq);
  return 1.0;
}

/* up to max_searches constrained moves of p toward goal; returns the searches used */
static int searches(ctx_t* x, double* p, const double* goal, double budget, int* bent, int* blocked_any,
                    double normal[3], int* have_normal) {
  const fb_cfg* c = x->c;
  double J[FB_MAXROWS * FB_MAXDOF], r[FB_MAXDOF], dq[FB_MAXDOF];
  int k = 0, used = 0, moves = 0;
  *blocked_any = 0;
  for (int it = 0; it < c->max_searches; it++) {
    diff(x, p, goal, r);
    if (k) project(c, r, J, k, dq); else mju_copy(dq, r, c->ndof);
    double len = length(c, dq);
    if (len <= 1e-12 * (1.0 + c->max_travel) || budget <= 0.0) break;
    int scaled = len > budget;
    if (scaled) { mju_scl(dq, dq, budget / len, c->ndof); len = budget; }
    int blocked;
    double frac = advance(x, p, dq, len, J, &k, &blocked, normal, have_normal);
    used++;
    budget -= frac * len;
    if (frac > 0.0) moves++;
    if (!blocked) {
      if (!k) {  /* unconstrained and unblocked: done */
        if (!scaled) mju_copy(p, goal, x->m->nq);  /* exactly the device, not its integral */
        break;
      }
      continue;
    }
    *blocked_any = 1;
  }
  *bent = moves > 1 || *blocked_any;
  return used;
}

/* the straight edge start -> end, checked as the strict re-check does */
static int chord_valid(ctx_t* x, const double* start, const double* end) {
  double dq[FB_MAXDOF];
  diff(x, start, end, dq);
  int n = (int)ceil(length(x->c, dq) / x->c->substep - 1e-9);
  for (int i = 1; i < n; i++)
    if (!valid(x, at(x, x->tmp, start, dq, (double)i / n))) return 0;
  return 1;
}

/* distance from the proxy's kinematics in dg to the nearest obstacle within the margin */
static double nearest(ctx_t* x, mjData* dg, const double* p, double normal[3]) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  if (c->margin <= 0 || c->npair == 0) return INFINITY;
  mju_copy(dg->qpos, p, m->nq);
  mj_kinematics(m, dg);
  double lbs[FB_MAXCAND];
  int ids[FB_MAXCAND], nc = 0;
  for (int i = 0; i < c->npair; i++) {
    /* lower bound: the agent geom's bounding sphere against the world geom's box */
    const double* xa = dg->geom_xpos + 3 * c->pair_agent[i];
    double s = 0.0;
    for (int j = 0; j < 3; j++) {
      double g = fabs(xa[j] - c->pair_center[3 * i + j]) - c->pair_half[3 * i + j];
      if (g > 0) s += g * g;
    }
    double lb = sqrt(s) - c->pair_reach[i];
    if (lb >= 0.0) continue;
    if (nc == FB_MAXCAND && lb >= lbs[nc - 1]) continue;
    int j = nc < FB_MAXCAND ? nc++ : nc - 1;  /* insertion sort, the largest drops out when full */
    while (j > 0 && lbs[j - 1] > lb) { lbs[j] = lbs[j - 1]; ids[j] = ids[j - 1]; j--; }
    lbs[j] = lb;
    ids[j] = i;
  }
  double best = c->margin, ft[6], best_ft[6];
  int found = 0;
  for (int k = 0; k < nc; k++) {
    if (lbs[k] + c->margin >= best) break;  /* sorted: no later pair can be nearer */
    int i = ids[k];
    double dist = mj_geomDistance(m, dg, c->pair_world[i], c->pair_agent[i], best, ft);
    if (dist < best) { best = dist; mju_copy(best_ft, ft, 6); found = 1; }
  }
  if (!found) return INFINITY;
  double v[3] = {best_ft[3] - best_ft[0], best_ft[4] - best_ft[1], best_ft[5] - best_ft[2]};
  double nv = mju_norm3(v);
  for (int j = 0; j < 3; j++) normal[j] = nv > 1e-12 ? v[j] / nv : 0.0;
  return best > 0 ? best : 0.0;
}

/* One frame. proxy (nq, in/out): the proxy's full qpos; goal (nq): the device's; at_device: the
 * proxy equalled the device after the previous frame. pull (ndof): device -> proxy tangent. */
int pathmod_feedback_step(const mjModel* m, mjData* d, mjData* dg, const fb_cfg* c, double* proxy,
                          const double* goal, int at_device, fb_out* out, double* pull) {
  if (c->ndof > FB_MAXDOF) return -1;
  int nq = m->nq, nv = m->nv;
  ctx_t x = {m, d, c, c->work, c->work + nq, c->work + 2 * nq, c->work + 3 * nq, c->work + 4 * nq,
             c->work + 4 * nq + 2 * nv, goal, 0, 0};
  double dev_normal[3] = {0, 0, 0}, block_normal[3] = {0, 0, 0}, near_normal[3] = {0, 0, 0};
  double dq[FB_MAXDOF];
  int device_free = valid(&x, goal), have_dev = 0, have_block = 0, used = 0, blocked = 0;
  out->depth = 0.0;
  if (!device_free && !x.oob) have_dev = deepest(&x, &out->depth, dev_normal) >= 0;
  diff(&x, proxy, goal, dq);
  if (device_free && at_device && length(c, dq) <= c->substep) {
    mju_copy(proxy, goal, nq);  /* the common case: free motion within one strict check step */
  } else {
    int bent;
    mju_copy(x.start, proxy, nq);
    used = searches(&x, proxy, goal, c->max_travel, &bent, &blocked, block_normal, &have_block);
    if (bent && !chord_valid(&x, x.start, proxy)) {
      /* rare: the bent motion's chord clips a corner. Redo it within one strict step: a chord
       * that short has no interior states to check */
      mju_copy(proxy, x.start, nq);
      int b2;
      used += searches(&x, proxy, goal, c->substep, &bent, &b2, block_normal, &have_block);
      blocked |= b2;
    }
  }
  out->device_free = device_free;
  out->in_contact = blocked && have_block;
  out->at_device = device_free && !blocked && memcmp(proxy, goal, sizeof(double) * nq) == 0;
  out->distance = nearest(&x, dg, proxy, near_normal);
  const double* nrm = have_dev ? dev_normal : (out->in_contact ? block_normal : near_normal);
  mju_copy3(out->normal, nrm);
  out->searches = used;
  out->checks = x.checks;
  diff(&x, goal, proxy, pull);
  if (c->se3) {  /* free joint: angular velocity in the device's body frame -> world frame */
    double w[3];
    mju_rotVecQuat(w, pull + 3, goal + c->quat_adr);
    mju_copy3(pull + 3, w);
  }
  return 0;
}
