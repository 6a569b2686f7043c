/* The consumer's side of hil_ring (ring.h), for Python. */
#include "ring.h"

int ring_header_size(void) { return (int)sizeof(hil_ring); }

void ring_init(hil_ring *r, uint64_t capacity, uint64_t size)
{
    atomic_store(&r->head, 0);
    atomic_store(&r->tail, 0);
    atomic_store(&r->lost, 0);
    r->capacity = capacity;
    r->size = size;
}

/* Copy up to `max` entries into `out`, oldest first; returns how many. */
uint64_t ring_read(hil_ring *r, unsigned char *out, uint64_t max)
{
    uint64_t tail = atomic_load_explicit(&r->tail, memory_order_relaxed);
    uint64_t head = atomic_load_explicit(&r->head, memory_order_acquire);
    uint64_t n = head - tail;
    if (n > max)
        n = max;
    for (uint64_t i = 0; i < n; i++)
        memcpy(out + i * r->size, r->data + ((tail + i) % r->capacity) * r->size, r->size);
    atomic_store_explicit(&r->tail, tail + n, memory_order_release);
    return n;
}

uint64_t ring_lost(hil_ring *r) { return atomic_load(&r->lost); }
