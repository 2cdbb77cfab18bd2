/* The network thread: the listening socket, connections, their buffers, timeouts and poll.
 *
 * Everything here is non-blocking and driven by one poll(2): the listening socket, the host's
 * connection, the control loop's wake-up pipe and the signal pipe. Frames from the host are
 * parsed from a receive buffer; frames to the host are queued in a send buffer and written as the
 * socket takes them. A run is handed to the control loop (loop.c); its samples come back through
 * the SPSC ring and go out as SAMPLES frames; when the loop has finished (safe output applied)
 * and the ring is drained, DONE is queued. The protocol's state machine is session.c's. */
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
#include "session.h"
#include "text.h"

#define RX_MIN_BYTES (64u * 1024u)      /* receive buffer to start with */
#define RX_CHUNK_BYTES (1u << 20)       /* at most this much per recv */
#define RX_BUDGET_BYTES (4u << 20)      /* per wake-up: a host that floods the link does not starve the stream */
#define TX_MAX_BYTES (16u * 1024u * 1024u) /* a host that lets more pile up has stopped reading */
#define POLL_MAX_MS 50                  /* the longest poll: stop requests and deadlines are seen within it */
#define LISTEN_BACKLOG 8

/* ------------------------------------------------------------------ small helpers */

void say(const char *fmt, ...) {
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

void session_close_fd(session_t *s) {
    if (s->fd >= 0) {
        close(s->fd);
        s->fd = -1;
    }
    s->tx_off = s->tx_len = 0;
    s->late_len = 0;
}

uint8_t *tx_begin(session_t *s, size_t payload_len) {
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

void tx_end(session_t *s, uint8_t type, size_t payload_len, uint8_t version) {
    if (s->tx_len == s->tx_off) s->last_tx_ns = now_ns(); /* the send-stall clock starts with the first pending byte */
    frame_seal(s->tx + s->tx_len, version, type, s->tx_seq++, (uint32_t)payload_len);
    s->tx_len += FRAME_HEADER_BYTES + payload_len;
    s->tx_total += FRAME_HEADER_BYTES + payload_len;
}

void send_error(ctx_t *c, unsigned code, const char *text) {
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

void request_end(ctx_t *c, int cause, const char *reason) {
    session_t *s = c->s;
    if (!s->run_active || s->end_requested) return;
    s->end_requested = 1;
    s->end_cause = cause;
    snprintf(s->end_reason, sizeof s->end_reason, "%s", reason);
    loop_request_end(c->srv->loop, cause);
}

/* the host stopped reading or reset the link: nothing more can be sent */
void lost_writer(ctx_t *c, const char *why) {
    session_t *s = c->s;
    say("host %s: %s; closing", s->peer, why);
    char reason[REASON_MAX];
    snprintf(reason, sizeof reason, "host stopped reading (%s)", why);
    request_end(c, strstr(why, "timeout") || strstr(why, "full") ? CAUSE_HOST_SILENCE : CAUSE_LINK_LOST, reason);
    s->no_done = 1;
    session_close_fd(s);
}

void start_closing(session_t *s) {
    if (!s->closing) {
        s->closing = 1;
        s->closing_since_ns = now_ns();
    }
}



/* ------------------------------------------------------------------ the SAMPLES stream */




/* ------------------------------------------------------------------ the state machine */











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
