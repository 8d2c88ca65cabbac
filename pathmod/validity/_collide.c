/* pathmod: collision-free test of many configurations, mj_kinematics + mj_collision in C.
 *
 * Built on first use by pathmod/validity/cloop.py (cc, against the MuJoCo headers and library in
 * the installed mujoco wheel) and called through ctypes, which releases the GIL. Each thread
 * owns one mjData over the shared, read-only mjModel (MuJoCo's documented pattern). */
#include <pthread.h>
#include <stdint.h>
#include <mujoco/mujoco.h>

typedef struct {
  const mjModel* m;
  mjData* d;
  const double* qs;
  int64_t lo, hi;
  int dim;
  const int32_t* adr;
  uint8_t* out;
} job_t;

static void* run(void* arg) {
  job_t* j = (job_t*)arg;
  mjData* d = j->d;
  for (int64_t i = j->lo; i < j->hi; i++) {
    const double* q = j->qs + i * j->dim;
    for (int k = 0; k < j->dim; k++) d->qpos[j->adr[k]] = q[k];
    mj_kinematics(j->m, d);
    mj_collision(j->m, d);
    j->out[i] = d->ncon == 0;
  }
  return NULL;
}

/* out[i] = 1 if configuration i (row i of qs, n x dim, written at qpos[adr]) has no contact.
 * Uses min(nthread, ...) threads, the caller's included; returns the number of threads used. */
int pathmod_collision_free(const mjModel* m, mjData** ds, int nthread, const double* qs,
                           int64_t n, int dim, const int32_t* adr, uint8_t* out,
                           int64_t min_per_thread) {
  if (nthread < 1) nthread = 1;
  if (min_per_thread < 1) min_per_thread = 1;
  if (n / min_per_thread < nthread) nthread = (int)(n / min_per_thread);
  if (nthread < 1) nthread = 1;
  if (nthread > 64) nthread = 64;
  job_t jobs[64];
  pthread_t tid[64];
  int started[64] = {0};
  for (int t = 0; t < nthread; t++) {
    jobs[t] = (job_t){m, ds[t], qs, n * t / nthread, n * (t + 1) / nthread, dim, adr, out};
  }
  for (int t = 1; t < nthread; t++) {
    started[t] = pthread_create(&tid[t], NULL, run, &jobs[t]) == 0;
    if (!started[t]) run(&jobs[t]);  /* no thread: do its share here */
  }
  run(&jobs[0]);
  for (int t = 1; t < nthread; t++) {
    if (started[t]) pthread_join(tid[t], NULL);
  }
  return nthread;
}
