/* pathmod: collision-free test of many configurations, in C.
 *
 * (About 930 lines on purpose: one translation unit shared by every C path of the checker, so the
 * per-state test inlines into each loop; sections: types, the pair test, interpolation, the
 * threaded entry points, contacts, the retractor's collect, RRT-Connect's extension, the rigid
 * steps; for the FCL checker's searches: RRT-Connect's nearest node in SE(3), the one mesh
 * body's states and poses.)
 *
 * Built on first use by pathmod/validity/cloop.py (cc, against the MuJoCo headers and library in
 * the installed mujoco wheel) and called through ctypes, which releases the GIL. Each thread
 * owns one mjData over the shared, read-only mjModel (MuJoCo's documented pattern).
 *
 * pathmod_check_all answers, for many configurations, "in bounds and collision-free?" (every
 * flag); pathmod_first_invalid the first configuration that is not (stopping early);
 * pathmod_check_edge the same over an edge's states, pathmod_check_edges every edge of a path.
 * A configuration's collision test is one of two, with the same answers (tests compare them):
 * - mj_kinematics + mj_collision;
 * - mj_kinematics, then only the agent-world geom pairs that mj_collision could test, and the
 *   agent's tested self pairs
 *   (pathmod/validity/pairs.py), each behind cheap conservative rejections (AABBs of the static
 *   world once per call, each agent geom's AABB once per state, MuJoCo's bounding-sphere rule),
 *   then MuJoCo's own narrowphase function for the pair (mjCOLLISIONFUNC), stopping at the
 *   first contact. mj_collision's broadphase (a covariance frame, sweep and prune over every
 *   geom) and midphase are filters in front of the same narrowphase calls, so skipping them
 *   changes no answer; the one post-filter (box-box contacts near a face) is handed back to
 *   mj_collision (docs/validity.md). */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <time.h>
#include <mujoco/mujoco.h>

/* The pairs a checker tests, built once per model in cloop.py. */
typedef struct {
  int npair;
  const int32_t* g1;        /* geom_type[g1] <= geom_type[g2], as mj_collideGeoms orders them */
  const int32_t* g2;
  const double* margin;     /* the margin mj_collision gives the pair */
  const uint8_t* boxbox;    /* both boxes: contacts go through the box-box post-filter */
  const int32_t* aslot;     /* the pair's agent geom, as an index into agent[] */
  const int32_t* wslot;     /* the pair's world geom, as an index into world[] (self pairs: agent[]) */
  const uint8_t* self;      /* a self pair: both geoms move (their boxes are the agent's) */
  int nagent;
  const int32_t* agent;     /* agent geoms that appear in a pair */
  int nworld;
  const int32_t* world;     /* world geoms that appear in a pair (they never move) */
} plan_t;

/* Everything a checker's calls share, set up once in cloop.py. */
typedef struct {
  const mjModel* m;
  mjData** ds;              /* one per thread */
  int nthread;
  int dim;                  /* coordinates per configuration, written at qpos[adr] */
  const int32_t* adr;
  int nbound;               /* the first nbound coordinates must lie in [lo, hi] */
  const double* lo;
  const double* hi;
  const plan_t* plan;       /* NULL: mj_collision decides every state */
  int64_t min_per_thread;
  int64_t fallbacks;        /* states the pair loop left to mj_collision (box-box post-filter) */
} ctx_t;

/* Blocks of states a thread takes at a time in FIRST_INVALID. */
#define BLOCK 64

/* An edge's states, interpolated in C exactly as pathmod/space.py does in numpy (same
 * operations in the same order, libm's sin as numpy's; see docs/validity.md). */
typedef struct {
  int kind;                 /* 0: joints, a + t (b - a); 1: SE(3), position lerp and slerp */
  const double* a;          /* dim values */
  const double* b;          /* dim values; SE(3): its quaternion already on a's hemisphere */
  int lin;                  /* SE(3): quaternions nearly equal, interpolated linearly */
  double theta, s;          /* SE(3): the angle between the quaternions and its sine */
} edge_t;

/* Many edges of a path at once (motion.edges_valid): edge i runs from a[i] to b[i] (rows of
 * dim; SE(3): b's quaternion already on a's hemisphere, with the angle and its sine per edge, as
 * space.interpolate_pairs computes them); its interior states are k / n for k = 1 .. n - 1, for
 * each of the nres part counts n = counts[i * nres + r]. */
typedef struct {
  int64_t m;
  int kind;
  const double* a;
  const double* b;
  const uint8_t* lin;
  const double* theta;
  const double* s;
  int nres;
  const int64_t* counts;
  uint8_t* out;             /* per edge: every interior state valid */
  int64_t next;             /* the next edge a thread takes (atomic) */
} edges_t;

/* What one threaded call computes; each public entry point below runs exactly one. */
typedef enum {
  EVERY_STATE,              /* out[i] for each of n states (pathmod_check_all) */
  FIRST_INVALID,            /* the lowest invalid of n states, stopping early (pathmod_first_invalid,
                               pathmod_check_edge) */
  EVERY_EDGE                /* edges->out[i] for each edge (pathmod_check_edges) */
} task_t;

/* Where the states of EVERY_STATE and FIRST_INVALID come from. */
typedef enum {
  ROWS,                     /* rows of qs (n x dim) */
  EDGE_AT                   /* the states of ``edge`` at fractions ts[0..n) */
} source_t;

typedef struct {
  const ctx_t* c;
  mjData* d;
  task_t task;
  source_t source;
  const edges_t* edges;     /* EVERY_EDGE */
  int64_t checked;          /* EVERY_EDGE: states checked, up to each edge's first invalid one */
  const double* qs;         /* ROWS */
  const double* ts;         /* EDGE_AT */
  const edge_t* edge;       /* EDGE_AT */
  double* q;                /* per-thread buffer for one interpolated state */
  int bad;                  /* a zero quaternion came out of the interpolation */
  int64_t n;
  uint8_t* out;             /* EVERY_STATE */
  int t, nt;                /* this thread, of nt: EVERY_STATE takes a contiguous share,
                               FIRST_INVALID takes blocks t, t + nt, ... */
  int64_t* found;           /* FIRST_INVALID: lowest invalid index seen (shared, atomic) */
  int64_t fallbacks;
  double* boxes;            /* per-thread scratch: agent and world AABBs */
  int world_done;
  int hot;
} job_t;

static int in_bounds(const ctx_t* c, const double* q) {
  for (int k = 0; k < c->nbound; k++) {
    if (!(c->lo[k] <= q[k] && q[k] <= c->hi[k])) return 0;  /* NaN too */
  }
  return 1;
}

static void set_qpos(const ctx_t* c, mjData* d, const double* q) {
  for (int k = 0; k < c->dim; k++) d->qpos[c->adr[k]] = q[k];
}

/* World-frame AABB of geom g as (lo[3], hi[3]): its local box m->geom_aabb through the pose,
 * grown by ``grow`` and by a relative 1e-9, so rounding never makes two boxes of touching geoms
 * apart (a filter may only be looser than exact). Planes (rbound 0) get an infinite box. */
static void world_aabb(const mjModel* m, const mjData* d, int g, double grow, double* box) {
  if (!(m->geom_rbound[g] > 0)) {
    for (int k = 0; k < 3; k++) {
      box[k] = -HUGE_VAL;
      box[3 + k] = HUGE_VAL;
    }
    return;
  }
  const double* c = m->geom_aabb + 6 * g;
  const double* R = d->geom_xmat + 9 * g;
  const double* p = d->geom_xpos + 3 * g;
  if (m->geom_type[g] == mjGEOM_SPHERE) {  /* any rotation: the center plus the radius */
    double half = m->geom_size[3 * g] + grow;
    for (int k = 0; k < 3; k++) {
      double h = half + 1e-9 * (1.0 + fabs(p[k]) + half);
      box[k] = p[k] - h;
      box[3 + k] = p[k] + h;
    }
    return;
  }
  for (int k = 0; k < 3; k++) {
    const double* r = R + 3 * k;
    double mid = p[k] + r[0] * c[0] + r[1] * c[1] + r[2] * c[2];
    double half = fabs(r[0]) * c[3] + fabs(r[1]) * c[4] + fabs(r[2]) * c[5];
    half += grow + 1e-9 * (1.0 + fabs(mid) + half);
    box[k] = mid - half;
    box[3 + k] = mid + half;
  }
}

static int boxes_apart(const double* a, const double* b) {
  return a[3] < b[0] || b[3] < a[0] || a[4] < b[1] || b[4] < a[1] || a[5] < b[2] || b[5] < a[2];
}

/* MuJoCo's bounding-sphere rule (mj_collision skips a pair whose spheres are apart by more than
 * the margin; planes have rbound 0 and use their half-space), with the same kind of slack. */
static int spheres_apart(const mjModel* m, const mjData* d, int g1, int g2, double margin) {
  double r1 = m->geom_rbound[g1], r2 = m->geom_rbound[g2];
  const double* p1 = d->geom_xpos + 3 * g1;
  const double* p2 = d->geom_xpos + 3 * g2;
  if (r1 > 0 && r2 > 0) {
    double dx = p1[0] - p2[0], dy = p1[1] - p2[1], dz = p1[2] - p2[2];
    double bound = (r1 + r2 + margin) * (1.0 + 1e-9) + 1e-12;
    return dx * dx + dy * dy + dz * dz > bound * bound;
  }
  for (int s = 0; s < 2; s++) {
    int gp = s ? g2 : g1, go = s ? g1 : g2;
    double ro = m->geom_rbound[go];
    if (m->geom_type[gp] == mjGEOM_PLANE && ro > 0) {
      const double* R = d->geom_xmat + 9 * gp;
      const double* pp = d->geom_xpos + 3 * gp;
      const double* po = d->geom_xpos + 3 * go;
      double dist = (po[0] - pp[0]) * R[2] + (po[1] - pp[1]) * R[5] + (po[2] - pp[2]) * R[8];
      if (dist > (margin + ro) * (1.0 + 1e-9) + 1e-12) return 1;
    }
  }
  return 0;
}

/* Where a point lies against box g (size + margin): 1 if clearly inside the box scaled by
 * ``scale`` (each local coordinate below its half size by a relative 1e-9, so rounding cannot
 * flip the answer), else 0. */
static int inside_box(const mjModel* m, const mjData* d, int g, const double* pt, double margin,
                      double scale) {
  const double* p = d->geom_xpos + 3 * g;
  const double* R = d->geom_xmat + 9 * g;
  const double* s = m->geom_size + 3 * g;
  double v[3] = {pt[0] - p[0], pt[1] - p[1], pt[2] - p[2]};
  for (int k = 0; k < 3; k++) {
    double local = R[k] * v[0] + R[3 + k] * v[1] + R[6 + k] * v[2];  /* R^T v */
    if (fabs(local) >= (s[k] + margin) * scale * (1.0 - 1e-9)) return 0;
  }
  return 1;
}

/* mj_collision drops a box-box contact that lies outside one box grown by 1% unless it lies
 * inside the other box shrunk by 1%. A contact that is clearly inside either shrunk box, or
 * clearly inside both grown boxes, is kept whatever the rounding: then the state surely
 * collides. Otherwise (rare) the caller lets mj_collision decide. */
static int boxbox_sure(const mjModel* m, const mjData* d, const mjPreContact* con, int num,
                       int g1, int g2, double margin) {
  for (int i = 0; i < num; i++) {
    const double* x = con[i].pos;
    if (inside_box(m, d, g1, x, margin, 1 / 1.01) || inside_box(m, d, g2, x, margin, 1 / 1.01) ||
        (inside_box(m, d, g1, x, margin, 1.01) && inside_box(m, d, g2, x, margin, 1.01)))
      return 1;
  }
  return 0;
}

/* 1 if configuration q collides: kinematics, then the plan's pairs or mj_collision. */
static int collides(job_t* j, const double* q) {
  const ctx_t* c = j->c;
  const mjModel* m = c->m;
  mjData* d = j->d;
  const plan_t* P = c->plan;
  set_qpos(c, d, q);
  mj_kinematics(m, d);
  if (!P) {
    mj_collision(m, d);
    return d->ncon > 0;
  }
  double* abox = j->boxes;
  double* wbox = j->boxes + 6 * P->nagent;
  if (!j->world_done) {  /* the world never moves: its boxes once per call, grown by the margin */
    double grow = 0;
    for (int p = 0; p < P->npair; p++) grow = P->margin[p] > grow ? P->margin[p] : grow;
    for (int w = 0; w < P->nworld; w++) world_aabb(m, d, P->world[w], grow, wbox + 6 * w);
    j->world_done = 1;
  }
  for (int a = 0; a < P->nagent; a++) world_aabb(m, d, P->agent[a], 0, abox + 6 * a);
  mjPreContact con[mjMAXCONPAIR];
  for (int k = 0; k < P->npair; k++) {
    /* the pair that collided last first, then the others in order: no effect on answers */
    int p = k == 0 ? j->hot : (k <= j->hot ? k - 1 : k);
    int g1 = P->g1[p], g2 = P->g2[p];
    double margin = P->margin[p];
    if (boxes_apart(abox + 6 * P->aslot[p], (P->self[p] ? abox : wbox) + 6 * P->wslot[p])) continue;
    if (spheres_apart(m, d, g1, g2, margin)) continue;
    mjfCollision f = mjCOLLISIONFUNC[m->geom_type[g1]][m->geom_type[g2]];
    if (!f) continue;
    int num = f(m, d, con, g1, g2, margin);
    if (num <= 0) continue;
    if (P->boxbox[p] && !boxbox_sure(m, d, con, num, g1, g2, margin)) {
      mj_collision(m, d);  /* near a box's face: let mj_collision decide this state */
      j->fallbacks++;
      return d->ncon > 0;
    }
    j->hot = p;
    return 1;
  }
  return 0;
}

/* Edge i of many edges, as one edge_t. */
static edge_t edge_of(const edges_t* E, int64_t i, int dim) {
  edge_t e = {.kind = E->kind, .a = E->a + i * dim, .b = E->b + i * dim};
  if (E->kind) {
    e.lin = E->lin[i];
    e.theta = E->theta[i];
    e.s = E->s[i];
  }
  return e;
}

/* The state of edge e at fraction t into q (dim values); 0, or 1 on a zero quaternion. */
static int interpolate(const edge_t* e, double t, int dim, double* q) {
  if (e->kind == 0) {
    for (int k = 0; k < dim; k++) q[k] = e->a[k] + t * (e->b[k] - e->a[k]);
    return 0;
  }
  for (int k = 0; k < 3; k++) q[k] = e->a[k] + t * (e->b[k] - e->a[k]);
  const double* qa = e->a + 3;
  const double* qb = e->b + 3;
  double* r = q + 3;
  if (e->lin) {
    for (int k = 0; k < 4; k++) r[k] = qa[k] + t * (qb[k] - qa[k]);
  } else {
    double c1 = sin((1.0 - t) * e->theta) / e->s, c2 = sin(t * e->theta) / e->s;
    for (int k = 0; k < 4; k++) r[k] = c1 * qa[k] + c2 * qb[k];
  }
  double nrm = sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3]);
  if (nrm < 1e-12) return 1;  /* numpy raises "zero quaternion" here (and lets NaN through, as this does) */
  for (int k = 0; k < 4; k++) r[k] = r[k] / nrm;
  if (r[0] < 0) {
    for (int k = 0; k < 4; k++) r[k] = -r[k];
  }
  return 0;
}

static const double* state(job_t* j, int64_t i) {
  if (j->source == ROWS) return j->qs + i * j->c->dim;
  j->bad |= interpolate(j->edge, j->ts[i], j->c->dim, j->q);
  return j->q;
}

static int valid(job_t* j, int64_t i) {
  const double* q = state(j, i);
  return in_bounds(j->c, q) && !collides(j, q);
}

/* EVERY_EDGE: take edges a few at a time; each edge's states in order, up to its first invalid. */
static void run_edges(job_t* j) {
  const edges_t* E = j->edges;
  int dim = j->c->dim;
  for (;;) {
    int64_t i0 = __atomic_fetch_add(&((edges_t*)E)->next, 8, __ATOMIC_RELAXED);
    if (i0 >= E->m) return;
    int64_t i1 = i0 + 8 < E->m ? i0 + 8 : E->m;
    for (int64_t i = i0; i < i1; i++) {
      edge_t e = edge_of(E, i, dim);
      int ok = 1;
      for (int r = 0; r < E->nres && ok; r++) {
        int64_t n = E->counts[i * E->nres + r];
        for (int64_t k = 1; k < n && ok; k++) {
          j->bad |= interpolate(&e, (double)k / (double)n, dim, j->q);
          j->checked++;
          ok = in_bounds(j->c, j->q) && !collides(j, j->q);
        }
      }
      E->out[i] = (uint8_t)ok;
    }
  }
}

static void run_every_state(job_t* j) {
  int64_t lo = j->n * j->t / j->nt, hi = j->n * (j->t + 1) / j->nt;
  for (int64_t i = lo; i < hi; i++) j->out[i] = (uint8_t)valid(j, i);
}

static void run_first_invalid(job_t* j) {
  for (int64_t b = (int64_t)j->t * BLOCK; b < j->n; b += (int64_t)j->nt * BLOCK) {
    if (__atomic_load_n(j->found, __ATOMIC_RELAXED) < b) return;  /* an earlier state failed */
    int64_t e = b + BLOCK < j->n ? b + BLOCK : j->n;
    for (int64_t i = b; i < e; i++) {
      if (!valid(j, i)) {
        int64_t cur = __atomic_load_n(j->found, __ATOMIC_RELAXED);
        while (i < cur && !__atomic_compare_exchange_n(j->found, &cur, i, 0, __ATOMIC_RELAXED, __ATOMIC_RELAXED)) {
        }
        return;
      }
    }
  }
}

static void* run(void* arg) {
  job_t* j = (job_t*)arg;
  switch (j->task) {
    case EVERY_STATE: run_every_state(j); break;
    case FIRST_INVALID: run_first_invalid(j); break;
    case EVERY_EDGE: run_edges(j); break;
  }
  return NULL;
}

/* What a threaded call found, each kind of answer in its own field. */
typedef struct {
  int error;                /* 0; NO_MEMORY; ZERO_QUATERNION (an interpolation met one) */
  int64_t first;            /* FIRST_INVALID: the lowest invalid index, or n */
  int64_t checked;          /* EVERY_EDGE: states checked */
} outcome_t;

#define NO_MEMORY (-1)
#define ZERO_QUATERNION (-2)

/* Runs ``proto``'s task over ``work`` units (states, or EVERY_EDGE's interior states) on up to
 * c->nthread threads, the caller's included; ``proto`` gives the task, source and buffers, each
 * thread gets a copy with its own mjData, scratch and share. */
static outcome_t run_threads(ctx_t* c, job_t proto, int64_t work) {
  outcome_t res = {0, work, 0};
  int nt = c->nthread < 1 ? 1 : c->nthread;
  int64_t per = c->min_per_thread < 1 ? 1 : c->min_per_thread;
  if (work / per < nt) nt = (int)(work / per);
  if (nt < 1) nt = 1;
  if (nt > 64) nt = 64;
  const plan_t* plan = mjcb_contactfilter ? NULL : c->plan;  /* a user filter: only mj_collision knows */
  size_t nbox = plan ? (size_t)(plan->nagent + plan->nworld) : 0;
  size_t scratch = 6 * (nbox + 1) + (size_t)c->dim;  /* boxes, then one state */
  double* buf = (double*)malloc(sizeof(double) * scratch * (size_t)nt);
  if (!buf) {
    res.error = NO_MEMORY;
    return res;
  }
  ctx_t local = *c;
  local.plan = plan;
  int64_t found = work;
  job_t jobs[64];
  pthread_t tid[64];
  int started[64] = {0};
  for (int t = 0; t < nt; t++) {
    double* mine = buf + scratch * (size_t)t;
    jobs[t] = proto;
    jobs[t].c = &local;
    jobs[t].d = c->ds[t];
    jobs[t].q = mine + 6 * (nbox + 1);
    jobs[t].n = work;
    jobs[t].t = t;
    jobs[t].nt = nt;
    jobs[t].found = &found;
    jobs[t].boxes = mine;
  }
  for (int t = 1; t < nt; t++) {
    started[t] = pthread_create(&tid[t], NULL, run, &jobs[t]) == 0;
    if (!started[t]) run(&jobs[t]);  /* no thread: do its share here */
  }
  run(&jobs[0]);
  for (int t = 1; t < nt; t++) {
    if (started[t]) pthread_join(tid[t], NULL);
  }
  int bad = 0;
  for (int t = 0; t < nt; t++) {
    c->fallbacks += jobs[t].fallbacks;
    bad |= jobs[t].bad;
    res.checked += jobs[t].checked;
  }
  free(buf);
  res.first = found;
  if (bad) res.error = ZERO_QUATERNION;
  return res;
}

/* out[i] = 1 if configuration i (row i of qs, n x dim) is in bounds and collision-free, for
 * every i; returns n, or -1 when out of memory. */
int64_t pathmod_check_all(ctx_t* c, const double* qs, int64_t n, uint8_t* out) {
  outcome_t r = run_threads(c, (job_t){.task = EVERY_STATE, .source = ROWS, .qs = qs, .out = out}, n);
  return r.error ? r.error : n;
}

/* The lowest i whose configuration (row i of qs) is out of bounds or collides, or n when none
 * is, checking in blocks and stopping early; -1 when out of memory. */
int64_t pathmod_first_invalid(ctx_t* c, const double* qs, int64_t n) {
  outcome_t r = run_threads(c, (job_t){.task = FIRST_INVALID, .source = ROWS, .qs = qs}, n);
  return r.error ? r.error : r.first;
}

/* The same over the states of an edge at fractions ts[0..n): the lowest invalid i, else n; -1
 * when out of memory, -2 if the interpolation met a zero quaternion. */
int64_t pathmod_check_edge(ctx_t* c, const edge_t* edge, const double* ts, int64_t n) {
  outcome_t r = run_threads(c, (job_t){.task = FIRST_INVALID, .source = EDGE_AT, .edge = edge, .ts = ts}, n);
  return r.error ? r.error : r.first;
}

/* edges->out[i] = every interior state of edge i valid (in bounds and collision-free); returns
 * the states checked (each edge's up to its first invalid one), -1 when out of memory, -2 on a
 * zero quaternion. Threads take edges 8 at a time; ``work`` (the total interior states) decides
 * how many run. */
int64_t pathmod_check_edges(ctx_t* c, edges_t* edges, int64_t work) {
  edges->next = 0;
  outcome_t r = run_threads(c, (job_t){.task = EVERY_EDGE, .edges = edges}, work);
  return r.error ? r.error : r.checked;
}

/* The states of an edge at fractions ts[0..n) into out (n x dim): what pathmod_check_edge checks,
 * for tests that compare it with numpy's interpolation bit for bit. Returns -2 on a zero
 * quaternion, else n. */
int64_t pathmod_edge_states(const ctx_t* c, const edge_t* edge, const double* ts, int64_t n, double* out) {
  int bad = 0;
  for (int64_t i = 0; i < n; i++) bad |= interpolate(edge, ts[i], c->dim, out + i * c->dim);
  return bad ? -2 : n;
}

/* Contacts of many configurations (the retractor's corrections, pathmod/strategies/retraction.py):
 * per state, mj_kinematics + mj_collision on the first thread's mjData, exactly what the Python
 * path does state by state, and the contacts packed state after state, in MuJoCo's order, as
 * MujocoChecker.contacts reports them: depth max(0, -dist) (numpy's maximum: NaN stays), the
 * normal frame[0..2] turned to point away from the agent (it points from geom[0] to geom[1]),
 * pos, and the agent's geom (agent[g] != 0 for agent geoms). At most ``cap`` contacts in all;
 * returns how many there were (more than cap: the caller asks again with room for all), and
 * ncon per state; when body/jnt >= 0, that body's xmat and that joint's xanchor per state (a
 * free joint's contact Jacobian in closed form). One thread: these batches are a dozen states. */
typedef struct {
  int64_t cap;
  int body, jnt;            /* -1: not wanted */
  const uint8_t* agent;     /* per geom: 1 for the agent's */
  int32_t* ncon;            /* n */
  double* depth;            /* cap */
  double* normal;           /* cap x 3 */
  double* pos;              /* cap x 3 */
  int32_t* geom;            /* cap */
  double* xmat;             /* n x 9 */
  double* xanchor;          /* n x 3 */
} contacts_t;

int64_t pathmod_contacts(ctx_t* c, const double* qs, int64_t n, contacts_t* o) {
  const mjModel* m = c->m;
  mjData* d = c->ds[0];
  int64_t total = 0;
  for (int64_t i = 0; i < n; i++) {
    set_qpos(c, d, qs + i * c->dim);
    mj_kinematics(m, d);
    mj_collision(m, d);
    o->ncon[i] = d->ncon;
    for (int j = 0; j < d->ncon; j++, total++) {
      if (total >= o->cap) continue;  /* counted, not stored */
      const mjContact* con = d->contact + j;
      int flip = o->agent[con->geom[0]] != 0;
      double v = -con->dist;
      o->depth[total] = 0.0 >= v ? 0.0 : v;
      for (int r = 0; r < 3; r++) {
        o->normal[3 * total + r] = flip ? -con->frame[r] : con->frame[r];
        o->pos[3 * total + r] = con->pos[r];
      }
      o->geom[total] = flip ? con->geom[0] : con->geom[1];
    }
    if (o->body >= 0) {
      for (int r = 0; r < 9; r++) o->xmat[9 * i + r] = d->xmat[9 * o->body + r];
    }
    if (o->jnt >= 0) {
      for (int r = 0; r < 3; r++) o->xanchor[3 * i + r] = d->xanchor[3 * o->jnt + r];
    }
  }
  return total;
}

/* Collect mode (the retractor's corrections): the invalid states among ``nodes`` (n rows of dim;
 * NULL or n = 0: none), then among the interior states of the edges of ``E`` (NULL: none), each
 * resolution's in turn, edge by edge, k = 1 .. n - 1: motion.edge_states' order, interpolated as
 * space.interpolate_pairs does. Invalid states are copied to ``out`` in that order (at most
 * ``cap`` rows); returns how many there were (more than cap: the caller asks again with room for
 * all), -1 when out of memory, -2 on a zero quaternion; *checked gets the states checked (all
 * of them). One thread: these chains are short. */
int64_t pathmod_collect(ctx_t* c, const double* nodes, int64_t n, const edges_t* E, double* out, int64_t cap,
                        int64_t* checked) {
  const plan_t* plan = mjcb_contactfilter ? NULL : c->plan;
  ctx_t local = *c;
  local.plan = plan;
  size_t nbox = plan ? (size_t)(plan->nagent + plan->nworld) : 0;
  double* buf = (double*)malloc(sizeof(double) * (6 * (nbox + 1) + (size_t)c->dim));
  if (!buf) return -1;
  job_t j = {.c = &local, .d = c->ds[0], .boxes = buf, .q = buf + 6 * (nbox + 1), .nt = 1};
  int dim = c->dim;
  int64_t bad = 0, seen = 0;
  for (int64_t i = 0; nodes && i < n; i++) {
    const double* q = nodes + i * dim;
    seen++;
    if (!(in_bounds(&local, q) && !collides(&j, q))) {
      if (bad < cap)
        for (int k = 0; k < dim; k++) out[bad * dim + k] = q[k];
      bad++;
    }
  }
  for (int r = 0; E && r < E->nres; r++) {
    for (int64_t i = 0; i < E->m; i++) {
      edge_t e = edge_of(E, i, dim);
      int64_t parts = E->counts[i * E->nres + r];
      for (int64_t k = 1; k < parts; k++) {
        j.bad |= interpolate(&e, (double)k / (double)parts, dim, j.q);
        seen++;
        if (!(in_bounds(&local, j.q) && !collides(&j, j.q))) {
          if (bad < cap)
            for (int x = 0; x < dim; x++) out[bad * dim + x] = j.q[x];
          bad++;
        }
      }
    }
  }
  c->fallbacks += j.fallbacks;
  free(buf);
  *checked = seen;
  return j.bad ? -2 : bad;
}

/* numpy's pairwise sum of x[0], x[s], ... (n of them, n <= 128): the order np.add.reduce adds
 * in (numpy's pairwise_sum: below 8 terms one by one from -0.0, else 8 accumulators). */
static double np_pairwise(const double* x, int n, int s) {
  if (n < 8) {
    double r = -0.0;
    for (int i = 0; i < n; i++) r += x[i * s];
    return r;
  }
  double r[8];
  for (int j = 0; j < 8; j++) r[j] = x[j * s];
  int i = 8;
  for (; i < n - (n % 8); i += 8)
    for (int j = 0; j < 8; j++) r[j] += x[(i + j) * s];
  double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
  for (; i < n; i++) res += x[i * s];
  return res;
}

/* np.add.reduceat over one segment of n >= 1 rows: the first, plus the pairwise sum of the rest. */
static double np_segment(const double* x, int n, int s) {
  return n == 1 ? x[0] : x[0] + np_pairwise(x + s, n - 1, s);
}

/* One step of RRT-Connect's "extend" in joint space under a coarse motion policy, or with
 * ``connect`` the steps repeated while they advance and the clock is before ``deadline``
 * (pathmod/strategies/rrt_connect.py, RRTConnect.extend and .connect, with search_checks.Coarse or
 * SparseSearch: one grid of resolution ``res`` walked from the nearest node, a blocked motion kept
 * up to 0.9 of its last valid fraction). The Python's operations in its order: nearest by numpy's
 * sum of squares (np_pairwise), its first minimum; space.distance; fractions k / n; so the trees
 * and the counts are the Python path's bit for bit (tests compare them). */
typedef struct {
  double* q;                /* the tree's nodes, cap rows of dim; a new one goes at row n */
  int64_t* parent;
  int64_t n, cap;
  const double* target;
  double range, res, min_step, deadline;  /* deadline: CLOCK_MONOTONIC seconds (time.monotonic) */
  int connect;
  int status;               /* TRAPPED 0, ADVANCED 1, REACHED 2; TREE_FULL 3: grow the tree and call
                               again; PYTHON 4: this step is the Python path's (a very long motion) */
  int64_t index;            /* the node the last step ended at */
  int64_t states, edges;    /* checks made (added to) */
} extend_t;

#define EXTEND_MAX_DIM 128
#define EXTEND_MAX_PARTS 65536 /* motion.MAX_BATCH: a longer motion is walked in chunks, in Python */

static double monotonic_now(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

int64_t pathmod_extend(ctx_t* c, extend_t* x) {
  int dim = c->dim;
  if (dim < 1 || dim > EXTEND_MAX_DIM) return -3;
  const plan_t* plan = mjcb_contactfilter ? NULL : c->plan;
  size_t nbox = plan ? (size_t)(plan->nagent + plan->nworld) : 0;
  double* buf = (double*)malloc(sizeof(double) * (6 * (nbox + 1) + (size_t)dim));
  if (!buf) return NO_MEMORY;
  ctx_t local = *c;
  local.plan = plan;
  job_t j = {.c = &local, .d = c->ds[0], .task = FIRST_INVALID, .source = EDGE_AT, .boxes = buf,
             .q = buf + 6 * (nbox + 1)};
  double sq[EXTEND_MAX_DIM], qn[EXTEND_MAX_DIM];
  for (;;) {
    if (x->n >= x->cap) {
      x->status = 3;
      break;
    }
    int64_t near = 0;
    double best = 0.0;
    int nan = 0;
    for (int64_t i = 0; i < x->n; i++) {  /* np.argmin(np.add.reduce(diff * diff, axis=1)) */
      const double* r = x->q + i * dim;
      for (int k = 0; k < dim; k++) {
        double dk = r[k] - x->target[k];
        sq[k] = dk * dk;
      }
      double v = np_pairwise(sq, dim, 1);
      if (v != v) {
        nan = 1;
        break;
      }
      if (i == 0 || v < best) {
        best = v;
        near = i;
      }
    }
    if (nan) {  /* numpy's argmin picks the first NaN: rare enough for the Python path */
      x->status = 4;
      break;
    }
    double d = sqrt(best);
    const double* a = x->q + near * dim;
    x->index = near;
    if (d < 1e-12) {
      x->status = 2;
      break;
    }
    int whole = d <= x->range;
    if (whole) {
      for (int k = 0; k < dim; k++) qn[k] = x->target[k];
    } else {
      double t = x->range / d;
      for (int k = 0; k < dim; k++) qn[k] = a[k] + t * (x->target[k] - a[k]);
    }
    for (int k = 0; k < dim; k++) {  /* space.distance(a, qn) */
      double dk = a[k] - qn[k];
      sq[k] = dk * dk;
    }
    double parts = ceil(sqrt(np_pairwise(sq, dim, 1)) / x->res - 1e-9);
    if (!(parts <= EXTEND_MAX_PARTS)) {
      x->status = 4;
      break;
    }
    int64_t n = parts < 1 ? 1 : (int64_t)parts;
    edge_t e = {.kind = 0, .a = a, .b = qn};
    int64_t bad = n;
    for (int64_t i = 0; i < n; i++) {  /* Coarse.last_valid: fractions (i + 1) / n in order */
      interpolate(&e, (double)(i + 1) / (double)n, dim, j.q);
      if (!(in_bounds(&local, j.q) && !collides(&j, j.q))) {
        bad = i;
        break;
      }
    }
    x->edges += 1;
    x->states += bad < n ? bad + 1 : n;
    double* out = x->q + x->n * dim;
    if (bad == n) {
      for (int k = 0; k < dim; k++) out[k] = qn[k];
      x->status = whole ? 2 : 1;
    } else {
      double frac = bad > 0 ? (double)bad / (double)n : 0.0;
      double m = x->range < d ? x->range : d;  /* Python's min(d, range) */
      if (frac * m < x->min_step) {
        x->status = 0;
        break;
      }
      double t = frac * 0.9;  /* backed off; Coarse.backed_off: the walk checked it */
      for (int k = 0; k < dim; k++) out[k] = a[k] + t * (qn[k] - a[k]);
      x->status = 1;
    }
    x->parent[x->n] = near;
    x->index = x->n;
    x->n += 1;
    if (!x->connect || x->status != 1 || monotonic_now() > x->deadline) break;
  }
  c->fallbacks += j.fallbacks;
  free(buf);
  return j.bad ? ZERO_QUATERNION : 0;
}

/* A rigid agent's retraction step (pathmod/strategies/retraction.py, Retractor._free_steps), up
 * to the linear solve: per state, its contacts (as pathmod_contacts reads them), then the normal
 * equations H dq' = g of the damped least squares, with numpy's very operations in numpy's order
 * (np.cross, einsum, np.add.reduceat, np.trace), so H and g equal the numpy path's bit for bit
 * (tests compare them). flag[i]: 0 no contact, 1 H and g written, 2 more than max_contacts
 * contacts (the caller picks the deepest in numpy). Row of contact c: [n w[0..2], (R^T ((p -
 * anchor) x n)) w[3..5]], right-hand side depth + margin. */
#define RIGID_MAX 128
int64_t pathmod_rigid_steps(ctx_t* c, const double* qs, int64_t n, const uint8_t* agent, int body, int jnt,
                            const double* w, double margin, int max_contacts, uint8_t* flag, double* H, double* g) {
  const mjModel* m = c->m;
  mjData* d = c->ds[0];
  if (max_contacts > RIGID_MAX) max_contacts = RIGID_MAX;
  double P[RIGID_MAX * 36], G[RIGID_MAX * 6];
  for (int64_t i = 0; i < n; i++) {
    set_qpos(c, d, qs + i * c->dim);
    mj_kinematics(m, d);
    mj_collision(m, d);
    int k = d->ncon;
    flag[i] = k == 0 ? 0 : (k > max_contacts ? 2 : 1);
    if (flag[i] != 1) continue;
    const double* R = d->xmat + 9 * body;
    const double* an = d->xanchor + 3 * jnt;
    for (int ci = 0; ci < k; ci++) {
      const mjContact* con = d->contact + ci;
      int flip = agent[con->geom[0]] != 0;
      double v = -con->dist;
      double depth = 0.0 >= v ? 0.0 : v;
      double nr[3], x[3], cr[3], A[6];
      for (int r = 0; r < 3; r++) {
        nr[r] = flip ? -con->frame[r] : con->frame[r];
        x[r] = con->pos[r] - an[r];
      }
      cr[0] = x[1] * nr[2] - x[2] * nr[1];
      cr[1] = x[2] * nr[0] - x[0] * nr[2];
      cr[2] = x[0] * nr[1] - x[1] * nr[0];
      for (int r = 0; r < 3; r++) {
        double rot = ((0.0 + cr[0] * R[r]) + cr[1] * R[3 + r]) + cr[2] * R[6 + r];
        A[r] = nr[r] * w[r];
        A[3 + r] = rot * w[3 + r];
      }
      double b = depth + margin;
      for (int r = 0; r < 6; r++) {
        for (int s = 0; s < 6; s++) P[36 * ci + 6 * r + s] = A[r] * A[s];
        G[6 * ci + r] = A[r] * b;
      }
    }
    double* h = H + 36 * i;
    double* gi = g + 6 * i;
    for (int e = 0; e < 36; e++) h[e] = np_segment(P + e, k, 36);
    for (int e = 0; e < 6; e++) gi[e] = np_segment(G + e, k, 6);
    double tr = 0.0;
    for (int r = 0; r < 6; r++) tr += h[7 * r];
    double reg = 1e-9 * (1.0 + tr);
    for (int r = 0; r < 6; r++)
      for (int s = 0; s < 6; s++) h[6 * r + s] += reg * (r == s ? 1.0 : 0.0);
  }
  return n;
}

/* RRT-Connect's nearest node in SE(3) (pathmod/strategies/rrt_connect.py, Tree.nearest): the
 * index numpy's np.argmin(space.distance_many(tree, target)) picks, for the Python to compute that
 * node's distance itself; -1 when this cannot be sure (a NaN, or another node within tol of it:
 * the Python takes numpy's path). Row i: x y z qw qx qy qz. The distance is
 *   |p_i - p_t| + w * 2 acos(min(|q_i . q_t|, 1)),
 * its translation part summed as numpy does (-0.0 + x^2 + y^2 + z^2, one sqrt: exact), the angle
 * through libm's acos, which differs from numpy's (SIMD) arccos by an ulp or two: so every node is
 * compared by a value within a few ulps of numpy's, and the node kept is numpy's wherever no
 * other one is within tol (1e-9 relative, a million times those ulps) of it. A node whose
 * translation part alone exceeds the best so far plus tol is skipped (the angle term is >= 0).
 * out: the kept node's translation part and |dot|, numpy's values bit for bit. */
int64_t pathmod_se3_nearest(const double* q, int64_t n, const double* t, double w, double* out) {
  double best = INFINITY, second = INFINITY, bs = 0.0, bdot = 0.0;
  int64_t bi = -1;
  for (int64_t i = 0; i < n; i++) {
    const double* r = q + 7 * i;
    double dx = r[0] - t[0], dy = r[1] - t[1], dz = r[2] - t[2];
    double s = sqrt(((-0.0 + dx * dx) + dy * dy) + dz * dz);
    if (s != s) return -1;
    double tol = 1e-9 * (1.0 + w + (best < INFINITY ? best : s));
    if (s > best + tol) continue;  /* cannot be within tol of the best: its distance is >= s */
    double dot = fabs(((((-0.0 + r[3] * t[3]) + r[4] * t[4]) + r[5] * t[5]) + r[6] * t[6]));
    if (dot != dot) return -1;
    double d = s + w * (2.0 * acos(dot < 1.0 ? dot : 1.0));
    if (d < best) {
      second = best;
      best = d;
      bi = i;
      bs = s;
      bdot = dot;
    } else if (d < second) {
      second = d;
    }
  }
  if (bi < 0 || second <= best + 1e-9 * (1.0 + w + best)) return -1;
  out[0] = bs;
  out[1] = bdot;
  return bi;
}

/* The FCL checker's one free mesh body (pathmod/validity/fcl_checker.py, _first_invalid_one): the
 * states of an edge at fractions ts (SE3Space.interpolator's ``at``) and each state's agent geom
 * pose (_pose_in_floats), with the Python's very operations in its order, so the same floats bit
 * for bit (tests compare them); the FCL calls stay in Python. */
static int body_pose(const double* q, const double* c, double* out) {
  double w = q[3], x = q[4], y = q[5], z = q[6];
  double n = sqrt(w * w + x * x + y * y + z * z);
  if (n == 0.0) return 1;  /* Python's ZeroDivisionError: the Python path raises it */
  w = w / n, x = x / n, y = y / n, z = z / n;
  double lx = c[0], ly = c[1], lz = c[2], bw = c[3], bx = c[4], by = c[5], bz = c[6];
  double t0 = 2.0 * (y * lz - z * ly), t1 = 2.0 * (z * lx - x * lz), t2 = 2.0 * (x * ly - y * lx);
  out[0] = w * bw - x * bx - y * by - z * bz;  /* the geom's quaternion first: FCL reads 4 values */
  out[1] = w * bx + x * bw + y * bz - z * by;
  out[2] = w * by - x * bz + y * bw + z * bx;
  out[3] = w * bz + x * by - y * bx + z * bw;
  out[4] = q[0] + lx + w * t0 + (y * t2 - z * t1);
  out[5] = q[1] + ly + w * t1 + (z * t0 - x * t2);
  out[6] = q[2] + lz + w * t2 + (x * t1 - y * t0);
  return 0;
}

static int in_box(const double* q, const double* c) {
  return c[7] <= q[0] && q[0] <= c[10] && c[8] <= q[1] && q[1] <= c[11] && c[9] <= q[2] && q[2] <= c[12];
}

/* States first .. first + n - 1 of an edge e (a[7], b[7] with b's quaternion on a's hemisphere,
 * slerp's linear case flag, theta, sin theta: SE3Space.slerp_params) at fractions ts, each posed
 * into out (7 a state: the geom's quaternion, then its position); c: the geom's local position and
 * quaternion, then the position bounds (lo[3], hi[3]). Returns how many states from the first are
 * in bounds (n when all are), or -2 on a zero quaternion. */
int64_t pathmod_body_edge(const double* e, const double* ts, int64_t n, const double* c, double* out) {
  const double *a = e, *b = e + 7;
  int lin = e[14] != 0.0;
  double theta = e[15], s = e[16];
  double dx = b[0] - a[0], dy = b[1] - a[1], dz = b[2] - a[2];
  double ew = b[3] - a[3], ei = b[4] - a[4], ej = b[5] - a[5], ek = b[6] - a[6];
  for (int64_t k = 0; k < n; k++) {
    double t = ts[k], q[7], w, i, j, l;
    if (lin) {
      w = a[3] + t * ew, i = a[4] + t * ei, j = a[5] + t * ej, l = a[6] + t * ek;
    } else {
      double fa = sin((1.0 - t) * theta) / s, fb = sin(t * theta) / s;
      w = fa * a[3] + fb * b[3], i = fa * a[4] + fb * b[4], j = fa * a[5] + fb * b[5], l = fa * a[6] + fb * b[6];
    }
    double nrm = sqrt(w * w + i * i + j * j + l * l);
    if (nrm == 0.0) return -2;
    w = w / nrm, i = i / nrm, j = j / nrm, l = l / nrm;
    if (w < 0) w = -w, i = -i, j = -j, l = -l;
    q[0] = a[0] + t * dx, q[1] = a[1] + t * dy, q[2] = a[2] + t * dz;
    q[3] = w, q[4] = i, q[5] = j, q[6] = l;
    if (!in_box(q, c)) return k;
    if (body_pose(q, c, out + 7 * k)) return -2;
  }
  return n;
}

/* The poses of n states (rows of 7) into out, as pathmod_body_edge; with ``bounds``, stopping at the
 * first state out of bounds (how many are in bounds from the first, n when all are). -2 on a zero
 * quaternion. */
int64_t pathmod_body_rows(const double* rows, int64_t n, const double* c, int bounds, double* out) {
  for (int64_t k = 0; k < n; k++) {
    if (bounds && !in_box(rows + 7 * k, c)) return k;
    if (body_pose(rows + 7 * k, c, out + 7 * k)) return -2;
  }
  return n;
}

#include "_layout.h"
PM_LAYOUT_BEGIN(pathmod_collide_layout)
  PM_SIZE(plan_t), PM_FIELD(plan_t, npair), PM_FIELD(plan_t, g1), PM_FIELD(plan_t, g2),
  PM_FIELD(plan_t, margin), PM_FIELD(plan_t, boxbox), PM_FIELD(plan_t, aslot), PM_FIELD(plan_t, wslot),
  PM_FIELD(plan_t, self),
  PM_FIELD(plan_t, nagent), PM_FIELD(plan_t, agent), PM_FIELD(plan_t, nworld), PM_FIELD(plan_t, world),
  PM_SIZE(ctx_t), PM_FIELD(ctx_t, m), PM_FIELD(ctx_t, ds), PM_FIELD(ctx_t, nthread), PM_FIELD(ctx_t, dim),
  PM_FIELD(ctx_t, adr), PM_FIELD(ctx_t, nbound), PM_FIELD(ctx_t, lo), PM_FIELD(ctx_t, hi), PM_FIELD(ctx_t, plan),
  PM_FIELD(ctx_t, min_per_thread), PM_FIELD(ctx_t, fallbacks),
  PM_SIZE(edge_t), PM_FIELD(edge_t, kind), PM_FIELD(edge_t, a), PM_FIELD(edge_t, b), PM_FIELD(edge_t, lin),
  PM_FIELD(edge_t, theta), PM_FIELD(edge_t, s),
  PM_SIZE(edges_t), PM_FIELD(edges_t, m), PM_FIELD(edges_t, kind), PM_FIELD(edges_t, a), PM_FIELD(edges_t, b),
  PM_FIELD(edges_t, lin), PM_FIELD(edges_t, theta), PM_FIELD(edges_t, s), PM_FIELD(edges_t, nres),
  PM_FIELD(edges_t, counts), PM_FIELD(edges_t, out), PM_FIELD(edges_t, next),
  PM_SIZE(contacts_t), PM_FIELD(contacts_t, cap), PM_FIELD(contacts_t, body), PM_FIELD(contacts_t, jnt),
  PM_FIELD(contacts_t, agent), PM_FIELD(contacts_t, ncon), PM_FIELD(contacts_t, depth),
  PM_FIELD(contacts_t, normal), PM_FIELD(contacts_t, pos), PM_FIELD(contacts_t, geom), PM_FIELD(contacts_t, xmat),
  PM_FIELD(contacts_t, xanchor),
  PM_SIZE(extend_t), PM_FIELD(extend_t, q), PM_FIELD(extend_t, parent), PM_FIELD(extend_t, n),
  PM_FIELD(extend_t, cap), PM_FIELD(extend_t, target), PM_FIELD(extend_t, range), PM_FIELD(extend_t, res),
  PM_FIELD(extend_t, min_step), PM_FIELD(extend_t, deadline), PM_FIELD(extend_t, connect),
  PM_FIELD(extend_t, status), PM_FIELD(extend_t, index), PM_FIELD(extend_t, states), PM_FIELD(extend_t, edges)
PM_LAYOUT_END(pathmod_collide_layout)
