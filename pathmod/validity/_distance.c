/* pathmod: agent-world distance of many configurations (MujocoChecker.distances), in C.
 *
 * Built on first use like _collide.c (cloop._build) and called through ctypes. For each
 * configuration: mj_kinematics, then the smallest mj_geomDistance over the pairs of the plan
 * (pathmod/validity/distance.py chose them: the pairs mj_collision tests whose distance MuJoCo
 * measures), each pair skipped when a lower bound of its distance (the agent geom's bounding
 * sphere against the world geom's oriented bounding box) is no smaller than the best so far, and
 * measured with that best as distmax (GJK stops early once it proves a pair farther), less the
 * plan's slack. Every value returned is capped at the plan's distmax: there a lower bound, not a
 * distance. */
#include <math.h>
#include <stdint.h>
#include <mujoco/mujoco.h>

typedef struct {
  int npair;
  const int32_t* agent;     /* pair k: agent geom agent[k], world geom world[k] */
  const int32_t* world;     /* (for a self pair, the agent's other geom) */
  const double* scale;      /* the factor pair k's distance counts with: 1, a self pair's 0.5 */
  int dim;                  /* coordinates per configuration, written at qpos[adr] */
  const int32_t* adr;
  double distmax;           /* the cap */
  double slack;             /* subtracted from every measured distance (GJK's tolerance) */
} dplan_t;

/* A lower bound of the distance between agent geom a and world geom w: their bounding sphere
 * and oriented box (geom_aabb is in the geom's frame); -inf when w's box is unbounded (planes). */
static double bound(const mjModel* m, const mjData* d, int a, int w) {
  const double* h = m->geom_aabb + 6 * w + 3;
  if (!(h[0] < 1e10 && h[1] < 1e10 && h[2] < 1e10)) return -INFINITY;
  const double* R = d->geom_xmat + 9 * w;
  const double* c0 = m->geom_aabb + 6 * w;
  double rel[3], s = 0;
  for (int i = 0; i < 3; i++)  /* agent centre minus the box centre, world frame */
    rel[i] = d->geom_xpos[3 * a + i] - d->geom_xpos[3 * w + i]
             - (R[3 * i] * c0[0] + R[3 * i + 1] * c0[1] + R[3 * i + 2] * c0[2]);
  for (int j = 0; j < 3; j++) {  /* in the box frame, outside the half size */
    double x = fabs(R[j] * rel[0] + R[3 + j] * rel[1] + R[6 + j] * rel[2]) - h[j];
    if (x > 0) s += x * x;
  }
  return sqrt(s) - m->geom_rbound[a];
}

/* out[i] = the distance of configuration qs[i], capped at distmax and at cap[i] when cap is given
 * (a caller that needs to know only whether the distance reaches cap[i]: a small cap rejects
 * most pairs by their bounds and stops GJK early); returns the pairs measured. */
int64_t pathmod_distances(const mjModel* m, mjData* d, const dplan_t* p, const double* qs, int64_t n,
                          const double* cap, double* out) {
  int64_t calls = 0;
  for (int64_t i = 0; i < n; i++) {
    const double* q = qs + i * p->dim;
    for (int k = 0; k < p->dim; k++) d->qpos[p->adr[k]] = q[k];
    mj_kinematics(m, d);
    double best = cap && cap[i] < p->distmax ? cap[i] : p->distmax;
    for (int k = 0; k < p->npair; k++) {
      int a = p->agent[k], w = p->world[k];
      double s = p->scale[k];
      if (bound(m, d, a, w) * s >= best) continue;
      double x = mj_geomDistance(m, d, a, w, best / s, NULL) * s;
      calls++;
      if (x < best) best = x - p->slack;  /* x == best: capped, no closer than best */
    }
    out[i] = best;
  }
  return calls;
}

#include "_layout.h"
PM_LAYOUT_BEGIN(pathmod_distance_layout)
  PM_SIZE(dplan_t), PM_FIELD(dplan_t, npair), PM_FIELD(dplan_t, agent), PM_FIELD(dplan_t, world),
  PM_FIELD(dplan_t, scale), PM_FIELD(dplan_t, dim), PM_FIELD(dplan_t, adr), PM_FIELD(dplan_t, distmax), PM_FIELD(dplan_t, slack)
PM_LAYOUT_END(pathmod_distance_layout)
