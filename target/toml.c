#include "toml.h"

#include <ctype.h>
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define TOML_MAX_DEFINED 1024 /* keys and tables one file may define */
#define TOML_MAX_DEPTH 16      /* nesting of arrays and inline tables */

typedef struct {
    const char *s;
    size_t len;
    size_t pos;
    int line;
    toml_callback cb;
    void *ctx;
    char *err;
    size_t errlen;
    int syntax;
    char table[TOML_PATH_MAX];
    char (*defined)[TOML_PATH_MAX];
    unsigned char *defined_table; /* 1: an explicit [table], 0: a value */
    size_t n_defined;
} parser_t;

static int syntax_error(parser_t *p, const char *what) {
    snprintf(p->err, p->errlen, "line %d: %s", p->line, what);
    p->syntax = 1;
    return -1;
}

static int peek(const parser_t *p) { return p->pos < p->len ? (unsigned char)p->s[p->pos] : -1; }

static void skip_ws(parser_t *p) {
    while (p->pos < p->len && (p->s[p->pos] == ' ' || p->s[p->pos] == '\t')) p->pos++;
}

static void skip_comment(parser_t *p) {
    if (peek(p) == '#')
        while (p->pos < p->len && p->s[p->pos] != '\n') p->pos++;
}

/* whitespace, comments and newlines (inside arrays) */
static int skip_blank(parser_t *p) {
    for (;;) {
        skip_ws(p);
        skip_comment(p);
        int c = peek(p);
        if (c == '\n') {
            p->pos++;
            p->line++;
        } else if (c == '\r' && p->pos + 1 < p->len && p->s[p->pos + 1] == '\n') {
            p->pos += 2;
            p->line++;
        } else {
            return 0;
        }
    }
}

/* end of a line after a statement: blanks, a comment, then a newline or the end */
static int end_of_line(parser_t *p) {
    skip_ws(p);
    skip_comment(p);
    int c = peek(p);
    if (c == -1) return 0;
    if (c == '\n') {
        p->pos++;
        p->line++;
        return 0;
    }
    if (c == '\r' && p->pos + 1 < p->len && p->s[p->pos + 1] == '\n') {
        p->pos += 2;
        p->line++;
        return 0;
    }
    return syntax_error(p, "expected the end of the line");
}

static int is_bare(int c) { return c >= 0 && (isalnum(c) || c == '_' || c == '-'); }

/* A basic "..." or literal '...' string on one line; its content (cut) into out. */
static int parse_string(parser_t *p, char *out, size_t outlen) {
    int quote = peek(p);
    size_t o = 0;
    if (p->pos + 2 < p->len && p->s[p->pos + 1] == quote && p->s[p->pos + 2] == quote)
        return syntax_error(p, "multi-line strings are not supported");
    p->pos++;
    for (;;) {
        int c = peek(p);
        if (c == -1 || c == '\n' || c == '\r') return syntax_error(p, "unterminated string");
        p->pos++;
        if (c == quote) break;
        if (c == '\\' && quote == '"') {
            int e = peek(p);
            if (e == -1) return syntax_error(p, "unterminated string");
            p->pos++;
            if (e == 'u' || e == 'U') {
                size_t digits = e == 'u' ? 4u : 8u;
                for (size_t i = 0; i < digits; i++, p->pos++)
                    if (!isxdigit(peek(p))) return syntax_error(p, "bad \\u escape in a string");
                c = '?';
            } else if (strchr("btnfr\"\\", e)) {
                c = e == 'n' ? '\n' : e == 't' ? '\t' : e;
            } else {
                return syntax_error(p, "bad escape in a string");
            }
        } else if (c < 0x20 && c != '\t') {
            return syntax_error(p, "control character in a string");
        }
        if (o + 1 < outlen) out[o++] = (char)c;
    }
    if (outlen) out[o] = '\0';
    return 0;
}

/* one key of a possibly dotted key, appended to path */
static int parse_key_part(parser_t *p, char *path, size_t pathlen) {
    char part[TOML_PATH_MAX];
    int c = peek(p);
    if (c == '"' || c == '\'') {
        if (parse_string(p, part, sizeof part)) return -1;
        if (strchr(part, '.')) return syntax_error(p, "a quoted key with a dot is not supported");
        if (!part[0]) return syntax_error(p, "empty key");
    } else {
        size_t o = 0;
        while (is_bare(peek(p))) {
            if (o + 1 >= sizeof part) return syntax_error(p, "key too long");
            part[o++] = p->s[p->pos++];
        }
        part[o] = '\0';
        if (!o) return syntax_error(p, "expected a key");
    }
    size_t have = strlen(path);
    if (have + (have ? 1 : 0) + strlen(part) + 1 > pathlen) return syntax_error(p, "key path too long");
    if (have) strcat(path, ".");
    strcat(path, part);
    return 0;
}

static int parse_key(parser_t *p, char *path, size_t pathlen) {
    for (;;) {
        skip_ws(p);
        if (parse_key_part(p, path, pathlen)) return -1;
        skip_ws(p);
        if (peek(p) != '.') return 0;
        p->pos++;
    }
}

/* a key or table may be defined once; a value may not be redefined as a table or the other way */
static int define(parser_t *p, const char *path, int table) {
    size_t n = strlen(path);
    for (size_t i = 0; i < p->n_defined; i++) {
        const char *d = p->defined[i];
        size_t m = strlen(d);
        if (strcmp(d, path) == 0) return syntax_error(p, table ? "table defined twice" : "key defined twice");
        /* a value d is a prefix of the new path: d cannot also be a table */
        if (!p->defined_table[i] && m < n && strncmp(d, path, m) == 0 && path[m] == '.')
            return syntax_error(p, "a key that holds a value is used as a table");
        if (!table && n < m && strncmp(d, path, n) == 0 && d[n] == '.')
            return syntax_error(p, "a table is redefined as a value");
    }
    if (p->n_defined >= TOML_MAX_DEFINED) return syntax_error(p, "too many keys");
    snprintf(p->defined[p->n_defined], TOML_PATH_MAX, "%s", path);
    p->defined_table[p->n_defined] = (unsigned char)table;
    p->n_defined++;
    return 0;
}

static int emit(parser_t *p, const char *path, const toml_value_t *v) {
    if (p->cb(p->ctx, path, v, p->err, p->errlen)) {
        p->syntax = 0;
        return -1;
    }
    return 0;
}

/* TOML numbers: digits with single underscores between them */
static int digits_ok(const char *s, size_t n, int (*isdig)(int)) {
    if (n == 0 || !isdig((unsigned char)s[0]) || !isdig((unsigned char)s[n - 1])) return 0;
    for (size_t i = 0; i < n; i++) {
        if (s[i] == '_') {
            if (!isdig((unsigned char)s[i + 1])) return 0;
        } else if (!isdig((unsigned char)s[i])) {
            return 0;
        }
    }
    return 1;
}

static int is_dec(int c) { return c >= '0' && c <= '9'; }
static int is_oct(int c) { return c >= '0' && c <= '7'; }
static int is_bin(int c) { return c == '0' || c == '1'; }
static int is_hex(int c) { return isxdigit(c) != 0; }

static int parse_number_token(const char *tok, toml_value_t *v) {
    size_t n = strlen(tok);
    const char *s = tok;
    int sign = 0;
    char clean[TOML_TEXT_MAX * 2];
    if (*s == '+' || *s == '-') {
        sign = *s == '-' ? -1 : 1;
        s++;
        n--;
    }
    if (strcmp(s, "inf") == 0 || strcmp(s, "nan") == 0) {
        v->num = s[0] == 'i' ? (sign < 0 ? -INFINITY : INFINITY) : NAN;
        v->is_int = 0;
        return 1;
    }
    if (!sign && n > 2 && s[0] == '0' && (s[1] == 'x' || s[1] == 'o' || s[1] == 'b')) {
        int (*isdig)(int) = s[1] == 'x' ? is_hex : s[1] == 'o' ? is_oct : is_bin;
        int base = s[1] == 'x' ? 16 : s[1] == 'o' ? 8 : 2;
        if (!digits_ok(s + 2, n - 2, isdig)) return 0;
        size_t o = 0;
        for (size_t i = 2; i < n && o + 1 < sizeof clean; i++)
            if (s[i] != '_') clean[o++] = s[i];
        clean[o] = '\0';
        errno = 0;
        unsigned long long x = strtoull(clean, NULL, base);
        if (errno) return 0;
        v->num = (double)x;
        v->is_int = 1;
        return 1;
    }
    /* decimal: int part, optional fraction, optional exponent */
    size_t i = 0;
    while (i < n && (is_dec((unsigned char)s[i]) || s[i] == '_')) i++;
    if (!digits_ok(s, i, is_dec)) return 0;
    if (s[0] == '0' && i > 1) return 0; /* no leading zeros */
    int is_int = 1;
    if (i < n && s[i] == '.') {
        size_t j = ++i;
        while (i < n && (is_dec((unsigned char)s[i]) || s[i] == '_')) i++;
        if (!digits_ok(s + j, i - j, is_dec)) return 0;
        is_int = 0;
    }
    if (i < n && (s[i] == 'e' || s[i] == 'E')) {
        i++;
        if (i < n && (s[i] == '+' || s[i] == '-')) i++;
        size_t j = i;
        while (i < n && (is_dec((unsigned char)s[i]) || s[i] == '_')) i++;
        if (!digits_ok(s + j, i - j, is_dec)) return 0;
        is_int = 0;
    }
    if (i != n) return 0;
    size_t o = 0;
    for (size_t k = 0; k < strlen(tok) && o + 1 < sizeof clean; k++)
        if (tok[k] != '_') clean[o++] = tok[k];
    clean[o] = '\0';
    v->num = strtod(clean, NULL);
    v->is_int = is_int;
    return 1;
}

static int parse_value(parser_t *p, const char *path, toml_value_t *v, int depth);

static int parse_inline_table(parser_t *p, const char *path, int depth) {
    toml_value_t t = {.kind = TOML_TABLE};
    snprintf(t.text, sizeof t.text, "{...}");
    if (define(p, path, 1) || emit(p, path, &t)) return -1;
    p->pos++; /* '{' */
    skip_ws(p);
    if (peek(p) == '}') {
        p->pos++;
        return 0;
    }
    for (;;) {
        char key[TOML_PATH_MAX];
        snprintf(key, sizeof key, "%s", path);
        if (parse_key(p, key, sizeof key)) return -1;
        if (peek(p) != '=') return syntax_error(p, "expected '=' after a key");
        p->pos++;
        skip_ws(p);
        toml_value_t v;
        if (parse_value(p, key, &v, depth + 1)) return -1;
        skip_ws(p);
        int c = peek(p);
        p->pos++;
        if (c == '}') return 0;
        if (c != ',') return syntax_error(p, "expected ',' or '}' in an inline table");
    }
}

static int parse_array(parser_t *p, toml_value_t *v, int depth) {
    p->pos++; /* '[' */
    v->kind = TOML_ARRAY;
    v->n = 0;
    v->numeric = 1;
    snprintf(v->text, sizeof v->text, "[...]");
    for (;;) {
        skip_blank(p);
        if (peek(p) == ']') {
            p->pos++;
            return 0;
        }
        toml_value_t item;
        if (parse_value(p, NULL, &item, depth + 1)) return -1;
        if (item.kind != TOML_NUMBER) v->numeric = 0;
        if (v->n < TOML_ARRAY_ITEMS) v->items[v->n] = item.num;
        v->n++;
        skip_blank(p);
        int c = peek(p);
        if (c == ',') {
            p->pos++;
            continue;
        }
        if (c == ']') {
            p->pos++;
            return 0;
        }
        return syntax_error(p, "expected ',' or ']' in an array");
    }
}

/* a value at p->pos; path NULL: an array item (not emitted) */
static int parse_value(parser_t *p, const char *path, toml_value_t *v, int depth) {
    memset(v, 0, sizeof *v);
    if (depth > TOML_MAX_DEPTH) return syntax_error(p, "nested too deeply");
    int c = peek(p);
    if (c == '"' || c == '\'') {
        v->kind = TOML_STRING;
        if (parse_string(p, v->text, sizeof v->text)) return -1;
    } else if (c == '[') {
        if (parse_array(p, v, depth)) return -1;
    } else if (c == '{') {
        if (!path) return syntax_error(p, "inline tables inside arrays are not supported");
        return parse_inline_table(p, path, depth);
    } else {
        char tok[TOML_TEXT_MAX];
        size_t o = 0;
        while (p->pos < p->len) {
            int d = (unsigned char)p->s[p->pos];
            if (!(isalnum(d) || d == '_' || d == '+' || d == '-' || d == '.' || d == ':')) break;
            if (o + 1 >= sizeof tok) return syntax_error(p, "value too long");
            tok[o++] = (char)d;
            p->pos++;
        }
        tok[o] = '\0';
        if (!o) return syntax_error(p, "expected a value");
        snprintf(v->text, sizeof v->text, "%s", tok);
        if (strcmp(tok, "true") == 0 || strcmp(tok, "false") == 0) {
            v->kind = TOML_BOOL;
            v->boolean = tok[0] == 't';
        } else if (parse_number_token(tok, v)) {
            v->kind = TOML_NUMBER;
        } else if (strchr(tok, ':') || (strlen(tok) >= 10 && tok[4] == '-' && tok[7] == '-')) {
            return syntax_error(p, "dates and times are not supported");
        } else {
            return syntax_error(p, "invalid value");
        }
    }
    if (path) {
        if (define(p, path, 0)) return -1;
        if (emit(p, path, v)) return -1;
    }
    return 0;
}

static int parse_table_header(parser_t *p) {
    p->pos++; /* '[' */
    if (peek(p) == '[') return syntax_error(p, "arrays of tables are not supported");
    char path[TOML_PATH_MAX] = "";
    if (parse_key(p, path, sizeof path)) return -1;
    if (peek(p) != ']') return syntax_error(p, "expected ']' after a table name");
    p->pos++;
    if (define(p, path, 1)) return -1;
    snprintf(p->table, sizeof p->table, "%s", path);
    toml_value_t t = {.kind = TOML_TABLE};
    snprintf(t.text, sizeof t.text, "[%.*s]", (int)sizeof t.text - 3, path);
    if (emit(p, path, &t)) return -1;
    return end_of_line(p);
}

static int parse_key_value(parser_t *p) {
    char path[TOML_PATH_MAX];
    snprintf(path, sizeof path, "%s", p->table);
    if (parse_key(p, path, sizeof path)) return -1;
    if (peek(p) != '=') return syntax_error(p, "expected '=' after a key");
    p->pos++;
    skip_ws(p);
    toml_value_t v;
    if (parse_value(p, path, &v, 0)) return -1;
    return end_of_line(p);
}

int toml_parse(const char *text, size_t len, toml_callback cb, void *ctx, int *syntax, char *err, size_t errlen) {
    parser_t p = {.s = text, .len = len, .line = 1, .cb = cb, .ctx = ctx, .err = err, .errlen = errlen};
    p.defined = malloc(sizeof *p.defined * TOML_MAX_DEFINED);
    p.defined_table = malloc(TOML_MAX_DEFINED);
    int rc = 0;
    if (!p.defined || !p.defined_table) {
        snprintf(err, errlen, "out of memory");
        rc = -1;
    }
    while (rc == 0) {
        skip_blank(&p);
        int c = peek(&p);
        if (c == -1) break;
        if (c == '[')
            rc = parse_table_header(&p);
        else if (c == '=')
            rc = syntax_error(&p, "expected a key before '='");
        else
            rc = parse_key_value(&p);
    }
    free(p.defined);
    free(p.defined_table);
    *syntax = p.syntax;
    return rc;
}
