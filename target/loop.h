/* The real-time control loop: one thread that runs an uploaded plan sample by sample at Ts
 * (docs/protocol.md sections 6-8), talks to the hardware through the HAL and hands the recorded
 * samples to the network thread through a preallocated SPSC ring. It never touches the socket,
 * never allocates and never takes a lock while a run is going. */
#ifndef TM_LOOP_H
#define TM_LOOP_H

#include <pthread.h>
#include <semaphore.h>
#include <stdatomic.h>
#include <stdint.h>

#include "hal.h"
#include "plan.h"
#include "ring.h"

#define LAT_HIST_US 20000 /* per-sample lateness histogram: 1 us bins up to 20 ms, then one overflow bin */

/* Why the loop stopped, beside the cause (for the DONE reason). */
enum loop_stop {
    LOOP_STOP_NONE = 0,
    LOOP_STOP_REQUESTED,  /* the network thread asked (STOP, ABORT, silence, link, protocol, shutdown) */
    LOOP_STOP_COMPLETE,   /* all N samples */
    LOOP_STOP_WATCHDOG,   /* y left [y_min, y_max] */
    LOOP_STOP_DIVERGED,   /* non-finite command or measurement */
    LOOP_STOP_QUEUE_FULL, /* paced: the network thread fell behind by the whole ring */
    LOOP_STOP_HAL_READ,   /* the HAL failed */
    LOOP_STOP_HAL_WRITE,
    LOOP_STOP_HAL_BEGIN,
};

typedef struct {
    int stop;             /* enum loop_stop */
    int cause;            /* enum run_cause */
    uint32_t n_samples;   /* recorded (and queued for sending) */
    uint32_t k_last;      /* the last recorded sample (watchdog, diverged) */
    double y_last_m;
    double u_last_V;
    int64_t t0_ns;        /* CLOCK_MONOTONIC at sample 0 */
    /* lateness of each sample: from its release t0 + k Ts to the end of its write_command; paced runs only */
    uint32_t lateness_count;
    double max_lateness_s;
    double p99_lateness_s;   /* 1 us resolution (upper edge of the histogram bin) */
    uint32_t late_samples;   /* lateness > Ts / 2 */
    uint32_t deadline_misses; /* lateness > Ts: the command was not out before the next release */
} run_result_t;

typedef struct {
    /* fixed at loop_init */
    const hal_ops_t *hal_ops;
    hal_t *hal;
    ring_t *ring;
    int wake_fd; /* write end of the network thread's wake-up pipe (non-blocking) */
    int realtime;
    double Ts_s;
    int64_t Ts_ns;
    double safe_output_V;
    pthread_t thread;
    sem_t go;
    /* a run */
    plan_t *plan;              /* set before loop_start, read-only while the run goes */
    _Atomic int end_request;   /* CAUSE_NONE, or the cause the network thread asks the run to end with */
    _Atomic int finished;      /* 1: result is ready, the safe output applied, the last block published */
    _Atomic int quit;
    _Atomic int64_t run_t0_ns; /* t0 of the run going (for the network thread's stream lateness) */
    run_result_t result;
    uint32_t hist[LAT_HIST_US + 1];
    double output_V; /* the output applied now; read by the network thread only between runs */
} loop_t;

/* Start the control thread: SCHED_FIFO at rt_priority (realtime and rt_priority > 0) where
 * permitted. `sched` receives what it got ("SCHED_FIFO 10" or "normal (SCHED_FIFO refused: ...)"). */
int loop_init(loop_t *l, const hal_ops_t *ops, hal_t *hal, ring_t *ring, int wake_fd, double Ts_s, int realtime,
              int rt_priority, double safe_output_V, char *sched, size_t schedlen, char *err, size_t errlen);
/* Run `plan` now (the loop must be idle). */
void loop_start(loop_t *l, plan_t *plan);
/* Ask the run to end with `cause` (the first request wins); it ends before its next sample. */
void loop_request_end(loop_t *l, int cause);
static inline int loop_finished(loop_t *l) { return atomic_load_explicit(&l->finished, memory_order_acquire); }
/* After loop_finished: the result; the loop is idle again. */
run_result_t loop_collect(loop_t *l);
/* Stop the thread (no run may be going). */
void loop_shutdown(loop_t *l);

#endif
