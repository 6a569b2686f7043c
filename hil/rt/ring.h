/* A single-producer, single-consumer ring of fixed-size entries: how a loop in C hands its
 * records to Python without ever waiting for it (hil/rt/ring.py).
 *
 * The loop pushes; Python reads through ring_read() (C11 acquire/release on the two indexes).
 * A full ring does not block the loop: the entry is counted in `lost` and dropped.
 */
#ifndef HIL_RING_H
#define HIL_RING_H

#include <stdatomic.h>
#include <stdint.h>
#include <string.h>

typedef struct {
    _Atomic uint64_t head;   /* entries pushed */
    char pad0[56];
    _Atomic uint64_t tail;   /* entries read */
    char pad1[56];
    uint64_t capacity;       /* entries */
    uint64_t size;           /* bytes per entry */
    _Atomic uint64_t lost;   /* entries dropped because the ring was full */
    char pad2[40];
    unsigned char data[];    /* capacity * size bytes */
} hil_ring;

#define HIL_RING_HEADER 192

static inline int ring_push(hil_ring *r, const void *entry)
{
    uint64_t head = atomic_load_explicit(&r->head, memory_order_relaxed);
    uint64_t tail = atomic_load_explicit(&r->tail, memory_order_acquire);
    if (head - tail >= r->capacity) {
        atomic_fetch_add_explicit(&r->lost, 1, memory_order_relaxed);
        return 0;
    }
    memcpy(r->data + (head % r->capacity) * r->size, entry, r->size);
    atomic_store_explicit(&r->head, head + 1, memory_order_release);
    return 1;
}

#endif
