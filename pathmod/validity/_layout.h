/* pathmod: each C struct that Python mirrors with ctypes exports its layout, so the mirror is
 * checked against the compiler's sizeof/offsetof when the library loads (validity/clayout.py)
 * instead of trusted. A C file lists its structs between PM_LAYOUT_BEGIN and PM_LAYOUT_END:
 *   PM_LAYOUT_BEGIN(pathmod_collide_layout)
 *     PM_SIZE(plan_t), PM_FIELD(plan_t, npair), ...
 *   PM_LAYOUT_END */
#ifndef PATHMOD_LAYOUT_H
#define PATHMOD_LAYOUT_H
#include <stddef.h>
#include <stdint.h>

typedef struct {
  const char* name;  /* "T" for sizeof(T), "T.f" for offsetof(T, f); NULL ends the table */
  int64_t value;
} pm_layout_t;

#define PM_SIZE(T) {#T, (int64_t)sizeof(T)}
#define PM_FIELD(T, f) {#T "." #f, (int64_t)offsetof(T, f)}
#define PM_LAYOUT_BEGIN(fn) static const pm_layout_t fn##_table[] = {
#define PM_LAYOUT_END(fn) , {NULL, 0}}; const pm_layout_t* fn(void) { return fn##_table; }
#endif
