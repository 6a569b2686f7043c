/* canio (canio.h) over python-can's udp_multicast bus: for a loop in C, on the socket python-can
 * opened and joined to the group (its options stay as python-can set them; hil.can.bus opens it
 * only inside a private network namespace).
 *
 * Each datagram is one frame as python-can's udp_multicast/utils.py packs it: a msgpack map of
 * timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel, dlc, data,
 * is_fd, bitrate_switch, error_state_indicator. A member of the group also receives what it sent
 * (multicast loopback); this side drops the echo of each of its own datagrams, as a SocketCAN
 * socket does not see its own frames.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <poll.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#include "canio.h"
#include "clocks.h"
#include "sockio.h"

#define UC_MAX_DATAGRAM 4096  /* python-can's receive buffer (max_buffer) */
#define UC_OWN 64             /* own datagrams whose echo has not come back yet */
#define UC_OWN_SIZE 192       /* the longest packed frame (64 data bytes) is about 190 bytes */

typedef struct {
    uint16_t len;
    uint8_t used;
    uint8_t bytes[UC_OWN_SIZE];
} uc_sent;

typedef struct {
    int fd;
    int fd_frames;                /* FD frames may be sent and received (python-can's fd=True) */
    struct sockaddr_storage dest; /* the group and port */
    socklen_t dest_len;
    uc_sent own[UC_OWN];
    int next_own;
    uint64_t lost, malformed, echoes;
} uc_io;

uc_io *uc_open(int fd, const char *group, int port, int fd_frames)
{
    uc_io *u = calloc(1, sizeof *u);
    if (!u)
        return NULL;
    u->fd = fd;
    u->fd_frames = fd_frames;
    struct sockaddr_in *v4 = (struct sockaddr_in *)&u->dest;
    struct sockaddr_in6 *v6 = (struct sockaddr_in6 *)&u->dest;
    if (inet_pton(AF_INET, group, &v4->sin_addr) == 1) {
        v4->sin_family = AF_INET;
        v4->sin_port = htons((uint16_t)port);
        u->dest_len = sizeof *v4;
    } else if (inet_pton(AF_INET6, group, &v6->sin6_addr) == 1) {
        v6->sin6_family = AF_INET6;
        v6->sin6_port = htons((uint16_t)port);
        u->dest_len = sizeof *v6;
    } else {
        free(u);
        return NULL;
    }
    int one = 1;
    setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one);
    return u;
}

void uc_free(uc_io *u) { free(u); }

/* Datagrams lost on send (a full socket buffer), received ones that were no packed frame, and
 * echoes of this side's own datagrams dropped. */
void uc_counts(uc_io *u, uint64_t out[3])
{
    out[0] = u->lost;
    out[1] = u->malformed;
    out[2] = u->echoes;
}

/* -- msgpack, the subset python-can's packb writes ------------------------------------------ */

static uint8_t *put_key(uint8_t *q, const char *key)
{
    size_t n = strlen(key);
    *q++ = (uint8_t)(0xa0 | n);  /* fixstr: every key is shorter than 32 bytes */
    memcpy(q, key, n);
    return q + n;
}

static uint8_t *put_bool(uint8_t *q, const char *key, int v)
{
    q = put_key(q, key);
    *q++ = v ? 0xc3 : 0xc2;
    return q;
}

static uint8_t *put_uint(uint8_t *q, const char *key, uint32_t v)
{
    q = put_key(q, key);
    if (v < 0x80) {
        *q++ = (uint8_t)v;
    } else if (v <= 0xff) {
        *q++ = 0xcc;
        *q++ = (uint8_t)v;
    } else if (v <= 0xffff) {
        *q++ = 0xcd;
        *q++ = (uint8_t)(v >> 8);
        *q++ = (uint8_t)v;
    } else {
        *q++ = 0xce;
        for (int s = 24; s >= 0; s -= 8)
            *q++ = (uint8_t)(v >> s);
    }
    return q;
}

static int pack(const canio_frame *f, double timestamp, uint8_t *out)
{
    int rtr = (f->can_id & CANIO_RTR_FLAG) != 0, fd = (f->flags & CANIO_FD_FDF) != 0;
    uint8_t *q = out;
    *q++ = 0x8b;  /* a map of 11 entries, in python-can's order */
    q = put_key(q, "timestamp");
    *q++ = 0xcb;  /* float 64, big-endian */
    uint64_t bits;
    memcpy(&bits, &timestamp, 8);
    for (int s = 56; s >= 0; s -= 8)
        *q++ = (uint8_t)(bits >> s);
    q = put_uint(q, "arbitration_id", f->can_id & CANIO_EFF_MASK);
    q = put_bool(q, "is_extended_id", (f->can_id & CANIO_EFF_FLAG) != 0);
    q = put_bool(q, "is_remote_frame", rtr);
    q = put_bool(q, "is_error_frame", (f->can_id & CANIO_ERR_FLAG) != 0);
    q = put_key(q, "channel");
    *q++ = 0xc0;  /* None */
    q = put_uint(q, "dlc", f->len);
    q = put_key(q, "data");
    int n = rtr ? 0 : f->len;
    *q++ = 0xc4;  /* bin 8 */
    *q++ = (uint8_t)n;
    memcpy(q, f->data, (size_t)n);
    q += n;
    q = put_bool(q, "is_fd", fd);
    q = put_bool(q, "bitrate_switch", fd && (f->flags & CANIO_FD_BRS));
    q = put_bool(q, "error_state_indicator", fd && (f->flags & CANIO_FD_ESI));
    return (int)(q - out);
}

typedef struct {
    const uint8_t *p, *end;
} reader;

static int need(reader *r, size_t n) { return (size_t)(r->end - r->p) >= n; }

static uint64_t be(const uint8_t *p, int n)
{
    uint64_t v = 0;
    for (int i = 0; i < n; i++)
        v = v << 8 | p[i];
    return v;
}

enum { V_NIL, V_BOOL, V_INT, V_FLOAT, V_BYTES, V_STR };

typedef struct {
    int type;
    int64_t i;
    const uint8_t *bytes;
    size_t n;
} value;

/* One value of the types a packed frame has; 0 for anything else. */
static int read_value(reader *r, value *v)
{
    if (!need(r, 1))
        return 0;
    uint8_t t = *r->p++;
    v->type = V_INT;
    if (t <= 0x7f) {
        v->i = t;
    } else if (t >= 0xe0) {
        v->i = (int8_t)t;
    } else if (t == 0xc0) {
        v->type = V_NIL;
    } else if (t == 0xc2 || t == 0xc3) {
        v->type = V_BOOL;
        v->i = t == 0xc3;
    } else if (t >= 0xcc && t <= 0xd3) {  /* uint 8..64 (0xcc..0xcf), int 8..64 (0xd0..0xd3) */
        int n = 1 << ((t - 0xcc) & 3);
        if (!need(r, (size_t)n))
            return 0;
        uint64_t u = be(r->p, n);
        v->i = t <= 0xcf || n == 8 ? (int64_t)u : (int64_t)(u << (64 - 8 * n)) >> (64 - 8 * n);
        r->p += n;
    } else if (t == 0xca || t == 0xcb) {  /* float 32, 64: only skipped (the time stamp) */
        size_t n = t == 0xca ? 4 : 8;
        if (!need(r, n))
            return 0;
        v->type = V_FLOAT;
        r->p += n;
    } else if (t == 0xc4 || t == 0xc5 || (t & 0xe0) == 0xa0 || t == 0xd9 || t == 0xda) {
        size_t n;
        if ((t & 0xe0) == 0xa0) {
            n = t & 0x1f;
        } else if (t == 0xc4 || t == 0xd9) {
            if (!need(r, 1))
                return 0;
            n = *r->p++;
        } else {
            if (!need(r, 2))
                return 0;
            n = (size_t)be(r->p, 2);
            r->p += 2;
        }
        if (!need(r, n))
            return 0;
        v->type = t == 0xc4 || t == 0xc5 ? V_BYTES : V_STR;  /* bin (the data), str (a key, the channel) */
        v->bytes = r->p;
        v->n = n;
        r->p += n;
    } else {
        return 0;
    }
    return 1;
}

static int key_is(const uint8_t *s, size_t n, const char *key) { return strlen(key) == n && !memcmp(s, key, n); }

/* A packed frame into *f: 1, or 0 where the datagram is none. */
static int unpack(const uint8_t *buf, size_t size, canio_frame *f)
{
    reader r = {buf, buf + size};
    if (!need(&r, 1))
        return 0;
    size_t entries;
    uint8_t t = *r.p++;
    if ((t & 0xf0) == 0x80) {
        entries = t & 0x0f;
    } else if (t == 0xde && need(&r, 2)) {
        entries = (size_t)be(r.p, 2);
        r.p += 2;
    } else {
        return 0;
    }
    int64_t id = -1, dlc = -1;
    int ext = 0, rtr = 0, err = 0, fd = 0, brs = 0, esi = 0;
    const uint8_t *data = NULL;
    size_t n_data = 0;
    for (size_t e = 0; e < entries; e++) {
        value key = {V_NIL, 0, NULL, 0}, v = {V_NIL, 0, NULL, 0};
        if (!read_value(&r, &key) || key.type != V_STR || !read_value(&r, &v))
            return 0;
        const uint8_t *k = key.bytes;
        size_t kn = key.n;
        int flag = v.type == V_BOOL && v.i;
        if (key_is(k, kn, "arbitration_id") && v.type == V_INT)
            id = v.i;
        else if (key_is(k, kn, "dlc") && v.type == V_INT)
            dlc = v.i;
        else if (key_is(k, kn, "data") && (v.type == V_BYTES || v.type == V_STR))
            data = v.bytes, n_data = v.n;
        else if (key_is(k, kn, "is_extended_id"))
            ext = flag;
        else if (key_is(k, kn, "is_remote_frame"))
            rtr = flag;
        else if (key_is(k, kn, "is_error_frame"))
            err = flag;
        else if (key_is(k, kn, "is_fd"))
            fd = flag;
        else if (key_is(k, kn, "bitrate_switch"))
            brs = flag;
        else if (key_is(k, kn, "error_state_indicator"))
            esi = flag;
    }
    if (id < 0 || id > (ext ? CANIO_EFF_MASK : CANIO_SFF_MASK) || n_data > (fd ? 64u : 8u))
        return 0;
    if (dlc < 0)
        dlc = (int64_t)n_data;
    if (!rtr && dlc != (int64_t)n_data)
        return 0;
    if (rtr && dlc > 8)
        return 0;
    f->can_id = (uint32_t)id | (ext ? CANIO_EFF_FLAG : 0) | (rtr ? CANIO_RTR_FLAG : 0) | (err ? CANIO_ERR_FLAG : 0);
    f->len = (uint8_t)dlc;
    f->flags = fd ? (uint8_t)(CANIO_FD_FDF | (brs ? CANIO_FD_BRS : 0) | (esi ? CANIO_FD_ESI : 0)) : 0;
    f->lost = 0;
    memset(f->data, 0, sizeof f->data);
    if (data)
        memcpy(f->data, data, n_data);
    return 1;
}

/* -- the transport ------------------------------------------------------------------------ */


static int own_echo(uc_io *u, const uint8_t *buf, size_t n)
{
    for (int i = 0; i < UC_OWN; i++) {
        uc_sent *s = &u->own[i];
        if (s->used && s->len == n && !memcmp(s->bytes, buf, n)) {
            s->used = 0;
            return 1;
        }
    }
    return 0;
}

int uc_send(void *ctx, const canio_frame *f, int64_t timeout_ns)
{
    uc_io *u = ctx;
    if ((f->flags & CANIO_FD_FDF) && !u->fd_frames)
        return -EINVAL;
    if (f->len > ((f->flags & CANIO_FD_FDF) ? 64 : 8))
        return -EINVAL;
    /* the send time: it also tells this side's datagrams from a member's identical frame */
    double stamp = real_s();
    uc_sent *own = &u->own[u->next_own];
    own->used = 0;  /* the oldest slot: an echo not back by now is not coming */
    int size = pack(f, stamp, own->bytes);
    int r = sock_send(u->fd, own->bytes, (size_t)size, (struct sockaddr *)&u->dest, u->dest_len, timeout_ns);
    if (r == 0) {
        own->len = (uint16_t)size;
        own->used = 1;
        u->next_own = (u->next_own + 1) % UC_OWN;
    } else if (r == 1) {
        u->lost++;
    }
    return r;
}

int uc_recv(void *ctx, canio_frame *f, int64_t timeout_ns)
{
    uc_io *u = ctx;
    /* an echo or a datagram that is no frame does not restart the wait */
    int64_t end = timeout_ns > 0 ? mono_ns() + timeout_ns : 0;
    for (;;) {
        uint8_t buf[UC_MAX_DATAGRAM];
        char control[SOCKSTAMP_CONTROL];
        struct iovec iov = {.iov_base = buf, .iov_len = sizeof buf};
        struct msghdr mh = {.msg_iov = &iov, .msg_iovlen = 1, .msg_control = control,
                            .msg_controllen = sizeof control};
        ssize_t n = recvmsg(u->fd, &mh, MSG_DONTWAIT);
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0 && errno == EAGAIN) {
            int64_t left = timeout_ns < 0 ? -1 : timeout_ns == 0 ? 0 : end - mono_ns();
            if (left == 0 || (timeout_ns > 0 && left <= 0))
                return 0;
            struct pollfd p = {.fd = u->fd, .events = POLLIN};
            struct timespec ts = {.tv_sec = left / 1000000000, .tv_nsec = left % 1000000000};
            int r = ppoll(&p, 1, left < 0 ? NULL : &ts, NULL);
            if (r < 0 && errno != EINTR)
                return -errno;
            if (r == 0)
                return 0;
            continue;
        }
        if (n < 0)
            return -errno;
        if (own_echo(u, buf, (size_t)n)) {
            u->echoes++;
            continue;
        }
        if (!unpack(buf, (size_t)n, f)) {
            u->malformed++;  /* python-can raises on it; a loop in C counts it and reads on */
            continue;
        }
        if ((f->flags & CANIO_FD_FDF) && !u->fd_frames)
            continue;  /* as python-can's bus without FD: not for it */
        f->stamp_ns = sockstamp_ns(&mh);
        return 1;
    }
}

int uc_recv_batch(void *ctx, canio_frame *f, int max, int64_t timeout_ns)
{
    int r = uc_recv(ctx, &f[0], timeout_ns);
    if (r <= 0)
        return r;
    int n = 1;
    while (n < max && (r = uc_recv(ctx, &f[n], 0)) == 1)
        n++;
    return r < 0 ? r : n;
}
