#include "msg.h"

#include <stdio.h>
#include <string.h>

#include "proto.h"
#include "wire.h"

/* --------------------------------------------------------------- reading */

typedef struct {
    const uint8_t *p;
    size_t len;
    size_t pos;
    const char *what;
    char *err;
    size_t errlen;
} reader_t;

static const uint8_t *take(reader_t *r, size_t n) {
    if (n > r->len - r->pos) {
        snprintf(r->err, r->errlen, "%s: payload too short (%zu bytes)", r->what, r->len);
        return NULL;
    }
    const uint8_t *v = r->p + r->pos;
    r->pos += n;
    return v;
}

static int take_str(reader_t *r, wire_str_t *s) {
    const uint8_t *n = take(r, 2);
    if (!n) return 0;
    uint16_t len = rd_u16(n);
    const uint8_t *b = take(r, len);
    if (!b) return 0;
    s->ptr = b;
    s->len = len;
    return 1;
}

static unsigned finish(reader_t *r) {
    if (r->pos != r->len) {
        snprintf(r->err, r->errlen, "%s: %zu unexpected trailing bytes", r->what, r->len - r->pos);
        return ERR_BAD_MESSAGE;
    }
    return ERR_NONE;
}

unsigned msg_decode_hello(const uint8_t *p, size_t len, hello_msg_t *m, char *err, size_t errlen) {
    reader_t r = {p, len, 0, "HELLO", err, errlen};
    const uint8_t *f = take(&r, HELLO_FIXED_BYTES);
    if (!f) return ERR_BAD_MESSAGE;
    m->version = rd_u16(f);
    m->role = f[2];
    m->flags = f[3];
    m->max_payload = rd_u32(f + 4);
    m->Ts_s = rd_f64(f + 8);
    if (!take_str(&r, &m->name) || !take_str(&r, &m->info)) return ERR_BAD_MESSAGE;
    return finish(&r);
}

unsigned msg_decode_start(const uint8_t *p, size_t len, uint32_t *flags, char *err, size_t errlen) {
    reader_t r = {p, len, 0, "START", err, errlen};
    const uint8_t *f = take(&r, START_BYTES);
    if (!f) return ERR_BAD_MESSAGE;
    *flags = rd_u32(f);
    return finish(&r);
}

unsigned msg_decode_heartbeat(const uint8_t *p, size_t len, heartbeat_msg_t *m, char *err, size_t errlen) {
    reader_t r = {p, len, 0, "HEARTBEAT", err, errlen};
    const uint8_t *f = take(&r, HEARTBEAT_BYTES);
    if (!f) return ERR_BAD_MESSAGE;
    m->counter = rd_u32(f);
    m->t_s = rd_f64(f + 4);
    return finish(&r);
}

unsigned msg_decode_reason(const char *what, const uint8_t *p, size_t len, wire_str_t *reason, char *err,
                           size_t errlen) {
    reader_t r = {p, len, 0, what, err, errlen};
    if (!take_str(&r, reason)) return ERR_BAD_MESSAGE;
    return finish(&r);
}

unsigned msg_decode_error(const uint8_t *p, size_t len, uint16_t *code, wire_str_t *text, char *err, size_t errlen) {
    reader_t r = {p, len, 0, "ERROR", err, errlen};
    const uint8_t *f = take(&r, ERROR_FIXED_BYTES);
    if (!f) return ERR_BAD_MESSAGE;
    *code = rd_u16(f);
    if (!take_str(&r, text)) return ERR_BAD_MESSAGE;
    return finish(&r);
}

unsigned msg_check_ready(const uint8_t *p, size_t len, char *err, size_t errlen) {
    reader_t r = {p, len, 0, "READY", err, errlen};
    if (!take(&r, READY_BYTES)) return ERR_BAD_MESSAGE;
    return finish(&r);
}

unsigned msg_check_samples(const uint8_t *p, size_t len, char *err, size_t errlen) {
    if (len < SAMPLES_HEAD_BYTES) {
        snprintf(err, errlen, "SAMPLES: payload too short");
        return ERR_BAD_MESSAGE;
    }
    uint64_t n = rd_u32(p + 4);
    if ((uint64_t)len != SAMPLES_HEAD_BYTES + 8u * SAMPLES_COLUMNS * n) {
        snprintf(err, errlen, "SAMPLES: %zu bytes do not hold %llu samples", len, (unsigned long long)n);
        return ERR_BAD_MESSAGE;
    }
    return ERR_NONE;
}

unsigned msg_check_done(const uint8_t *p, size_t len, char *err, size_t errlen) {
    reader_t r = {p, len, 0, "DONE", err, errlen};
    wire_str_t s;
    if (!take(&r, DONE_FIXED_BYTES) || !take_str(&r, &s)) return ERR_BAD_MESSAGE;
    return finish(&r);
}

/* --------------------------------------------------------------- writing */

/* The longest prefix of s[0..n) of at most PROTO_STR_MAX bytes that ends on a character boundary. */
static size_t str_cut(const char *s, size_t n) {
    if (n <= PROTO_STR_MAX) return n;
    size_t k = PROTO_STR_MAX;
    while (k > 0 && ((unsigned char)s[k] & 0xC0u) == 0x80u) k--; /* s[k] is the first byte left out */
    return k;
}

size_t msg_str_size(size_t n) { return 2 + (n > PROTO_STR_MAX ? PROTO_STR_MAX : n); }

size_t msg_put_str(uint8_t *dst, const char *s, size_t n) {
    size_t k = str_cut(s, n);
    wr_u16(dst, (uint16_t)k);
    memcpy(dst + 2, s, k);
    return 2 + k;
}

size_t msg_hello_size(size_t name_len, size_t info_len) {
    return HELLO_FIXED_BYTES + msg_str_size(name_len) + msg_str_size(info_len);
}

size_t msg_encode_hello(uint8_t *dst, uint16_t version, uint8_t flags, uint32_t max_payload, double Ts_s,
                        const char *name, const char *info) {
    wr_u16(dst, version);
    dst[2] = (uint8_t)ROLE_TARGET;
    dst[3] = flags;
    wr_u32(dst + 4, max_payload);
    wr_f64(dst + 8, Ts_s);
    size_t o = HELLO_FIXED_BYTES;
    o += msg_put_str(dst + o, name, strlen(name));
    o += msg_put_str(dst + o, info, strlen(info));
    return o;
}

size_t msg_encode_ready(uint8_t *dst, uint32_t n, uint32_t nd, uint32_t block_samples, uint32_t load_crc32,
                        double duration_s) {
    wr_u32(dst, n);
    wr_u32(dst + 4, nd);
    wr_u32(dst + 8, block_samples);
    wr_u32(dst + 12, load_crc32);
    wr_f64(dst + 16, duration_s);
    return READY_BYTES;
}

size_t msg_encode_heartbeat(uint8_t *dst, const heartbeat_msg_t *m) {
    wr_u32(dst, m->counter);
    wr_f64(dst + 4, m->t_s);
    return HEARTBEAT_BYTES;
}

size_t msg_done_size(const done_msg_t *m) {
    return DONE_FIXED_BYTES + msg_str_size(strlen(m->reason)) + (m->with_stats ? DONE_STATS_BYTES : 0u);
}

size_t msg_encode_done(uint8_t *dst, const done_msg_t *m) {
    dst[0] = m->status;
    dst[1] = m->cause;
    dst[2] = m->safe_output;
    dst[3] = m->realtime;
    wr_u32(dst + 4, m->n_samples);
    wr_u32(dst + 8, m->deadline_misses);
    wr_u32(dst + 12, m->n_blocks);
    wr_f64(dst + 16, m->output_V);
    wr_f64(dst + 24, m->max_lateness_s);
    wr_f64(dst + 32, m->elapsed_s);
    size_t o = DONE_FIXED_BYTES;
    o += msg_put_str(dst + o, m->reason, strlen(m->reason));
    if (m->with_stats) {
        wr_f64(dst + o, m->p99_lateness_s);
        wr_u32(dst + o + 8, m->late_samples);
        wr_u32(dst + o + 12, m->lateness_count);
        o += DONE_STATS_BYTES;
    }
    return o;
}

size_t msg_error_size(const char *text) { return ERROR_FIXED_BYTES + msg_str_size(strlen(text)); }

size_t msg_encode_error(uint8_t *dst, uint16_t code, const char *text) {
    wr_u16(dst, code);
    return ERROR_FIXED_BYTES + msg_put_str(dst + ERROR_FIXED_BYTES, text, strlen(text));
}

size_t msg_samples_size(uint32_t n) { return SAMPLES_HEAD_BYTES + 8u * SAMPLES_COLUMNS * (size_t)n; }

size_t msg_encode_samples(uint8_t *dst, uint32_t k0, uint32_t n, const double *r, const double *y, const double *u,
                          const double *d) {
    wr_u32(dst, k0);
    wr_u32(dst + 4, n);
    uint8_t *o = dst + SAMPLES_HEAD_BYTES;
    wr_f64s(o, r, n);
    wr_f64s(o + 8u * n, y, n);
    wr_f64s(o + 16u * n, u, n);
    wr_f64s(o + 24u * n, d, n);
    return msg_samples_size(n);
}
