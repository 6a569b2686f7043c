/* The CAN I/O the bench's native code shares: one frame layout, and one interface for every
 * transport a cyclic loop runs on (hostbus.c, socketcan.c).
 *
 * A loop in C (controller_rt/src/cycle.c, plant_fmu/src/cycle.c) gets a `canio` from Python: the
 * transport's context and its functions. It never knows which transport it has, as a python-can
 * caller never does.
 */
#ifndef HIL_CANIO_H
#define HIL_CANIO_H

#include <stdint.h>

#define CANIO_EFF_FLAG 0x80000000u  /* <linux/can.h> */
#define CANIO_RTR_FLAG 0x40000000u
#define CANIO_ERR_FLAG 0x20000000u
#define CANIO_EFF_MASK 0x1FFFFFFFu
#define CANIO_SFF_MASK 0x000007FFu
#define CANIO_FD_BRS 0x01
#define CANIO_FD_ESI 0x02
#define CANIO_FD_FDF 0x04            /* set: a CAN FD frame */

/* One frame: the first 8 bytes are Linux's struct canfd_frame (can_id with its flags, len, flags),
 * then hostbus's own fields where canfd_frame has its reserved bytes and the time stamp. */
typedef struct {
    uint32_t can_id;   /* CAN ID | CANIO_EFF_FLAG | CANIO_RTR_FLAG | CANIO_ERR_FLAG */
    uint8_t len;       /* data bytes: 0..8 classical, an FD length 0..8, 12, .., 64; a remote frame's DLC */
    uint8_t flags;     /* CANIO_FD_* */
    uint16_t lost;     /* hostbus: frames the sender could not deliver to this receiver before this one */
    int64_t stamp_ns;  /* CLOCK_REALTIME ns: when the frame was sent (hostbus) or received (socketcan) */
    uint8_t data[64];
} canio_frame;

#define CANIO_HEADER 16   /* bytes before data[] */

/* send: 0 sent to every receiver that had room, 1 the frame was lost for at least one receiver
 * (counted where the transport counts), <0 -errno. timeout_ns: 0 never wait, > 0 wait up to that
 * long for room, < 0 without a limit.
 * recv: 1 a frame into *f (its stamp set), 0 none within timeout_ns (0: do not wait, < 0: no
 * limit), <0 -errno (-ESHUTDOWN: the transport was closed while waiting). */
typedef int (*canio_send_fn)(void *ctx, const canio_frame *f, int64_t timeout_ns);
typedef int (*canio_recv_fn)(void *ctx, canio_frame *f, int64_t timeout_ns);
/* recv_batch: up to `max` frames, every one queued once the first has come (waiting for it as
 * recv does); returns how many, 0 none within timeout_ns, <0 -errno. */
typedef int (*canio_recv_batch_fn)(void *ctx, canio_frame *f, int max, int64_t timeout_ns);

typedef struct {
    void *ctx;
    canio_send_fn send;
    canio_recv_fn recv;
    canio_recv_batch_fn recv_batch;
} canio;

#endif
