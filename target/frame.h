/* Frames of protocol v1 (docs/protocol.md section 2): the incremental parser of a byte stream and the encoder. */
#ifndef TM_FRAME_H
#define TM_FRAME_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    uint8_t type;
    uint8_t version;
    uint32_t seq;
    uint32_t length;
    const uint8_t *payload; /* points into the parsed buffer */
} frame_t;

enum frame_result { FRAME_NEED_MORE = 0, FRAME_OK = 1, FRAME_ERROR = 2 };

typedef struct {
    uint32_t max_payload; /* receive limit [bytes] */
    uint32_t expect_seq;  /* the sender's next frame counter */
    uint32_t frames;      /* good frames so far */
    int failed;           /* a stream error was seen: the stream cannot be resynchronised */
} frame_decoder_t;

void frame_decoder_init(frame_decoder_t *d, uint32_t max_payload);

/* Parse the next frame from `buf[0..have)`. The checks run as soon as their bytes are there, in
 * the order of section 2: magic (each byte), version, length <= limit (once the header is there,
 * before any payload), CRC, sequence. FRAME_OK fills `out` (payload pointing into `buf`) and
 * `*used` (bytes consumed); FRAME_NEED_MORE: wait for bytes (`*need`: the whole frame's size
 * once the header is known, else 0); FRAME_ERROR fills `*code` and `err`, and the decoder stays
 * failed. */
int frame_parse(frame_decoder_t *d, const uint8_t *buf, size_t have, frame_t *out, size_t *used, size_t *need,
                unsigned *code, char *err, size_t errlen);

/* Write the 16-byte header for a payload already at `frame + 16` and fill in the CRC. */
void frame_seal(uint8_t *frame, uint8_t version, uint8_t type, uint32_t seq, uint32_t length);

#endif
