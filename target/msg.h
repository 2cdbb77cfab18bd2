/* Message payloads of protocol v1 (docs/protocol.md section 3), LOAD aside (plan.h).
 *
 * Decoders check that a payload has exactly the length its layout gives and return ERR_NONE or
 * ERR_BAD_MESSAGE with the text the reference implementation uses ("START: payload too short
 * (0 bytes)", "HELLO: 3 unexpected trailing bytes"). Encoders write a payload into `dst` (which the
 * caller sized with the matching *_size function) and return its length. */
#ifndef TM_MSG_H
#define TM_MSG_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    const uint8_t *ptr; /* into the payload, not terminated */
    uint16_t len;
} wire_str_t;

typedef struct {
    uint16_t version;
    uint8_t role;
    uint8_t flags;
    uint32_t max_payload;
    double Ts_s;
    wire_str_t name;
    wire_str_t info;
} hello_msg_t;

typedef struct {
    uint32_t counter;
    double t_s;
} heartbeat_msg_t;

typedef struct {
    uint8_t status;
    uint8_t cause;
    uint8_t safe_output;
    uint8_t realtime;
    uint32_t n_samples;
    uint32_t deadline_misses;
    uint32_t n_blocks;
    double output_V;
    double max_lateness_s;
    double elapsed_s;
    const char *reason; /* terminated */
    int with_stats;     /* append the section 8.1 tail */
    double p99_lateness_s;
    uint32_t late_samples;
    uint32_t lateness_count;
} done_msg_t;

unsigned msg_decode_hello(const uint8_t *p, size_t len, hello_msg_t *m, char *err, size_t errlen);
unsigned msg_decode_start(const uint8_t *p, size_t len, uint32_t *flags, char *err, size_t errlen);
unsigned msg_decode_heartbeat(const uint8_t *p, size_t len, heartbeat_msg_t *m, char *err, size_t errlen);
/* STOP and ABORT (`what` names the type), ERROR (code and text) */
unsigned msg_decode_reason(const char *what, const uint8_t *p, size_t len, wire_str_t *reason, char *err, size_t errlen);
unsigned msg_decode_error(const uint8_t *p, size_t len, uint16_t *code, wire_str_t *text, char *err, size_t errlen);
/* Target -> host messages a host has no business sending; checked only so that a malformed one is
 * BAD_MESSAGE and a well-formed one BAD_STATE, as for the reference target. */
unsigned msg_check_ready(const uint8_t *p, size_t len, char *err, size_t errlen);
unsigned msg_check_samples(const uint8_t *p, size_t len, char *err, size_t errlen);
unsigned msg_check_done(const uint8_t *p, size_t len, char *err, size_t errlen);

/* a str field: u16 byte count (cut at 65535 bytes on a character boundary) + the bytes */
size_t msg_str_size(size_t n);
size_t msg_put_str(uint8_t *dst, const char *s, size_t n);

size_t msg_hello_size(size_t name_len, size_t info_len);
size_t msg_encode_hello(uint8_t *dst, uint16_t version, uint8_t flags, uint32_t max_payload, double Ts_s,
                        const char *name, const char *info);
size_t msg_encode_ready(uint8_t *dst, uint32_t n, uint32_t nd, uint32_t block_samples, uint32_t load_crc32,
                        double duration_s);
size_t msg_encode_heartbeat(uint8_t *dst, const heartbeat_msg_t *m);
size_t msg_done_size(const done_msg_t *m);
size_t msg_encode_done(uint8_t *dst, const done_msg_t *m);
size_t msg_error_size(const char *text);
size_t msg_encode_error(uint8_t *dst, uint16_t code, const char *text);
/* SAMPLES: header + four columns r, y, u, d of n samples */
size_t msg_samples_size(uint32_t n);
size_t msg_encode_samples(uint8_t *dst, uint32_t k0, uint32_t n, const double *r, const double *y, const double *u,
                          const double *d);

#endif
