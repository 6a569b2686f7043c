/* What the socket transports of canio (socketcan.c, udp_multicast.c) share: a send that waits
 * for room in the socket's buffer up to its timeout, and the receive time of what recvmsg() read
 * (the kernel's SO_TIMESTAMPNS stamp, CLOCK_REALTIME). */
#ifndef HIL_SOCKIO_H
#define HIL_SOCKIO_H

#include <errno.h>
#include <poll.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#include "clocks.h"

#define SOCKSTAMP_CONTROL CMSG_SPACE(sizeof(struct timespec))

/* `size` bytes to `dest` (NULL: where the socket is bound or connected to), whole, as canio.h's send: 0 sent, 1 the
 * buffer stayed full for timeout_ns (0: no wait, < 0: no limit; the caller counts the loss),
 * < 0 -errno. */
static inline int sock_send(int fd, const void *buf, size_t size, const struct sockaddr *dest, socklen_t dest_len,
                            int64_t timeout_ns)
{
    int64_t end = 0;
    for (;;) {
        ssize_t n = sendto(fd, buf, size, MSG_DONTWAIT, dest, dest_len);
        if (n == (ssize_t)size)
            return 0;
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0 && (errno == EAGAIN || errno == ENOBUFS) && timeout_ns != 0) {
            int64_t t = mono_ns();
            if (!end)
                end = t + timeout_ns;
            int64_t left = timeout_ns < 0 ? -1 : end - t;
            if (timeout_ns < 0 || left > 0) {
                struct pollfd p = {.fd = fd, .events = POLLOUT};
                struct timespec ts = {.tv_sec = left / 1000000000, .tv_nsec = left % 1000000000};
                ppoll(&p, 1, left < 0 ? NULL : &ts, NULL);
                continue;
            }
        }
        if (n < 0 && (errno == EAGAIN || errno == ENOBUFS))
            return 1;
        return n < 0 ? -errno : -EIO;
    }
}

static inline int64_t sockstamp_ns(struct msghdr *mh)
{
    for (struct cmsghdr *c = CMSG_FIRSTHDR(mh); c; c = CMSG_NXTHDR(mh, c)) {
        if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS) {
            struct timespec ts;
            memcpy(&ts, CMSG_DATA(c), sizeof ts);
            return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
        }
    }
    return real_ns();
}

#endif
