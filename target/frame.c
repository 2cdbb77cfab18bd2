#include "frame.h"

#include <stdio.h>

#include "crc32.h"
#include "proto.h"
#include "wire.h"

void frame_decoder_init(frame_decoder_t *d, uint32_t max_payload) {
    d->max_payload = max_payload;
    d->expect_seq = 0;
    d->frames = 0;
    d->failed = 0;
}

static int fail(frame_decoder_t *d, unsigned *code, unsigned c) {
    d->failed = 1;
    *code = c;
    return FRAME_ERROR;
}

int frame_parse(frame_decoder_t *d, const uint8_t *buf, size_t have, frame_t *out, size_t *used, size_t *need,
                unsigned *code, char *err, size_t errlen) {
    *used = 0;
    *need = 0;
    if (d->failed) {
        snprintf(err, errlen, "the stream failed before");
        return fail(d, code, ERR_BAD_FRAME);
    }
    static const uint8_t magic[2] = {PROTO_MAGIC0, PROTO_MAGIC1};
    for (size_t i = 0; i < have && i < 2; i++) {
        if (buf[i] != magic[i]) {
            snprintf(err, errlen, "not a twomass frame (bad magic byte 0x%02x)", buf[i]);
            return fail(d, code, ERR_BAD_FRAME);
        }
    }
    if (have >= 3 && buf[2] != PROTO_VERSION) {
        snprintf(err, errlen, "peer speaks protocol version %u, this side speaks version %u", buf[2], PROTO_VERSION);
        return fail(d, code, ERR_BAD_VERSION);
    }
    if (have < FRAME_HEADER_BYTES) return FRAME_NEED_MORE;
    uint32_t length = rd_u32(buf + 8);
    if (length > d->max_payload) {
        snprintf(err, errlen, "frame of %u bytes exceeds the limit of %u bytes", length, d->max_payload);
        return fail(d, code, ERR_TOO_LARGE);
    }
    size_t total = (size_t)FRAME_HEADER_BYTES + length;
    if (have < total) {
        *need = total;
        return FRAME_NEED_MORE;
    }
    uint32_t crc = crc32_update(crc32_update(0, buf, FRAME_CRC_OFFSET), buf + FRAME_HEADER_BYTES, length);
    if (crc != rd_u32(buf + FRAME_CRC_OFFSET)) {
        snprintf(err, errlen, "corrupt frame (CRC mismatch) at frame %u", d->frames);
        return fail(d, code, ERR_BAD_FRAME);
    }
    uint32_t seq = rd_u32(buf + 4);
    if (seq != d->expect_seq) {
        snprintf(err, errlen, "frame sequence gap: expected %u, got %u", d->expect_seq, seq);
        return fail(d, code, ERR_BAD_FRAME);
    }
    d->expect_seq = seq + 1u; /* mod 2^32 */
    d->frames++;
    out->version = buf[2];
    out->type = buf[3];
    out->seq = seq;
    out->length = length;
    out->payload = buf + FRAME_HEADER_BYTES;
    *used = total;
    return FRAME_OK;
}

void frame_seal(uint8_t *frame, uint8_t version, uint8_t type, uint32_t seq, uint32_t length) {
    frame[0] = PROTO_MAGIC0;
    frame[1] = PROTO_MAGIC1;
    frame[2] = version;
    frame[3] = type;
    wr_u32(frame + 4, seq);
    wr_u32(frame + 8, length);
    uint32_t crc = crc32_update(crc32_update(0, frame, FRAME_CRC_OFFSET), frame + FRAME_HEADER_BYTES, length);
    wr_u32(frame + FRAME_CRC_OFFSET, crc);
}
