#include "config.h"

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "config_table.h"
#include "numeric.h"
#include "text.h"
#include "toml.h"

/* what the files said, key by key, before the checks (Python: the merged dict before _build) */
typedef struct {
    int given;
    toml_value_t v;
} raw_value_t;

typedef struct {
    raw_value_t keys[64];
    raw_value_t sim_plant[PLANT_PARAMS];
} raw_config_t;

static const char *const TABLES[] = {"plant", "rig", "actuator", "sim", "link"};
#define N_TABLES (sizeof TABLES / sizeof TABLES[0])

static double *field(target_config_t *cfg, size_t offset) { return (double *)(void *)((char *)cfg + offset); }

static int is_table(const char *name) {
    for (size_t i = 0; i < N_TABLES; i++)
        if (strcmp(TABLES[i], name) == 0) return 1;
    return 0;
}

static int is_skipped(const char *name) {
    for (size_t i = 0; i < CONFIG_N_SKIPPED_TABLES; i++)
        if (strcmp(CONFIG_SKIPPED_TABLES[i], name) == 0) return 1;
    return 0;
}

static int find_key(const char *table, const char *key) {
    for (size_t i = 0; i < CONFIG_N_KEYS; i++)
        if (strcmp(CONFIG_KEYS[i].table, table) == 0 && strcmp(CONFIG_KEYS[i].key, key) == 0) return (int)i;
    return -1;
}

static int find_plant_key(const char *key) {
    for (int i = 0; i < PLANT_PARAMS; i++)
        if (strcmp(PLANT_KEYS[i], key) == 0) return i;
    return -1;
}

/* ------------------------------------------------------------------ merging a file */

static int on_value(void *ctx, const char *path, const toml_value_t *v, char *err, size_t errlen) {
    raw_config_t *raw = ctx;
    char parts[4][TOML_PATH_MAX];
    int n = 0;
    const char *s = path;
    while (n < 4) {
        const char *dot = strchr(s, '.');
        size_t len = dot ? (size_t)(dot - s) : strlen(s);
        snprintf(parts[n], sizeof parts[n], "%.*s", (int)len, s);
        n++;
        if (!dot) break;
        s = dot + 1;
    }
    int deeper = strchr(s, '.') != NULL || n == 4; /* more parts than the four kept */
    if (is_skipped(parts[0])) return 0;
    if (!is_table(parts[0])) {
        snprintf(err, errlen, "config: unknown key '%s'", parts[0]);
        return -1;
    }
    if (n == 1) {
        if (v->kind != TOML_TABLE) {
            snprintf(err, errlen, "config: '%s' must be a table", parts[0]);
            return -1;
        }
        return 0;
    }
    if (strcmp(parts[0], "sim") == 0 && strcmp(parts[1], "plant") == 0) {
        if (n == 2) {
            if (v->kind != TOML_TABLE) {
                snprintf(err, errlen, "config: 'sim.plant' must be a table");
                return -1;
            }
            return 0;
        }
        int i = find_plant_key(parts[2]);
        if (i < 0) {
            snprintf(err, errlen, "config: unknown key 'sim.plant.%s'", parts[2]);
            return -1;
        }
        if (n > 3 || deeper || v->kind == TOML_TABLE) {
            snprintf(err, errlen, "config: 'sim.plant.%s' must be a number, got a table", parts[2]);
            return -1;
        }
        raw->sim_plant[i].given = 1;
        raw->sim_plant[i].v = *v;
        return 0;
    }
    int k = find_key(parts[0], parts[1]);
    if (k < 0) {
        snprintf(err, errlen, "config: unknown key '%s.%s'", parts[0], parts[1]);
        return -1;
    }
    if (n > 2 || v->kind == TOML_TABLE) {
        snprintf(err, errlen, "config: '%s.%s' must be a value, not a table", parts[0], parts[1]);
        return -1;
    }
    raw->keys[k].given = 1;
    raw->keys[k].v = *v;
    return 0;
}

static int read_file(const char *path, char **text, size_t *len, char *err, size_t errlen) {
    /* a regular file of at most CONFIG_FILE_MAX_BYTES (a FIFO would block, /dev/zero never ends) */
    int fd = open(path, O_RDONLY | O_NONBLOCK);
    if (fd < 0) {
        if (errno == ENOENT)
            snprintf(err, errlen, "config: file not found: %s", path);
        else
            snprintf(err, errlen, "config: cannot read %s: %s", path, strerror(errno));
        return -1;
    }
    struct stat st;
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
        snprintf(err, errlen, "config: %s is %s, not a TOML file", path,
                 S_ISDIR(st.st_mode) ? "a directory" : "not a regular file");
        close(fd);
        return -1;
    }
    char *buf = malloc(CONFIG_FILE_MAX_BYTES + 2);
    if (!buf) {
        snprintf(err, errlen, "config: out of memory reading %s", path);
        close(fd);
        return -1;
    }
    size_t have = 0;
    for (;;) {
        ssize_t r = read(fd, buf + have, CONFIG_FILE_MAX_BYTES + 1 - have);
        if (r < 0 && errno == EINTR) continue;
        if (r < 0) {
            snprintf(err, errlen, "config: cannot read %s: %s", path, strerror(errno));
            free(buf);
            close(fd);
            return -1;
        }
        if (r == 0) break;
        have += (size_t)r;
        if (have > CONFIG_FILE_MAX_BYTES) {
            snprintf(err, errlen, "config: %s is larger than %u kB; not a configuration", path,
                     CONFIG_FILE_MAX_BYTES / 1024u);
            free(buf);
            close(fd);
            return -1;
        }
    }
    close(fd);
    buf[have] = '\0';
    if (!utf8_valid(buf, have) || memchr(buf, '\0', have)) {
        snprintf(err, errlen, "config: %s is not UTF-8 text", path);
        free(buf);
        return -1;
    }
    *text = buf;
    *len = have;
    return 0;
}

static int merge_file(raw_config_t *raw, const char *path, char *err, size_t errlen) {
    char *text;
    size_t len;
    if (read_file(path, &text, &len, err, errlen)) return -1;
    char msg[512];
    int syntax = 0;
    int rc = toml_parse(text, len, on_value, raw, &syntax, msg, sizeof msg);
    free(text);
    if (rc) {
        if (syntax)
            snprintf(err, errlen, "config: malformed TOML in %s: %s", path, msg);
        else
            snprintf(err, errlen, "%s", msg);
        return -1;
    }
    return 0;
}

/* ------------------------------------------------------------------ building and checking */

static const char *check_problem(config_check_t c, double x) {
    switch (c) {
    case CHECK_POSITIVE: return x > 0 ? NULL : "must be > 0";
    case CHECK_NONNEG: return x >= 0 ? NULL : "must be >= 0";
    case CHECK_TS_RANGE: return (x >= CONFIG_TS_MIN_S && x <= CONFIG_TS_MAX_S) ? NULL : "must lie in 1e-06..0.01";
    case CHECK_ANY: return NULL;
    }
    return NULL;
}

static int number(const char *where, const toml_value_t *v, double *out, char *err, size_t errlen) {
    if (v->kind != TOML_NUMBER) {
        snprintf(err, errlen, "config: '%s' must be a number, got %s", where, v->text);
        return -1;
    }
    if (!isfinite(v->num)) {
        char num[32];
        fmt_repr(num, sizeof num, v->num);
        snprintf(err, errlen, "config: '%s' must be finite, got %s", where, num);
        return -1;
    }
    *out = v->num;
    return 0;
}

static void show_list(char *buf, size_t len, const double *x, size_t n) {
    sbuf_t sb;
    sb_init(&sb, buf, len);
    sb_printf(&sb, "[");
    for (size_t i = 0; i < n && i < TOML_ARRAY_ITEMS; i++) {
        char num[32];
        fmt_repr(num, sizeof num, x[i]);
        sb_printf(&sb, "%s%s", i ? ", " : "", num);
    }
    sb_printf(&sb, "]");
}

/* one key of CONFIG_KEYS: its value from the files (or the default) into cfg */
static int build_key(target_config_t *cfg, const raw_config_t *raw, size_t i, char *err, size_t errlen) {
    const config_key_t *k = &CONFIG_KEYS[i];
    char where[128];
    snprintf(where, sizeof where, "%s.%s", k->table, k->key);
    double *dst = field(cfg, k->offset);
    const raw_value_t *rv = &raw->keys[i];
    if (!rv->given) {
        if (k->from_actuator) return 0; /* filled from [actuator] below */
        for (unsigned j = 0; j < k->count; j++) dst[j] = k->def[j];
        return 0;
    }
    const toml_value_t *v = &rv->v;
    if (k->count == 1) {
        if (number(where, v, dst, err, errlen)) return -1;
        const char *problem = check_problem(k->check, *dst);
        if (problem) {
            char num[32];
            fmt_repr(num, sizeof num, *dst);
            snprintf(err, errlen, "config: '%s' %s, got %s", where, problem, num);
            return -1;
        }
        return 0;
    }
    if (v->kind != TOML_ARRAY) {
        snprintf(err, errlen, "config: '%s' must be a list, got %s", where, v->text);
        return -1;
    }
    if (!v->numeric) {
        snprintf(err, errlen, "config: '%s' entries must be numbers", where);
        return -1;
    }
    for (size_t j = 0; j < v->n && j < TOML_ARRAY_ITEMS; j++) {
        if (!isfinite(v->items[j])) {
            char num[32];
            fmt_repr(num, sizeof num, v->items[j]);
            snprintf(err, errlen, "config: '%s[%zu]' must be finite, got %s", where, j, num);
            return -1;
        }
    }
    if (v->n != k->count) {
        char list[256];
        show_list(list, sizeof list, v->items, v->n);
        snprintf(err, errlen, "config: '%s' must have %u entries, got %s", where, k->count, list);
        return -1;
    }
    for (unsigned j = 0; j < k->count; j++) dst[j] = v->items[j];
    return 0;
}

static int check_rig(const rig_params_t *r, char *err, size_t errlen) {
    if (!(r->u_min_V < r->u_max_V)) {
        snprintf(err, errlen, "config: rig.u_min_V must be < rig.u_max_V");
        return -1;
    }
    if (!(r->x1_min_m < r->x1_max_m)) {
        snprintf(err, errlen, "config: rig.x1_min_m must be < rig.x1_max_m");
        return -1;
    }
    if (!(r->y_min_m < r->y_max_m)) {
        snprintf(err, errlen, "config: rig.y_min_m must be < rig.y_max_m");
        return -1;
    }
    if (!(r->u_min_V <= r->safe_output_V && r->safe_output_V <= r->u_max_V)) {
        snprintf(err, errlen, "config: rig.safe_output_V must lie in [u_min_V, u_max_V]");
        return -1;
    }
    double nyquist = TM_PI / r->Ts_s;
    if (!(r->jitter_freq_rad_s < nyquist)) {
        char f[32];
        fmt_g(f, sizeof f, r->jitter_freq_rad_s);
        snprintf(err, errlen,
                 "config: rig.jitter_freq_rad_s must be below the Nyquist frequency pi/rig.Ts_s = %.4g rad/s, got %s",
                 nyquist, f);
        return -1;
    }
    return 0;
}

static double plant_get(const plant_params_t *p, int i) {
    return *(const double *)(const void *)((const char *)p + PLANT_OFFSETS[i]);
}

static void plant_set(plant_params_t *p, int i, double x) {
    *(double *)(void *)((char *)p + PLANT_OFFSETS[i]) = x;
}

static int check_plant_value(const char *table, int i, double x, char *err, size_t errlen) {
    /* the field checks of PlantParams: eta >= 0, all others > 0 */
    config_check_t c = strcmp(PLANT_KEYS[i], "eta") == 0 ? CHECK_NONNEG : CHECK_POSITIVE;
    const char *problem = check_problem(c, x);
    if (problem) {
        char num[32];
        fmt_repr(num, sizeof num, x);
        snprintf(err, errlen, "config: '%s.%s' %s, got %s", table, PLANT_KEYS[i], problem, num);
        return -1;
    }
    return 0;
}

/* _check_plausible: both plants in PLANT_RANGES and resolved by Ts; both u_ss > 0 over the stroke */
static int check_plausible(const target_config_t *cfg, char *err, size_t errlen) {
    const struct {
        const char *table;
        const plant_params_t *p;
    } plants[2] = {{"plant", &cfg->plant}, {"sim.plant", &cfg->sim_plant}};
    for (int t = 0; t < 2; t++) {
        for (int i = 0; i < PLANT_PARAMS; i++) {
            double v = plant_get(plants[t].p, i);
            if (!(PLANT_RANGES[i].lo <= v && v <= PLANT_RANGES[i].hi)) {
                char a[32], lo[32], hi[32];
                fmt_g(a, sizeof a, v);
                fmt_g(lo, sizeof lo, PLANT_RANGES[i].lo);
                fmt_g(hi, sizeof hi, PLANT_RANGES[i].hi);
                snprintf(err, errlen, "config: '%s.%s' = %s is not a plausible rig (expected %s..%s)", plants[t].table,
                         PLANT_KEYS[i], a, lo, hi);
                return -1;
            }
        }
        const plant_params_t *p = plants[t].p;
        const char *names[2] = {"sqrt(k/m)", "sqrt(k/M)"};
        double rates[2] = {sqrt(p->k / p->m), sqrt(p->k / p->M)};
        for (int j = 0; j < 2; j++) {
            if (!(rates[j] * cfg->rig.Ts_s <= CONFIG_MAX_RATE_TS)) {
                char ts[32];
                fmt_g(ts, sizeof ts, cfg->rig.Ts_s);
                snprintf(err, errlen,
                         "config: [%s] gives %s = %.4g rad/s, too fast for rig.Ts_s = %s s (rate * Ts must be <= %g): "
                         "not a plausible rig",
                         plants[t].table, names[j], rates[j], ts, CONFIG_MAX_RATE_TS);
                return -1;
            }
        }
    }
    const struct {
        const char *table;
        const double *c;
    } polys[2] = {{"actuator", cfg->actuator.u_ss_coeffs}, {"sim", cfg->sim.u_ss_coeffs}};
    double lo = cfg->rig.x1_min_m, hi = cfg->rig.x1_max_m;
    for (int t = 0; t < 2; t++) {
        const double *c = polys[t].c;
        double xs[3] = {lo, hi, 0.0};
        int nx = 2;
        if (c[2] != 0.0) {
            double vertex = -c[1] / (2 * c[2]);
            if (lo < vertex && vertex < hi) xs[nx++] = vertex;
        }
        double low = INFINITY;
        for (int i = 0; i < nx; i++) {
            double u = c[0] + c[1] * xs[i] + c[2] * xs[i] * xs[i];
            if (u < low) low = u;
        }
        if (!(low > 0)) {
            char a[32], b[32];
            fmt_g(a, sizeof a, lo);
            fmt_g(b, sizeof b, hi);
            snprintf(err, errlen,
                     "config: '%s.u_ss_coeffs' gives u_ss(x1) = %.4g V inside the stroke rig.x1_min_m..rig.x1_max_m = "
                     "%s..%s m; the holding voltage must stay > 0",
                     polys[t].table, low, a, b);
            return -1;
        }
    }
    return 0;
}

static int build(target_config_t *cfg, const raw_config_t *raw, char *err, size_t errlen) {
    for (size_t i = 0; i < CONFIG_N_KEYS; i++) {
        if (build_key(cfg, raw, i, err, errlen)) return -1;
        /* RigParams.__post_init__ runs once [rig] is complete */
        if (strcmp(CONFIG_KEYS[i].table, "rig") == 0 &&
            (i + 1 == CONFIG_N_KEYS || strcmp(CONFIG_KEYS[i + 1].table, "rig") != 0)) {
            if (check_rig(&cfg->rig, err, errlen)) return -1;
        }
    }
    /* TWIN_FROM_MODEL: [sim] u_ss_coeffs and k_m default to [actuator]'s */
    cfg->sim_u_ss_set = raw->keys[find_key("sim", "u_ss_coeffs")].given;
    cfg->sim_k_m_set = raw->keys[find_key("sim", "k_m")].given;
    if (!cfg->sim_u_ss_set) memcpy(cfg->sim.u_ss_coeffs, cfg->actuator.u_ss_coeffs, sizeof cfg->sim.u_ss_coeffs);
    if (!cfg->sim_k_m_set) cfg->sim.k_m = cfg->actuator.k_m;
    cfg->sim_plant = cfg->plant;
    cfg->sim_plant_set = 0;
    for (int i = 0; i < PLANT_PARAMS; i++) {
        if (!raw->sim_plant[i].given) continue;
        char where[64];
        snprintf(where, sizeof where, "sim.plant.%s", PLANT_KEYS[i]);
        double x;
        if (number(where, &raw->sim_plant[i].v, &x, err, errlen)) return -1;
        if (check_plant_value("sim.plant", i, x, err, errlen)) return -1;
        plant_set(&cfg->sim_plant_over, i, x);
        plant_set(&cfg->sim_plant, i, x);
        cfg->sim_plant_set |= 1u << i;
    }
    return check_plausible(cfg, err, errlen);
}

int config_load(target_config_t *cfg, const char *const *paths, int n_paths, char *err, size_t errlen) {
    memset(cfg, 0, sizeof *cfg);
    raw_config_t *raw = calloc(1, sizeof *raw);
    if (!raw) {
        snprintf(err, errlen, "config: out of memory");
        return -1;
    }
    int rc = 0;
    if (n_paths > CONFIG_MAX_FILES) {
        snprintf(err, errlen, "config: at most %d --config files", CONFIG_MAX_FILES);
        rc = -1;
    }
    for (int i = 0; rc == 0 && i < n_paths; i++) {
        if (strlen(paths[i]) >= CONFIG_PATH_MAX) {
            snprintf(err, errlen, "config: path too long: %.64s...", paths[i]);
            rc = -1;
            break;
        }
        rc = merge_file(raw, paths[i], err, errlen);
        snprintf(cfg->sources[cfg->n_sources++], CONFIG_PATH_MAX, "%s", paths[i]);
    }
    if (rc == 0) rc = build(cfg, raw, err, errlen);
    free(raw);
    return rc;
}

double config_gravity_feedforward_V(const plant_params_t *p) { return (p->m + p->M) * p->g * p->R / p->Psi; }

/* ------------------------------------------------------------------ JSON */

static void json_plant(sbuf_t *sb, const plant_params_t *p, unsigned mask) {
    sb_printf(sb, "{");
    int first = 1;
    for (int i = 0; i < PLANT_PARAMS; i++) {
        if (!(mask & (1u << i))) continue;
        sb_printf(sb, "%s\"%s\": ", first ? "" : ", ", PLANT_KEYS[i]);
        sb_json_number(sb, plant_get(p, i));
        first = 0;
    }
    sb_printf(sb, "}");
}

void config_write_json(FILE *out, const target_config_t *cfg) {
    static char buf[16384];
    sbuf_t sb;
    sb_init(&sb, buf, sizeof buf);
    sb_printf(&sb, "{");
    const char *prev = "";
    for (size_t i = 0; i < CONFIG_N_KEYS; i++) {
        const config_key_t *k = &CONFIG_KEYS[i];
        if (strcmp(prev, k->table) != 0) {
            if (prev[0]) {
                if (strcmp(prev, "sim") == 0) {
                    sb_printf(&sb, ", \"plant\": ");
                    json_plant(&sb, &cfg->sim_plant_over, cfg->sim_plant_set);
                }
                sb_printf(&sb, "}, ");
            }
            sb_printf(&sb, "\"%s\": {", k->table);
        } else {
            sb_printf(&sb, ", ");
        }
        prev = k->table;
        const double *v = (const double *)(const void *)((const char *)cfg + k->offset);
        sb_printf(&sb, "\"%s\": ", k->key);
        if (k->count == 1) {
            sb_json_number(&sb, v[0]);
        } else {
            sb_printf(&sb, "[");
            for (unsigned j = 0; j < k->count; j++) {
                if (j) sb_printf(&sb, ", ");
                sb_json_number(&sb, v[j]);
            }
            sb_printf(&sb, "]");
        }
    }
    sb_printf(&sb, "}, \"sim_plant\": ");
    json_plant(&sb, &cfg->sim_plant, (1u << PLANT_PARAMS) - 1u);
    sb_printf(&sb, ", \"sources\": [");
    for (int i = 0; i < cfg->n_sources; i++) {
        if (i) sb_printf(&sb, ", ");
        sb_json_string(&sb, cfg->sources[i]);
    }
    sb_printf(&sb, "]}");
    fputs(buf, out);
}
