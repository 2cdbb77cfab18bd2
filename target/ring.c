#include "ring.h"

#include <stdlib.h>
#include <string.h>

int ring_init(ring_t *r, size_t capacity, uint32_t block_samples) {
    size_t cap = 1;
    while (cap < capacity) cap <<= 1;
    memset(r, 0, sizeof *r);
    r->slots = calloc(cap, sizeof *r->slots);
    r->storage = calloc(cap * block_samples * 4u, sizeof(double)); /* calloc: touched by the kernel on first use */
    if (!r->slots || !r->storage) {
        ring_free(r);
        return -1;
    }
    memset(r->storage, 0, cap * block_samples * 4u * sizeof(double)); /* fault the pages in now, not in the loop */
    for (size_t i = 0; i < cap; i++) {
        double *base = r->storage + i * block_samples * 4u;
        r->slots[i].r_m = base;
        r->slots[i].y_m = base + block_samples;
        r->slots[i].u_V = base + 2u * block_samples;
        r->slots[i].d_V = base + 3u * block_samples;
    }
    r->capacity = cap;
    r->block_samples = block_samples;
    atomic_init(&r->head, 0);
    atomic_init(&r->tail, 0);
    return 0;
}

void ring_free(ring_t *r) {
    free(r->slots);
    free(r->storage);
    r->slots = NULL;
    r->storage = NULL;
}

void ring_reset(ring_t *r) {
    atomic_store(&r->head, 0);
    atomic_store(&r->tail, 0);
}
