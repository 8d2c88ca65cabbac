/* rtprobe: how late a bare 1 kHz loop wakes on this host, with no Python in it.

   The loop of pathmod.realtime in C: clock_nanosleep(TIMER_ABSTIME) until SPIN us before each
   tick, then spin on CLOCK_MONOTONIC to the tick. Per frame it records the lateness of the
   wake-up; while spinning it also records the largest gap between two consecutive clock reads
   (a gap is time the CPU was taken from a runnable, spinning task: an interrupt, a kernel
   thread, or the hypervisor not running the virtual CPU). It reads the CPU's steal time
   (/proc/stat) and the task's own run-queue delay (/proc/self/schedstat) before and after: a
   stall the guest kernel caused shows as run-queue delay, one the host caused as steal.

   Build: cc -O2 -o rtprobe tools/rtprobe.c
   Run:   rtprobe SECONDS [PRIO (0: SCHED_OTHER)] [CPU (-1: no pin)] [SPIN_US] [MLOCK 0/1] [TAG]
   Prints one JSON line; stalls (runs of frames that woke > 500 us late; a frame after a stall
   starts late too, as the loop catches up) are listed as [ms after t0, us late, ms of steal and of irq+softirq on the CPU in the <= 100 ms before] with t0 on
   CLOCK_MONOTONIC, so two probes run at once on different CPUs can be compared (a stall both
   see at the same instant stopped the whole machine). */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

#define PERIOD_NS 1000000LL
#define MAX_STALLS 200

static long long now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* One CPU's line of /proc/stat (or the total with cpu < 0): v[5] irq, v[6] softirq, v[7] steal,
   in USER_HZ ticks */
static int cpu_times(int cpu, long long v[8]) {
    FILE *f = fopen("/proc/stat", "r");
    char name[16], want[16];
    long long x[8];
    int found = 0;
    if (!f) return 0;
    snprintf(want, sizeof want, cpu < 0 ? "cpu" : "cpu%d", cpu);
    while (!found && fscanf(f, "%15s %lld %lld %lld %lld %lld %lld %lld %lld%*[^\n]", name, &x[0], &x[1], &x[2],
                            &x[3], &x[4], &x[5], &x[6], &x[7]) == 9)
        if (!strcmp(name, want)) { memcpy(v, x, sizeof x); found = 1; }
    fclose(f);
    return found;
}

static long long ms(long long ticks) { return ticks * 1000 / sysconf(_SC_CLK_TCK); }

static long long runqueue_delay_ns(void) { /* 2nd field of /proc/self/schedstat */
    FILE *f = fopen("/proc/self/schedstat", "r");
    long long run = 0, wait = -1;
    if (!f) return -1;
    if (fscanf(f, "%lld %lld", &run, &wait) != 2) wait = -1;
    fclose(f);
    return wait;
}

static int cmp(const void *a, const void *b) {
    long long x = *(const long long *)a, y = *(const long long *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    double seconds = argc > 1 ? atof(argv[1]) : 10;
    int prio = argc > 2 ? atoi(argv[2]) : 0, cpu = argc > 3 ? atoi(argv[3]) : -1;
    long long spin = (argc > 4 ? atoll(argv[4]) : 200) * 1000LL;
    int lock = argc > 5 ? atoi(argv[5]) : 0;
    const char *tag = argc > 6 ? argv[6] : "";
    long frames = (long)(seconds * 1e9 / PERIOD_NS);
    long long *late = calloc(frames, sizeof *late), stall_t[MAX_STALLS], stall_us[MAX_STALLS], stall_steal[MAX_STALLS], stall_irq[MAX_STALLS];
    int nstall = 0, got_prio = 0, got_cpu = -1, got_lock = 0;
    long long max_gap = 0, gaps_50us = 0, events = 0;

    if (cpu >= 0) {
        cpu_set_t s;
        CPU_ZERO(&s);
        CPU_SET(cpu, &s);
        if (!sched_setaffinity(0, sizeof s, &s)) got_cpu = cpu;
    }
    if (prio > 0) {
        struct sched_param p = {.sched_priority = prio};
        if (!sched_setscheduler(0, SCHED_FIFO, &p)) got_prio = prio;
    }
    if (lock && !mlockall(MCL_CURRENT | MCL_FUTURE)) got_lock = 1;
    memset(late, 0, frames * sizeof *late); /* touch the pages before the loop */

    int steal_cpu = got_cpu >= 0 ? got_cpu : -1;
    long long c0[8] = {0}, c1[8] = {0}, last[8] = {0}, cur[8] = {0}, rq0 = runqueue_delay_ns();
    cpu_times(steal_cpu, c0);
    memcpy(last, c0, sizeof c0);
    long long t0 = now_ns() + 20000000LL;
    t0 -= t0 % PERIOD_NS; /* ticks on whole milliseconds: probes started apart share them */
    for (long k = 0; k < frames; k++) {
        long long tick = t0 + k * PERIOD_NS, wake = tick - spin;
        struct timespec ts = {wake / 1000000000LL, wake % 1000000000LL};
        if (now_ns() < wake) clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        long long prev = now_ns(), t = prev;
        while (t < tick) {
            t = now_ns();
            long long g = t - prev;
            if (g > max_gap) max_gap = g;
            if (g > 50000) gaps_50us++;
            prev = t;
        }
        late[k] = t - tick;
        if (late[k] > PERIOD_NS / 2 && (k == 0 || late[k - 1] <= PERIOD_NS / 2) && ++events && nstall < MAX_STALLS) {
            stall_t[nstall] = tick;
            cpu_times(steal_cpu, cur); /* against the sample of <= 100 ms ago */
            stall_steal[nstall] = ms(cur[7] - last[7]);
            stall_irq[nstall] = ms(cur[5] + cur[6] - last[5] - last[6]);
            stall_us[nstall++] = late[k] / 1000;
        }
        if (k % 100 == 0) cpu_times(steal_cpu, last); /* in the slack after the tick */
    }
    long long rq1 = runqueue_delay_ns();
    cpu_times(steal_cpu, c1);
    long missed = 0, late_half = 0;
    for (long k = 0; k < frames; k++) {
        missed += late[k] > PERIOD_NS;
        late_half += late[k] > PERIOD_NS / 2;
    }
    qsort(late, frames, sizeof *late, cmp);
    printf("{\"tag\": \"%s\", \"frames\": %ld, \"prio\": %d, \"cpu\": %d, \"mlock\": %d, \"spin_us\": %lld, "
           "\"missed\": %ld, \"missed_share\": %.5f, \"late_half\": %ld, \"p50_us\": %.1f, \"p99_us\": %.1f, "
           "\"p999_us\": %.1f, \"max_us\": %.1f, \"spin_max_gap_us\": %.1f, \"spin_gaps_over_50us\": %lld, "
           "\"stall_events\": %lld, \"steal_ms\": %lld, \"irq_softirq_ms\": %lld, \"runqueue_delay_ms\": %.3f, \"t0_ns\": %lld, \"stalls\": [",
           tag, frames, got_prio, got_cpu, got_lock, spin / 1000, missed, (double)missed / frames, late_half,
           late[frames / 2] / 1e3, late[(long)(frames * 0.99)] / 1e3, late[(long)(frames * 0.999)] / 1e3,
           late[frames - 1] / 1e3, max_gap / 1e3, gaps_50us, events, ms(c1[7] - c0[7]), ms(c1[5] + c1[6] - c0[5] - c0[6]),
           (rq1 - rq0) / 1e6, t0);
    for (int i = 0; i < nstall; i++) printf("%s[%lld, %lld, %lld, %lld]", i ? ", " : "", (stall_t[i] - t0) / 1000000, stall_us[i],
                                         stall_steal[i], stall_irq[i]);
    printf("]}\n");
    free(late);
    return 0;
}
