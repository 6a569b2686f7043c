/* The clocks the bench's C loops read, in ns (or s): CLOCK_MONOTONIC for deadlines,
 * CLOCK_REALTIME for the frames' stamps, the thread's CPU time for its share of a core. */
#ifndef HIL_CLOCKS_H
#define HIL_CLOCKS_H

#include <stdint.h>
#include <time.h>

static inline int64_t clock_ns(clockid_t clock)
{
    struct timespec ts;
    clock_gettime(clock, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static inline int64_t mono_ns(void) { return clock_ns(CLOCK_MONOTONIC); }
static inline int64_t real_ns(void) { return clock_ns(CLOCK_REALTIME); }
static inline int64_t cpu_ns(void) { return clock_ns(CLOCK_THREAD_CPUTIME_ID); }
/* In lockstep the answer a loop waits for is microseconds away (the other role's law or FMU
 * step): it polls this long, yielding its CPU to whatever else is runnable there, before it
 * blocks, since waking a blocked thread costs tens of µs on a VM. */
#define LOCKSTEP_POLL_NS 30000

static inline double real_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

#endif
