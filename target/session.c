/* The protocol's state machine for one connection (docs/protocol.md section 4): HELLO, LOAD,
 * START, HEARTBEAT, STOP/ABORT, errors in and out of a run; the SAMPLES stream from the control
 * loop's ring with the injected faults; the end of a run (DONE, the log line). The socket side
 * (buffers, timeouts, poll) is server.c's. */
#define _GNU_SOURCE
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "loop.h"
#include "msg.h"
#include "proto.h"
#include "session.h"
#include "text.h"

#define SOFTWARE "twomass-target 1.0 (C reference target, protocol v1)"
#define TARGET_NAME "twomass-target"
#define INFO_MAX 65000                  /* HELLO info: fits a str, with CONFIG_MAX_FILES long paths */

static const char *const STATE_NAMES[] = {"connected", "idle", "loaded", "running"};

/* the run is over (loop finished, ring drained): DONE, the log line, then what was to follow */
void finish_run(ctx_t *c) {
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
void pump_ring(ctx_t *c) {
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
        if (code == ERR_BAD_PLAN && (s->state == ST_IDLE || s->state == ST_LOADED)) {
            plan_free(s->plan); /* a LOAD refused with BAD_PLAN (its N, nc or nd) leaves no plan loaded (section 3) */
            s->plan = NULL;
            s->state = ST_IDLE;
        }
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

void on_frame(ctx_t *c, const frame_t *fr) {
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
void on_bad_stream(ctx_t *c, unsigned code, const char *text) {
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
