/* The receive time of a datagram or CAN frame read with recvmsg(): the kernel's SO_TIMESTAMPNS
 * stamp (CLOCK_REALTIME), or now where the socket gave none. Shared by the socket transports of
 * canio (socketcan.c, udp_multicast.c). */
#ifndef HIL_SOCKSTAMP_H
#define HIL_SOCKSTAMP_H

#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#define SOCKSTAMP_CONTROL CMSG_SPACE(sizeof(struct timespec))

static inline int64_t sockstamp_ns(struct msghdr *mh)
{
    for (struct cmsghdr *c = CMSG_FIRSTHDR(mh); c; c = CMSG_NXTHDR(mh, c)) {
        if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS) {
            struct timespec ts;
            memcpy(&ts, CMSG_DATA(c), sizeof ts);
            return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
        }
    }
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

#endif
