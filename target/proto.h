/* Protocol v1 constants (docs/protocol.md): message types, error codes, causes, flags, limits. */
#ifndef TM_PROTO_H
#define TM_PROTO_H

#include <stdint.h>

#define PROTO_VERSION 1u
#define PROTO_MAGIC0 0x54u /* 'T' */
#define PROTO_MAGIC1 0x4Du /* 'M' */
#define FRAME_HEADER_BYTES 16u
#define FRAME_CRC_OFFSET 12u
#define PROTO_MAX_PAYLOAD (32u * 1024u * 1024u) /* section 10: the receive limit this target announces */
#define PROTO_MAX_ORDER 64u                     /* LOAD: nc <= 64 */
#define PROTO_MAX_DELAY_SAMPLES (1u << 20)      /* LOAD: nd <= 2^20 */
#define PROTO_MAX_SAMPLES 0x7FFFFFFFu           /* LOAD: N <= 2^31 - 1 */
#define PROTO_STR_MAX 0xFFFFu                   /* a str field: u16 byte count */

enum msg_type {
    MSG_HELLO = 0x01,
    MSG_LOAD = 0x02,
    MSG_READY = 0x03,
    MSG_START = 0x04,
    MSG_SAMPLES = 0x05,
    MSG_HEARTBEAT = 0x06,
    MSG_STOP = 0x07,
    MSG_ABORT = 0x08,
    MSG_DONE = 0x09,
    MSG_ERROR = 0x0A,
};

enum err_code {
    ERR_NONE = 0,
    ERR_BAD_FRAME = 1,
    ERR_BAD_VERSION = 2,
    ERR_UNKNOWN_TYPE = 3,
    ERR_TOO_LARGE = 4,
    ERR_BAD_STATE = 5,
    ERR_BAD_PLAN = 6,
    ERR_BUSY = 7,
    ERR_SILENCE = 8,
    ERR_INTERNAL = 9,
    ERR_BAD_MESSAGE = 10,
};

enum run_status { STATUS_COMPLETE = 0, STATUS_ABORTED = 1, STATUS_FAILED = 2 };

enum run_cause {
    CAUSE_NONE = -1, /* internal: no end requested */
    CAUSE_COMPLETE = 0,
    CAUSE_WATCHDOG = 1,
    CAUSE_HOST_STOP = 2,
    CAUSE_HOST_ABORT = 3,
    CAUSE_HOST_SILENCE = 4,
    CAUSE_PROTOCOL = 5,
    CAUSE_LINK_LOST = 6,
    CAUSE_TARGET_FAULT = 7,
};

#define ROLE_HOST 0u
#define ROLE_TARGET 1u

/* HELLO flags of the target */
#define HELLO_FLAG_REALTIME 0x01u   /* paces at Ts */
#define HELLO_FLAG_SIMULATED 0x02u  /* uses x0 and seed */
#define HELLO_FLAG_DONE_STATS 0x04u /* appends the lateness statistics to DONE when the host asks (section 8.1) */
/* HELLO flags of the host */
#define HOST_FLAG_DONE_STATS 0x01u  /* the host reads DONE's statistics tail (section 8.1) */

/* fixed sizes of the payloads (section 3) */
#define HELLO_FIXED_BYTES 16u
#define LOAD_FIXED_BYTES 152u
#define READY_BYTES 24u
#define START_BYTES 4u
#define SAMPLES_HEAD_BYTES 8u
#define SAMPLES_COLUMNS 4u
#define HEARTBEAT_BYTES 12u
#define DONE_FIXED_BYTES 40u
#define DONE_STATS_BYTES 16u /* the negotiated tail: f64 p99_lateness_s, u32 late_samples, u32 lateness_count */
#define ERROR_FIXED_BYTES 2u

const char *msg_type_name(unsigned type);   /* "HELLO", ... or NULL for an unknown type */
const char *err_code_name(unsigned code);   /* "BAD_FRAME", ... */
const char *cause_name(int cause);          /* "complete", "watchdog", ... (lower case, as the host shows it) */
const char *status_name(int status);        /* "complete", "aborted", "failed" */

#endif
