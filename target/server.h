/* The network thread: the listening socket, one host at a time, the protocol's state machine
 * (docs/protocol.md section 4), the timeouts (section 5), and the SAMPLES stream fed from the
 * control loop's ring. It runs in the main thread; the control loop runs in its own. */
#ifndef TM_SERVER_H
#define TM_SERVER_H

#include <stddef.h>

#include "config.h"
#include "hal.h"
#include "loop.h"
#include "options.h"
#include "ring.h"

typedef struct {
    const target_config_t *cfg;
    options_t *opt;
    const hal_ops_t *hal_ops;
    hal_t *hal;
    loop_t *loop;
    ring_t *ring;
    int listen_fd;
    int wake_fd;   /* read end of the loop's wake-up pipe */
    int signal_fd; /* read end of the signal pipe (SIGINT, SIGTERM) */
    uint32_t block_samples;
    char address[128]; /* HOST:PORT as listening */
    char scheduling[128];         /* the control thread's */
    char network_scheduling[64];  /* this thread's */
    int memory_locked;
} server_t;

/* Listen on opt->host:opt->port; fills address. 0, or -1 with a one-line err. */
int server_listen(server_t *srv, char *err, size_t errlen);
/* Serve until a signal, --max-sessions or --idle-exit. Returns 0. */
int server_run(server_t *srv);

#endif
