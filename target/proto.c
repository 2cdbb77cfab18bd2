#include "proto.h"

#include <stddef.h>

static const char *const MSG_NAMES[] = {NULL, "HELLO", "LOAD", "READY", "START", "SAMPLES",
                                        "HEARTBEAT", "STOP", "ABORT", "DONE", "ERROR"};
static const char *const ERR_NAMES[] = {"NONE", "BAD_FRAME", "BAD_VERSION", "UNKNOWN_TYPE", "TOO_LARGE", "BAD_STATE",
                                        "BAD_PLAN", "BUSY", "SILENCE", "INTERNAL", "BAD_MESSAGE"};
static const char *const CAUSE_NAMES[] = {"complete", "watchdog", "host_stop", "host_abort",
                                          "host_silence", "protocol", "link_lost", "target_fault"};
static const char *const STATUS_NAMES[] = {"complete", "aborted", "failed"};

#define COUNT(a) (sizeof(a) / sizeof((a)[0]))

const char *msg_type_name(unsigned type) { return type < COUNT(MSG_NAMES) ? MSG_NAMES[type] : NULL; }

const char *err_code_name(unsigned code) { return code < COUNT(ERR_NAMES) ? ERR_NAMES[code] : "UNKNOWN"; }

const char *cause_name(int cause) {
    return (cause >= 0 && (size_t)cause < COUNT(CAUSE_NAMES)) ? CAUSE_NAMES[cause] : "none";
}

const char *status_name(int status) {
    return (status >= 0 && (size_t)status < COUNT(STATUS_NAMES)) ? STATUS_NAMES[status] : "failed";
}
