/* twomass-target: the reference real-time target of the twomass rig protocol v1.
 *
 *   twomass-target [--host 127.0.0.1] [--port 7700] [--realtime] [--rt-priority 10] [--config F ...]
 *                  [--fault SPEC ...] [--block-ms 10] [--max-sessions N] [--idle-exit S]
 *                  [--hal twin] [--print-config]
 *
 * The flags and defaults of `twomass rig serve`. SIGINT and SIGTERM end a run with the safe output
 * (DONE, cause TARGET_FAULT, "target shut down"), close the connection and exit 0. A bad flag or
 * configuration: one line "error: ..." on stderr, exit 2. */
#define _GNU_SOURCE /* pipe2-free: fcntl; mlockall, sigaction */
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <unistd.h>
#ifdef __linux__
#include <sys/eventfd.h>
#endif

#include "config.h"
#include "crc32.h"
#include "hal.h"
#include "loop.h"
#include "options.h"
#include "ring.h"
#include "server.h"
#include "text.h"
#include "twin.h"

#define EXIT_USAGE 2         /* a bad flag or configuration, as the twomass CLI */
#define RING_MARGIN_S 1.0    /* the sample queue holds 2 silence timeouts + this much of a run */
#define RING_MIN_BLOCKS 16
#define MS_PER_S 1e3
#define EXIT_TERMINATED 143  /* 128 + SIGTERM, as the twomass CLI */
#define PARENT_PID_VARIABLE "TWOMASS_PARENT_PID"

static int signal_pipe[2] = {-1, -1};
static volatile sig_atomic_t got_signal;

static void on_signal(int signo) {
    int saved = errno;
    got_signal = signo;
    ssize_t rc = write(signal_pipe[1], "x", 1);
    (void)rc;
    errno = saved;
}

static void usage(FILE *out) {
    fprintf(out,
            "usage: twomass-target [--host HOST] [--port PORT] [--realtime] [--rt-priority N] [--config FILE]...\n"
            "                      [--fault SPEC]... [--block-ms MS] [--max-sessions N] [--idle-exit SECONDS]\n"
            "                      [--hal NAME] [--print-config]\n"
            "\n"
            "The reference real-time target of the twomass rig protocol v1 (docs/protocol.md).\n"
            "  --host HOST         address to listen on (default %s)\n"
            "  --port PORT         TCP port, 0: any free port (default %d)\n"
            "  --realtime          pace the loop at Ts (clock_nanosleep), SCHED_FIFO and mlockall where permitted\n"
            "  --rt-priority N     with --realtime: the control thread's SCHED_FIFO priority, 0: normal (default %d)\n"
            "  --config FILE, -c   a twomass TOML ([plant], [rig], [actuator], [sim], [sim.plant], [link]); repeatable\n"
            "  --fault SPEC        inject once: drop-after=N, stall-after=N, corrupt-after=N, bad-version (repeatable)\n"
            "  --block-ms MS       samples per SAMPLES frame, as a duration (default %g)\n"
            "  --max-sessions N    exit after serving this many connections\n"
            "  --idle-exit S       exit after this many seconds without a connection\n"
            "  --hal NAME          the I/O: %s (default %s)\n"
            "  --print-config      print the effective configuration and the twin's discretisation as JSON, exit\n",
            OPT_DEFAULT_HOST, OPT_DEFAULT_PORT, OPT_DEFAULT_RT_PRIORITY, OPT_DEFAULT_BLOCK_MS, hal_names(),
            OPT_DEFAULT_HAL);
}

static int fail(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static int fail(const char *fmt, ...) {
    char msg[1024];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    char line[1100];
    text_one_line(line, sizeof line, msg, strlen(msg));
    fprintf(stderr, "error: %s\n", line);
    return EXIT_USAGE;
}

static int parse_long(const char *flag, const char *s, long *out) {
    char *end;
    errno = 0;
    long v = strtol(s, &end, 10);
    if (errno || end == s || *end) return fail("%s must be an integer, got '%s'", flag, s);
    *out = v;
    return 0;
}

static int parse_double(const char *flag, const char *s, double *out) {
    char *end;
    errno = 0;
    double v = strtod(s, &end);
    if (errno == ERANGE && fabs(v) > 1.0) v = INFINITY;
    if (end == s || *end || isnan(v)) return fail("%s must be a number, got '%s'", flag, s);
    *out = v;
    return 0;
}

static const struct {
    const char *name;
    int takes_value;
} FLAGS[] = {{"--host", 1},        {"--port", 1},      {"--realtime", 0},     {"--rt-priority", 1},
             {"--config", 1},      {"--fault", 1},     {"--block-ms", 1},     {"--max-sessions", 1},
             {"--idle-exit", 1},   {"--hal", 1},       {"--print-config", 0}, {"--help", 0},
             {"-h", 0}};

static int parse_args(int argc, char **argv, options_t *o) {
    memset(o, 0, sizeof *o);
    o->host = OPT_DEFAULT_HOST;
    o->port = OPT_DEFAULT_PORT;
    o->rt_priority = OPT_DEFAULT_RT_PRIORITY;
    o->block_ms = OPT_DEFAULT_BLOCK_MS;
    o->hal = OPT_DEFAULT_HAL;
    for (int i = 1; i < argc; i++) {
        char flag[64];
        const char *arg = argv[i], *val = NULL;
        const char *eq = strncmp(arg, "--", 2) == 0 ? strchr(arg, '=') : NULL;
        if (eq) {
            snprintf(flag, sizeof flag, "%.*s", (int)(eq - arg), arg);
            val = eq + 1;
        } else {
            snprintf(flag, sizeof flag, "%s", arg);
        }
        if (strcmp(flag, "-c") == 0) snprintf(flag, sizeof flag, "--config");
        int takes = -1;
        for (size_t k = 0; k < sizeof FLAGS / sizeof FLAGS[0]; k++)
            if (strcmp(flag, FLAGS[k].name) == 0) takes = FLAGS[k].takes_value;
        if (takes < 0) return fail("no such option: %s (see --help)", flag);
        if (takes && !val) {
            if (i + 1 >= argc) return fail("option %s requires a value", flag);
            val = argv[++i];
        }
        if (!takes && val) return fail("option %s takes no value", flag);
        long n;
        if (strcmp(flag, "--help") == 0 || strcmp(flag, "-h") == 0) {
            usage(stdout);
            exit(0);
        } else if (strcmp(flag, "--realtime") == 0) {
            o->realtime = 1;
        } else if (strcmp(flag, "--print-config") == 0) {
            o->print_config = 1;
        } else if (strcmp(flag, "--host") == 0) {
            if (!val[0]) return fail("--host must not be empty");
            o->host = val;
        } else if (strcmp(flag, "--port") == 0) {
            if (parse_long("--port", val, &n)) return EXIT_USAGE;
            if (n < 0 || n > OPT_MAX_PORT) return fail("--port must be in 0..%d, got %ld", OPT_MAX_PORT, n);
            o->port = (int)n;
        } else if (strcmp(flag, "--rt-priority") == 0) {
            if (parse_long("--rt-priority", val, &n)) return EXIT_USAGE;
            if (n < 0 || n > OPT_MAX_RT_PRIORITY)
                return fail("--rt-priority must be in 0..%d, got %ld", OPT_MAX_RT_PRIORITY, n);
            o->rt_priority = (int)n;
        } else if (strcmp(flag, "--config") == 0) {
            if (o->n_config >= CONFIG_MAX_FILES) return fail("at most %d --config files", CONFIG_MAX_FILES);
            o->config_paths[o->n_config++] = val;
        } else if (strcmp(flag, "--fault") == 0) {
            char err[256];
            if (o->n_faults >= OPT_MAX_FAULTS) return fail("at most %d --fault", OPT_MAX_FAULTS);
            if (fault_parse(val, &o->faults[o->n_faults], err, sizeof err)) return fail("%s", err);
            o->n_faults++;
        } else if (strcmp(flag, "--block-ms") == 0) {
            if (parse_double("--block-ms", val, &o->block_ms)) return EXIT_USAGE;
            if (!(o->block_ms > 0)) {
                char g[32];
                fmt_g(g, sizeof g, o->block_ms);
                return fail("--block-ms must be > 0, got %s", g);
            }
        } else if (strcmp(flag, "--max-sessions") == 0) {
            if (parse_long("--max-sessions", val, &n)) return EXIT_USAGE;
            if (n < 1) return fail("--max-sessions must be >= 1, got %ld", n);
            o->max_sessions = n;
        } else if (strcmp(flag, "--idle-exit") == 0) {
            if (parse_double("--idle-exit", val, &o->idle_exit_s)) return EXIT_USAGE;
            if (!(o->idle_exit_s > 0)) {
                char g[32];
                fmt_g(g, sizeof g, o->idle_exit_s);
                return fail("--idle-exit must be > 0 s, got %s", g);
            }
        } else if (strcmp(flag, "--hal") == 0) {
            o->hal = val;
        } else {
            return fail("no such option: %s (see --help)", flag);
        }
    }
    return 0;
}

static void print_config(const target_config_t *cfg, uint32_t block_samples) {
    double Ad[TWIN_STATES * TWIN_STATES], Bd[TWIN_STATES], Ed[TWIN_STATES];
    int ok = twin_discretize(&cfg->sim_plant, cfg->rig.Ts_s, Ad, Bd, Ed) == 0;
    printf("{\"config\": ");
    config_write_json(stdout, cfg);
    static char buf[4096];
    sbuf_t sb;
    sb_init(&sb, buf, sizeof buf);
    sb_printf(&sb, ", \"block_samples\": %u, \"twin\": {\"u_d_V\": ", block_samples);
    sb_json_number(&sb, config_gravity_feedforward_V(&cfg->sim_plant));
    const struct {
        const char *name;
        const double *x;
        int n;
    } mats[] = {{"Ad", Ad, TWIN_STATES * TWIN_STATES}, {"Bd", Bd, TWIN_STATES}, {"Ed", Ed, TWIN_STATES}};
    for (size_t m = 0; m < 3; m++) {
        sb_printf(&sb, ", \"%s\": ", mats[m].name);
        if (!ok) {
            sb_printf(&sb, "null");
            continue;
        }
        sb_printf(&sb, "[");
        for (int i = 0; i < mats[m].n; i++) {
            char num[40];
            snprintf(num, sizeof num, "%.17g", mats[m].x[i]);
            sb_printf(&sb, "%s%s", i ? ", " : "", num);
        }
        sb_printf(&sb, "]");
    }
    sb_printf(&sb, "}}\n");
    fputs(buf, stdout);
}

static int make_pipe(int fds[2]);

/* The loop's wake-up: on Linux an eventfd, whose write takes a spinlock only (a pipe's write takes
 * the pipe's mutex, which the network thread may hold while preempted: a priority inversion). */
static int make_wakeup(int fds[2]) {
#ifdef __linux__
    int fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    if (fd >= 0) {
        fds[0] = fds[1] = fd;
        return 0;
    }
#endif
    return make_pipe(fds);
}

static int make_pipe(int fds[2]) {
    if (pipe(fds)) return -1;
    for (int i = 0; i < 2; i++) {
        fcntl(fds[i], F_SETFL, fcntl(fds[i], F_GETFL) | O_NONBLOCK);
        fcntl(fds[i], F_SETFD, FD_CLOEXEC);
    }
    return 0;
}

/* Started by twomass as a child (its processes.child_env sets TWOMASS_PARENT_PID): end with that parent, also
 * when it is SIGKILLed -- the kernel then sends SIGTERM (PR_SET_PDEATHSIG), which this target answers as an
 * operator's (safe output, exit).  A parent already gone: exit at once.  A value that is no pid is ignored. */
static void end_with_parent_if_asked(void) {
    const char *want = getenv(PARENT_PID_VARIABLE);
    if (!want || !*want) return;
    char *end = NULL;
    errno = 0;
    long pid = strtol(want, &end, 10);
    if (errno || *end != '\0' || pid <= 1) return;
    (void)unsetenv(PARENT_PID_VARIABLE); /* not passed on */
    if (prctl(PR_SET_PDEATHSIG, SIGTERM, 0, 0, 0) != 0) return;
    if ((long)getppid() != pid) _exit(EXIT_TERMINATED); /* the parent died before prctl: no signal will come */
}

int main(int argc, char **argv) {
    end_with_parent_if_asked();
    options_t opt;
    if (parse_args(argc, argv, &opt)) return EXIT_USAGE;
    setvbuf(stdout, NULL, _IOLBF, 0);
    (void)crc32_update(0, NULL, 0); /* build the CRC tables before any thread starts */
    static target_config_t cfg;
    char err[1024];
    if (config_load(&cfg, opt.config_paths, opt.n_config, err, sizeof err)) return fail("%s", err);
    /* as the emulator: round(block_s / Ts) samples, block_s in (0, silence_timeout_s] */
    double block_s = opt.block_ms / MS_PER_S;
    if (!(block_s > 0 && block_s <= cfg.link.silence_timeout_s)) {
        char a[32], b[32];
        fmt_g(a, sizeof a, cfg.link.silence_timeout_s);
        fmt_g(b, sizeof b, block_s);
        return fail("block length must be in (0, link.silence_timeout_s = %s] s, got %s s", a, b);
    }
    double blk = nearbyint(block_s / cfg.rig.Ts_s);
    uint32_t block_samples = blk < 1 ? 1u : (uint32_t)blk;
    if (opt.print_config) {
        print_config(&cfg, block_samples);
        return 0;
    }
    const hal_ops_t *hal_ops = hal_find(opt.hal);
    if (!hal_ops) return fail("unknown --hal '%s' (choose from %s)", opt.hal, hal_names());
    static ring_t ring;
    double span_s = 2.0 * cfg.link.silence_timeout_s + RING_MARGIN_S;
    size_t blocks = (size_t)ceil(span_s / (block_samples * cfg.rig.Ts_s));
    if (ring_init(&ring, blocks < RING_MIN_BLOCKS ? RING_MIN_BLOCKS : blocks, block_samples))
        return fail("out of memory for the sample queue");
    static server_t srv;
    srv.cfg = &cfg;
    srv.opt = &opt;
    srv.ring = &ring;
    srv.block_samples = block_samples;
    if (server_listen(&srv, err, sizeof err)) return fail("%s", err);
    if (strcmp(opt.host, "127.0.0.1") && strcmp(opt.host, "localhost") && strcmp(opt.host, "::1"))
        fprintf(stderr, "warning: the target listens on %s, beyond this machine\n", opt.host);
    hal_t *hal = NULL;
    if (hal_ops->open(&hal, &cfg, err, sizeof err)) return fail("%s", err);
    if (hal_ops->apply_safe_output(hal, cfg.rig.safe_output_V)) return fail("hal %s: cannot apply the safe output", hal_ops->name);
    int wake[2];
    if (make_wakeup(wake) || make_pipe(signal_pipe)) return fail("cannot create a pipe: %s", strerror(errno));
    if (opt.realtime) {
        if (mlockall(MCL_CURRENT | MCL_FUTURE) == 0)
            srv.memory_locked = 1;
        else
            fprintf(stderr, "warning: mlockall refused (%s): the target's memory may be paged out\n", strerror(errno));
    }
    /* the control thread must not take SIGINT/SIGTERM (they would interrupt its sleeps) */
    sigset_t block, old;
    sigemptyset(&block);
    sigaddset(&block, SIGINT);
    sigaddset(&block, SIGTERM);
    sigaddset(&block, SIGPIPE);
    pthread_sigmask(SIG_BLOCK, &block, &old);
    static loop_t loop;
    char sched[128];
    int rc = loop_init(&loop, hal_ops, hal, &ring, wake[1], cfg.rig.Ts_s, opt.realtime, opt.rt_priority,
                       cfg.rig.safe_output_V, sched, sizeof sched, err, sizeof err);
    pthread_sigmask(SIG_SETMASK, &old, NULL);
    if (rc) return fail("%s", err);
    if (opt.realtime && opt.rt_priority > 0 && strncmp(sched, "SCHED_FIFO", 10) != 0)
        fprintf(stderr, "warning: %s: the control loop runs at normal priority\n", sched);
    /* the network thread (this one) one step below the loop, so that the stream keeps up on a busy
     * machine without ever delaying a sample (it blocks in poll, never spins) */
    char net_sched[64] = "normal";
    if (opt.realtime && opt.rt_priority > 1 && strncmp(sched, "SCHED_FIFO", 10) == 0) {
        struct sched_param sp = {.sched_priority = opt.rt_priority - 1};
        if (pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0)
            snprintf(net_sched, sizeof net_sched, "SCHED_FIFO %d", sp.sched_priority);
    }
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);
    srv.hal_ops = hal_ops;
    srv.hal = hal;
    srv.loop = &loop;
    srv.wake_fd = wake[0];
    srv.signal_fd = signal_pipe[0];
    snprintf(srv.scheduling, sizeof srv.scheduling, "%s", sched);
    snprintf(srv.network_scheduling, sizeof srv.network_scheduling, "%s", net_sched);
    char faults[512] = "";
    sbuf_t sb;
    sb_init(&sb, faults, sizeof faults);
    for (int i = 0; i < opt.n_faults; i++) {
        char spec[64];
        fault_spec(&opt.faults[i], spec, sizeof spec);
        sb_printf(&sb, "%s%s", i ? ", " : ", faults: ", spec);
    }
    char mode[256];
    if (opt.realtime)
        snprintf(mode, sizeof mode, "realtime, scheduling %s, memory %s, network thread %s", sched,
                 srv.memory_locked ? "locked" : "not locked", net_sched);
    else
        snprintf(mode, sizeof mode, "as fast as possible");
    printf("listening on %s (twomass C target, protocol v1, %s, %u samples per frame, hal %s%s)\n", srv.address, mode,
           block_samples, hal_ops->name, faults);
    server_run(&srv);
    loop_shutdown(&loop);
    hal_ops->apply_safe_output(hal, cfg.rig.safe_output_V);
    hal_ops->close(hal);
    ring_free(&ring);
    char safe[32];
    fmt_g(safe, sizeof safe, cfg.rig.safe_output_V);
    if (got_signal) printf("stopped (%s); output at the safe %s V\n", got_signal == SIGINT ? "SIGINT" : "SIGTERM", safe);
    return 0;
}
