/* The network thread: sockets, the per-connection state machine, timeouts and the SAMPLES stream.
 *
 * Everything here is non-blocking and driven by one poll(2): the listening socket, the host's
 * connection, the control loop's wake-up pipe and the signal pipe. Frames from the host are
 * parsed from a receive buffer; frames to the host are queued in a send buffer and written as the
 * socket takes them. A run is handed to the control loop (loop.c); its samples come back through
 * the SPSC ring and go out as SAMPLES frames; when the loop has finished (safe output applied)
 * and the ring is drained, DONE is queued. */
#define _GNU_SOURCE /* MSG_NOSIGNAL, getaddrinfo */
#include "server.h"

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "frame.h"
#include "msg.h"
#include "numeric.h"
#include "proto.h"
#include "text.h"

#define SOFTWARE "twomass-target 1.0 (C reference target, protocol v1)"
#define TARGET_NAME "twomass-target"
#define RX_MIN_BYTES (64u * 1024u)      /* receive buffer to start with */
#define RX_CHUNK_BYTES (1u << 20)       /* at most this much per recv */
#define RX_BUDGET_BYTES (4u << 20)      /* per wake-up: a host that floods the link does not starve the stream */
#define TX_MAX_BYTES (16u * 1024u * 1024u) /* a host that lets more pile up has stopped reading */
#define TX_HIGH_WATER (256u * 1024u)    /* move blocks from the ring while less is pending */
#define POLL_MAX_MS 50                  /* the longest poll: stop requests and deadlines are seen within it */
#define LISTEN_BACKLOG 8
#define TEXT_MAX 1024                   /* ERROR texts */
#define REASON_MAX (TEXT_MAX + 128)     /* DONE reasons: a text and what it is about */
#define INFO_MAX 65000                  /* HELLO info: fits a str, with CONFIG_MAX_FILES long paths */
#define LATE_FIFO 64                    /* SAMPLES frames whose completion time is tracked */
#define CLOSE_FLUSH_MAX_NS (NS_PER_S)   /* at shutdown, the last frames get this long to leave */

enum state { ST_CONNECTED, ST_IDLE, ST_LOADED, ST_RUNNING };
static const char *const STATE_NAMES[] = {"connected", "idle", "loaded", "running"};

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

/* ------------------------------------------------------------------ small helpers */

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * NS_PER_S + ts.tv_nsec;
}

static double s_of(int64_t ns) { return (double)ns / (double)NS_PER_S; }

static void say(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void say(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vprintf(fmt, ap);
    va_end(ap);
    putchar('\n');
    fflush(stdout);
}

static int set_nonblocking(int fd) {
    int fl = fcntl(fd, F_GETFL);
    return fl < 0 ? -1 : fcntl(fd, F_SETFL, fl | O_NONBLOCK);
}

static void peer_name(const struct sockaddr_storage *sa, char *buf, size_t len) {
    char host[INET6_ADDRSTRLEN] = "?";
    unsigned port = 0;
    if (sa->ss_family == AF_INET) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)(const void *)sa;
        inet_ntop(AF_INET, &a->sin_addr, host, sizeof host);
        port = ntohs(a->sin_port);
        snprintf(buf, len, "%s:%u", host, port);
    } else if (sa->ss_family == AF_INET6) {
        const struct sockaddr_in6 *a = (const struct sockaddr_in6 *)(const void *)sa;
        inet_ntop(AF_INET6, &a->sin6_addr, host, sizeof host);
        port = ntohs(a->sin6_port);
        snprintf(buf, len, "[%s]:%u", host, port);
    } else {
        snprintf(buf, len, "?");
    }
}

/* ------------------------------------------------------------------ listening */

int server_listen(server_t *srv, char *err, size_t errlen) {
    struct addrinfo hints = {.ai_family = AF_UNSPEC, .ai_socktype = SOCK_STREAM, .ai_flags = AI_PASSIVE};
    struct addrinfo *res = NULL;
    char port[16];
    snprintf(port, sizeof port, "%d", srv->opt->port);
    int rc = getaddrinfo(srv->opt->host, port, &hints, &res);
    if (rc != 0) {
        snprintf(err, errlen, "cannot listen on %s:%d: %s", srv->opt->host, srv->opt->port, gai_strerror(rc));
        return -1;
    }
    int fd = -1, last_errno = 0;
    for (struct addrinfo *ai = res; ai; ai = ai->ai_next) {
        fd = socket(ai->ai_family, ai->ai_socktype, ai->ai_protocol);
        if (fd < 0) {
            last_errno = errno;
            continue;
        }
        int one = 1;
        setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
        if (bind(fd, ai->ai_addr, ai->ai_addrlen) == 0 && listen(fd, LISTEN_BACKLOG) == 0) break;
        last_errno = errno;
        close(fd);
        fd = -1;
    }
    freeaddrinfo(res);
    if (fd < 0) {
        snprintf(err, errlen, "cannot listen on %s:%d: %s", srv->opt->host, srv->opt->port, strerror(last_errno));
        return -1;
    }
    set_nonblocking(fd);
    struct sockaddr_storage sa;
    socklen_t sl = sizeof sa;
    getsockname(fd, (struct sockaddr *)&sa, &sl);
    peer_name(&sa, srv->address, sizeof srv->address);
    srv->listen_fd = fd;
    return 0;
}

/* ------------------------------------------------------------------ the send buffer */

static void session_close_fd(session_t *s) {
    if (s->fd >= 0) {
        close(s->fd);
        s->fd = -1;
    }
    s->tx_off = s->tx_len = 0;
    s->late_len = 0;
}

static uint8_t *tx_begin(session_t *s, size_t payload_len) {
    if (s->fd < 0) return NULL;
    size_t need = FRAME_HEADER_BYTES + payload_len;
    if (s->tx_off == s->tx_len) s->tx_off = s->tx_len = 0;
    if (s->tx_len + need > s->tx_cap && s->tx_off > 0) {
        memmove(s->tx, s->tx + s->tx_off, s->tx_len - s->tx_off);
        s->tx_len -= s->tx_off;
        s->tx_off = 0;
    }
    if (s->tx_len + need > s->tx_cap) {
        size_t cap = s->tx_cap ? s->tx_cap : RX_MIN_BYTES;
        while (cap < s->tx_len + need) cap *= 2;
        if (cap > TX_MAX_BYTES) return NULL;
        uint8_t *t = realloc(s->tx, cap);
        if (!t) return NULL;
        s->tx = t;
        s->tx_cap = cap;
    }
    return s->tx + s->tx_len + FRAME_HEADER_BYTES;
}

static void tx_end(session_t *s, uint8_t type, size_t payload_len, uint8_t version) {
    if (s->tx_len == s->tx_off) s->last_tx_ns = now_ns(); /* the send-stall clock starts with the first pending byte */
    frame_seal(s->tx + s->tx_len, version, type, s->tx_seq++, (uint32_t)payload_len);
    s->tx_len += FRAME_HEADER_BYTES + payload_len;
    s->tx_total += FRAME_HEADER_BYTES + payload_len;
}

static void lost_writer(ctx_t *c, const char *why);

/* queue one message; on a send buffer that cannot grow the host has stopped reading */
#define TX_OR_FAIL(c, ptr, len)                                  \
    do {                                                         \
        ptr = tx_begin((c)->s, (len));                           \
        if (!ptr) {                                              \
            if ((c)->s->fd >= 0) lost_writer((c), "send buffer full"); \
            return;                                              \
        }                                                        \
    } while (0)

static void send_error(ctx_t *c, unsigned code, const char *text) {
    session_t *s = c->s;
    say("host %s: ERROR %s: %s", s->peer, err_code_name(code), text);
    uint8_t *p;
    TX_OR_FAIL(c, p, msg_error_size(text));
    tx_end(s, MSG_ERROR, msg_encode_error(p, (uint16_t)code, text), PROTO_VERSION);
}

static void tx_write(ctx_t *c) {
    session_t *s = c->s;
    while (s->fd >= 0 && s->tx_off < s->tx_len) {
        ssize_t w = send(s->fd, s->tx + s->tx_off, s->tx_len - s->tx_off, MSG_NOSIGNAL);
        if (w < 0) {
            if (errno == EINTR) continue;
            if (errno == EAGAIN || errno == EWOULDBLOCK) break;
            char why[128];
            snprintf(why, sizeof why, "send failed (%s)", strerror(errno));
            lost_writer(c, why);
            return;
        }
        s->tx_off += (size_t)w;
        s->tx_written += (uint64_t)w;
        int64_t t = now_ns();
        s->last_tx_ns = t;
        /* SAMPLES frames handed to the socket: their lateness against their release (section 8) */
        int64_t t0 = s->run_active ? atomic_load_explicit(&c->srv->loop->run_t0_ns, memory_order_acquire) : 0;
        while (s->late_len && s->late[s->late_head].end <= s->tx_written) {
            late_entry_t *e = &s->late[s->late_head];
            if (t0) {
                int64_t late = t - (t0 + (int64_t)e->k1 * c->srv->loop->Ts_ns);
                if (late > s->max_block_late_ns) s->max_block_late_ns = late;
            }
            s->late_head = (s->late_head + 1) % LATE_FIFO;
            s->late_len--;
        }
    }
    if (s->tx_off == s->tx_len) s->tx_off = s->tx_len = 0;
}

/* ------------------------------------------------------------------ ending a run, the connection */

static void request_end(ctx_t *c, int cause, const char *reason) {
    session_t *s = c->s;
    if (!s->run_active || s->end_requested) return;
    s->end_requested = 1;
    s->end_cause = cause;
    snprintf(s->end_reason, sizeof s->end_reason, "%s", reason);
    loop_request_end(c->srv->loop, cause);
}

/* the host stopped reading or reset the link: nothing more can be sent */
static void lost_writer(ctx_t *c, const char *why) {
    session_t *s = c->s;
    say("host %s: %s; closing", s->peer, why);
    char reason[REASON_MAX];
    snprintf(reason, sizeof reason, "host stopped reading (%s)", why);
    request_end(c, strstr(why, "timeout") || strstr(why, "full") ? CAUSE_HOST_SILENCE : CAUSE_LINK_LOST, reason);
    s->no_done = 1;
    session_close_fd(s);
}

static void start_closing(session_t *s) {
    if (!s->closing) {
        s->closing = 1;
        s->closing_since_ns = now_ns();
    }
}

/* the run is over (loop finished, ring drained): DONE, the log line, then what was to follow */
static void finish_run(ctx_t *c) {
    server_t *srv = c->srv;
    session_t *s = c->s;
    run_result_t res = loop_collect(srv->loop);
    int cause = res.cause, status;
    char reason[REASON_MAX] = "";
    if (res.stop == LOOP_STOP_REQUESTED || (s->link_fault && s->end_requested)) {
        cause = s->end_cause;
        snprintf(reason, sizeof reason, "%s", s->end_reason);
    } else if (res.stop == LOOP_STOP_WATCHDOG) {
        char lo[32], hi[32];
        fmt_g(lo, sizeof lo, s->plan->y_min_m * 1e3);
        fmt_g(hi, sizeof hi, s->plan->y_max_m * 1e3);
        snprintf(reason, sizeof reason, "stroke watchdog: y = %.3f mm outside [%s, %s] mm at t = %.4f s",
                 res.y_last_m * 1e3, lo, hi, (double)res.k_last * s->plan->Ts_s);
    } else if (res.stop == LOOP_STOP_DIVERGED) {
        char u[32], y[32];
        fmt_g(u, sizeof u, res.u_last_V);
        fmt_g(y, sizeof y, res.y_last_m);
        snprintf(reason, sizeof reason,
                 "diverged: non-finite command or measurement at sample %u (t = %.4f s): u = %s V, y = %s m; "
                 "the command was not applied",
                 res.k_last, (double)res.k_last * s->plan->Ts_s, u, y);
    } else if (res.stop == LOOP_STOP_QUEUE_FULL) {
        snprintf(reason, sizeof reason, "host stopped reading: the queue of %g s of samples is full; safe output applied",
                 (double)srv->ring->capacity * srv->block_samples * s->plan->Ts_s);
    } else if (res.stop == LOOP_STOP_HAL_READ || res.stop == LOOP_STOP_HAL_WRITE || res.stop == LOOP_STOP_HAL_BEGIN) {
        const char *what = res.stop == LOOP_STOP_HAL_READ ? "reading the measurement"
                           : res.stop == LOOP_STOP_HAL_WRITE ? "writing the command"
                                                              : "preparing the run";
        snprintf(reason, sizeof reason, "target internal error: HAL %s failed %s at sample %u", srv->hal_ops->name,
                 what, res.k_last);
    }
    int hal_failed = res.stop >= LOOP_STOP_HAL_READ;
    status = cause == CAUSE_COMPLETE ? STATUS_COMPLETE : hal_failed ? STATUS_FAILED : STATUS_ABORTED;
    uint32_t n_samples = s->link_fault ? s->n_sent : res.n_samples;
    double elapsed_s = s_of(now_ns() - s->t_start_ns);
    int realtime = srv->opt->realtime;
    if (!s->no_done && s->fd >= 0) { /* (the log line below says whether it went out) */
        done_msg_t d = {.status = (uint8_t)status,
                        .cause = (uint8_t)cause,
                        .safe_output = 1,
                        .realtime = (uint8_t)realtime,
                        .n_samples = n_samples,
                        .deadline_misses = res.deadline_misses,
                        .n_blocks = s->n_blocks,
                        .output_V = srv->loop->output_V,
                        .max_lateness_s = res.max_lateness_s,
                        .elapsed_s = elapsed_s,
                        .reason = reason,
                        .with_stats = (s->host_flags & HOST_FLAG_DONE_STATS) != 0,
                        .p99_lateness_s = res.p99_lateness_s,
                        .late_samples = res.late_samples,
                        .lateness_count = res.lateness_count};
        uint8_t *p = tx_begin(s, msg_done_size(&d));
        if (p)
            tx_end(s, MSG_DONE, msg_encode_done(p, &d), PROTO_VERSION);
        else
            lost_writer(c, "send buffer full");
    }
    char late[512] = "";
    if (realtime)
        snprintf(late, sizeof late,
                 ", lateness max %.1f us, p99 %.0f us, %u of %u samples over Ts/2, %u deadline misses "
                 "(stream: max block lateness %.2f ms)",
                 res.max_lateness_s * US_PER_S, res.p99_lateness_s * US_PER_S, res.late_samples, res.lateness_count,
                 res.deadline_misses, s->max_block_late_ns == INT64_MIN ? 0.0 : s_of(s->max_block_late_ns) * 1e3);
    char safe[32];
    fmt_g(safe, sizeof safe, srv->loop->output_V);
    int done_sent = !s->no_done && s->fd >= 0;
    say("host %s: run '%s' %s (%s) after %u of %u samples%s; output at the safe %s V; DONE %s%s%s", s->peer,
        s->plan->label, status_name(status), cause_name(cause), n_samples, s->plan->n, late, safe,
        done_sent ? "sent" : "not sent (the link is gone)", reason[0] ? ": " : "", reason);
    plan_free(s->plan);
    s->plan = NULL;
    s->run_active = 0;
    s->end_requested = 0;
    s->stalled = s->corrupt_next = s->link_fault = 0;
    s->blk_off = 0;
    if (s->fd >= 0) s->state = ST_IDLE;
    if (s->post_code && s->fd >= 0) send_error(c, s->post_code, s->post_text);
    s->post_code = 0;
    if (s->silence_after && s->fd >= 0) {
        char text[128];
        snprintf(text, sizeof text, "no frame from the host for %g s; closing", srv->cfg->link.silence_timeout_s);
        send_error(c, ERR_SILENCE, text);
        start_closing(s);
    }
    s->silence_after = 0;
    if (s->no_done && s->fd >= 0) start_closing(s); /* a dropped link: the samples before it still go out */
    s->no_done = 0;
}

/* queue an ERROR to follow the DONE of the run being ended */
static void post_error(session_t *s, unsigned code, const char *text) {
    if (s->post_code) return;
    s->post_code = code;
    snprintf(s->post_text, sizeof s->post_text, "%s", text);
}

/* ------------------------------------------------------------------ the SAMPLES stream */

static fault_t *next_sample_fault(ctx_t *c) {
    fault_t *best = NULL;
    uint32_t n = c->s->plan->n;
    for (int i = 0; i < c->srv->opt->n_faults; i++) {
        fault_t *f = &c->srv->opt->faults[i];
        if (f->fired || f->kind == FAULT_BAD_VERSION || f->after >= n) continue;
        if (!best || f->after < best->after) best = f;
    }
    return best;
}

static void fire_fault(ctx_t *c, fault_t *f) {
    session_t *s = c->s;
    char spec[64];
    f->fired = 1;
    fault_spec(f, spec, sizeof spec);
    say("host %s: injected fault %s at sample %u", s->peer, spec, s->n_sent);
    s->link_fault = f->kind == FAULT_DROP_AFTER || f->kind == FAULT_STALL_AFTER;
    if (f->kind == FAULT_DROP_AFTER) {
        char reason[128];
        snprintf(reason, sizeof reason, "injected fault %s: connection dropped", spec);
        request_end(c, CAUSE_TARGET_FAULT, reason);
        s->no_done = 1;
        start_closing(s); /* what is queued still goes out, then the connection is closed without DONE */
    } else if (f->kind == FAULT_STALL_AFTER) {
        s->stalled = 1;
    } else {
        s->corrupt_next = 1;
    }
}

/* move published blocks from the ring into SAMPLES frames (cut at a pending fault) */
static void pump_ring(ctx_t *c) {
    session_t *s = c->s;
    ring_t *ring = c->srv->ring;
    sample_block_t *b;
    while ((b = ring_consumer_slot(ring)) != NULL) {
        int discard = s->fd < 0 || s->no_done || s->stalled; /* (a closing link still gets its samples, then DONE) */
        if (!discard) {
            if (s->tx_len - s->tx_off >= TX_HIGH_WATER) return; /* the rest when the socket has taken this */
            fault_t *f = next_sample_fault(c);
            if (f && s->n_sent >= f->after) {
                fire_fault(c, f);
                continue;
            }
            uint32_t m = b->n - s->blk_off;
            if (f && f->after - s->n_sent < m) m = f->after - s->n_sent;
            uint32_t k0 = b->k0 + s->blk_off;
            uint8_t *p = tx_begin(s, msg_samples_size(m));
            if (!p) {
                lost_writer(c, "send buffer full");
                continue;
            }
            size_t o = s->blk_off;
            size_t len = msg_encode_samples(p, k0, m, b->r_m + o, b->y_m + o, b->u_V + o, b->d_V + o);
            tx_end(s, MSG_SAMPLES, len, PROTO_VERSION);
            if (s->corrupt_next) { /* the first byte of r[k0]: the CRC no longer matches */
                p[SAMPLES_HEAD_BYTES] ^= 0xFFu;
                s->corrupt_next = 0;
            }
            if (s->late_len < LATE_FIFO) {
                s->late[(s->late_head + s->late_len) % LATE_FIFO] = (late_entry_t){s->tx_total, k0 + m};
                s->late_len++;
            }
            s->n_sent += m;
            s->n_blocks++;
            s->blk_off += m;
            if (s->blk_off < b->n) continue;
        }
        s->blk_off = 0;
        ring_release(ring);
    }
}

/* ------------------------------------------------------------------ the state machine */

static void close_now(ctx_t *c) { start_closing(c->s); }

static void out_of_state(ctx_t *c, const char *name) {
    session_t *s = c->s;
    char text[TEXT_MAX];
    if (s->run_active) {
        char reason[REASON_MAX];
        snprintf(reason, sizeof reason, "%s not allowed while running", name);
        request_end(c, CAUSE_PROTOCOL, reason);
        snprintf(text, sizeof text, "%s not allowed in state running", name);
        post_error(s, ERR_BAD_STATE, text);
        return;
    }
    snprintf(text, sizeof text, "%s not allowed in state %s", name, STATE_NAMES[s->state]);
    send_error(c, ERR_BAD_STATE, text);
}

static void on_bad_message(ctx_t *c, unsigned code, const char *text) {
    session_t *s = c->s;
    if (code == ERR_UNKNOWN_TYPE || !s->run_active) {
        send_error(c, code, text);
        if (s->state == ST_CONNECTED) close_now(c); /* nothing but HELLO is taken before HELLO */
        return;
    }
    char reason[REASON_MAX];
    snprintf(reason, sizeof reason, "bad message from the host: %s", text);
    request_end(c, CAUSE_PROTOCOL, reason);
    post_error(s, code, text);
}

static void build_info(ctx_t *c, char *buf, size_t len) {
    server_t *srv = c->srv;
    const target_config_t *cfg = srv->cfg;
    sbuf_t sb;
    sb_init(&sb, buf, len);
    sb_printf(&sb, "{\"name\": \"%s\", \"software\": \"%s\", \"simulated\": %s, \"hal\": \"%s\", \"realtime\": %s, ",
              TARGET_NAME, SOFTWARE, srv->hal_ops->simulated ? "true" : "false", srv->hal_ops->name,
              srv->opt->realtime ? "true" : "false");
    sb_printf(&sb, "\"scheduling\": ");
    sb_json_string(&sb, srv->scheduling);
    sb_printf(&sb, ", \"network_scheduling\": ");
    sb_json_string(&sb, srv->network_scheduling);
    sb_printf(&sb, ", \"memory_locked\": %s, \"loop\": \"per sample, clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)\"",
              srv->memory_locked ? "true" : "false");
    sb_printf(&sb, ", \"Ts_s\": ");
    sb_json_number(&sb, cfg->rig.Ts_s);
    sb_printf(&sb, ", \"block_samples\": %u, \"queue_blocks\": %zu, \"silence_timeout_s\": ", srv->block_samples,
              srv->ring->capacity);
    sb_json_number(&sb, cfg->link.silence_timeout_s);
    sb_printf(&sb, ", \"safe_output_V\": ");
    sb_json_number(&sb, cfg->rig.safe_output_V);
    sb_printf(&sb, ", \"output_V\": ");
    sb_json_number(&sb, srv->loop->output_V);
    sb_printf(&sb, ", \"limits\": {\"u_min_V\": ");
    sb_json_number(&sb, cfg->rig.u_min_V);
    sb_printf(&sb, ", \"u_max_V\": ");
    sb_json_number(&sb, cfg->rig.u_max_V);
    sb_printf(&sb, ", \"y_min_m\": ");
    sb_json_number(&sb, cfg->rig.y_min_m);
    sb_printf(&sb, ", \"y_max_m\": ");
    sb_json_number(&sb, cfg->rig.y_max_m);
    sb_printf(&sb, "}");
    const char *hal = srv->hal_ops->describe ? srv->hal_ops->describe(srv->hal) : NULL;
    if (hal) sb_printf(&sb, ", \"%s\": %s", srv->hal_ops->simulated ? "twin" : "hal_info", hal);
    sb_printf(&sb, ", \"config_sources\": [");
    for (int i = 0; i < cfg->n_sources; i++) {
        if (i) sb_printf(&sb, ", ");
        sb_json_string(&sb, cfg->sources[i]);
    }
    sb_printf(&sb, "], \"faults\": [");
    int first = 1;
    for (int i = 0; i < srv->opt->n_faults; i++) {
        if (srv->opt->faults[i].fired) continue;
        char spec[64];
        fault_spec(&srv->opt->faults[i], spec, sizeof spec);
        sb_printf(&sb, "%s\"%s\"", first ? "" : ", ", spec);
        first = 0;
    }
    sb_printf(&sb, "], \"sessions\": %u, \"refused\": %u, \"extensions\": [\"done-stats\"]}", c->sessions, c->refused);
}

static void on_hello(ctx_t *c, const hello_msg_t *m) {
    session_t *s = c->s;
    if (s->state != ST_CONNECTED) {
        out_of_state(c, "HELLO");
        return;
    }
    if (m->version != PROTO_VERSION) {
        char text[128];
        snprintf(text, sizeof text, "this target speaks protocol version %u, the host asked for %u", PROTO_VERSION,
                 m->version);
        send_error(c, ERR_BAD_VERSION, text);
        close_now(c);
        return;
    }
    static char info[INFO_MAX];
    build_info(c, info, sizeof info);
    server_t *srv = c->srv;
    uint8_t flags = (uint8_t)((srv->opt->realtime ? HELLO_FLAG_REALTIME : 0u) |
                              (srv->hal_ops->simulated ? HELLO_FLAG_SIMULATED : 0u) | HELLO_FLAG_DONE_STATS);
    uint16_t version = PROTO_VERSION;
    for (int i = 0; i < srv->opt->n_faults; i++) {
        fault_t *f = &srv->opt->faults[i];
        if (f->kind == FAULT_BAD_VERSION && !f->fired) {
            f->fired = 1;
            version = PROTO_VERSION + 1;
            say("host %s: injected fault bad-version: answering HELLO with version %u", s->peer, version);
            break;
        }
    }
    uint8_t *p;
    TX_OR_FAIL(c, p, msg_hello_size(strlen(TARGET_NAME), strlen(info)));
    size_t len = msg_encode_hello(p, version, flags, PROTO_MAX_PAYLOAD, srv->cfg->rig.Ts_s, TARGET_NAME, info);
    tx_end(s, MSG_HELLO, len, (uint8_t)version);
    if (version != PROTO_VERSION) return;
    s->host_flags = m->flags;
    s->state = ST_IDLE;
}

static void on_load(ctx_t *c, plan_t *plan) {
    session_t *s = c->s;
    if (s->state != ST_IDLE && s->state != ST_LOADED) {
        plan_free(plan);
        out_of_state(c, "LOAD");
        return;
    }
    char text[TEXT_MAX];
    if (plan_check(plan, &c->srv->cfg->rig, text, sizeof text) != ERR_NONE) {
        plan_free(plan);
        plan_free(s->plan);
        s->plan = NULL;
        s->state = ST_IDLE;
        send_error(c, ERR_BAD_PLAN, text);
        return;
    }
    plan_free(s->plan);
    s->plan = plan;
    s->state = ST_LOADED;
    uint8_t *p;
    TX_OR_FAIL(c, p, READY_BYTES);
    double duration_s = plan->n * plan->Ts_s;
    tx_end(s, MSG_READY, msg_encode_ready(p, plan->n, plan->nd, c->srv->block_samples, plan->load_crc32, duration_s),
           PROTO_VERSION);
    char dur[32];
    fmt_g(dur, sizeof dur, duration_s);
    say("host %s: loaded '%s' (%u samples, %s s)", s->peer, plan->label, plan->n, dur);
}

static void on_start(ctx_t *c, uint32_t flags) {
    session_t *s = c->s;
    if (s->state != ST_LOADED || !s->plan || s->run_active) {
        out_of_state(c, "START");
        return;
    }
    if (flags) {
        char text[64];
        snprintf(text, sizeof text, "unknown START flags 0x%08x", flags);
        send_error(c, ERR_BAD_MESSAGE, text);
        return;
    }
    s->state = ST_RUNNING;
    s->run_active = 1;
    s->end_requested = 0;
    s->n_sent = s->n_blocks = s->blk_off = 0;
    s->stalled = s->corrupt_next = s->link_fault = s->no_done = s->silence_after = 0;
    s->post_code = 0;
    s->late_len = 0;
    s->max_block_late_ns = INT64_MIN; /* (negative: the frames leave before the end of their last period) */
    s->t_start_ns = now_ns();
    ring_reset(c->srv->ring);
    say("host %s: run '%s' started (%s)", s->peer, s->plan->label,
        c->srv->opt->realtime ? "realtime" : "as fast as possible");
    loop_start(c->srv->loop, s->plan);
}

static void on_stop(ctx_t *c, int abort, wire_str_t why) {
    session_t *s = c->s;
    char host_reason[600], reason[TEXT_MAX];
    text_one_line(host_reason, sizeof host_reason, (const char *)why.ptr, why.len);
    snprintf(reason, sizeof reason, "%s by the host%s%s", abort ? "aborted" : "stopped", host_reason[0] ? ": " : "",
             host_reason);
    int cause = abort ? CAUSE_HOST_ABORT : CAUSE_HOST_STOP;
    if (s->run_active) {
        request_end(c, cause, reason);
        return;
    }
    /* outside a run: drop the plan, make safe, confirm */
    server_t *srv = c->srv;
    plan_free(s->plan);
    s->plan = NULL;
    s->state = ST_IDLE;
    srv->hal_ops->apply_safe_output(srv->hal, srv->cfg->rig.safe_output_V);
    srv->loop->output_V = srv->cfg->rig.safe_output_V;
    done_msg_t d = {.status = STATUS_ABORTED,
                    .cause = (uint8_t)cause,
                    .safe_output = 1,
                    .realtime = (uint8_t)srv->opt->realtime,
                    .output_V = srv->loop->output_V,
                    .reason = reason,
                    .with_stats = (s->host_flags & HOST_FLAG_DONE_STATS) != 0};
    uint8_t *p;
    TX_OR_FAIL(c, p, msg_done_size(&d));
    tx_end(s, MSG_DONE, msg_encode_done(p, &d), PROTO_VERSION);
}

static void on_frame(ctx_t *c, const frame_t *fr) {
    session_t *s = c->s;
    char text[TEXT_MAX];
    const char *name = msg_type_name(fr->type);
    if (!name) {
        snprintf(text, sizeof text, "unknown message type 0x%02x", fr->type);
        on_bad_message(c, ERR_UNKNOWN_TYPE, text);
        return;
    }
    unsigned code = ERR_NONE;
    hello_msg_t hello;
    heartbeat_msg_t hb;
    wire_str_t str;
    uint16_t ecode = 0;
    uint32_t start_flags = 0;
    plan_t *plan = NULL;
    switch (fr->type) {
    case MSG_HELLO: code = msg_decode_hello(fr->payload, fr->length, &hello, text, sizeof text); break;
    case MSG_LOAD: code = plan_decode(fr->payload, fr->length, &plan, text, sizeof text); break;
    case MSG_READY: code = msg_check_ready(fr->payload, fr->length, text, sizeof text); break;
    case MSG_START: code = msg_decode_start(fr->payload, fr->length, &start_flags, text, sizeof text); break;
    case MSG_SAMPLES: code = msg_check_samples(fr->payload, fr->length, text, sizeof text); break;
    case MSG_HEARTBEAT: code = msg_decode_heartbeat(fr->payload, fr->length, &hb, text, sizeof text); break;
    case MSG_STOP: code = msg_decode_reason("STOP", fr->payload, fr->length, &str, text, sizeof text); break;
    case MSG_ABORT: code = msg_decode_reason("ABORT", fr->payload, fr->length, &str, text, sizeof text); break;
    case MSG_DONE: code = msg_check_done(fr->payload, fr->length, text, sizeof text); break;
    case MSG_ERROR: code = msg_decode_error(fr->payload, fr->length, &ecode, &str, text, sizeof text); break;
    default: break;
    }
    if (code != ERR_NONE) {
        on_bad_message(c, code, text);
        return;
    }
    if (s->state == ST_CONNECTED && fr->type != MSG_HELLO) {
        plan_free(plan);
        snprintf(text, sizeof text, "expected HELLO first, got %s", name);
        send_error(c, ERR_BAD_STATE, text);
        close_now(c);
        return;
    }
    switch (fr->type) {
    case MSG_HELLO: on_hello(c, &hello); break;
    case MSG_LOAD: on_load(c, plan); break;
    case MSG_START: on_start(c, start_flags); break;
    case MSG_HEARTBEAT:
        if (!s->run_active) { /* echo outside a run (the host measures the round trip) */
            uint8_t *p;
            TX_OR_FAIL(c, p, HEARTBEAT_BYTES);
            tx_end(s, MSG_HEARTBEAT, msg_encode_heartbeat(p, &hb), PROTO_VERSION);
        }
        break;
    case MSG_STOP: on_stop(c, 0, str); break;
    case MSG_ABORT: on_stop(c, 1, str); break;
    case MSG_ERROR: {
        char t[600];
        text_one_line(t, sizeof t, (const char *)str.ptr, str.len);
        say("host %s reports %s: %s", s->peer, err_code_name(ecode), t);
        break;
    }
    default: out_of_state(c, name); break; /* READY, SAMPLES, DONE: the target's messages */
    }
}

/* a framing error: the stream cannot be trusted; end a run (DONE), ERROR, close */
static void on_bad_stream(ctx_t *c, unsigned code, const char *text) {
    session_t *s = c->s;
    if (s->run_active) {
        char reason[REASON_MAX];
        snprintf(reason, sizeof reason, "bad frame from the host: %s", text);
        request_end(c, CAUSE_PROTOCOL, reason);
        post_error(s, code, text);
    } else {
        send_error(c, code, text);
    }
    start_closing(s);
}

/* parse and handle the complete frames received, unless a run is being ended (then after its DONE) */
static void process_input(ctx_t *c) {
    session_t *s = c->s;
    while (s->fd >= 0 && !s->closing && !s->end_requested && s->rx_off < s->rx_len) {
        frame_t fr;
        size_t used, need;
        unsigned code;
        char text[TEXT_MAX];
        int r = frame_parse(&s->dec, s->rx + s->rx_off, s->rx_len - s->rx_off, &fr, &used, &need, &code, text,
                            sizeof text);
        if (r == FRAME_NEED_MORE) {
            if (need > s->rx_cap - s->rx_off) { /* make room for the whole frame */
                memmove(s->rx, s->rx + s->rx_off, s->rx_len - s->rx_off);
                s->rx_len -= s->rx_off;
                s->rx_off = 0;
                if (need > s->rx_cap) {
                    uint8_t *b = realloc(s->rx, need + RX_MIN_BYTES);
                    if (!b) {
                        on_bad_stream(c, ERR_INTERNAL, "target internal error: out of memory for a frame");
                        return;
                    }
                    s->rx = b;
                    s->rx_cap = need + RX_MIN_BYTES;
                }
            }
            break;
        }
        if (r == FRAME_ERROR) {
            s->rx_off = s->rx_len = 0;
            on_bad_stream(c, code, text);
            return;
        }
        on_frame(c, &fr);
        s->rx_off += used;
    }
    if (s->rx_off == s->rx_len) s->rx_off = s->rx_len = 0;
}

static void read_input(ctx_t *c) {
    session_t *s = c->s;
    for (size_t budget = 0; budget < RX_BUDGET_BYTES;) {
        if (s->rx_len == s->rx_cap) {
            if (s->rx_off > 0) {
                memmove(s->rx, s->rx + s->rx_off, s->rx_len - s->rx_off);
                s->rx_len -= s->rx_off;
                s->rx_off = 0;
            } else {
                size_t cap = s->rx_cap * 2;
                if (cap > FRAME_HEADER_BYTES + (size_t)PROTO_MAX_PAYLOAD + RX_MIN_BYTES) return; /* parse first */
                uint8_t *b = realloc(s->rx, cap);
                if (!b) return;
                s->rx = b;
                s->rx_cap = cap;
            }
        }
        size_t room = s->rx_cap - s->rx_len;
        if (room > RX_CHUNK_BYTES) room = RX_CHUNK_BYTES;
        ssize_t r = recv(s->fd, s->rx + s->rx_len, room, 0);
        if (r < 0 && errno == EINTR) continue;
        if (r < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) return;
        if (r <= 0) {
            const char *why = r == 0 ? "the host closed the connection" : strerror(errno);
            if (r < 0) say("host %s: %s", s->peer, why);
            process_input(c); /* what came before the end still counts */
            if (s->run_active) {
                request_end(c, CAUSE_LINK_LOST, r == 0 ? why : "the host reset the connection");
                s->no_done = 1;
            }
            if (s->fd >= 0) start_closing(s); /* answers to its last frames still go out (a half-closed host reads them) */
            return;
        }
        s->rx_len += (size_t)r;
        budget += (size_t)r;
        s->last_rx_ns = now_ns(); /* any byte is a sign of life */
        process_input(c);
        if (s->fd < 0 || s->closing || s->end_requested) return;
        /* on until EAGAIN: a host that sent its last frame and hung up is seen to have hung up
         * before a new connection is accepted (else the reconnecting host would be told BUSY) */
    }
}

/* ------------------------------------------------------------------ sessions */

static session_t *session_new(int fd, const char *peer) {
    session_t *s = calloc(1, sizeof *s);
    if (!s) return NULL;
    s->rx = malloc(RX_MIN_BYTES);
    if (!s->rx) {
        free(s);
        return NULL;
    }
    s->rx_cap = RX_MIN_BYTES;
    s->fd = fd;
    snprintf(s->peer, sizeof s->peer, "%s", peer);
    frame_decoder_init(&s->dec, PROTO_MAX_PAYLOAD);
    s->last_rx_ns = s->last_tx_ns = now_ns();
    return s;
}

static void session_free(ctx_t *c) {
    session_t *s = c->s;
    server_t *srv = c->srv;
    session_close_fd(s);
    plan_free(s->plan);
    free(s->rx);
    free(s->tx);
    /* section 7: the safe output whenever a connection ends */
    srv->hal_ops->apply_safe_output(srv->hal, srv->cfg->rig.safe_output_V);
    srv->loop->output_V = srv->cfg->rig.safe_output_V;
    char safe[32];
    fmt_g(safe, sizeof safe, srv->loop->output_V);
    say("host %s disconnected; output at the safe %s V", s->peer, safe);
    free(s);
    c->s = NULL;
    c->idle_since_ns = now_ns();
}

static void accept_hosts(ctx_t *c) {
    for (;;) {
        struct sockaddr_storage sa;
        socklen_t sl = sizeof sa;
        int fd = accept(c->srv->listen_fd, (struct sockaddr *)&sa, &sl);
        if (fd < 0) return; /* nobody after all, or the host gave up already */
        char peer[80];
        peer_name(&sa, peer, sizeof peer);
        set_nonblocking(fd);
        int one = 1;
        setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
        if (c->s) { /* one host at a time: ERROR BUSY, close */
            const char *text = "target busy: another host is connected";
            uint8_t frame[FRAME_HEADER_BYTES + 128];
            size_t len = msg_encode_error(frame + FRAME_HEADER_BYTES, ERR_BUSY, text);
            frame_seal(frame, PROTO_VERSION, MSG_ERROR, 0, (uint32_t)len);
            ssize_t w = send(fd, frame, FRAME_HEADER_BYTES + len, MSG_NOSIGNAL);
            (void)w;
            close(fd);
            c->refused++;
            say("host %s refused: busy (another host is connected)", peer);
            continue;
        }
        session_t *s = session_new(fd, peer);
        if (!s) {
            close(fd);
            continue;
        }
        c->s = s;
        c->sessions++;
        say("host %s connected", peer);
    }
}

/* deadlines: host silence, a stalled send, a close that takes too long */
static void check_timeouts(ctx_t *c) {
    session_t *s = c->s;
    server_t *srv = c->srv;
    int64_t t = now_ns();
    int64_t silence_ns = (int64_t)llround(srv->cfg->link.silence_timeout_s * (double)NS_PER_S);
    if (s->fd >= 0 && s->tx_off < s->tx_len && t - s->last_tx_ns > silence_ns) {
        lost_writer(c, "send failed (timeout)");
        return;
    }
    if (s->fd >= 0 && s->closing && t - s->closing_since_ns > silence_ns) {
        session_close_fd(s);
        return;
    }
    if (s->fd < 0 || s->closing || t - s->last_rx_ns <= silence_ns) return;
    char text[128];
    if (s->run_active) {
        if (s->end_requested) return;
        snprintf(text, sizeof text, "host silent for more than %g s: safe output applied",
                 srv->cfg->link.silence_timeout_s);
        request_end(c, CAUSE_HOST_SILENCE, text);
        s->silence_after = 1;
        return;
    }
    snprintf(text, sizeof text, "no frame from the host for %g s; closing", srv->cfg->link.silence_timeout_s);
    send_error(c, ERR_SILENCE, text);
    start_closing(s);
}

/* one step of a session after poll: input, the stream, the end of a run, output, close */
static void service_session(ctx_t *c, short revents) {
    session_t *s = c->s;
    if (s->fd >= 0 && (revents & (POLLIN | POLLHUP | POLLERR)) && !s->closing && !s->end_requested) read_input(c);
    else if (s->fd >= 0 && (revents & (POLLHUP | POLLERR)) && s->closing) session_close_fd(s);
    if (s->run_active) pump_ring(c);
    /* the run is over once the loop has finished and every block is out; a stalled link holds its
     * DONE until the host ends the run (STOP, ABORT, silence, link) */
    if (s->run_active && loop_finished(c->srv->loop) && !ring_consumer_slot(c->srv->ring) &&
        (!s->stalled || s->end_requested || s->fd < 0)) {
        finish_run(c);
        process_input(c); /* frames that came while the run was being ended */
    }
    if (c->stopping && s->run_active) request_end(c, CAUSE_TARGET_FAULT, "target shut down");
    if (c->stopping && !s->run_active) start_closing(s);
    if (s->fd >= 0) tx_write(c);
    if (s->fd >= 0) check_timeouts(c);
    if (s->fd >= 0 && s->closing && s->tx_off == s->tx_len && !s->run_active) {
        shutdown(s->fd, SHUT_WR);
        char sink[4096]; /* what the host sent meanwhile: read, so that close sends FIN, not RST */
        while (recv(s->fd, sink, sizeof sink, 0) > 0) {
        }
        session_close_fd(s);
    }
    if (s->fd < 0 && !s->run_active) session_free(c);
}

int server_run(server_t *srv) {
    ctx_t ctx = {.srv = srv, .idle_since_ns = now_ns()};
    ctx_t *c = &ctx;
    const options_t *opt = srv->opt;
    for (;;) {
        session_t *s = c->s;
        if (!s && c->stopping) break;
        if (!s && opt->max_sessions > 0 && c->sessions >= (unsigned)opt->max_sessions) break;
        if (!s && opt->idle_exit_s > 0 && s_of(now_ns() - c->idle_since_ns) > opt->idle_exit_s) {
            char t[32];
            fmt_g(t, sizeof t, opt->idle_exit_s);
            say("no host for %s s, exiting", t);
            break;
        }
        struct pollfd pf[4];
        int n = 0, i_conn = -1, i_listen = -1;
        pf[n++] = (struct pollfd){.fd = srv->signal_fd, .events = POLLIN};
        pf[n++] = (struct pollfd){.fd = srv->wake_fd, .events = POLLIN};
        if (!c->stopping && (!s || s->fd >= 0)) { /* not while a closed host's run is being wound up */
            i_listen = n;
            pf[n++] = (struct pollfd){.fd = srv->listen_fd, .events = POLLIN};
        }
        if (s && s->fd >= 0) {
            short ev = 0;
            if (!s->closing && !s->end_requested) ev |= POLLIN; /* POLLHUP and POLLERR come anyway */
            if (s->tx_off < s->tx_len) ev |= POLLOUT;
            i_conn = n;
            pf[n++] = (struct pollfd){.fd = s->fd, .events = ev};
        }
        int timeout = POLL_MAX_MS;
        if (s && s->run_active && s->end_requested) timeout = 1; /* the loop ends within a sample */
        if (poll(pf, (nfds_t)n, timeout) < 0 && errno != EINTR) {
            say("poll failed: %s", strerror(errno));
            break;
        }
        if (pf[0].revents & POLLIN) {
            char b[64];
            while (read(srv->signal_fd, b, sizeof b) > 0) {
            }
            c->stopping = 1;
        }
        if (pf[1].revents & POLLIN) {
            uint64_t b[512]; /* an eventfd reads as one 8-byte counter, a pipe as its bytes */
            while (read(srv->wake_fd, b, sizeof b) > 0) {
            }
        }
        if (s) {
            /* a host that closed and at once reconnected (one connection per run): its FIN came
             * before the new SYN; read that end first, so that it is not told BUSY */
            short rev = i_conn >= 0 ? pf[i_conn].revents : 0;
            if (i_listen >= 0 && (pf[i_listen].revents & POLLIN) && s->fd >= 0 && !(rev & POLLIN)) {
                struct pollfd q = {.fd = s->fd, .events = POLLIN};
                if (poll(&q, 1, 0) > 0) rev |= q.revents;
            }
            service_session(c, rev);
        }
        if (i_listen >= 0 && (pf[i_listen].revents & POLLIN)) accept_hosts(c);
    }
    if (c->s) { /* bounded: a session that cannot finish is dropped */
        session_close_fd(c->s);
        if (!c->s->run_active) session_free(c);
    }
    return 0;
}
