/* canio (canio.h) over a SocketCAN raw socket: a vcan or a real CAN interface, for a loop in C
 * on the socket python-can opened (its filters and options stay as python-can set them).
 *
 * Frames are Linux's struct can_frame (CAN_MTU 16) or struct canfd_frame (CANFD_MTU 72); the
 * receive time stamp is the kernel's (SO_TIMESTAMPNS, CLOCK_REALTIME).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <poll.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#include "canio.h"
#include "sockio.h"

#define CAN_MTU 16
#define CANFD_MTU 72

typedef struct {
    int fd;
    int fd_frames;  /* the socket has CAN_RAW_FD_FRAMES: it may carry FD frames */
    uint64_t lost;  /* sends the kernel refused for a full transmit queue */
} sc_io;

sc_io *sc_open(int fd, int fd_frames)
{
    sc_io *s = calloc(1, sizeof *s);
    if (!s)
        return NULL;
    s->fd = fd;
    s->fd_frames = fd_frames;
    int one = 1;
    setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one);
    return s;
}

void sc_free(sc_io *s) { free(s); }

uint64_t sc_lost(sc_io *s) { return s->lost; }

int sc_send(void *ctx, const canio_frame *f, int64_t timeout_ns)
{
    sc_io *s = ctx;
    uint8_t buf[CANFD_MTU];
    memset(buf, 0, sizeof buf);
    memcpy(buf, &f->can_id, 4);
    buf[4] = f->len;
    int fd = (f->flags & CANIO_FD_FDF) != 0;
    size_t size = CAN_MTU;
    if (fd) {
        buf[5] = f->flags & (CANIO_FD_BRS | CANIO_FD_ESI);
        size = CANFD_MTU;
    }
    if (!(f->can_id & CANIO_RTR_FLAG))
        memcpy(buf + 8, f->data, f->len);
    int r = sock_send(s->fd, buf, size, NULL, 0, timeout_ns);
    if (r == 1)
        s->lost++;
    return r;
}

int sc_recv(void *ctx, canio_frame *f, int64_t timeout_ns)
{
    sc_io *s = ctx;
    for (;;) {
        uint8_t buf[CANFD_MTU];
        char control[SOCKSTAMP_CONTROL];
        struct iovec iov = {.iov_base = buf, .iov_len = sizeof buf};
        struct msghdr mh = {.msg_iov = &iov, .msg_iovlen = 1, .msg_control = control,
                            .msg_controllen = sizeof control};
        ssize_t n = recvmsg(s->fd, &mh, MSG_DONTWAIT);
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0 && errno == EAGAIN) {
            if (timeout_ns == 0)
                return 0;
            struct pollfd p = {.fd = s->fd, .events = POLLIN};
            struct timespec ts = {.tv_sec = timeout_ns / 1000000000, .tv_nsec = timeout_ns % 1000000000};
            int r = ppoll(&p, 1, timeout_ns < 0 ? NULL : &ts, NULL);
            if (r < 0 && errno != EINTR)
                return -errno;
            if (r == 0)
                return 0;
            timeout_ns = 0;  /* readable now: one more try, no second wait */
            continue;
        }
        if (n < 0)
            return -errno;
        if (n != CAN_MTU && n != CANFD_MTU)
            continue;
        memcpy(&f->can_id, buf, 4);
        f->len = buf[4];
        f->flags = n == CANFD_MTU ? (uint8_t)(CANIO_FD_FDF | (buf[5] & (CANIO_FD_BRS | CANIO_FD_ESI))) : 0;
        if (f->len > (n == CANFD_MTU ? 64 : 8))
            continue;
        f->lost = 0;
        memcpy(f->data, buf + 8, f->len);
        f->stamp_ns = sockstamp_ns(&mh);
        return 1;
    }
}

int sc_recv_batch(void *ctx, canio_frame *f, int max, int64_t timeout_ns)
{
    int r = sc_recv(ctx, &f[0], timeout_ns);
    if (r <= 0)
        return r;
    int n = 1;
    while (n < max && (r = sc_recv(ctx, &f[n], 0)) == 1)
        n++;
    return r < 0 ? r : n;
}
