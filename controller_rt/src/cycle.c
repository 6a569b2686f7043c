/* The master's cyclic path in C: tick -> SYNC out -> TPDOs in -> law -> envelope -> RPDOs out,
 * then the end of the run (Shutdown or quick stop, repeated until the drives confirm it).
 *
 * Python (controller_rt/native.py) fills `ctl` and calls ctl_run() from the loop's thread,
 * which ctypes runs without the GIL. The law is a compiled function (controller_rt/laws/
 * compiled.py) called through `law`. Every cycle's record goes to the `rows` ring, every frame
 * that is not the cycle's (EMCY, heartbeats, the unexpected) to the `events` ring; Python
 * reads both while the loop runs and never delays a frame.
 *
 * The time model (docs/architecture.md):
 * - lockstep: SYNC k+1 goes out as soon as cycle k's RPDOs are out; virtual time, t_k = k Ts.
 * - realtime: SYNC k is due at t0 + k Ts on CLOCK_MONOTONIC. The loop sleeps with
 *   clock_nanosleep to `lead_ns` before the deadline and spins the rest. A tick whose deadline
 *   has passed by more than a period is skipped on the grid and counted, never sent late in a
 *   burst. The TPDOs are polled for `poll_ns` after the SYNC, then waited for without spinning,
 *   up to `guard_ns` before the next deadline; the command goes out at once and takes effect at
 *   the next SYNC (one period of delay). A cycle without every TPDO by then is "held": the
 *   drives keep the last command (zero torque until they have answered in time
 *   `stale_cycles` times in a row).
 * - pipelined: at SYNC k the law uses the TPDOs that answered SYNC k-1, nothing waits.
 * Each TPDO is matched to the SYNC it answers by the SYNC counter the drive echoes in it where
 * it maps one, else by its time stamp (after the SYNC went out). The law runs at the sample's
 * own time: the drive's latch stamp (0x1013, µs) where the TPDO carries one, else the SYNC's.
 *
 * Every cycle each axis's statusword is decoded (CiA 402, 0x6041): a drive that reports
 * FAULT, or leaves OPERATION ENABLED, stops the run, as does the safety envelope
 * (controller_rt/envelope.py, in the compiled law), a NaN command and `stale_cycles` held
 * cycles in a row (communication loss).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#include "canio.h"
#include "clocks.h"
#include "ring.h"

#define MAX_PDO 4
#define SYNC_ID 0x080u
#define SYNC_COUNTER_OVERFLOW 240
#define EMCY_BASE 0x080u
#define HEARTBEAT_BASE 0x700u
#define CW_SHUTDOWN 0x06
#define CW_ENABLE_OPERATION 0x0F
#define CW_QUICK_STOP 0x02
#define SW_FAULT 0x08

typedef void (*law_fn)(const double *k, const double *g, double *s, const double *in, double *out);

/* the compiled law's outputs (controller_rt/laws/compiled.py OUT_FIELDS) */
enum { O_CX, O_CY, O_UX, O_UY, O_EPS_C, O_EPS_T, O_XD, O_YD, O_X, O_Y, O_VX, O_VY, O_T, O_THETA,
       O_VIOLATION = O_THETA + 8, O_VIOLATION_VALUE, O_NAN, O_N };

#pragma pack(push, 1)
typedef struct {  /* hil.record.CONTROLLER_DTYPE */
    uint32_t k;
    double t;
    int32_t enc_x, enc_y;
    int16_t cmd_x, cmd_y;
    double u_x, u_y, xd, yd, eps_c, eps_t, theta_hat[8];
    int64_t sync_ns, wake_ns, compute_ns, sync_to_rpdo_ns, tpdo_in_ns, tpdo_read_ns;
    uint8_t overrun, held;
} ctl_row;

typedef struct {  /* controller_rt.native.EVENT_DTYPE */
    int64_t k;
    int64_t stamp_ns;
    uint32_t can_id;
    int32_t kind;
    uint8_t len;
    uint8_t data[64];
    uint8_t pad[7];
} ctl_event;
#pragma pack(pop)

enum { EV_FRAME = 1, EV_STALE = 2 };
enum { MODE_LOCKSTEP, MODE_REALTIME, MODE_PIPELINED };
/* controller_rt.native.Stop */
enum { STOP_NONE, STOP_DONE, STOP_REQUESTED, STOP_COMMUNICATION_LOSS, STOP_FAULT, STOP_LEFT_ENABLED,
       STOP_ENVELOPE, STOP_NAN, STOP_NMT, STOP_BUS };
/* counts[] */
enum { C_HELD, C_STALE, C_EMCY, C_OVERRUNS, C_UNEXPECTED, C_SKIPPED, C_ROWS, C_SEND_LOST, C_END_CYCLES,
       C_CPU_NS, C_N = 16 };

typedef struct {
    canio io;
    /* the schedule */
    int32_t mode;
    int64_t period_ns, cycles;      /* cycles < 0: until stopped */
    double Ts;                      /* the period [s] */
    int64_t lead_ns, guard_ns, poll_ns;
    int64_t tick_after_sync_ns;     /* realtime: the grid's phase (ctl_first_deadline); < 0: any */
    int64_t lockstep_cap_ns, lockstep_floor_ns, lockstep_factor;
    int64_t stale_cycles, start_wait_cycles;
    int64_t heartbeat_every;        /* ticks; 0: none */
    uint32_t heartbeat_id;
    int64_t end_cycles;             /* the end phase's cycles at most */
    /* the frames */
    int32_t fd;
    int32_t n_tpdo;
    uint32_t tpdo_id[MAX_PDO];
    int32_t tpdo_len[MAX_PDO], sw_off[MAX_PDO][2], pos_off[MAX_PDO][2], tpdo_axis[MAX_PDO][2];
    int32_t stamp_off[MAX_PDO], echo_off[MAX_PDO];
    int32_t n_rpdo;
    uint32_t rpdo_id[MAX_PDO];
    int32_t rpdo_len[MAX_PDO], cw_off[MAX_PDO][2], tq_off[MAX_PDO][2], rpdo_axis[MAX_PDO][2];
    int32_t n_nodes;
    uint32_t node_id[MAX_PDO];
    /* the law */
    law_fn law;
    double *k, *g, *s;
    /* the rings */
    hil_ring *rows, *events;
    /* control and results */
    volatile int32_t stop_request;
    int32_t stop_reason, stop_node, stop_axis;
    int64_t stop_k;
    uint32_t stop_word;
    double stop_value;
    int32_t end_confirmed, end_command;
    int64_t counts[C_N];
    int64_t last_k;
} ctl;

typedef struct {
    int32_t enc[2];
    uint16_t sw[2];
    int32_t have;       /* bit i: TPDO i came */
    int32_t stamped;
    uint32_t stamp_us;
    int64_t t_in_ns;    /* the last one's stamp (CLOCK_REALTIME) */
} sample;

static void sleep_until(int64_t t_ns)
{
    struct timespec ts = {.tv_sec = t_ns / 1000000000, .tv_nsec = t_ns % 1000000000};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
}

static uint8_t sync_counter(int64_t k) { return (uint8_t)(k % SYNC_COUNTER_OVERFLOW + 1); }

static void put16(uint8_t *p, int v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static int send_frame(ctl *c, uint32_t id, const uint8_t *data, int len)
{
    canio_frame f;
    f.can_id = id;
    f.len = (uint8_t)len;
    /* the FD profile's cyclic frames, SYNC included, are FD frames with bit-rate switch
     * (hil.can.schedule); the heartbeat is classical */
    f.flags = c->fd && id != c->heartbeat_id ? CANIO_FD_FDF | CANIO_FD_BRS : 0;
    f.lost = 0;
    f.stamp_ns = 0;
    memcpy(f.data, data, (size_t)len);
    int r = c->io.send(c->io.ctx, &f, 0);
    if (r == 1)
        c->counts[C_SEND_LOST]++;
    return r < 0 ? r : 0;
}

static int send_rpdo(ctl *c, int controlword, int cx, int cy)
{
    int cmd[2] = {cx, cy};
    for (int i = 0; i < c->n_rpdo; i++) {
        uint8_t d[64] = {0};
        for (int a = 0; a < 2; a++) {
            int axis = c->rpdo_axis[i][a];
            if (axis < 0)
                continue;
            put16(d + c->cw_off[i][a], controlword);
            put16(d + c->tq_off[i][a], cmd[axis]);
        }
        int r = send_frame(c, c->rpdo_id[i], d, c->rpdo_len[i]);
        if (r < 0)
            return r;
    }
    return 0;
}

static int send_sync(ctl *c, int64_t k, int64_t *t_mono, int64_t *t_real)
{
    uint8_t counter = sync_counter(k);
    *t_real = real_ns();
    *t_mono = mono_ns();
    c->last_k = k;
    return send_frame(c, SYNC_ID, &counter, 1);
}

static void event(ctl *c, int kind, int64_t k, const canio_frame *f)
{
    ctl_event e;
    memset(&e, 0, sizeof e);
    e.k = k;
    e.kind = kind;
    if (f) {
        e.stamp_ns = f->stamp_ns;
        e.can_id = f->can_id;
        e.len = f->len;
        memcpy(e.data, f->data, f->len <= 64 ? f->len : 64);
    }
    ring_push(c->events, &e);
}

static void stop(ctl *c, int reason, int64_t k, int node, int axis, uint32_t word, double value)
{
    if (c->stop_reason)
        return;
    c->stop_reason = reason;
    c->stop_k = k;
    c->stop_node = node;
    c->stop_axis = axis;
    c->stop_word = word;
    c->stop_value = value;
}

static int tpdo_index(const ctl *c, uint32_t id)
{
    for (int i = 0; i < c->n_tpdo; i++)
        if (c->tpdo_id[i] == id)
            return i;
    return -1;
}

static int node_of(const ctl *c, uint32_t id, uint32_t base)
{
    if (id <= base || id > base + 0x7F)
        return -1;
    for (int i = 0; i < c->n_nodes; i++)
        if (c->node_id[i] == id - base)
            return (int)c->node_id[i];
    return -1;
}

/* A frame that is not a TPDO: to Python, and a drive that reset or left OPERATIONAL stops the run. */
static void other_frame(ctl *c, const canio_frame *f, int64_t k)
{
    uint32_t id = f->can_id;
    if (id & (CANIO_EFF_FLAG | CANIO_ERR_FLAG)) {
        c->counts[C_UNEXPECTED]++;
        event(c, EV_FRAME, k, f);
        return;
    }
    id &= CANIO_SFF_MASK;
    if (id == SYNC_ID || id == c->heartbeat_id)
        return;  /* our own, from a transport that echoes */
    for (int i = 0; i < c->n_rpdo; i++)
        if (id == c->rpdo_id[i])
            return;
    int node = node_of(c, id, EMCY_BASE);
    if (node >= 0) {
        c->counts[C_EMCY]++;
        event(c, EV_FRAME, k, f);
        return;
    }
    node = node_of(c, id, HEARTBEAT_BASE);
    if (node >= 0) {
        int state = f->len == 1 ? f->data[0] : -1;
        if (state == 0 || state == 0x7F || state == 0x04) {  /* boot-up, pre-operational, stopped */
            event(c, EV_FRAME, k, f);
            stop(c, STOP_NMT, k, node, -1, (uint32_t)state, 0);
        }
        return;
    }
    if (id > HEARTBEAT_BASE && id <= HEARTBEAT_BASE + 0x7F)
        return;  /* another node's heartbeat */
    c->counts[C_UNEXPECTED]++;
    event(c, EV_FRAME, k, f);
}

static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }

static int32_t get32(const uint8_t *p) { return (int32_t)((uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24); }

/* A TPDO into the sample of the SYNC it answers among `n` candidates (cycle, SYNC send time
 * [CLOCK_REALTIME ns], sample), newest last; 0 when it answers none (stale). */
static int take_tpdo(ctl *c, const canio_frame *f, int i, int n, const int64_t *ks, const int64_t *sent, sample **into)
{
    int answer = -1;
    if (f->len != c->tpdo_len[i])
        return 0;
    if (c->echo_off[i] >= 0) {
        for (int j = 0; j < n; j++)
            if (f->data[c->echo_off[i]] == sync_counter(ks[j]))
                answer = j;
    } else {
        for (int j = 0; j < n; j++)
            if (f->stamp_ns >= sent[j])
                answer = j;
    }
    if (answer < 0)
        return 0;
    sample *s = into[answer];
    for (int a = 0; a < 2; a++) {
        int axis = c->tpdo_axis[i][a];
        if (axis < 0)
            continue;
        s->enc[axis] = get32(f->data + c->pos_off[i][a]);
        s->sw[axis] = get16(f->data + c->sw_off[i][a]);
    }
    if (c->stamp_off[i] >= 0) {
        s->stamped = 1;
        s->stamp_us = (uint32_t)get32(f->data + c->stamp_off[i]);
    }
    s->have |= 1 << i;
    if (f->stamp_ns > s->t_in_ns)
        s->t_in_ns = f->stamp_ns;
    return 1;
}

/* TPDOs for SYNC k (sent at `sent`) into *s until `until_ns` (CLOCK_MONOTONIC), polling for
 * `poll_ns` first: 1 all came, 0 not by then, <0 a bus error. */
static int collect(ctl *c, int64_t k, int64_t sent, sample *s, int64_t until_ns, int64_t poll_end_ns)
{
    int all = (1 << c->n_tpdo) - 1;
    int64_t ks[1] = {k}, sents[1] = {sent};
    sample *into[1] = {s};
    while (s->have != all) {
        canio_frame f;
        int64_t now = mono_ns();
        /* poll first, then block until lead_ns before the end and poll the rest: a timed wait
         * can wake tens of µs late, and the held command must still go out before the deadline */
        int64_t wait = now < poll_end_ns ? 0 : until_ns - c->lead_ns - now;
        if (wait < 0)
            wait = 0;
        int r = c->io.recv(c->io.ctx, &f, wait);
        if (r < 0)
            return r;
        if (r == 0) {
            if (mono_ns() >= until_ns)
                return 0;
            if (wait == 0 && c->mode == MODE_LOCKSTEP)
                sched_yield();
            continue;
        }
        int i = (f.can_id & (CANIO_EFF_FLAG | CANIO_RTR_FLAG | CANIO_ERR_FLAG)) ? -1 : tpdo_index(c, f.can_id);
        if (i < 0) {
            other_frame(c, &f, k);
        } else if (!take_tpdo(c, &f, i, 1, ks, sents, into)) {
            c->counts[C_STALE]++;
            event(c, EV_STALE, k, &f);
        }
    }
    return 1;
}

/* Every frame queued now, into the samples of the candidate SYNCs (pipelined). */
static int drain(ctl *c, int64_t k, int n, const int64_t *ks, const int64_t *sent, sample **into)
{
    canio_frame f;
    int r;
    while ((r = c->io.recv(c->io.ctx, &f, 0)) == 1) {
        int i = (f.can_id & (CANIO_EFF_FLAG | CANIO_RTR_FLAG | CANIO_ERR_FLAG)) ? -1 : tpdo_index(c, f.can_id);
        if (i < 0) {
            other_frame(c, &f, k);
        } else if (!take_tpdo(c, &f, i, n, ks, sent, into)) {
            c->counts[C_STALE]++;
            event(c, EV_STALE, k, &f);
        }
    }
    return r < 0 ? r : 0;
}

static int is_operation_enabled(uint16_t sw) { return (sw & 0x6F) == 0x27; }

/* A sample's statuswords: the stop a drive's state calls for, or 0. */
static int check_states(ctl *c, const sample *s, int64_t k)
{
    for (int a = 0; a < 2; a++) {
        uint16_t sw = s->sw[a];
        int node = -1;
        for (int i = 0; i < c->n_tpdo; i++)
            for (int j = 0; j < 2; j++)
                if (c->tpdo_axis[i][j] == a)
                    node = (int)(c->tpdo_id[i] - 0x180u);
        if (sw & SW_FAULT) {
            stop(c, STOP_FAULT, k, node, a, sw, 0);
            return 1;
        }
        if (!is_operation_enabled(sw)) {
            stop(c, STOP_LEFT_ENABLED, k, node, a, sw, 0);
            return 1;
        }
    }
    return 0;
}

typedef struct {
    int64_t t_first_sync, last_sync_ns;
    double last_t;
    int have_sample;
    int64_t stamp_total_us;
    uint32_t stamp_last;
    int stamp_started;
    int64_t fresh_run, stale_run;
    int in_step;
    int cmd[2];
    int32_t last_enc[2];
    double in[3], out[O_N];
} run_state;

/* The law for a complete sample of cycle k; returns the command's stop (0: none). */
static int command(ctl *c, run_state *r, const sample *s, int64_t k, int64_t t_sync)
{
    if (check_states(c, s, k))
        return 1;
    double t_ns;
    if (c->mode == MODE_LOCKSTEP) {
        t_ns = (double)(k * c->period_ns);
    } else if (s->stamped) {
        if (!r->stamp_started) {
            r->stamp_started = 1;
            r->stamp_last = s->stamp_us;
        }
        r->stamp_total_us += (uint32_t)(s->stamp_us - r->stamp_last);  /* 0x1013 wraps every 71.6 min */
        r->stamp_last = s->stamp_us;
        t_ns = (double)(r->stamp_total_us * 1000);
    } else {
        t_ns = (double)(t_sync - r->t_first_sync);
    }
    r->in[0] = s->enc[0];
    r->in[1] = s->enc[1];
    r->in[2] = t_ns;
    c->law(c->k, c->g, c->s, r->in, r->out);
    r->last_enc[0] = s->enc[0];
    r->last_enc[1] = s->enc[1];
    r->stale_run = 0;
    if (++r->fresh_run >= c->stale_cycles)
        r->in_step = 1;
    if (r->out[O_NAN] != 0) {
        stop(c, STOP_NAN, k, -1, -1, 0, 0);
        return 1;
    }
    if (r->out[O_VIOLATION] != 0) {
        stop(c, STOP_ENVELOPE, k, -1, -1, (uint32_t)r->out[O_VIOLATION], r->out[O_VIOLATION_VALUE]);
        return 1;
    }
    r->cmd[0] = (int)r->out[O_CX];
    r->cmd[1] = (int)r->out[O_CY];
    return 0;
}

/* No fresh sample for cycle k: the last command (or zero, before the drives are in step); a
 * communication-loss stop after too many in a row. Returns the stop (0: none). */
static int held(ctl *c, run_state *r, int64_t k)
{
    c->counts[C_HELD]++;
    r->stale_run++;
    r->fresh_run = 0;
    int64_t limit = c->stale_cycles;
    if (!r->in_step && k < c->start_wait_cycles && limit < c->start_wait_cycles)
        limit = c->start_wait_cycles;
    if (r->stale_run > limit) {
        stop(c, STOP_COMMUNICATION_LOSS, k, -1, -1, 0, (double)r->stale_run);
        return 1;
    }
    if (!r->in_step)
        r->cmd[0] = r->cmd[1] = 0;
    return 0;
}

static void record(ctl *c, run_state *r, int64_t k, double t, int64_t t_sync, int64_t wake, int64_t t0, int64_t t_rpdo,
                   int was_held, int64_t deadline, const sample *s, int64_t t_sync_real, int64_t t_read)
{
    ctl_row row;
    row.k = (uint32_t)k;
    row.t = t;
    row.enc_x = r->last_enc[0];
    row.enc_y = r->last_enc[1];
    row.cmd_x = (int16_t)r->cmd[0];
    row.cmd_y = (int16_t)r->cmd[1];
    row.u_x = r->out[O_UX];
    row.u_y = r->out[O_UY];
    row.xd = r->out[O_XD];
    row.yd = r->out[O_YD];
    row.eps_c = r->out[O_EPS_C];
    row.eps_t = r->out[O_EPS_T];
    for (int j = 0; j < 8; j++)
        row.theta_hat[j] = r->out[O_THETA + j];
    row.sync_ns = t_sync;
    row.wake_ns = wake;
    row.compute_ns = t_rpdo - t0;
    row.sync_to_rpdo_ns = t_rpdo - t_sync;
    row.tpdo_in_ns = s && !was_held ? s->t_in_ns - t_sync_real : 0;
    row.tpdo_read_ns = s && !was_held ? t_read - t_sync : 0;
    row.overrun = deadline > 0 && t_rpdo > deadline;
    row.held = (uint8_t)was_held;
    if (row.overrun)
        c->counts[C_OVERRUNS]++;
    ring_push(c->rows, &row);
    c->counts[C_ROWS]++;
}

static double time_of_held(const run_state *r, int64_t t_sync)
{
    if (!r->have_sample)
        return (double)(t_sync - r->t_first_sync) / 1e9;
    return r->last_t + (double)(t_sync - r->last_sync_ns) / 1e9;
}

/* The next tick (realtime): its index and deadline, sleeping until it; skipped ticks counted.
 * A tick more than a period late, before the sleep (an overrun) or after it (the thread was
 * stopped), is skipped on the grid: no catch-up burst, and no SYNC that carries a stale counter. */
static int64_t tick(ctl *c, int64_t t0, int64_t *k, int64_t *wake)
{
    for (;;) {
        int64_t dl = t0 + *k * c->period_ns;
        int64_t now = mono_ns();
        if (now - dl > c->period_ns) {
            int64_t m = (now - t0 + c->period_ns - 1) / c->period_ns;
            c->counts[C_SKIPPED] += m - *k;
            *k = m;
            dl = t0 + m * c->period_ns;
        }
        if (dl - c->lead_ns > now)
            sleep_until(dl - c->lead_ns);
        while ((now = mono_ns()) < dl) {
        }
        if (now - dl <= c->period_ns) {
            *wake = now - dl;
            return dl;
        }
    }
}

/* The end of the run: `controlword` (Shutdown, or quick stop) right after each SYNC, inside
 * the synchronous window, until every axis's statusword confirms it, for end_cycles at most. */
static void end_phase(ctl *c, run_state *r, int64_t k, int64_t t0, int controlword)
{
    c->end_command = controlword;
    c->end_confirmed = 0;
    int all = (1 << c->n_tpdo) - 1;
    for (int64_t e = 0; e < c->end_cycles; e++, k++) {
        int64_t t_sync, t_real, wake = 0, deadline;
        if (c->mode == MODE_LOCKSTEP) {
            deadline = mono_ns() + c->lockstep_floor_ns;
        } else {
            tick(c, t0, &k, &wake);
            deadline = t0 + (k + 1) * c->period_ns - c->guard_ns;
        }
        if (send_sync(c, k, &t_sync, &t_real) < 0 || send_rpdo(c, controlword, 0, 0) < 0)
            return;
        c->counts[C_END_CYCLES]++;
        if (c->heartbeat_every && e % c->heartbeat_every == 0) {
            uint8_t state = 0x05;  /* OPERATIONAL: the drives' heartbeat consumers go on seeing the master */
            send_frame(c, c->heartbeat_id, &state, 1);
        }
        sample s;
        memset(&s, 0, sizeof s);
        if (collect(c, k, t_real, &s, deadline, t_sync + c->poll_ns) < 0)
            return;
        if (s.have != all)
            continue;
        int done = 1;
        for (int a = 0; a < 2; a++) {
            uint16_t sw = s.sw[a];
            int fault = (sw & 0x4F) == 0x08;
            int disabled = (sw & 0x4F) == 0x40;
            int ready = (sw & 0x6F) == 0x21;
            int quick_stop_active = (sw & 0x6F) == 0x07;
            if (!(fault || disabled || (controlword == CW_SHUTDOWN ? ready : quick_stop_active)))
                done = 0;
        }
        if (done) {
            c->end_confirmed = 1;
            return;
        }
    }
    (void)r;
}

/* The first deadline of the realtime grid: a period or two from `now_ns`, on the phase that puts
 * the kernel's scheduler tick `tick_after_sync_ns` after a SYNC. The tick comes at multiples of
 * its period on CLOCK_MONOTONIC (the kernel aligns it so, unless booted with skew_tick=1), and its
 * period (4 ms at HZ=250, 1 ms at HZ=1000) is a multiple of the bench's periods, so it falls at
 * the same place in the cycle every time it comes. Half a period after a SYNC, both loops are
 * between their cycles: the commands are out, and neither has woken for the next SYNC yet, so
 * the tick costs idle time instead of a TPDO, a command or a wake-up (docs/realtime.md, "The
 * kernel's tick"). < 0: a period from now, whatever the phase. */
int64_t ctl_first_deadline(int64_t now_ns, int64_t period_ns, int64_t tick_after_sync_ns)
{
    int64_t t0 = now_ns + period_ns;
    if (tick_after_sync_ns < 0 || period_ns <= 0)
        return t0;
    int64_t want = (period_ns - tick_after_sync_ns % period_ns) % period_ns;
    return t0 + ((want - t0 % period_ns) % period_ns + period_ns) % period_ns;
}

int ctl_run(ctl *c)
{
    run_state r;
    memset(&r, 0, sizeof r);
    memset(c->counts, 0, sizeof c->counts);
    c->stop_reason = 0;
    c->last_k = -1;
    for (int j = 0; j < O_N; j++)
        r.out[j] = 0;
    for (int j = 0; j < 8; j++)
        r.out[O_THETA + j] = NAN;
    int64_t cpu0 = cpu_ns();
    int64_t t0 = ctl_first_deadline(mono_ns(), c->period_ns, c->mode == MODE_LOCKSTEP ? -1 : c->tick_after_sync_ns);
    int64_t k = 0, slowest = 0, next_heartbeat = 0;
    sample prev_sample, cur;
    int64_t prev_k = -1, prev_sync = 0, prev_real = 0;
    memset(&prev_sample, 0, sizeof prev_sample);
    int all = (1 << c->n_tpdo) - 1;
    int err = 0;
    while (!c->stop_reason) {
        if (c->stop_request) {
            stop(c, STOP_REQUESTED, k, -1, -1, 0, 0);
            break;
        }
        if (c->cycles >= 0 && k >= c->cycles) {
            stop(c, STOP_DONE, k, -1, -1, 0, 0);
            break;
        }
        int64_t wake = 0, deadline = 0, t_sync, t_real;
        if (c->mode != MODE_LOCKSTEP) {
            tick(c, t0, &k, &wake);
            if (c->cycles >= 0 && k >= c->cycles) {
                stop(c, STOP_DONE, k, -1, -1, 0, 0);
                break;
            }
            deadline = t0 + (k + 1) * c->period_ns;
        }
        if ((err = send_sync(c, k, &t_sync, &t_real)) < 0)
            break;
        if (r.t_first_sync == 0)
            r.t_first_sync = t_sync;
        int complete, stopped = 0;
        int64_t t_read = 0, t_start, sample_sync = t_sync, sample_real = t_real, sample_k = k;
        memset(&cur, 0, sizeof cur);
        sample *used = &cur;
        if (c->mode == MODE_PIPELINED) {
            int64_t ks[2] = {prev_k, k}, sents[2] = {prev_real, t_real};
            sample *into[2] = {&prev_sample, &cur};
            int n = prev_k >= 0 ? 2 : 1;
            if ((err = drain(c, k, n, n == 2 ? ks : ks + 1, n == 2 ? sents : sents + 1, n == 2 ? into : into + 1)) < 0)
                break;
            t_start = t_read = mono_ns();
            complete = prev_k >= 0 && prev_sample.have == all;
            used = &prev_sample;
            sample_sync = prev_sync;
            sample_real = prev_real;
            sample_k = prev_k;
        } else {
            int64_t until = c->mode == MODE_LOCKSTEP
                ? t_sync + (c->lockstep_factor * slowest > c->lockstep_cap_ns ? c->lockstep_cap_ns
                            : c->lockstep_factor * slowest < c->lockstep_floor_ns ? c->lockstep_floor_ns
                            : c->lockstep_factor * slowest)
                : deadline - c->guard_ns;
            int got = collect(c, k, t_real, &cur, until,
                              c->mode == MODE_LOCKSTEP ? mono_ns() + LOCKSTEP_POLL_NS : t_sync + c->poll_ns);
            if (got < 0) {
                err = got;
                break;
            }
            t_start = t_read = mono_ns();
            complete = got == 1;
            if (complete && c->mode == MODE_LOCKSTEP && t_read - t_sync > slowest)
                slowest = t_read - t_sync;
        }
        double t;
        if (complete) {
            stopped = command(c, &r, used, sample_k, sample_sync);
            t = r.out[O_T];
            r.have_sample = 1;
            r.last_t = t;
            r.last_sync_ns = sample_sync;
        } else {
            stopped = (c->mode != MODE_PIPELINED || prev_k >= 0) ? held(c, &r, k) : 0;
            t = c->mode == MODE_LOCKSTEP ? (double)k * c->Ts
                : prev_k < 0 && c->mode == MODE_PIPELINED ? 0.0 : time_of_held(&r, t_sync);
        }
        if (stopped) {  /* quick stop at once: it takes effect at the next SYNC */
            send_rpdo(c, CW_QUICK_STOP, 0, 0);
            break;
        }
        if ((err = send_rpdo(c, CW_ENABLE_OPERATION, r.cmd[0], r.cmd[1])) < 0)
            break;
        int64_t t_rpdo = mono_ns();
        record(c, &r, k, t, t_sync, wake, t_start, t_rpdo, !complete && (c->mode != MODE_PIPELINED || prev_k >= 0),
               deadline, used, sample_real, t_read);
        if (c->heartbeat_every && k >= next_heartbeat) {
            uint8_t state = 0x05;  /* OPERATIONAL */
            if ((err = send_frame(c, c->heartbeat_id, &state, 1)) < 0)
                break;
            next_heartbeat = k + c->heartbeat_every;
        }
        if (c->mode == MODE_PIPELINED) {
            prev_sample = cur;
            prev_k = k;
            prev_sync = t_sync;
            prev_real = t_real;
        }
        k++;
    }
    if (err < 0) {
        stop(c, STOP_BUS, c->last_k, -1, -1, 0, (double)-err);
    } else {
        int reason = c->stop_reason;
        end_phase(c, &r, c->last_k + 1, t0, reason == STOP_DONE || reason == STOP_REQUESTED ? CW_SHUTDOWN : CW_QUICK_STOP);
    }
    c->counts[C_CPU_NS] = cpu_ns() - cpu0;
    return c->stop_reason;
}

int ctl_size(void) { return (int)sizeof(ctl); }
int ctl_row_size(void) { return (int)sizeof(ctl_row); }
int ctl_event_size(void) { return (int)sizeof(ctl_event); }
