/* A lock-free single-producer single-consumer ring of sample blocks, preallocated: the control
 * loop (producer) fills the block at the head in place and publishes it; the network thread
 * (consumer) sends the block at the tail and releases it. No allocation, no lock, no syscall. */
#ifndef TM_RING_H
#define TM_RING_H

#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>

typedef struct {
    uint32_t k0; /* index of the first sample */
    uint32_t n;  /* samples in the block (1..block_samples) */
    double *r_m, *y_m, *u_V, *d_V;
} sample_block_t;

typedef struct {
    sample_block_t *slots;
    size_t capacity;   /* a power of two */
    uint32_t block_samples;
    double *storage;
    _Atomic size_t head; /* written by the producer: blocks published */
    _Atomic size_t tail; /* written by the consumer: blocks released */
} ring_t;

/* Allocate (and touch) `capacity` (rounded up to a power of two) blocks of `block_samples`. */
int ring_init(ring_t *r, size_t capacity, uint32_t block_samples);
void ring_free(ring_t *r);
/* empty it (only while neither side uses it) */
void ring_reset(ring_t *r);

/* producer: the block to fill next, or NULL if the ring is full */
static inline sample_block_t *ring_producer_slot(ring_t *r) {
    size_t head = atomic_load_explicit(&r->head, memory_order_relaxed);
    size_t tail = atomic_load_explicit(&r->tail, memory_order_acquire);
    if (head - tail >= r->capacity) return NULL;
    return &r->slots[head & (r->capacity - 1)];
}

static inline void ring_publish(ring_t *r) {
    atomic_store_explicit(&r->head, atomic_load_explicit(&r->head, memory_order_relaxed) + 1, memory_order_release);
}

/* consumer: the oldest published block, or NULL */
static inline sample_block_t *ring_consumer_slot(ring_t *r) {
    size_t tail = atomic_load_explicit(&r->tail, memory_order_relaxed);
    size_t head = atomic_load_explicit(&r->head, memory_order_acquire);
    if (tail == head) return NULL;
    return &r->slots[tail & (r->capacity - 1)];
}

static inline void ring_release(ring_t *r) {
    atomic_store_explicit(&r->tail, atomic_load_explicit(&r->tail, memory_order_relaxed) + 1, memory_order_release);
}

#endif
