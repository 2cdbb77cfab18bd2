/* Little-endian fields of protocol v1 (docs/protocol.md section 1), independent of the host's byte order. */
#ifndef TM_WIRE_H
#define TM_WIRE_H

#include <stdint.h>
#include <string.h>

static inline uint16_t rd_u16(const uint8_t *p) { return (uint16_t)(p[0] | (uint16_t)(p[1] << 8)); }

static inline uint32_t rd_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static inline uint64_t rd_u64(const uint8_t *p) { return (uint64_t)rd_u32(p) | ((uint64_t)rd_u32(p + 4) << 32); }

static inline double rd_f64(const uint8_t *p) {
    uint64_t bits = rd_u64(p);
    double v;
    memcpy(&v, &bits, sizeof v);
    return v;
}

static inline void wr_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static inline void wr_u32(uint8_t *p, uint32_t v) {
    for (int i = 0; i < 4; i++) p[i] = (uint8_t)((v >> (8 * i)) & 0xFFu);
}

static inline void wr_u64(uint8_t *p, uint64_t v) {
    wr_u32(p, (uint32_t)(v & 0xFFFFFFFFu));
    wr_u32(p + 4, (uint32_t)(v >> 32));
}

static inline void wr_f64(uint8_t *p, double v) {
    uint64_t bits;
    memcpy(&bits, &v, sizeof bits);
    wr_u64(p, bits);
}

/* Copy n doubles from the wire into an array (and back). */
static inline void rd_f64s(double *dst, const uint8_t *src, size_t n) {
    for (size_t i = 0; i < n; i++) dst[i] = rd_f64(src + 8 * i);
}

static inline void wr_f64s(uint8_t *dst, const double *src, size_t n) {
    for (size_t i = 0; i < n; i++) wr_f64(dst + 8 * i, src[i]);
}

#endif
