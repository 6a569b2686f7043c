/* Where in the kernel tick's period a spinning thread loses the CPU: a SCHED_FIFO thread on CPU
 * reads CLOCK_MONOTONIC in a loop for SECONDS and counts every gap longer than GAP_US, by the
 * phase (20 µs bins of the 4 ms tick of CONFIG_HZ=250) at which it began. Bins with fewer than
 * 1 % of the ticks are left out. What docs/realtime.md ("The kernel's tick") is measured with.
 *
 *   cc -O2 -o scripts/tick-gaps scripts/tick-gaps.c
 *   scripts/tick-gaps CPU SECONDS GAP_US      (root: SCHED_FIFO; run one per CPU at once)
 *
 * The thread spins all the time: keep SECONDS below the kernel's RT throttling window's share
 * (sched_rt_runtime_us, 0.95 s of every second), or the kernel throttles it. */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define TICK_NS 4000000LL
#define BIN_NS 20000LL
#define BINS (TICK_NS / BIN_NS)

static long long now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1000000000LL + t.tv_nsec;
}

int main(int argc, char **argv)
{
    if (argc != 4) {
        fprintf(stderr, "usage: %s CPU SECONDS GAP_US\n", argv[0]);
        return 2;
    }
    int cpu = atoi(argv[1]);
    double seconds = atof(argv[2]);
    long long gap = atoll(argv[3]) * 1000;
    if (seconds <= 0 || seconds > 0.9 || gap <= 0) {
        fprintf(stderr, "tick-gaps: SECONDS must be in (0, 0.9], GAP_US > 0\n");
        return 2;
    }
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    struct sched_param sp = {.sched_priority = 50};
    if (sched_setaffinity(0, sizeof set, &set) || sched_setscheduler(0, SCHED_FIFO, &sp)) {
        perror("tick-gaps: CPU or SCHED_FIFO");
        return 1;
    }
    static long n[BINS];
    static double total_us[BINS];
    long long end = now_ns() + (long long)(seconds * 1e9), prev = now_ns();
    for (long long t; (t = now_ns()) < end; prev = t) {
        if (t - prev > gap) {
            int b = (int)((prev % TICK_NS) / BIN_NS);
            n[b]++;
            total_us[b] += (double)(t - prev) / 1e3;
        }
    }
    long ticks = (long)(seconds * 1e9 / TICK_NS);
    printf("CPU %d, %ld ticks: phase [µs] gaps (mean µs)\n", cpu, ticks);
    for (int b = 0; b < BINS; b++)
        if (n[b] * 100 >= ticks)
            printf("  %4lld  %4ld  (%.0f)\n", b * BIN_NS / 1000, n[b], total_us[b] / (double)n[b]);
    return 0;
}
