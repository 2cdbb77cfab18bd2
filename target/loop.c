#define _GNU_SOURCE /* pthread attributes, clock_nanosleep, prctl */
#include "loop.h"

#include <errno.h>
#include <math.h>
#include <sched.h>
#include <stdio.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#ifdef __linux__
#include <sys/prctl.h>
#endif

#include "numeric.h"
#include "proto.h"

#define LOOP_STACK_BYTES (256u * 1024u)   /* the control thread's stack, prefaulted */
#define LOOP_STACK_PREFAULT (64u * 1024u)
#define UNPACED_WAIT_NS 50000             /* unpaced: a full ring is waited out in steps of 50 us */
#define P99_FRACTION 0.99

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * NS_PER_S + ts.tv_nsec;
}

static void sleep_until_ns(int64_t t) {
    struct timespec ts = {.tv_sec = (time_t)(t / NS_PER_S), .tv_nsec = (long)(t % NS_PER_S)};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
}

static void wake(loop_t *l) {
    /* 8 bytes: an eventfd's increment (a pipe takes them as 8 bytes); non-blocking, and a full
     * counter or pipe has woken the reader already */
    const uint64_t one = 1;
    ssize_t rc = write(l->wake_fd, &one, sizeof one);
    (void)rc;
}

/* Python's float modulo (the kernel's `%`): the result takes the sign of m */
static double py_mod(double x, double m) {
    double r = fmod(x, m);
    if (r != 0.0) {
        if ((r < 0.0) != (m < 0.0)) r += m;
    } else {
        r = copysign(0.0, m);
    }
    return r;
}

static void lateness_summary(loop_t *l, run_result_t *res) {
    if (!res->lateness_count) return;
    uint64_t rank = (uint64_t)ceil(P99_FRACTION * (double)res->lateness_count);
    uint64_t cum = 0;
    for (uint32_t b = 0; b <= LAT_HIST_US; b++) {
        cum += l->hist[b];
        if (cum >= rank) {
            res->p99_lateness_s = b == LAT_HIST_US ? res->max_lateness_s : (double)(b + 1) / US_PER_S;
            break;
        }
    }
    if (res->p99_lateness_s > res->max_lateness_s) res->p99_lateness_s = res->max_lateness_s;
}

/* One plan, sample by sample (section 6). */
static void run_plan(loop_t *l) {
    plan_t *p = l->plan;
    run_result_t *res = &l->result;
    memset(res, 0, sizeof *res);
    ring_t *ring = l->ring;
    const uint32_t n = p->n, nc = p->nc, delay_len = p->nd + 1u, block = ring->block_samples;
    const double *A = p->A, *B = p->B, *C = p->C, *D = p->D, *r = p->r_m, *uff = p->u_ff_V, *d = p->d_V;
    double *xc = p->xc, *xc_next = p->xc_next, *dbuf = p->dbuf_V;
    const double u_bias = p->u_bias_V, u_gain = p->u_gain, jit_amp = p->jitter_amplitude_V;
    const double jit_w = p->jitter_freq_rad_s, jit_ph = p->jitter_phase_rad, Ts = p->Ts_s;
    const double u_lo = p->u_min_V, u_hi = p->u_max_V, y_lo = p->y_min_m, y_hi = p->y_max_m;
    const int64_t Ts_ns = l->Ts_ns, half_Ts_ns = l->Ts_ns / 2;
    memcpy(xc, p->xc0, sizeof(double) * nc);
    for (uint32_t i = 0; i < delay_len; i++) dbuf[i] = p->u_hold_V;
    memset(l->hist, 0, sizeof l->hist);
    int64_t max_late_ns = 0;
    char err[128];
    int stop = LOOP_STOP_COMPLETE, cause = CAUSE_COMPLETE;
    sample_block_t *blk = NULL;
    uint32_t fill = 0, recorded = 0;
    if (l->hal_ops->begin_run(l->hal, p->x0, p->seed, err, sizeof err)) {
        stop = LOOP_STOP_HAL_BEGIN;
        cause = CAUSE_TARGET_FAULT;
        res->t0_ns = now_ns();
        goto done;
    }
    const int64_t t0 = now_ns();
    res->t0_ns = t0;
    atomic_store_explicit(&l->run_t0_ns, t0, memory_order_release);
    for (uint32_t k = 0; k < n; k++) {
        const int64_t release = t0 + (int64_t)k * Ts_ns;
        if (l->realtime) sleep_until_ns(release);
        int req = atomic_load_explicit(&l->end_request, memory_order_acquire);
        if (req != CAUSE_NONE) {
            stop = LOOP_STOP_REQUESTED;
            cause = req;
            break;
        }
        if (!blk) {
            while (!(blk = ring_producer_slot(ring))) {
                if (l->realtime) break; /* never wait in a paced run */
                struct timespec pause = {0, UNPACED_WAIT_NS};
                nanosleep(&pause, NULL);
                if ((req = atomic_load_explicit(&l->end_request, memory_order_acquire)) != CAUSE_NONE) break;
            }
            if (!blk) {
                stop = req != CAUSE_NONE ? LOOP_STOP_REQUESTED : LOOP_STOP_QUEUE_FULL;
                cause = req != CAUSE_NONE ? req : CAUSE_HOST_SILENCE;
                break;
            }
            blk->k0 = k;
            fill = 0;
        }
        /* --- measurement */
        double y;
        if (l->hal_ops->read_measurement(l->hal, &y)) {
            stop = LOOP_STOP_HAL_READ;
            cause = CAUSE_TARGET_FAULT;
            res->k_last = k;
            break;
        }
        const double rk = r[k];
        /* --- controller: u_c = C xc + D [r, y];  xc <- A xc + B [r, y]  (sums in index order) */
        double uc = D[0] * rk + D[1] * y;
        for (uint32_t i = 0; i < nc; i++) uc += C[i] * xc[i];
        for (uint32_t i = 0; i < nc; i++) {
            double acc = B[2 * i] * rk + B[2 * i + 1] * y;
            for (uint32_t j = 0; j < nc; j++) acc += A[i * nc + j] * xc[j];
            xc_next[i] = acc;
        }
        double *swap = xc;
        xc = xc_next;
        xc_next = swap;
        /* --- command: pre-compensation, feedforward, jitter */
        double u = u_bias + u_gain * (uc + uff[k]);
        if (jit_amp != 0.0) {
            double ph = py_mod(jit_w * ((double)k * Ts) + jit_ph, TM_TWO_PI);
            if (ph < TM_PI)
                u += jit_amp;
            else
                u -= jit_amp;
        }
        blk->r_m[fill] = rk;
        blk->d_V[fill] = d[k];
        /* --- divergence: recorded as computed, never applied (section 7) */
        if (!isfinite(u) || !isfinite(y)) {
            blk->y_m[fill] = y;
            blk->u_V[fill] = u;
            fill++;
            recorded++;
            res->k_last = k;
            res->y_last_m = y;
            res->u_last_V = u;
            stop = LOOP_STOP_DIVERGED;
            cause = CAUSE_TARGET_FAULT;
            break;
        }
        /* --- limits, record */
        if (u < u_lo)
            u = u_lo;
        else if (u > u_hi)
            u = u_hi;
        blk->y_m[fill] = y;
        blk->u_V[fill] = u;
        fill++;
        recorded++;
        /* --- stroke watchdog: the sample is sent, the plant is not driven by it */
        if (y < y_lo || y > y_hi) {
            res->k_last = k;
            res->y_last_m = y;
            res->u_last_V = u;
            stop = LOOP_STOP_WATCHDOG;
            cause = CAUSE_WATCHDOG;
            break;
        }
        /* --- delay to the sample, disturbance, limits again: the plant input for [t, t + Ts) */
        const uint32_t w = k % delay_len;
        dbuf[w] = u;
        double v = dbuf[w + 1 < delay_len ? w + 1 : 0] + d[k];
        if (v < u_lo)
            v = u_lo;
        else if (v > u_hi)
            v = u_hi;
        if (l->hal_ops->write_command(l->hal, v)) {
            res->k_last = k;
            stop = LOOP_STOP_HAL_WRITE;
            cause = CAUSE_TARGET_FAULT;
            break;
        }
        l->output_V = v;
        if (l->realtime) {
            int64_t late = now_ns() - release;
            if (late < 0) late = 0;
            if (late > max_late_ns) max_late_ns = late;
            int64_t bin = late / 1000;
            l->hist[bin < LAT_HIST_US ? bin : LAT_HIST_US]++;
            res->lateness_count++;
            if (late > half_Ts_ns) res->late_samples++;
            if (late > Ts_ns) res->deadline_misses++;
        }
        if (fill == block) {
            blk->n = fill;
            ring_publish(ring);
            wake(l);
            blk = NULL;
        }
    }
    if (stop == LOOP_STOP_COMPLETE && l->realtime) sleep_until_ns(t0 + (int64_t)n * Ts_ns); /* the last period */
done:
    /* section 7: safe output whenever a run ends, for any cause */
    l->hal_ops->apply_safe_output(l->hal, l->safe_output_V);
    l->output_V = l->safe_output_V;
    if (blk && fill > 0) {
        blk->n = fill;
        ring_publish(ring);
    }
    res->stop = stop;
    res->cause = cause;
    res->n_samples = recorded;
    res->max_lateness_s = (double)max_late_ns / (double)NS_PER_S;
    lateness_summary(l, res);
    atomic_store_explicit(&l->finished, 1, memory_order_release);
    wake(l);
}

static void prefault_stack(void) {
    volatile unsigned char buf[LOOP_STACK_PREFAULT];
    for (size_t i = 0; i < sizeof buf; i += 4096) buf[i] = 0;
}

static void *loop_main(void *arg) {
    loop_t *l = arg;
#ifdef __linux__
    prctl(PR_SET_TIMERSLACK, 1UL, 0UL, 0UL, 0UL); /* 1 ns: normal-priority sleeps wake on time too */
#endif
    prefault_stack();
    for (;;) {
        while (sem_wait(&l->go) != 0 && errno == EINTR) {
        }
        if (atomic_load(&l->quit)) break;
        run_plan(l);
    }
    return NULL;
}

int loop_init(loop_t *l, const hal_ops_t *ops, hal_t *hal, ring_t *ring, int wake_fd, double Ts_s, int realtime,
              int rt_priority, double safe_output_V, char *sched, size_t schedlen, char *err, size_t errlen) {
    memset(l, 0, sizeof *l);
    l->hal_ops = ops;
    l->hal = hal;
    l->ring = ring;
    l->wake_fd = wake_fd;
    l->Ts_s = Ts_s;
    l->Ts_ns = (int64_t)llround(Ts_s * (double)NS_PER_S);
    l->realtime = realtime;
    l->safe_output_V = safe_output_V;
    l->output_V = safe_output_V;
    atomic_init(&l->end_request, CAUSE_NONE);
    atomic_init(&l->finished, 0);
    atomic_init(&l->quit, 0);
    atomic_init(&l->run_t0_ns, 0);
    if (sem_init(&l->go, 0, 0)) {
        snprintf(err, errlen, "cannot create the control thread's semaphore: %s", strerror(errno));
        return -1;
    }
    pthread_attr_t attr;
    pthread_attr_init(&attr);
    pthread_attr_setstacksize(&attr, LOOP_STACK_BYTES);
    snprintf(sched, schedlen, "normal");
    int rc = -1;
    if (realtime && rt_priority > 0) {
        int lo = sched_get_priority_min(SCHED_FIFO), hi = sched_get_priority_max(SCHED_FIFO);
        struct sched_param sp = {.sched_priority = rt_priority < lo ? lo : rt_priority > hi ? hi : rt_priority};
        pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&attr, SCHED_FIFO);
        pthread_attr_setschedparam(&attr, &sp);
        rc = pthread_create(&l->thread, &attr, loop_main, l);
        if (rc == 0)
            snprintf(sched, schedlen, "SCHED_FIFO %d", sp.sched_priority);
        else
            snprintf(sched, schedlen, "normal (SCHED_FIFO refused: %s)", strerror(rc));
        pthread_attr_setinheritsched(&attr, PTHREAD_INHERIT_SCHED);
    }
    if (rc != 0) rc = pthread_create(&l->thread, &attr, loop_main, l);
    pthread_attr_destroy(&attr);
    if (rc != 0) {
        snprintf(err, errlen, "cannot start the control thread: %s", strerror(rc));
        sem_destroy(&l->go);
        return -1;
    }
    return 0;
}

void loop_start(loop_t *l, plan_t *plan) {
    l->plan = plan;
    atomic_store_explicit(&l->end_request, CAUSE_NONE, memory_order_relaxed);
    atomic_store_explicit(&l->finished, 0, memory_order_relaxed);
    sem_post(&l->go); /* a release: the plan and the flags are visible to the loop */
}

void loop_request_end(loop_t *l, int cause) {
    int none = CAUSE_NONE;
    atomic_compare_exchange_strong_explicit(&l->end_request, &none, cause, memory_order_release, memory_order_relaxed);
}

run_result_t loop_collect(loop_t *l) {
    run_result_t r = l->result;
    atomic_store_explicit(&l->finished, 0, memory_order_relaxed);
    l->plan = NULL;
    return r;
}

void loop_shutdown(loop_t *l) {
    loop_request_end(l, CAUSE_TARGET_FAULT); /* a run still going ends before its next sample */
    atomic_store(&l->quit, 1);
    sem_post(&l->go);
    pthread_join(l->thread, NULL);
    sem_destroy(&l->go);
}
