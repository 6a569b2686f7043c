/* The simulated drives' cyclic path in C: SYNC in -> latch -> TPDO out -> RPDOs in -> torque ->
 * FMU step, for every node of the plant, on one bus.
 *
 * Python (plant_fmu/native.py) owns the drives (NMT, SDO, the CiA 402 state machine, the
 * communication monitors, EMCY): it tells this loop what each node is through pl_set_nodes()
 * (a seqlock: the loop takes a consistent copy at each SYNC) and gets from it, through two
 * rings, every SYNC's record and every frame that is not the cycle's (NMT, SDO, an RPDO that
 * asks for a state transition, heartbeats). ctypes runs pl_run() without the GIL.
 *
 * At each wake-up the loop reads everything queued and answers the newest SYNC only: a plant
 * behind the grid never stays behind. The older SYNCs are recorded (their receive stamps, no
 * TPDO) and the FMU goes to the newest one's time in one step (FMI allows a step of any size).
 *
 * The time model (docs/architecture.md): lockstep latches at k Ts (virtual time) and steps the
 * FMU by Ts; realtime latches at the SYNC's receive stamp on the drive's clock (µs). Realtime
 * also steps the FMU ahead, right after a SYNC, to the grid's time of the next one (the
 * earliest it can come); at that SYNC the position is carried on from there to its stamp for
 * the TPDO, which goes out at once, and only then does the FMU step on to that time exactly:
 * the physics leaves the SYNC-to-TPDO path. The loop sleeps (clock_nanosleep) until just before
 * the next SYNC is due, polls briefly, then blocks in the receive. A SYNC half a period overdue
 * (a master that stalls) does not stop the physics: the drives go on applying the torque in
 * force, and the FMU goes on one period at a time, so the SYNC that ends the silence is answered
 * at once, with no integration of the whole gap before its TPDO.
 *
 * A cyclic RPDO (the controlwords in force, inside the synchronous window 0x1007) sets the
 * node's target torque; the torque in force at a SYNC is the last one received before it
 * (synchronous RPDOs take effect at the next SYNC). An RPDO that asks for another controlword
 * goes to Python, which takes the transition (at once, or, `strict`, at the next SYNC).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "canio.h"
#include "clocks.h"
#include "fmi_calls.h"
#include "ring.h"

#define MAX_NODES 4
#define MAX_BATCH 4096            /* more than a sender's hostbus queue: one read takes all of a stall's backlog */
#define SYNC_ID 0x080u
#define SYNC_COUNTER_OVERFLOW 240
#define MAX_SYNC_GAP_US 1000000   /* a longer gap between two SYNCs is a step of the wall clock */
#define GRID_CREEP_S 0.01e-6      /* the grid creeps 0.01 µs per SYNC toward the SYNCs (50 ppm) */

typedef struct {  /* one node, as Python says it is (plant_fmu.native._Node) */
    int32_t operational;          /* NMT OPERATIONAL */
    int32_t n_axes;
    int32_t axis[2];              /* the gantry axis of each local axis */
    int32_t cw_in_force[2];       /* an RPDO with these controlwords takes no transition */
    int32_t torque_on[2];         /* OPERATION ENABLED in CST: the torque is applied */
    int32_t statusword[2];
    int32_t torque_offset[2], torque_max[2];  /* 0x60B2, 0x6072 [‰] */
    int64_t window_us;            /* 0x1007; 0: none */
    int32_t tpdo_on;              /* its TPDO goes out at each SYNC */
    int32_t counted;              /* 0x1019 > 1: the SYNC carries a counter */
    uint32_t rpdo_id, tpdo_id;
    int32_t rpdo_len, tpdo_len;
    int32_t cw_off[2], tq_off[2]; /* in its RPDO */
    int32_t sw_off[2], pos_off[2];/* in its TPDO */
    int32_t stamp_off, echo_off;  /* 0x1013, 0x2100 in its TPDO; -1: not mapped */
} pl_node;

typedef struct {  /* what the loop keeps of each node */
    int32_t target[2];
    int32_t fresh, cycles, outside_window;
    int64_t last_rpdo_us, last_sync_us;
    int32_t pending;              /* strict: a transition RPDO waits for the SYNC */
    canio_frame held;
} pl_live;

#pragma pack(push, 1)
typedef struct {  /* hil.record.PLANT_DTYPE */
    uint32_t k;
    double t;
    int32_t enc_x, enc_y;
    double x, y, vx, vy, force_x, force_y, d_x, d_y;
    int16_t torque_x, torque_y;
    double sync_period_s;
    int64_t sync_read_ns, sync_to_tpdo_ns;
    uint8_t rpdo_late;
} pl_row;

typedef struct {  /* plant_fmu.native.EVENT_DTYPE */
    int64_t k;
    int64_t stamp_ns;
    uint32_t can_id;
    int32_t kind;
    int64_t value;
    uint8_t len;
    uint8_t data[64];
    uint8_t pad[7];
} pl_event;
#pragma pack(pop)

enum { EV_FRAME = 1, EV_OUTSIDE_WINDOW, EV_SYNC_REPEATED, EV_SYNCS_MISSED, EV_SYNC_SKIPPED, EV_SYNC_IGNORED,
       EV_RPDO_LENGTH, EV_FMU };
enum { C_SYNCS, C_SKIPPED, C_MISSED, C_REPEATED, C_IGNORED, C_LATE_RPDO, C_OUTSIDE_WINDOW, C_FORWARDED,
       C_SEND_LOST, C_CPU_NS, C_MALFORMED, C_OVERDUE_STEPS, C_LEAD_NS, C_PYTHON_LATE,
       C_SYNC_AT_WAKE, C_POLL_NS, C_N = 16 };

typedef struct {
    canio io;
    int32_t lockstep;
    int32_t strict;               /* transition RPDOs take effect at the next SYNC, the last one winning */
    int32_t fd;                   /* the TPDOs are FD frames */
    double period_s;
    int64_t period_us;
    int64_t lead_ns, late_ns;     /* realtime: poll from at least this long before a SYNC is due to this long after */
    /* the FMU */
    int32_t fmi3;
    void *fmu;
    void *set_real, *get_real, *get_integer, *do_step;
    uint32_t vr_in[4], vr_enc[2], vr_out[6];
    int32_t n_out;
    double fmu_time;
    double resolution;            /* m per count */
    double volts_per_code[2];
    int64_t d_on_k, d_off_k;      /* the set's disturbance d_y from cycle d_on_k to d_off_k */
    double d_y;
    /* the nodes (pl_set_nodes) */
    _Atomic uint32_t gen;
    int32_t n_nodes;
    pl_node nodes[MAX_NODES];
    /* rings and control */
    hil_ring *rows, *events;
    int32_t notify_fd;            /* an eventfd written when a frame goes to Python; -1: none */
    volatile int32_t stop_request;
    /* what Python reads */
    int64_t k;                    /* the cycle the next SYNC opens */
    int64_t last_rpdo_us[MAX_NODES], last_sync_us[MAX_NODES];
    /* the wall clock [µs] up to which the loop has taken in the bus: every frame received before
     * it is handled, its time above; the drives' monitors judge gaps up to it, not up to the
     * caller's clock, so that a loop that did not run (a stalled CPU) is not a bus gone quiet */
    int64_t seen_us;
    int64_t counts[C_N];
    int32_t fmu_status;
    double outputs[8];            /* enc_x, enc_y, x, y, vx, vy, force_x, force_y at the last SYNC */
    /* frames handed to Python (EV_FRAME), and how many of them Python has acted on: it sets the
     * nodes from them, then stores here the count it read before taking the events */
    _Atomic uint64_t frames_handed, frames_done;
} pl;

typedef struct {  /* the loop's own */
    pl_node nodes[MAX_NODES];
    pl_live live[MAX_NODES];
    uint32_t gen;
    int32_t synced;               /* a SYNC has come */
    double grid_s;                /* realtime: the SYNC grid t0 + k Ts [s, wall clock] */
    int64_t t0_us, latch_us, fmu_us;
    double last_sync_s;
    double out[8];                /* the FMU's outputs where it is now: enc_x, enc_y, x, y, vx, vy, fx, fy */
    double inputs[4];
    int32_t spec;                 /* stepped ahead to spec_due_us */
    int64_t spec_due_us, spec_h_us;
    double spec_out[8], spec_before[8];
    int16_t codes[2];             /* the torque codes applied from the last SYNC */
    /* the SYNCs of this batch the loop will not answer: their rows go out after the TPDO */
    struct { int64_t k; double sync_period, ts; } *skips;
    int n_skips;
    double skip_out[8];           /* the FMU's outputs when the batch was read */
    double t_read;
    double t_sent;                /* when the last TPDOs went out */
    int64_t lead_ns;              /* realtime: how long before a SYNC is due the loop wakes (follow_lateness) */
    double late_q_ns;             /* the estimate of the LEAD_QUANTILE of its wake-up lateness */
} pl_run_state;

/* Python's side of the nodes: a consistent copy reaches the loop at its next SYNC. */
void pl_set_nodes(pl *p, const pl_node *nodes, int n)
{
    atomic_fetch_add_explicit(&p->gen, 1, memory_order_acq_rel);  /* odd: being written */
    memcpy(p->nodes, nodes, sizeof(pl_node) * (size_t)n);
    p->n_nodes = n;
    atomic_fetch_add_explicit(&p->gen, 1, memory_order_release);
}

static void take_nodes(pl *p, pl_run_state *r)
{
    uint32_t g = atomic_load_explicit(&p->gen, memory_order_acquire);
    if (g == r->gen || (g & 1))
        return;
    pl_node copy[MAX_NODES];
    memcpy(copy, p->nodes, sizeof copy);
    if (atomic_load_explicit(&p->gen, memory_order_acquire) != g)
        return;  /* written meanwhile: the next SYNC takes it */
    memcpy(r->nodes, copy, sizeof copy);
    r->gen = g;
}

static void event(pl *p, int kind, int64_t k, const canio_frame *f, int64_t value)
{
    pl_event e;
    memset(&e, 0, sizeof e);
    e.k = k;
    e.kind = kind;
    e.value = value;
    if (f) {
        e.stamp_ns = f->stamp_ns;
        e.can_id = f->can_id;
        e.len = f->len <= 64 ? f->len : 64;
        memcpy(e.data, f->data, e.len);
    }
    ring_push(p->events, &e);
    if (kind == EV_FRAME)
        atomic_fetch_add_explicit(&p->frames_handed, 1, memory_order_release);
    if (kind == EV_FRAME && p->notify_fd >= 0) {
        uint64_t one = 1;
        if (write(p->notify_fd, &one, sizeof one) < 0) { /* the counter is set already */ }
    }
}

/* -- the FMU ------------------------------------------------------------------------------------ */
static int fmu_inputs(pl *p, const double in[4])
{
    return fmi_set_inputs(p->fmi3, p->set_real, p->fmu, p->vr_in, in);
}

static int fmu_step(pl *p, double h)
{
    int st = fmi_do_step(p->fmi3, p->do_step, p->fmu, p->fmu_time, h);
    p->fmu_time += h;
    return st;
}

static int fmu_read(pl *p, double out[8])
{
    return fmi_read(p->fmi3, p->get_integer, p->get_real, p->fmu, p->vr_enc, p->vr_out, (size_t)p->n_out, out);
}

static int fmu_failed(pl *p, int st, int64_t k)
{
    if (st <= 1)
        return 0;
    p->fmu_status = st;
    event(p, EV_FMU, k, NULL, st);
    return 1;
}

/* -- frames ------------------------------------------------------------------------------------- */
static void put32(uint8_t *q, uint32_t v)
{
    q[0] = (uint8_t)v;
    q[1] = (uint8_t)(v >> 8);
    q[2] = (uint8_t)(v >> 16);
    q[3] = (uint8_t)(v >> 24);
}

static void put16(uint8_t *q, int v)
{
    q[0] = (uint8_t)v;
    q[1] = (uint8_t)(v >> 8);
}

static int get16s(const uint8_t *q) { return (int16_t)(uint16_t)(q[0] | q[1] << 8); }
static int get16u(const uint8_t *q) { return (uint16_t)(q[0] | q[1] << 8); }

static int plain_id(const canio_frame *f)
{
    return (f->can_id & (CANIO_EFF_FLAG | CANIO_RTR_FLAG | CANIO_ERR_FLAG)) ? -1 : (int)(f->can_id & CANIO_SFF_MASK);
}

static int rpdo_node(const pl_run_state *r, int id, int n)
{
    for (int i = 0; i < n; i++)
        if ((int)r->nodes[i].rpdo_id == id)
            return i;
    return -1;
}

static int64_t drive_us(pl *p, pl_run_state *r, const canio_frame *f)
{
    return p->lockstep ? r->latch_us : f->stamp_ns / 1000;
}

/* An RPDO of node i: its target torque if it is cyclic and in the window, else to Python. */
static void on_rpdo(pl *p, pl_run_state *r, int i, const canio_frame *f)
{
    pl_node *n = &r->nodes[i];
    pl_live *l = &r->live[i];
    if (f->len != n->rpdo_len) {
        event(p, EV_RPDO_LENGTH, p->k, f, i);  /* Python: EMCY 0x8210, in any NMT state */
        return;
    }
    if (!n->operational)
        return;
    int64_t now = drive_us(p, r, f);
    if (n->window_us && l->last_sync_us && now - l->last_sync_us > n->window_us) {
        p->counts[C_OUTSIDE_WINDOW]++;
        if (!l->outside_window)
            event(p, EV_OUTSIDE_WINDOW, p->k, f, now - l->last_sync_us);
        l->outside_window = 1;
        return;  /* not processed: the torque of the last one stays in force */
    }
    l->outside_window = 0;
    l->fresh = 1;
    l->last_rpdo_us = now;
    p->last_rpdo_us[i] = now;
    int cyclic = 1;
    for (int a = 0; a < n->n_axes; a++) {
        l->target[a] = get16s(f->data + n->tq_off[a]);
        if (get16u(f->data + n->cw_off[a]) != n->cw_in_force[a])
            cyclic = 0;
    }
    if (cyclic)
        return;
    p->counts[C_FORWARDED]++;
    if (p->strict) {
        l->held = *f;
        l->pending = 1;
    } else {
        event(p, EV_FRAME, p->k, f, 0);
    }
}

static int send_tpdo(pl *p, pl_run_state *r, int i, const int32_t enc[2], int64_t k)
{
    pl_node *n = &r->nodes[i];
    canio_frame f;
    memset(&f, 0, sizeof f);
    f.can_id = n->tpdo_id;
    f.len = (uint8_t)n->tpdo_len;
    f.flags = p->fd ? CANIO_FD_FDF | CANIO_FD_BRS : 0;
    for (int a = 0; a < n->n_axes; a++) {
        put16(f.data + n->sw_off[a], n->statusword[a]);
        put32(f.data + n->pos_off[a], (uint32_t)enc[n->axis[a]]);
    }
    if (n->stamp_off >= 0)
        put32(f.data + n->stamp_off, (uint32_t)r->latch_us);
    if (n->echo_off >= 0)
        f.data[n->echo_off] = (uint8_t)(k % SYNC_COUNTER_OVERFLOW + 1);
    int rc = p->io.send(p->io.ctx, &f, 0);
    if (rc == 1)
        p->counts[C_SEND_LOST]++;
    return rc;
}

/* Which cycle a SYNC opens, from its counter (and, realtime, the time since the last one):
 * -1 for a repeated SYNC. */
static int64_t sync_cycle(pl *p, pl_run_state *r, const canio_frame *f, int counted)
{
    int64_t k = p->k;
    if (!counted || f->len != 1)
        return k;
    int64_t missed = (int64_t)f->data[0] - (k % SYNC_COUNTER_OVERFLOW + 1);
    if (missed < 0)
        missed += SYNC_COUNTER_OVERFLOW;
    double ts = (double)f->stamp_ns * 1e-9;
    if (!p->lockstep && r->synced && ts - r->last_sync_s > 0.5 * SYNC_COUNTER_OVERFLOW * p->period_s) {
        /* the counter wraps every SYNC_COUNTER_OVERFLOW SYNCs: a longer stall of the master
         * shows in the time since the last SYNC only */
        int64_t gap = (int64_t)llround((ts - r->last_sync_s) / p->period_s) - 1;
        int64_t wraps = (int64_t)llround((double)(gap - missed) / SYNC_COUNTER_OVERFLOW);
        if (wraps > 0)
            missed += SYNC_COUNTER_OVERFLOW * wraps;
    }
    if (missed == SYNC_COUNTER_OVERFLOW - 1 && k > 0) {
        p->counts[C_REPEATED]++;
        event(p, EV_SYNC_REPEATED, k, f, 0);
        return -1;
    }
    if (missed) {
        p->counts[C_MISSED] += missed;
        event(p, EV_SYNCS_MISSED, k, f, missed);
    }
    return k + missed;
}

static int any_operational(const pl_run_state *r, int n)
{
    for (int i = 0; i < n; i++)
        if (r->nodes[i].operational)
            return 1;
    return 0;
}

static int counted(const pl_run_state *r, int n)
{
    for (int i = 0; i < n; i++)
        if (r->nodes[i].operational)
            return r->nodes[i].counted;
    return 0;
}

/* The latch time of SYNC k on the drive's clock [µs]: k Ts in lockstep; realtime, its stamp
 * (whole µs since the first SYNC), the grid following the earliest SYNCs. */
static int64_t latch_time(pl *p, pl_run_state *r, const canio_frame *f, int64_t k)
{
    if (p->lockstep)
        return k * p->period_us;
    double ts = (double)f->stamp_ns * 1e-9;
    int first = !r->synced;
    double grid = ts - (double)k * p->period_s;
    r->grid_s = first ? grid : (r->grid_s + GRID_CREEP_S < grid ? r->grid_s + GRID_CREEP_S : grid);
    int64_t t_us = (int64_t)nearbyint(ts * 1e6);
    if (first)
        r->t0_us = t_us;
    int64_t latch_us = t_us - r->t0_us;
    if (!first && !(0 < latch_us - r->latch_us && latch_us - r->latch_us < MAX_SYNC_GAP_US)) {
        latch_us = r->latch_us + p->period_us;  /* the wall clock stepped: one nominal period on */
        r->t0_us = t_us - latch_us;
        r->grid_s = grid;
    }
    return latch_us;
}

static void push_row(pl *p, pl_run_state *r, int64_t k, int64_t latch_us, double sync_period, double d_y,
                     double t_read, double ts, double t_sent, int late)
{
    pl_row row;
    row.k = (uint32_t)k;
    row.t = (double)latch_us * 1e-6;
    row.enc_x = (int32_t)r->out[0];
    row.enc_y = (int32_t)r->out[1];
    row.x = r->out[2];
    row.y = r->out[3];
    row.vx = r->out[4];
    row.vy = r->out[5];
    row.force_x = r->out[6];
    row.force_y = r->out[7];
    row.d_x = 0.0;
    row.d_y = d_y;
    row.torque_x = r->codes[0];
    row.torque_y = r->codes[1];
    row.sync_period_s = sync_period;
    row.sync_read_ns = (int64_t)((t_read - ts) * 1e9);
    row.sync_to_tpdo_ns = t_sent > 0 ? (int64_t)((t_sent - ts) * 1e9) : -1;
    row.rpdo_late = (uint8_t)late;
    ring_push(p->rows, &row);
}

static double set_disturbance(const pl *p, int64_t k)
{
    return p->d_y != 0 && p->d_on_k <= k && k < p->d_off_k ? p->d_y : 0.0;
}

/* A SYNC the loop will not answer (a newer one is queued): its row has its stamp (so the timing
 * observer sees how late it was read), the FMU's state where it is, and no TPDO (-1). The row
 * waits until the newest SYNC's TPDO is out (flush_skipped): the queue delays no answer. */
static void skipped_sync(pl *p, pl_run_state *r, const canio_frame *f)
{
    int n = p->n_nodes;
    if (!any_operational(r, n))
        return;
    int64_t k = sync_cycle(p, r, f, counted(r, n));
    if (k < 0)
        return;
    p->counts[C_SKIPPED]++;
    double ts = (double)f->stamp_ns * 1e-9;
    double sync_period = r->synced ? ts - r->last_sync_s : 0.0;
    if (!r->synced)
        r->latch_us = latch_time(p, r, f, k);  /* the first SYNC sets the drive's clock */
    for (int i = 0; i < n; i++)  /* the synchronous window of the RPDOs queued behind it */
        r->live[i].last_sync_us = p->lockstep ? k * p->period_us : f->stamp_ns / 1000;
    r->skips[r->n_skips].k = k;
    r->skips[r->n_skips].sync_period = sync_period;
    r->skips[r->n_skips].ts = ts;
    r->n_skips++;
    r->last_sync_s = ts;
    r->synced = 1;
    p->k = k + 1;
}

static void flush_skipped(pl *p, pl_run_state *r)
{
    if (!r->n_skips)
        return;
    double now_out[8];
    memcpy(now_out, r->out, sizeof now_out);
    memcpy(r->out, r->skip_out, sizeof r->out);
    for (int i = 0; i < r->n_skips; i++) {
        int64_t k = r->skips[i].k;
        int64_t latch_us = p->lockstep ? k * p->period_us : (int64_t)nearbyint(r->skips[i].ts * 1e6) - r->t0_us;
        push_row(p, r, k, latch_us, r->skips[i].sync_period, set_disturbance(p, k), r->t_read, r->skips[i].ts, -1.0, 0);
    }
    memcpy(r->out, now_out, sizeof r->out);
    r->n_skips = 0;
}

/* The position carried on from the step ahead (at spec_due_us) to latch_us, at the interval's
 * mean acceleration; counts rounded as the FMU rounds them (gantry_model.c: floor(q/res + 0.5)). */
static void extrapolate(pl *p, pl_run_state *r, double out[8])
{
    double e = (double)(r->latch_us - r->spec_due_us) * 1e-6;
    memcpy(out, r->spec_out, sizeof r->spec_out);
    if (e == 0)
        return;
    double h = (double)r->spec_h_us * 1e-6;
    double ax = (r->spec_out[4] - r->spec_before[4]) / h, ay = (r->spec_out[5] - r->spec_before[5]) / h;
    double x = r->spec_out[2] + (r->spec_out[4] + 0.5 * ax * e) * e;
    double y = r->spec_out[3] + (r->spec_out[5] + 0.5 * ay * e) * e;
    out[0] = floor(x / p->resolution + 0.5);
    out[1] = floor(y / p->resolution + 0.5);
    out[2] = x;
    out[3] = y;
    out[4] = r->spec_out[4] + ax * e;
    out[5] = r->spec_out[5] + ay * e;
}

/* No SYNC half a period after the FMU's time (realtime): the physics one period on, with the
 * torque in force (zero on an axis whose drive stopped applying it meanwhile). */
static int overdue_step(pl *p, pl_run_state *r)
{
    take_nodes(p, r);
    for (int i = 0; i < p->n_nodes; i++) {
        pl_node *nd = &r->nodes[i];
        for (int a = 0; a < nd->n_axes; a++)
            if (!nd->operational || !nd->torque_on[a]) {
                r->inputs[nd->axis[a]] = 0.0;
                r->codes[nd->axis[a]] = 0;
            }
    }
    memcpy(r->spec_before, r->spec_out, sizeof r->spec_out);
    int st = fmu_inputs(p, r->inputs);
    if (st <= 1)
        st = fmu_step(p, p->period_s);
    if (st <= 1)
        st = fmu_read(p, r->spec_out);
    if (fmu_failed(p, st, p->k))
        return -1;
    r->spec_due_us += p->period_us;
    r->spec_h_us = p->period_us;
    r->fmu_us = r->spec_due_us;
    p->counts[C_OVERDUE_STEPS]++;
    return 0;
}

/* Lockstep: the drives' state machines run in Python (the controlwords, NMT, SDO the loop hands
 * over). Before a SYNC is answered, Python has acted on every frame handed to it and set the
 * nodes, so that the TPDO says the state after them as a drive's does at its next SYNC, whatever
 * the two threads' loads: a lockstep run's end phase and state changes are the same each time.
 * A Python side slower than LOCKSTEP_PYTHON_WAIT_NS is counted, and the SYNC answered. */
#define LOCKSTEP_PYTHON_WAIT_NS 50000000
static void await_python(pl *p)
{
    uint64_t want = atomic_load_explicit(&p->frames_handed, memory_order_acquire);
    if (atomic_load_explicit(&p->frames_done, memory_order_acquire) >= want)
        return;
    int64_t start = mono_ns();
    while (atomic_load_explicit(&p->frames_done, memory_order_acquire) < want && !p->stop_request) {
        int64_t now = mono_ns();
        if (now - start > LOCKSTEP_PYTHON_WAIT_NS) {
            p->counts[C_PYTHON_LATE]++;
            return;
        }
        if (now - start < LOCKSTEP_POLL_NS) {
            sched_yield();
        } else {
            struct timespec ts = {0, 20000};
            nanosleep(&ts, NULL);
        }
    }
}

/* SYNC: latch, TPDOs, the torque in force from now, the FMU on, the record. 0, or -errno. */
static int on_sync(pl *p, pl_run_state *r, const canio_frame *f, double t_read)
{
    int n = p->n_nodes;
    take_nodes(p, r);
    for (int i = 0; i < n; i++) {  /* strict: transitions take effect at the SYNC */
        if (r->live[i].pending) {
            r->live[i].pending = 0;
            event(p, EV_FRAME, p->k, &r->live[i].held, 1);
        }
    }
    if (p->lockstep) {
        await_python(p);
        take_nodes(p, r);
    }
    if (!any_operational(r, n)) {
        p->counts[C_IGNORED]++;
        return 0;
    }
    int64_t k = sync_cycle(p, r, f, counted(r, n));
    if (k < 0)
        return 0;
    p->counts[C_SYNCS]++;
    double ts = (double)f->stamp_ns * 1e-9;
    double sync_period = r->synced ? ts - r->last_sync_s : 0.0;
    int first = !r->synced;
    int64_t latch_us = latch_time(p, r, f, k);
    for (int i = 0; i < n; i++)
        r->live[i].last_sync_us = p->last_sync_us[i] = p->lockstep ? latch_us : f->stamp_ns / 1000;
    /* 1: the FMU to this SYNC (carried on from the step ahead, or stepped exactly) */
    double at_sync[8];
    int carried = 0;
    int st = 0;
    if (!first) {
        if (r->spec && latch_us - r->spec_due_us <= p->period_us) {
            int64_t saved = r->latch_us;
            r->latch_us = latch_us;
            extrapolate(p, r, at_sync);
            r->latch_us = saved;
            carried = 1;
        } else {
            if ((st = fmu_inputs(p, r->inputs)) <= 1) {
                if (p->lockstep)
                    st = fmu_step(p, p->period_s);
                else if (latch_us > r->fmu_us) {
                    st = fmu_step(p, (double)(latch_us - r->fmu_us) * 1e-6);
                    r->fmu_us = latch_us;
                }
            }
            if (st <= 1)
                st = fmu_read(p, r->out);
            if (fmu_failed(p, st, k))
                return 0;
            memcpy(at_sync, r->out, sizeof at_sync);
        }
    } else {
        memcpy(at_sync, r->out, sizeof at_sync);
    }
    r->latch_us = latch_us;
    /* 2: what the drives measured at this SYNC, sent at once */
    int32_t enc[2] = {(int32_t)at_sync[0], (int32_t)at_sync[1]};
    for (int i = 0; i < n; i++) {
        if (r->nodes[i].operational && r->nodes[i].tpdo_on) {
            int rc = send_tpdo(p, r, i, enc, k);
            if (rc < 0)
                return rc;
        }
    }
    double t_sent = r->t_sent = real_s();
    flush_skipped(p, r);
    if (carried && latch_us > r->spec_due_us) {  /* the FMU exactly to this SYNC, the TPDO out */
        st = fmu_step(p, (double)(latch_us - r->spec_due_us) * 1e-6);
        if (st <= 1)
            st = fmu_read(p, r->out);
        if (fmu_failed(p, st, k))
            return 0;
        r->fmu_us = latch_us;
    } else if (carried) {
        memcpy(r->out, at_sync, sizeof r->out);  /* the FMU is at the grid's time, past the SYNC */
    }
    r->spec = 0;
    /* 3: the torque received since the last SYNC */
    int late = 0;
    double applied[2] = {0, 0};
    int16_t codes[2] = {0, 0};
    for (int i = 0; i < n; i++) {
        pl_node *nd = &r->nodes[i];
        pl_live *l = &r->live[i];
        if (!nd->operational)
            continue;
        if (l->cycles && !l->fresh)
            late = 1;
        l->fresh = 0;
        l->cycles++;
        for (int a = 0; a < nd->n_axes; a++) {
            int demand = 0;
            if (nd->torque_on[a]) {  /* DriveNode.applied_torque */
                demand = l->target[a] + nd->torque_offset[a];
                int lim = nd->torque_max[a];
                demand = demand > lim ? lim : demand < -lim ? -lim : demand;
            }
            codes[nd->axis[a]] = (int16_t)demand;
            applied[nd->axis[a]] = (double)demand * p->volts_per_code[nd->axis[a]];
        }
    }
    if (late)
        p->counts[C_LATE_RPDO]++;
    double d_y = set_disturbance(p, k);
    r->inputs[0] = applied[0];
    r->inputs[1] = applied[1];
    r->inputs[2] = 0.0;
    r->inputs[3] = d_y;
    /* 4: realtime, the FMU ahead to the grid's time of the next SYNC */
    if (!p->lockstep) {
        double due_s = r->grid_s + (double)(k + 1) * p->period_s;
        int64_t due_us = (int64_t)nearbyint(due_s * 1e6) - r->t0_us;
        int64_t h_us = due_us - r->fmu_us;
        if (0 < h_us && h_us <= 2 * p->period_us) {
            memcpy(r->spec_before, r->out, sizeof r->out);
            st = fmu_inputs(p, r->inputs);
            if (st <= 1)
                st = fmu_step(p, (double)h_us * 1e-6);
            if (st <= 1)
                st = fmu_read(p, r->spec_out);
            if (fmu_failed(p, st, k))
                return 0;
            r->spec = 1;
            r->spec_due_us = due_us;
            r->spec_h_us = h_us;
            r->fmu_us = due_us;
        }
    }
    r->codes[0] = codes[0];
    r->codes[1] = codes[1];
    push_row(p, r, k, latch_us, sync_period, d_y, t_read, ts, t_sent, late);
    memcpy(p->outputs, r->out, sizeof p->outputs);
    r->last_sync_s = ts;
    r->synced = 1;
    p->k = k + 1;
    return 0;
}

/* A batch of frames, in order: the newest SYNC answered, the older ones recorded as skipped. */
static int handle(pl *p, pl_run_state *r, canio_frame *batch, int n, double t_read)
{
    int newest = -1;
    take_nodes(p, r);
    r->n_skips = 0;
    r->t_read = t_read;
    memcpy(r->skip_out, r->out, sizeof r->out);
    for (int i = 0; i < n; i++)
        if (plain_id(&batch[i]) == (int)SYNC_ID)
            newest = i;
    for (int i = 0; i < n; i++) {
        canio_frame *f = &batch[i];
        int id = plain_id(f);
        if (id == (int)SYNC_ID) {
            if (i < newest) {
                skipped_sync(p, r, f);
            } else {
                int rc = on_sync(p, r, f, t_read);
                flush_skipped(p, r);  /* where the SYNC went unanswered (no node operational, repeated) */
                if (rc < 0)
                    return rc;
            }
            continue;
        }
        take_nodes(p, r);
        int node = id >= 0 ? rpdo_node(r, id, p->n_nodes) : -1;
        if (node >= 0) {
            on_rpdo(p, r, node, f);
        } else {
            p->counts[C_FORWARDED]++;
            event(p, EV_FRAME, p->k, f, 0);
        }
    }
    return 0;
}

static int has_sync(const canio_frame *batch, int n)
{
    for (int i = 0; i < n; i++)
        if (plain_id(&batch[i]) == (int)SYNC_ID)
            return 1;
    return 0;
}

/* Everything queued (after waiting up to `wait_ns` for the first frame), in order, with its read time. */
static int read_batch(pl *p, canio_frame *batch, int64_t wait_ns, double *t_read, double *t_start)
{
    double before = *t_start = real_s();
    int n = p->io.recv_batch(p->io.ctx, batch, MAX_BATCH, wait_ns);
    if (n > 0)
        *t_read = real_s();
    else if (n == 0) {
        /* nothing came until the wait ran out (a frame would have ended it): by then, or now */
        double until = before + (double)wait_ns * 1e-9, now = real_s();
        p->seen_us = (int64_t)((until < now ? until : now) * 1e6);
    }
    return n;
}

/* Handle a batch read at t_read, then say the bus is taken in up to the read's start: frames
 * that came while it was handled are the next batch's. */
static int handle_seen(pl *p, pl_run_state *r, canio_frame *batch, int n, double t_read, double t_start)
{
    int rc = handle(p, r, batch, n, t_read);
    if (rc >= 0)
        p->seen_us = (int64_t)(t_start * 1e6);
    return rc;
}

/* The lead follows the loop's own wake-up lateness: its LEAD_QUANTILE (a stochastic quantile
 * estimate, one step of LEAD_STEP_NS a wake-up, so that a stall moves it by one step), between
 * the configured lead and a quarter period. A host whose timers fire late (a VM's) then has the
 * loop polling when the SYNC comes in about three cycles of four, and the fourth answered as it
 * wakes: a longer lead polls in every cycle for the sake of that one (docs/realtime.md). One with
 * punctual timers spins no longer than the configured lead. */
#define LEAD_QUANTILE 0.75
#define LEAD_STEP_NS 500.0
static void follow_lateness(const pl *p, pl_run_state *r, double late_s)
{
    r->late_q_ns += late_s * 1e9 > r->late_q_ns ? LEAD_STEP_NS * LEAD_QUANTILE : -LEAD_STEP_NS * (1.0 - LEAD_QUANTILE);
    if (r->late_q_ns < 0)
        r->late_q_ns = 0;
    int64_t lead = (int64_t)r->late_q_ns, most = p->period_us * 1000 / 4;
    r->lead_ns = lead < p->lead_ns ? p->lead_ns : lead > most ? most : lead;
}

/* follow_lateness over `n` wake-ups `late_s` late, from `lead_ns` (a test's seam): the lead it
 * ends with [ns] */
int64_t pl_lead_after(int64_t lead_ns, int64_t period_us, const double *late_s, int n)
{
    pl p;
    pl_run_state r;
    memset(&p, 0, sizeof p);
    memset(&r, 0, sizeof r);
    p.lead_ns = r.lead_ns = lead_ns;
    p.period_us = period_us;
    for (int i = 0; i < n; i++)
        follow_lateness(&p, &r, late_s[i]);
    return r.lead_ns;
}

static void sleep_until_real(double t_s)
{
    struct timespec ts;
    ts.tv_sec = (time_t)t_s;
    ts.tv_nsec = (long)((t_s - (double)ts.tv_sec) * 1e9);
    while (clock_nanosleep(CLOCK_REALTIME, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
}

/* Serve the bus until stop_request: 0, or -errno (a bus error). */
int pl_run(pl *p, const double *initial_outputs)
{
    canio_frame *batch = calloc(MAX_BATCH, sizeof *batch);  /* touched now: resident under mlockall */
    pl_run_state r;
    memset(&r, 0, sizeof r);
    r.skips = calloc(MAX_BATCH, sizeof *r.skips);
    if (!batch || !r.skips) {
        free(batch);
        free(r.skips);
        return -ENOMEM;
    }
    memcpy(r.out, initial_outputs, sizeof r.out);
    memset(p->counts, 0, sizeof p->counts);
    r.lead_ns = p->counts[C_LEAD_NS] = p->lead_ns;
    int64_t cpu0 = cpu_ns();
    int rc = 0;
    while (!p->stop_request) {
        int64_t wait = 10000000;  /* the longest the loop blocks: it looks at stop_request */
        if (!p->lockstep && r.synced) {
            /* sleep on a timer to just before the next SYNC is due, then poll for it: a frame
             * that comes meanwhile (the RPDO) waits in the socket and wakes no one */
            double due = r.grid_s + (double)p->k * p->period_s;
            double wake_at = due - (double)r.lead_ns * 1e-9;
            int woke = 0;
            if (real_s() < wake_at) {
                sleep_until_real(wake_at);
                follow_lateness(p, &r, real_s() - wake_at);
                p->counts[C_LEAD_NS] = r.lead_ns;
                woke = 1;
            }
            int64_t polled_from = mono_ns();
            int64_t poll_end = polled_from + (int64_t)((due - real_s()) * 1e9) + p->late_ns;
            int n = 0;
            double t_read = 0, t_start = 0;
            while (!n && mono_ns() < poll_end && !p->stop_request) {
                n = read_batch(p, batch, 0, &t_read, &t_start);
                if (n < 0) {
                    rc = n;
                    goto out;
                }
                if (woke && n && has_sync(batch, n))
                    p->counts[C_SYNC_AT_WAKE]++;  /* it came while the loop slept: the lead was too short */
                woke = 0;
            }
            p->counts[C_POLL_NS] += mono_ns() - polled_from;
            while (!n && !p->stop_request) {
                /* the SYNC is late: wait for it until half a period past the FMU's time, then
                 * step the physics on (a stalled master), and wait again */
                double step_at = r.spec ? (double)(r.t0_us + r.spec_due_us) * 1e-6 + 0.5 * p->period_s : 0;
                int64_t w = r.spec ? (int64_t)((step_at - real_s()) * 1e9) : wait;
                n = read_batch(p, batch, w <= 0 ? 0 : w < wait ? w : wait, &t_read, &t_start);
                if (n)
                    break;
                if (r.spec && real_s() >= step_at && overdue_step(p, &r) < 0)
                    r.spec = 0;  /* the FMU failed: recorded, the loop serves the bus on */
            }
            if (n < 0) {
                rc = n;
                break;
            }
            if (!n)
                continue;
            if ((rc = handle_seen(p, &r, batch, n, t_read, t_start)) < 0)
                break;
            continue;
        }
        double t_read = 0;
        double t_start = 0;
        int n = 0;
        if (p->lockstep) {
            int64_t poll_end = mono_ns() + LOCKSTEP_POLL_NS;
            while (!(n = read_batch(p, batch, 0, &t_read, &t_start)) && mono_ns() < poll_end && !p->stop_request)
                sched_yield();
        }
        if (!n)
            n = read_batch(p, batch, wait, &t_read, &t_start);
        if (n < 0) {
            rc = n;
            break;
        }
        if ((rc = handle_seen(p, &r, batch, n, t_read, t_start)) < 0)
            break;
    }
out:
    p->counts[C_CPU_NS] = cpu_ns() - cpu0;
    free(batch);
    free(r.skips);
    return rc;
}

/* The cost of a wake-up that finds `queued` SYNCs and answers the newest, `reps` times: each
 * time from the batch read to the TPDO out in ns_out (the reading itself excluded, as the batch
 * is made here, and the rows of the skipped SYNCs, which wait for the TPDO): the seam of the
 * test that the queue costs no work per SYNC. The SYNCs of a batch come as a burst (stamped 1 µs
 * apart), so that every wake-up, whatever it finds, has the same simulated time to step; the
 * TPDOs go out on p->io. */
int pl_wake_cost(pl *p, const double *initial_outputs, int queued, int reps, int64_t *ns_out)
{
    canio_frame *batch = calloc((size_t)queued, sizeof *batch);
    pl_run_state r;
    memset(&r, 0, sizeof r);
    r.skips = calloc((size_t)queued, sizeof *r.skips);
    if (!batch || !r.skips) {
        free(batch);
        free(r.skips);
        return -ENOMEM;
    }
    memcpy(r.out, initial_outputs, sizeof r.out);
    int64_t k = p->k;
    int rc = 0;
    for (int rep = 0; rep < reps && rc >= 0; rep++) {
        int64_t now = real_ns();
        for (int j = 0; j < queued; j++, k++) {
            canio_frame *f = &batch[j];
            memset(f, 0, CANIO_HEADER + 1);
            f->can_id = SYNC_ID;
            f->len = 1;
            f->data[0] = (uint8_t)(k % SYNC_COUNTER_OVERFLOW + 1);
            f->stamp_ns = now - (int64_t)(queued - 1 - j) * 1000;
        }
        double t_read = real_s();
        r.t_sent = 0;
        rc = handle(p, &r, batch, queued, t_read);
        ns_out[rep] = r.t_sent > 0 ? (int64_t)((r.t_sent - t_read) * 1e9) : -1;
    }
    free(batch);
    free(r.skips);
    return rc;
}

int pl_size(void) { return (int)sizeof(pl); }
int pl_node_size(void) { return (int)sizeof(pl_node); }
int pl_row_size(void) { return (int)sizeof(pl_row); }
int pl_event_size(void) { return (int)sizeof(pl_event); }
