/* The plant's answer to a SYNC, in C: wait for the SYNC on a hostbus socket, latch the position
 * at its receive time and send the TPDOs, before any Python runs (plant_fmu/sync_answer.py).
 *
 * Python arms one answer at a time: the TPDO frames with the statuswords filled in, where the
 * position, the time stamp and the SYNC counter echo go, and the FMU's outputs at
 * the grid's time of the coming SYNC (the plant stepped ahead to it). sa_wait() blocks on the
 * socket until wake_at, polls from then until poll_until, then blocks until block_until. A SYNC
 * it answers at once: position carried on from the grid's time to the SYNC's receive time
 * exactly as Plant._extrapolated does it (same operations in the same order, IEEE double, no
 * contraction into FMAs), counts rounded as gantry_model.c rounds them.
 *
 * An RPDO that repeats the controlwords in force on drives in OPERATION ENABLED (the cyclic case:
 * no transition, only a new torque) inside the synchronous window it holds back and keeps
 * waiting: Python handles it after the SYNC's TPDOs are out, before the SYNC, as it would have
 * before (its torque takes effect at that SYNC either way). Everything else (another RPDO, NMT,
 * SDO, a SYNC it may not answer) goes back to Python at once, with the RPDOs held before it.
 *
 * Where Python arms it for that too (FMI 2), it then steps the FMU as Plant.on_sync would, with
 * the FMU's own functions: exactly to the SYNC with the inputs in force, then, with the torques
 * of the RPDOs it held for the SYNC (or those in force) and the cycle's disturbance as inputs,
 * ahead to the grid's time of the next SYNC (Plant._step_ahead: the same grid, the same times,
 * the same checks). Python takes the FMU's outputs from here and checks the inputs and times.
 *
 * Frames are hostbus's wire layout, a Linux struct canfd_frame cut after its data
 * (hil/can/hostbus.py); receive time stamps are SO_TIMESTAMPNS (CLOCK_REALTIME).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <poll.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#define SA_MAX_TX 16
#define SA_MAX_TPDO 4
#define SA_MAX_RX 64
#define SA_HEADER 8
#define SA_MTU 72
#define CAN_EFF_FLAG 0x80000000u
#define CAN_RTR_FLAG 0x40000000u
#define CAN_ERR_FLAG 0x20000000u
#define CANFD_FDF 0x04
#define SYNC_ID 0x080u

/* sa_state.at[]: the armed answer's integers */
enum {
    AT_EXPECT_COUNTER,  /* the SYNC counter it answers; -1: none checked */
    AT_T0_US,           /* the drive clock's µs at the first SYNC */
    AT_LAST_LATCH_US,   /* the last SYNC's latch time on that clock */
    AT_DUE_US,          /* the grid's time of the coming SYNC, where the FMU is */
    AT_H_US,            /* the FMU's step ahead to due_us */
    AT_CHECK_AT_US,     /* a drive monitor may run out after this: Python answers */
    AT_ENC_X, AT_ENC_Y, /* the FMU's own counts at due_us */
    AT_ECHO,            /* the SYNC counter echo 0x2100 in the TPDO */
    AT_N
};

/* the FMI 2 functions the plant's FMU exports (fmi2Functions.h; fmi2Status and fmi2Boolean are int) */
typedef int (*fmi2_set_real)(void *, const uint32_t *, size_t, const double *);
typedef int (*fmi2_get_real)(void *, const uint32_t *, size_t, double *);
typedef int (*fmi2_get_integer)(void *, const uint32_t *, size_t, int32_t *);
typedef int (*fmi2_do_step)(void *, double, double, int);

typedef struct {
    uint32_t can_id;
    uint8_t len;
    uint8_t flags;
    uint8_t res[2];
    uint8_t data[64];
} sa_frame;

typedef struct {
    /* the bus */
    int32_t rx_fd;
    int32_t fd_ok;               /* a classical bus ignores FD frames, as hostbus does */
    int32_t n_tx;
    int32_t tx_fd[SA_MAX_TX];
    /* the wait [CLOCK_REALTIME s] */
    double wake_at, poll_until, block_until;
    /* the bus's and the drives' constants */
    int64_t period_us, max_gap_us;
    double resolution;           /* m per count */
    /* the armed answer: set armed = 1 */
    int32_t armed;
    int64_t at[AT_N];            /* see the AT_* indexes */
    double spec[6];              /* the FMU's x, y, vx, vy at due_us, and vx, vy h_us before it */
    int32_t n_tpdo;
    int32_t tpdo_size[SA_MAX_TPDO];       /* wire bytes of each TPDO */
    int32_t pos_off[SA_MAX_TPDO][2];      /* data offset of x's, y's position (I32), -1: none */
    int32_t stamp_off[SA_MAX_TPDO];       /* of 0x1013 (U32 µs), -1: none */
    int32_t echo_off[SA_MAX_TPDO];        /* of 0x2100 (U8), -1: none */
    sa_frame tpdo[SA_MAX_TPDO];
    /* the RPDOs it may hold back */
    int32_t n_hold;
    uint32_t hold_id[SA_MAX_TPDO];
    int32_t hold_len[SA_MAX_TPDO];        /* data bytes */
    int32_t hold_cw_off[SA_MAX_TPDO][2];  /* data offset of each axis's controlword (U16), -1: none */
    int32_t hold_cw[SA_MAX_TPDO][2];      /* the controlword in force */
    int64_t hold_window_us[SA_MAX_TPDO];  /* 0x1007, 0: none */
    int64_t last_sync_us;                 /* the drives' clock at the last SYNC [µs], -1: none */
    /* what came */
    int32_t n_rx;
    int32_t more;                /* frames still queued after SA_MAX_RX */
    int32_t malformed;           /* datagrams that were not a frame (skipped), running count */
    sa_frame rx[SA_MAX_RX];
    double rx_ts[SA_MAX_RX];
    double t_read;               /* when the first of them was read */
    int32_t sync_at;             /* rx index of the SYNC, -1: none came */
    /* the answer, if answered */
    int32_t answered;
    int64_t latch_us;
    int32_t enc_x, enc_y;
    double t_sent;
    int32_t tx_errno[SA_MAX_TX]; /* 0, EAGAIN (that peer's queue was full) or why the send failed */
    /* the FMU: stepped here after the answer while fmu_armed (GantryFMU's component and functions) */
    int32_t fmu_armed;
    int32_t n_out;               /* real outputs: x, y, vx, vy (, force_x, force_y) */
    void *fmu;
    fmi2_set_real set_real;
    fmi2_get_real get_real;
    fmi2_get_integer get_integer;
    fmi2_do_step do_step;
    uint32_t vr_in[4], vr_enc[2], vr_out[6];
    double fmu_time;             /* GantryFMU.time: the FMU's communication point [s] */
    int64_t k;                   /* the cycle the coming SYNC opens */
    double grid_s, period_s, creep_s;  /* Plant._grid_s before this SYNC, the period, GRID_CREEP_S */
    int32_t target[2];           /* each axis's target torque in force [per mille] */
    int32_t torque_offset[2], torque_max[2];  /* 0x60B2, 0x6072 */
    double volts_per_code[2];    /* the FMU's volts per per-mille of torque demand */
    double disturbance[2];       /* d_x, d_y [V] from this SYNC on */
    int32_t hold_tq_off[SA_MAX_TPDO][2];  /* data offset of each axis's target torque (I16), -1: none */
    int32_t hold_axis[SA_MAX_TPDO][2];    /* the gantry axis of each, -1: none */
    /* bit 2: it stepped the FMU after the answer, bit 0: exactly to the SYNC, bit 1: ahead;
     * fmu_status > 1: a step failed */
    int32_t stepped;
    int32_t fmu_status;
    int32_t exact_enc[2], ahead_enc[2];
    double exact_out[6], ahead_out[6];
    double inputs[4];            /* u_x, u_y, d_x, d_y of the step ahead */
    double grid_after;           /* Plant._grid_s after this SYNC */
    int64_t ahead_due_us, ahead_h_us;
} sa_state;

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

/* One datagram into s->rx[i]: 1 a frame, 0 nothing queued, -errno on failure. */
static int read_one(sa_state *s, int i)
{
    for (;;) {
        char control[CMSG_SPACE(sizeof(struct timespec))];
        struct iovec iov = {.iov_base = &s->rx[i], .iov_len = SA_MTU};
        struct msghdr mh = {.msg_iov = &iov, .msg_iovlen = 1, .msg_control = control,
                            .msg_controllen = sizeof control};
        ssize_t n = recvmsg(s->rx_fd, &mh, MSG_DONTWAIT);
        if (n < 0)
            return (errno == EAGAIN || errno == EWOULDBLOCK) ? 0 : -errno;
        sa_frame *f = &s->rx[i];
        int remote = (f->can_id & CAN_RTR_FLAG) != 0;
        int fd = (f->flags & CANFD_FDF) != 0;
        if (n < SA_HEADER || (mh.msg_flags & MSG_TRUNC) || n != SA_HEADER + (remote ? 0 : f->len)
            || f->len > (fd ? 64 : 8)) {
            s->malformed++;
            continue;
        }
        if (fd && !s->fd_ok)
            continue;
        double stamp = -1.0;
        for (struct cmsghdr *c = CMSG_FIRSTHDR(&mh); c; c = CMSG_NXTHDR(&mh, c)) {
            if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS) {
                struct timespec ts;
                memcpy(&ts, CMSG_DATA(c), sizeof ts);
                stamp = (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
            }
        }
        s->rx_ts[i] = stamp >= 0 ? stamp : now_s();
        return 1;
    }
}

static int is_sync(const sa_frame *f)
{
    return (f->can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)) == 0 && f->can_id == SYNC_ID;
}

static void put_le32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

/* Whether the RPDO in rx[i] may wait for the SYNC (see the head of this file). */
static int holds(const sa_state *s, int i)
{
    const sa_frame *f = &s->rx[i];
    if (!s->armed || (f->can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)))
        return 0;
    for (int r = 0; r < s->n_hold; r++) {
        if (f->can_id != s->hold_id[r])
            continue;
        if (f->len != s->hold_len[r])  /* an FD frame's padding included */
            return 0;
        for (int a = 0; a < 2; a++) {
            int off = s->hold_cw_off[r][a];
            if (off >= 0 && (f->data[off] | f->data[off + 1] << 8) != s->hold_cw[r][a])
                return 0;
        }
        if (s->hold_window_us[r] && s->last_sync_us >= 0
            && (int64_t)(s->rx_ts[i] * 1e6) - s->last_sync_us > s->hold_window_us[r])
            return 0;
        return 1;
    }
    return 0;
}

/* The armed answer to the SYNC in rx[i], if it may be given here: 1 sent, 0 left to Python. */
static int answer(sa_state *s, int i)
{
    const sa_frame *f = &s->rx[i];
    double ts = s->rx_ts[i];
    if (s->at[AT_EXPECT_COUNTER] >= 0 && (f->len != 1 || f->data[0] != (uint8_t)s->at[AT_EXPECT_COUNTER]))
        return 0;
    if ((int64_t)(ts * 1e6) > s->at[AT_CHECK_AT_US])  /* the drive's monitors are Python's */
        return 0;
    int64_t latch_us = (int64_t)nearbyint(ts * 1e6) - s->at[AT_T0_US];  /* Python's round(): half to even */
    int64_t gap = latch_us - s->at[AT_LAST_LATCH_US];
    if (gap <= 0 || gap >= s->max_gap_us || latch_us - s->at[AT_DUE_US] > s->period_us)
        return 0;
    int32_t enc_x = (int32_t)s->at[AT_ENC_X], enc_y = (int32_t)s->at[AT_ENC_Y];
    double e = (double)(latch_us - s->at[AT_DUE_US]) * 1e-6;
    if (e != 0) {  /* Plant._extrapolated */
        double h = (double)s->at[AT_H_US] * 1e-6;
        double ax = (s->spec[2] - s->spec[4]) / h, ay = (s->spec[3] - s->spec[5]) / h;
        double x = s->spec[0] + (s->spec[2] + 0.5 * ax * e) * e;
        double y = s->spec[1] + (s->spec[3] + 0.5 * ay * e) * e;
        enc_x = (int32_t)floor(x / s->resolution + 0.5);
        enc_y = (int32_t)floor(y / s->resolution + 0.5);
    }
    for (int i = 0; i < s->n_tpdo; i++) {
        uint8_t *d = s->tpdo[i].data;
        if (s->pos_off[i][0] >= 0)
            put_le32(d + s->pos_off[i][0], (uint32_t)enc_x);
        if (s->pos_off[i][1] >= 0)
            put_le32(d + s->pos_off[i][1], (uint32_t)enc_y);
        if (s->stamp_off[i] >= 0)
            put_le32(d + s->stamp_off[i], (uint32_t)latch_us);
        if (s->echo_off[i] >= 0)
            d[s->echo_off[i]] = (uint8_t)s->at[AT_ECHO];
        for (int p = 0; p < s->n_tx; p++) {
            if (send(s->tx_fd[p], &s->tpdo[i], (size_t)s->tpdo_size[i], MSG_DONTWAIT) < 0 && !s->tx_errno[p])
                s->tx_errno[p] = errno;
        }
    }
    s->t_sent = now_s();
    s->latch_us = latch_us;
    s->enc_x = enc_x;
    s->enc_y = enc_y;
    return 1;
}

static int read_outputs(sa_state *s, int32_t enc[2], double out[6])
{
    int st = s->get_integer(s->fmu, s->vr_enc, 2, enc);
    int st2 = s->get_real(s->fmu, s->vr_out, (size_t)s->n_out, out);
    return st > st2 ? st : st2;
}

static int16_t get_le16(const uint8_t *p)
{
    return (int16_t)(uint16_t)(p[0] | p[1] << 8);
}

/* After the answer to the SYNC in rx[i]: the FMU as Plant.on_sync and Plant._step_ahead step it. */
static void step_fmu(sa_state *s, int i)
{
    int st;
    s->stepped = 4;
    int64_t fmu_us = s->at[AT_DUE_US];
    if (s->latch_us > fmu_us) {  /* 1: exactly to the SYNC, with the inputs in force */
        double h = (double)(s->latch_us - fmu_us) * 1e-6;
        if ((st = s->do_step(s->fmu, s->fmu_time, h, 1)) > 1 || (st = read_outputs(s, s->exact_enc, s->exact_out)) > 1) {
            s->fmu_status = st;
            return;
        }
        s->fmu_time += h;
        fmu_us = s->latch_us;
        s->stepped |= 1;
    }
    int64_t target[2] = {s->target[0], s->target[1]};
    for (int j = 0; j < i; j++) {  /* 3: the RPDOs held for this SYNC, in order (the last counts) */
        for (int r = 0; r < s->n_hold; r++) {
            if (s->rx[j].can_id != s->hold_id[r])
                continue;
            for (int a = 0; a < 2; a++)
                if (s->hold_axis[r][a] >= 0)
                    target[s->hold_axis[r][a]] = get_le16(s->rx[j].data + s->hold_tq_off[r][a]);
        }
    }
    for (int a = 0; a < 2; a++) {  /* DriveNode.applied_torque, then the power stage */
        int64_t demand = target[a] + s->torque_offset[a], limit = s->torque_max[a];
        int64_t applied = demand > limit ? limit : demand < -limit ? -limit : demand;
        s->inputs[a] = (double)applied * s->volts_per_code[a];
        s->inputs[2 + a] = s->disturbance[a];
    }
    double grid = s->rx_ts[i] - (double)s->k * s->period_s;  /* Plant.on_sync's grid */
    double g = s->grid_s + s->creep_s;
    s->grid_after = grid < g ? grid : g;
    double due_s = s->grid_after + (double)(s->k + 1) * s->period_s;  /* Plant._step_ahead */
    int64_t due_us = (int64_t)nearbyint(due_s * 1e6) - s->at[AT_T0_US];
    int64_t h_us = due_us - fmu_us;
    if (!(0 < h_us && h_us <= 2 * s->period_us))
        return;
    double h = (double)h_us * 1e-6;
    if ((st = s->set_real(s->fmu, s->vr_in, 4, s->inputs)) > 1 || (st = s->do_step(s->fmu, s->fmu_time, h, 1)) > 1
        || (st = read_outputs(s, s->ahead_enc, s->ahead_out)) > 1) {
        s->fmu_status = st;
        return;
    }
    s->fmu_time += h;
    s->ahead_due_us = due_us;
    s->ahead_h_us = h_us;
    s->stepped |= 2;
}

/* Block until a datagram is queued on fd or `left` seconds have passed: 0, or -errno (EINTR: a
 * signal, Ctrl-C, goes back to Python, which handles it). */
static int block(int fd, double left)
{
    struct timespec ts = {.tv_sec = (time_t)left, .tv_nsec = (long)((left - (double)(time_t)left) * 1e9)};
    struct pollfd p = {.fd = fd, .events = POLLIN};
    return ppoll(&p, 1, &ts, NULL) < 0 ? -errno : 0;
}

/* Frames that came, in s->rx[0 .. n_rx-1]: 0 none by block_until, -errno on failure. A SYNC
 * (rx[sync_at]) comes after the RPDOs held back for it and with what was queued behind it; it
 * is answered (s->answered) only when no newer SYNC is among them. t_read: when the SYNC was
 * read, else the first frame. */
int sa_wait(sa_state *s)
{
    int n = 0;
    s->n_rx = s->more = s->answered = s->stepped = s->fmu_status = 0;
    s->sync_at = -1;
    memset(s->tx_errno, 0, sizeof s->tx_errno);
    for (;;) {
        int got = read_one(s, n);
        if (got < 0)
            return got;
        if (got) {
            if (n == 0)
                s->t_read = now_s();
            if (n + 1 < SA_MAX_RX && !is_sync(&s->rx[n]) && holds(s, n)) {
                n++;  /* held back: wait on for the SYNC */
                continue;
            }
            n++;
            break;
        }
        double now = now_s();
        if (now >= s->wake_at && now < s->poll_until)
            continue;
        double until = now < s->wake_at ? s->wake_at : s->block_until;
        if (now >= until) {
            s->n_rx = n;
            return n;
        }
        int rc = block(s->rx_fd, until - now);
        if (rc)
            return rc;
    }
    s->n_rx = n;
    if (!is_sync(&s->rx[n - 1]))
        return n;
    s->t_read = now_s();
    s->sync_at = n - 1;
    int newer = 0;
    while (s->n_rx < SA_MAX_RX) {
        int got = read_one(s, s->n_rx);
        if (got < 0)
            return got;
        if (!got)
            break;
        newer |= is_sync(&s->rx[s->n_rx]);
        s->n_rx++;
    }
    if (s->n_rx == SA_MAX_RX)
        s->more = 1;
    if (s->armed && !newer && !s->more)
        s->answered = answer(s, s->sync_at);
    if (s->answered && s->fmu_armed)
        step_fmu(s, s->sync_at);
    s->armed = s->fmu_armed = 0;
    return s->n_rx;
}

int sa_size(void)
{
    return (int)sizeof(sa_state);
}
