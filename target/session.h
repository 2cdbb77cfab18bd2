/* Internal to the network thread: a connection's state, shared by server.c (sockets, buffers,
 * timeouts, poll) and session.c (the protocol's state machine, the SAMPLES stream, DONE). */
#ifndef TM_SESSION_H
#define TM_SESSION_H

#include <stddef.h>
#include <stdint.h>
#include <time.h>

#include "frame.h"
#include "numeric.h"
#include "plan.h"
#include "server.h"

#define TX_HIGH_WATER (256u * 1024u)    /* move blocks from the ring while less is pending */
#define TEXT_MAX 1024                   /* ERROR texts */
#define REASON_MAX (TEXT_MAX + 128)     /* DONE reasons: a text and what it is about */
#define LATE_FIFO 64                    /* SAMPLES frames whose completion time is tracked */

enum state { ST_CONNECTED, ST_IDLE, ST_LOADED, ST_RUNNING };

typedef struct {
    uint64_t end; /* tx_total at the frame's end */
    uint32_t k1;  /* one past its last sample */
} late_entry_t;

typedef struct {
    int fd; /* -1 once closed (the session lives on until its run is wound up) */
    char peer[80];
    int state;
    frame_decoder_t dec;
    uint8_t *rx;
    size_t rx_cap, rx_off, rx_len;
    uint8_t *tx;
    size_t tx_cap, tx_off, tx_len;
    uint64_t tx_total, tx_written;
    uint32_t tx_seq;
    int64_t last_rx_ns, last_tx_ns;
    uint8_t host_flags;
    plan_t *plan;
    /* the run */
    int run_active;
    int end_requested;
    int end_cause;
    char end_reason[REASON_MAX];
    int64_t t_start_ns;
    uint32_t n_sent, n_blocks, blk_off;
    int stalled, corrupt_next;
    int link_fault;    /* an injected drop or stall: the run ends as the fault says, with the samples sent */
    int no_done;       /* the link cannot carry DONE (lost, dropped, stopped reading) */
    int silence_after; /* after DONE: ERROR SILENCE and close */
    unsigned post_code;
    char post_text[TEXT_MAX];
    int closing;       /* flush what is queued, then close */
    int64_t closing_since_ns;
    late_entry_t late[LATE_FIFO];
    size_t late_head, late_len;
    int64_t max_block_late_ns;
} session_t;

typedef struct {
    server_t *srv;
    session_t *s;
    unsigned sessions, refused;
    int stopping;
    int64_t idle_since_ns;
} ctx_t;

static inline int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * NS_PER_S + ts.tv_nsec;
}

static inline double s_of(int64_t ns) { return (double)ns / (double)NS_PER_S; }

/* server.c: the log, the send buffer, ending a connection */
void say(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
uint8_t *tx_begin(session_t *s, size_t payload_len); /* room for one frame's payload, or NULL */
void tx_end(session_t *s, uint8_t type, size_t payload_len, uint8_t version); /* seal it */
void send_error(ctx_t *c, unsigned code, const char *text);
void request_end(ctx_t *c, int cause, const char *reason); /* ask the loop to end the run (first wins) */
void lost_writer(ctx_t *c, const char *why);               /* nothing more can be sent: close */
void start_closing(session_t *s);                          /* flush what is queued, then close */
void session_close_fd(session_t *s);

/* queue one message; on a send buffer that cannot grow the host has stopped reading */
#define TX_OR_FAIL(c, ptr, len)                                  \
    do {                                                         \
        ptr = tx_begin((c)->s, (len));                           \
        if (!ptr) {                                              \
            if ((c)->s->fd >= 0) lost_writer((c), "send buffer full"); \
            return;                                              \
        }                                                        \
    } while (0)

/* session.c: the state machine */
void on_frame(ctx_t *c, const frame_t *fr);                        /* a well-framed frame from the host */
void on_bad_stream(ctx_t *c, unsigned code, const char *text);     /* a framing error */
void pump_ring(ctx_t *c);                                          /* SAMPLES from the loop's ring */
void finish_run(ctx_t *c);                                         /* the loop finished, the ring is empty: DONE */

#endif
