/* pathmod: one haptic feedback frame (the algorithm is described in pathmod/feedback.py).
 *
 * (About 540 lines on purpose: one translation unit, so the compiler inlines the whole frame's
 * path; the parts are in the order a frame runs them.)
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
#define FB_MAXSEED 16  /* constraint rows one frame hands the next */

typedef struct {
  int ndof;                  /* agent dofs */
  int nbound;                /* bounded coordinates (SE(3): x y z; joints: all) */
  int se3;                   /* 1: one free joint (dofs: linear world, angular body frame) */
  int quat_adr;              /* qpos index of the free joint's quaternion */
  int max_searches, bisect_steps, pgs_sweeps, npair, nself;
  double rot_weight, substep, max_travel, margin;
  double skin;               /* gap (world length) a stop before a contact aims to leave */
  double touch;              /* obstacles nearer the proxy than this become the next frame's rows */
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
  const double* pair_reach;  /* agent geom's bounding radius + max(margin, touch) */
  const int32_t* self_a;     /* the agent's tested self pairs (arm-arm, link-link): both move, */
  const int32_t* self_b;     /* so their bounds are per state: the two bounding spheres */
  const double* self_reach;  /* both geoms' bounding radii + max(margin, touch) */
  const uint8_t* is_agent;   /* per geom */
  double* work;              /* scratch: 4 nq + 2 nv + 3 nv doubles */
} fb_cfg;

typedef struct {
  double depth, distance;
  double normal[3];
  int32_t in_contact, searches, checks, device_free, at_device;
} fb_out;

/* what one frame hands the next: a constraint row (row . dq >= 0) for each obstacle within
 * `touch` of the proxy, from mj_geomDistance's witness points at the proxy itself, so a proxy
 * resting on a surface slides from the first search instead of spending one to find the
 * surface again (recomputed every frame at the final proxy: no stale plane outlives its
 * obstacle) */
typedef struct {
  int32_t n, pad;
  double normal[3];  /* the nearest one's, out of the obstacle */
  double gap[FB_MAXSEED];  /* each row's contact distance at the proxy */
  double rows[FB_MAXSEED * FB_MAXDOF];
} fb_memo;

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

/* row = n . J(c): how fast motion dq moves contact con's agent geom along n (out of the other
 * geom); a self contact (both geoms the agent's) moves both: the row is the relative motion,
 * n . (J_geom0(c) - J_geom1(c)). Needs mj_comPos. */
static void contact_row(ctx_t* x, const mjContact* con, const double n[3], double* row) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  int g0 = con->geom[0], g1 = con->geom[1];
  int first = c->is_agent[g0];
  mj_jac(m, x->d, x->jacp, NULL, con->pos, m->geom_bodyid[first ? g0 : g1]);
  for (int j = 0; j < c->ndof; j++) {
    int col = c->dofs[j];
    row[j] = n[0] * x->jacp[col] + n[1] * x->jacp[m->nv + col] + n[2] * x->jacp[2 * m->nv + col];
  }
  if (first && c->is_agent[g1]) {
    mj_jac(m, x->d, x->jacp, NULL, con->pos, m->geom_bodyid[g1]);
    for (int j = 0; j < c->ndof; j++) {
      int col = c->dofs[j];
      row[j] -= n[0] * x->jacp[col] + n[1] * x->jacp[m->nv + col] + n[2] * x->jacp[2 * m->nv + col];
    }
  }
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
    contact_row(x, con, n, J + k * c->ndof);
    if (i == kd) *deep = k;
    k++;
  }
  return k;
}

/* how fast motion dq drives the deepest contact in d deeper (its row . dq, negated) */
static double contact_rate(ctx_t* x, const double* dq) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  mjData* d = x->d;
  double depth, n[3];
  int kd = deepest(x, &depth, n);
  if (kd < 0) return 0.0;
  const mjContact* con = d->contact + kd;
  int g0 = con->geom[0], g1 = con->geom[1];
  if (g0 < 0 || g1 < 0) return 0.0;
  mj_comPos(m, d);
  double row[FB_MAXDOF];
  contact_row(x, con, n, row);
  double rate = 0.0;
  for (int j = 0; j < c->ndof; j++) rate -= dq[j] * row[j];
  return rate;
}

/* dq: the motion nearest r (metric diag(1/minv)) with J dq >= b, by projected Gauss-Seidel on
 * the multipliers (bounded work; validity never rests on it: every motion is checked) */
static int project(const fb_cfg* c, const double* r, const double* J, const double* b, int k, int nseed,
                   int* seeds_active, double* dq) {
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
      double g = mju_dot(row, dq, nd) - b[i];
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
  int active = 0;
  *seeds_active = 0;
  for (int i = 0; i < k; i++)
    if (lam[i] > 0) { active++; if (i < nseed) (*seeds_active)++; }
  return active;
}

/* move p along dq (length len) as far as it stays valid, checking at the strict spacing; a blocked
 * motion stops just before the contact and appends its rows. Returns the fraction moved. */
static double advance(ctx_t* x, double* p, const double* dq, double len, const double* end, double* J, int* k,
                      int* blocked, double normal[3], int* have_normal) {
  const fb_cfg* c = x->c;
  int n = (int)ceil(len / c->substep - 1e-9);
  if (n < 1) n = 1;
  double lo = 0.0;
  *blocked = 0;
  for (int i = 1; i <= n; i++) {
    double s = (double)i / n;
    if (i == n && end) { mju_copy(x->q, end, x->m->nq); lo = s; continue; }  /* known valid: not checked again */
    if (valid(x, at(x, x->q, p, dq, s))) { lo = s; continue; }
    double hi = s, depth = 0.0, nn[3];
    int oob = x->oob;
    if (!oob && deepest(x, &depth, nn) >= 0) { mju_copy3(normal, nn); *have_normal = 1; }
    int deep, added = rows(x, J + (*k) * c->ndof, FB_MAXROWS - *k, &deep);
    /* where the deepest contact began if it approached linearly, less the skin (conservative
     * advancement); bisection when that guess is not free */
    double rate = (!oob && deep >= 0) ? -mju_dot(J + (*k + deep) * c->ndof, dq, c->ndof) : 0.0;
    double guess = rate > 0 ? hi - (depth + c->skin) / rate : 0.5 * (lo + hi);
    *k += added;
    *blocked = 1;
    for (int b = 0; b < c->bisect_steps; b++) {
      if (guess <= lo) break;  /* already touching: stay */
      if (valid(x, at(x, x->q, p, dq, guess))) { lo = guess; break; }
      hi = guess;
      /* the failed state's deepest contact, advanced back the same way: a contact already there
       * at lo (touching, or grazing at the collider's tolerance while sliding) ends the search,
       * so a proxy resting on a surface does not spend its searches on halvings that all fail */
      double mid = 0.5 * (lo + hi);
      guess = mid;
      if (!x->oob && deepest(x, &depth, nn) >= 0) {
        double r = contact_rate(x, dq);
        if (!(r > 0)) break;
        double ca = hi - (depth + c->skin) / r;
        if (ca <= lo) break;
        if (ca < mid) guess = ca;
      }
    }
    if (lo > 0.0) mju_copy(p, at(x, x->q, p, dq, lo), x->m->nq);
    return lo;
  }
  mju_copy(p, x->q, x->m->nq);
  return 1.0;
}

/* up to max_searches constrained moves of p toward goal; returns the searches used */
static int searches(ctx_t* x, double* p, const double* goal, int goal_free, const fb_memo* memo, double budget,
                    int* bent, int* blocked_any, int* held, double normal[3], int* have_normal) {
  const fb_cfg* c = x->c;
  double J[FB_MAXROWS * FB_MAXDOF], b[FB_MAXROWS], r[FB_MAXDOF], dq[FB_MAXDOF];
  int nseed = memo->n, k = nseed, used = 0, moves = 0, partial = 0;
  mju_copy(J, memo->rows, nseed * c->ndof);
  /* a handed-over row lets its contact close to the skin (a linearised distance constraint);
   * rows found by this frame's searches keep their contact from getting deeper */
  for (int i = 0; i < FB_MAXROWS; i++) b[i] = i < nseed ? c->skin - memo->gap[i] : 0.0;
  *blocked_any = *held = 0;
  for (int it = 0; it < c->max_searches; it++) {
    int active = 0, seeds = 0;
    diff(x, p, goal, r);
    if (k) active = project(c, r, J, b, k, nseed, &seeds, dq); else mju_copy(dq, r, c->ndof);
    if (seeds) *held = 1;
    double len = length(c, dq);
    /* a bent motion under a hundredth of a strict step is the projection's rounding: not worth a check */
    if (len <= (active ? 1e-2 * c->substep : 1e-12 * (1.0 + c->max_travel)) || budget <= 0.0) break;
    int scaled = len > budget;
    if (scaled) { mju_scl(dq, dq, budget / len, c->ndof); len = budget; }
    int blocked;
    /* the straight motion to a free device ends at the device: its check is this frame's first */
    const double* end = (!active && !scaled && goal_free) ? goal : NULL;
    double frac = advance(x, p, dq, len, end, J, &k, &blocked, normal, have_normal);
    used++;
    budget -= frac * len;
    for (int i = 0; i < nseed; i++) b[i] -= frac * mju_dot(J + i * c->ndof, dq, c->ndof);  /* gap used up */
    if (frac > 0.0) { moves++; partial |= frac < 1.0; }
    if (!blocked) {
      if (!active) {  /* unconstrained and unblocked: done */
        if (!scaled) mju_copy(p, goal, x->m->nq);  /* exactly the device, not its integral */
        break;
      }
      continue;
    }
    *blocked_any = 1;
  }
  /* one whole move is the frame's edge, already checked at the strict spacing; two moves, or
   * one cut short (its checks were spaced for the whole motion), need the straight edge checked */
  *bent = moves > 1 || partial;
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

/* n . J(pos) of body `body` over the agent's dofs, added with sign `sgn` to row */
static void add_jac(ctx_t* x, mjData* dg, int body, const double pos[3], const double n[3], double sgn,
                    double* row) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  mj_jac(m, dg, x->jacp, NULL, pos, body);
  for (int j = 0; j < c->ndof; j++) {
    int col = c->dofs[j];
    row[j] += sgn * (n[0] * x->jacp[col] + n[1] * x->jacp[m->nv + col] + n[2] * x->jacp[2 * m->nv + col]);
  }
}

/* memo's row for a contact at point pos (on the agent's side) with normal n out of the obstacle;
 * an obstacle that is the agent's own geom (a self pair: the other arm, another link) moves
 * too: the row is the relative motion, as contact_row's */
static void seed_row(ctx_t* x, mjData* dg, int other, int agent, const double pos[3], const double n[3],
                     double gap, fb_memo* memo) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  double* row = memo->rows + memo->n * c->ndof;
  mju_zero(row, c->ndof);
  add_jac(x, dg, m->geom_bodyid[agent], pos, n, 1.0, row);
  if (c->is_agent[other]) add_jac(x, dg, m->geom_bodyid[other], pos, n, -1.0, row);
  memo->gap[memo->n++] = gap > 0 ? gap : 0.0;
}

/* memo's rows for an obstacle `dist` (< touch) from the proxy: the pair's contacts within touch
 * from its own collider (a face resting on a face gives several points, so the next frame cannot
 * roll the body about one of them), else one row along mj_geomDistance's witness segment ft */
static void seed(ctx_t* x, mjData* dg, int world, int agent, const double ft[6], double dist, fb_memo* memo,
                 double* nearest_seed) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  int first = m->geom_type[agent] <= m->geom_type[world];  /* the colliders take the lower type first */
  int g1 = first ? agent : world, g2 = first ? world : agent;
  mjfCollision f = mjCOLLISIONFUNC[m->geom_type[g1]][m->geom_type[g2]];
  mjPreContact con[mjMAXCONPAIR];
  int nc = f ? f(m, dg, con, g1, g2, c->touch) : 0;
  double n[3];
  for (int i = 0; i < nc && memo->n < FB_MAXSEED; i++) {
    if (!(con[i].dist < c->touch)) continue;
    double sgn = first ? -1.0 : 1.0;  /* normal: g1 -> g2; wanted: out of the obstacle */
    for (int j = 0; j < 3; j++) n[j] = sgn * con[i].normal[j];
    seed_row(x, dg, world, agent, con[i].pos, n, con[i].dist, memo);
  }
  if (nc == 0) {  /* the collider found nothing within touch (box-box with a margin can miss) */
    double len;
    n[0] = ft[3] - ft[0]; n[1] = ft[4] - ft[1]; n[2] = ft[5] - ft[2];
    len = mju_normalize3(n);
    if (!(len > 1e-3 * c->touch)) return;  /* too small a gap to give a direction: left to the searches */
    seed_row(x, dg, world, agent, ft + 3, n, dist, memo);
  }
  if (dist < *nearest_seed) {
    *nearest_seed = dist;
    if (nc > 0) for (int j = 0; j < 3; j++) memo->normal[j] = (first ? -1.0 : 1.0) * con[0].normal[j];
    else mju_copy3(memo->normal, n);
  }
}

/* candidate k of nearest(): (the other geom, the agent's geom) of world pair k, or of self pair
 * k - npair (both the agent's) */
static void pair_of(const fb_cfg* c, int k, int* other, int* agent) {
  if (k < c->npair) { *other = c->pair_world[k]; *agent = c->pair_agent[k]; }
  else { *other = c->self_a[k - c->npair]; *agent = c->self_b[k - c->npair]; }
}

/* distance from the proxy's kinematics in dg to the nearest obstacle within the margin (a world
 * geom, or the agent's own for a tested self pair: the other arm); the obstacles within `touch`
 * become memo's rows */
static double nearest(ctx_t* x, mjData* dg, const double* p, double normal[3], fb_memo* memo, double* grad) {
  const fb_cfg* c = x->c;
  const mjModel* m = x->m;
  double reach = c->margin > c->touch ? c->margin : c->touch;
  memo->n = 0;
  if (reach <= 0 || c->npair + c->nself == 0) return INFINITY;
  mju_copy(dg->qpos, p, m->nq);
  mj_kinematics(m, dg);
  double lbs[FB_MAXCAND];
  int ids[FB_MAXCAND], nc = 0;
  for (int i = 0; i < c->npair + c->nself; i++) {
    double s = 0.0, lb;
    if (i < c->npair) {  /* lower bound: the agent geom's bounding sphere against the world geom's box */
      const double* xa = dg->geom_xpos + 3 * c->pair_agent[i];
      for (int j = 0; j < 3; j++) {
        double g = fabs(xa[j] - c->pair_center[3 * i + j]) - c->pair_half[3 * i + j];
        if (g > 0) s += g * g;
      }
      lb = sqrt(s) - c->pair_reach[i];
    } else {  /* a self pair: the two bounding spheres where they are now */
      int k = i - c->npair;
      const double *xa = dg->geom_xpos + 3 * c->self_a[k], *xb = dg->geom_xpos + 3 * c->self_b[k];
      for (int j = 0; j < 3; j++) s += (xa[j] - xb[j]) * (xa[j] - xb[j]);
      lb = sqrt(s) - c->self_reach[k];
    }
    if (lb >= 0.0) continue;
    if (nc == FB_MAXCAND && lb >= lbs[nc - 1]) continue;
    int j = nc < FB_MAXCAND ? nc++ : nc - 1;  /* insertion sort, the largest drops out when full */
    while (j > 0 && lbs[j - 1] > lb) { lbs[j] = lbs[j - 1]; ids[j] = ids[j - 1]; j--; }
    lbs[j] = lb;
    ids[j] = i;
  }
  double best = c->margin, ft[6], best_ft[6], nearest_seed = INFINITY;
  int found = 0, comp = 0, best_agent = -1, best_other = -1;
  for (int k = 0; k < nc; k++) {
    double bound = best > c->touch ? best : c->touch;
    if (lbs[k] + reach >= bound) break;  /* sorted: no later pair can be nearer */
    int other, agent;
    pair_of(c, ids[k], &other, &agent);
    double dist = mj_geomDistance(m, dg, other, agent, bound, ft);
    if (dist < best) { best = dist; mju_copy(best_ft, ft, 6); found = 1; best_agent = agent; best_other = other; }
    if (dist < c->touch && memo->n < FB_MAXSEED) {
      if (!comp) { mj_comPos(m, dg); comp = 1; }
      seed(x, dg, other, agent, ft, dist, memo, &nearest_seed);
    }
  }
  if (!found) return INFINITY;
  double v[3] = {best_ft[3] - best_ft[0], best_ft[4] - best_ft[1], best_ft[5] - best_ft[2]};
  double nv = mju_norm3(v);
  for (int j = 0; j < 3; j++) normal[j] = nv > 1e-12 ? v[j] / nv : 0.0;
  if (nv > 1e-12) {  /* the distance's gradient over the agent's dofs: the normal at its witness point */
    if (!comp) mj_comPos(m, dg);
    add_jac(x, dg, m->geom_bodyid[best_agent], best_ft + 3, normal, 1.0, grad);
    /* a self pair: the other witness point moves too, and away along -normal is apart */
    if (c->is_agent[best_other]) add_jac(x, dg, m->geom_bodyid[best_other], best_ft, normal, -1.0, grad);
  }
  return best > 0 ? best : 0.0;
}

/* One frame. proxy (nq, in/out): the proxy's full qpos; goal (nq): the device's; at_device: the
 * proxy equalled the device after the previous frame. pull (ndof): device -> proxy tangent; grad
 * (ndof): the proxy's nearest distance's gradient over the tangent (zeros beyond the margin). */
int pathmod_feedback_step(const mjModel* m, mjData* d, mjData* dg, const fb_cfg* c, double* proxy,
                          const double* goal, int at_device, fb_out* out, double* pull, fb_memo* memo,
                          double* grad) {
  if (c->ndof > FB_MAXDOF) return -1;
  int nq = m->nq, nv = m->nv;
  ctx_t x = {m, d, c, c->work, c->work + nq, c->work + 2 * nq, c->work + 3 * nq, c->work + 4 * nq,
             c->work + 4 * nq + 2 * nv, goal, 0, 0};
  double dev_normal[3] = {0, 0, 0}, block_normal[3] = {0, 0, 0}, near_normal[3] = {0, 0, 0};
  double dq[FB_MAXDOF];
  int device_free = valid(&x, goal), have_dev = 0, have_block = 0, used = 0, blocked = 0, held = 0;
  out->depth = 0.0;
  if (!device_free && !x.oob) have_dev = deepest(&x, &out->depth, dev_normal) >= 0;
  diff(&x, proxy, goal, dq);
  if (device_free && at_device && length(c, dq) <= c->substep) {
    mju_copy(proxy, goal, nq);  /* the common case: free motion within one strict check step */
  } else {
    int bent;
    mju_copy(x.start, proxy, nq);
    used = searches(&x, proxy, goal, device_free, memo, c->max_travel, &bent, &blocked, &held, block_normal,
                    &have_block);
    if (bent && !chord_valid(&x, x.start, proxy)) {
      /* rare: the bent motion's chord clips a corner. Redo it within one strict step: a chord
       * that short has no interior states to check */
      mju_copy(proxy, x.start, nq);
      int b2, h2;
      used += searches(&x, proxy, goal, device_free, memo, c->substep, &bent, &b2, &h2, block_normal, &have_block);
      blocked |= b2;
      held |= h2;
    }
  }
  /* held back by a surface the proxy rests on (a handed-over row that bent the motion) counts
   * as contact too: that frame's searches need not have hit the surface again */
  if (held && !have_block) { mju_copy3(block_normal, memo->normal); have_block = 1; }
  out->device_free = device_free;
  out->in_contact = (blocked || held) && have_block;
  out->at_device = device_free && !blocked && !held && memcmp(proxy, goal, sizeof(double) * nq) == 0;
  mju_zero(grad, c->ndof);
  out->distance = nearest(&x, dg, proxy, near_normal, memo, grad);
  const double* nrm = have_dev ? dev_normal : (out->in_contact ? block_normal : near_normal);
  mju_copy3(out->normal, nrm);
  out->searches = used;
  out->checks = x.checks;
  diff(&x, goal, proxy, pull);
  if (c->se3) {  /* free joint: angular velocity in the body frame -> world frame */
    double w[3];
    mju_rotVecQuat(w, pull + 3, goal + c->quat_adr);
    mju_copy3(pull + 3, w);
    mju_rotVecQuat(w, grad + 3, proxy + c->quat_adr);  /* (at the proxy: the gradient's frame) */
    mju_copy3(grad + 3, w);
  }
  return 0;
}

#include "_layout.h"
PM_LAYOUT_BEGIN(pathmod_feedback_layout)
  PM_SIZE(fb_cfg), PM_FIELD(fb_cfg, ndof), PM_FIELD(fb_cfg, nbound), PM_FIELD(fb_cfg, se3),
  PM_FIELD(fb_cfg, quat_adr), PM_FIELD(fb_cfg, max_searches), PM_FIELD(fb_cfg, bisect_steps),
  PM_FIELD(fb_cfg, pgs_sweeps), PM_FIELD(fb_cfg, npair), PM_FIELD(fb_cfg, nself), PM_FIELD(fb_cfg, rot_weight),
  PM_FIELD(fb_cfg, substep), PM_FIELD(fb_cfg, max_travel), PM_FIELD(fb_cfg, margin), PM_FIELD(fb_cfg, skin),
  PM_FIELD(fb_cfg, touch), PM_FIELD(fb_cfg, dofs), PM_FIELD(fb_cfg, bound_qadr), PM_FIELD(fb_cfg, bound_dof),
  PM_FIELD(fb_cfg, bound_lo), PM_FIELD(fb_cfg, bound_hi), PM_FIELD(fb_cfg, minv),
  PM_FIELD(fb_cfg, pair_world), PM_FIELD(fb_cfg, pair_agent), PM_FIELD(fb_cfg, pair_center),
  PM_FIELD(fb_cfg, pair_half), PM_FIELD(fb_cfg, pair_reach), PM_FIELD(fb_cfg, self_a), PM_FIELD(fb_cfg, self_b),
  PM_FIELD(fb_cfg, self_reach), PM_FIELD(fb_cfg, is_agent),
  PM_FIELD(fb_cfg, work), PM_SIZE(fb_out), PM_FIELD(fb_out, depth), PM_FIELD(fb_out, distance),
  PM_FIELD(fb_out, normal), PM_FIELD(fb_out, in_contact), PM_FIELD(fb_out, searches),
  PM_FIELD(fb_out, checks), PM_FIELD(fb_out, device_free), PM_FIELD(fb_out, at_device), PM_SIZE(fb_memo),
  PM_FIELD(fb_memo, n), PM_FIELD(fb_memo, pad), PM_FIELD(fb_memo, normal), PM_FIELD(fb_memo, gap),
  PM_FIELD(fb_memo, rows)
PM_LAYOUT_END(pathmod_feedback_layout)
