#include "text.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void fmt_g(char *buf, size_t len, double x) {
    if (isnan(x))
        snprintf(buf, len, "nan");
    else
        snprintf(buf, len, "%g", x);
}

void fmt_repr(char *buf, size_t len, double x) {
    if (isnan(x)) {
        snprintf(buf, len, "nan");
        return;
    }
    if (isinf(x)) {
        snprintf(buf, len, x > 0 ? "inf" : "-inf");
        return;
    }
    for (int prec = 1; prec <= 17; prec++) {
        snprintf(buf, len, "%.*g", prec, x);
        if (strtod(buf, NULL) == x) break;
    }
    /* Python writes integral floats with ".0" unless in exponent form */
    if (!strpbrk(buf, ".eEn") && strlen(buf) + 2 < len) strcat(buf, ".0");
}

void fmt_json_number(char *buf, size_t len, double x) {
    if (!isfinite(x))
        snprintf(buf, len, "null");
    else
        fmt_repr(buf, len, x);
}

/* Length of the valid UTF-8 sequence at s (1..4), or 0 if it is not one. */
static size_t utf8_seq(const unsigned char *s, size_t n) {
    unsigned c = s[0];
    size_t len;
    uint32_t cp;
    if (c < 0x80) return 1;
    if (c >= 0xC2 && c <= 0xDF) {
        len = 2;
        cp = c & 0x1Fu;
    } else if (c >= 0xE0 && c <= 0xEF) {
        len = 3;
        cp = c & 0x0Fu;
    } else if (c >= 0xF0 && c <= 0xF4) {
        len = 4;
        cp = c & 0x07u;
    } else {
        return 0;
    }
    if (n < len) return 0;
    for (size_t i = 1; i < len; i++) {
        if ((s[i] & 0xC0u) != 0x80u) return 0;
        cp = (cp << 6) | (s[i] & 0x3Fu);
    }
    if ((len == 3 && cp < 0x800) || (len == 4 && (cp < 0x10000 || cp > 0x10FFFF))) return 0; /* overlong / range */
    if (cp >= 0xD800 && cp <= 0xDFFF) return 0;                                             /* surrogates */
    return len;
}

int utf8_valid(const char *s, size_t n) {
    const unsigned char *p = (const unsigned char *)s;
    size_t i = 0;
    while (i < n) {
        size_t k = utf8_seq(p + i, n - i);
        if (k == 0) return 0;
        i += k;
    }
    return 1;
}

size_t text_one_line(char *dst, size_t dstlen, const char *src, size_t n) {
    const unsigned char *p = (const unsigned char *)src;
    size_t o = 0, i = 0;
    if (dstlen == 0) return 0;
    while (i < n) {
        size_t k = utf8_seq(p + i, n - i);
        if (k == 0 || (k == 1 && (p[i] < 0x20 || p[i] == 0x7F))) {
            if (o + 1 >= dstlen) break;
            dst[o++] = '?';
            i += k ? k : 1;
            continue;
        }
        if (o + k >= dstlen) break;
        memcpy(dst + o, p + i, k);
        o += k;
        i += k;
    }
    dst[o] = '\0';
    return o;
}

void sb_init(sbuf_t *sb, char *buf, size_t cap) {
    sb->buf = buf;
    sb->cap = cap;
    sb->len = 0;
    sb->full = 0;
    if (cap) buf[0] = '\0';
}

void sb_printf(sbuf_t *sb, const char *fmt, ...) {
    if (sb->full || sb->cap == 0) return;
    va_list ap;
    va_start(ap, fmt);
    int n = vsnprintf(sb->buf + sb->len, sb->cap - sb->len, fmt, ap);
    va_end(ap);
    if (n < 0 || (size_t)n >= sb->cap - sb->len) {
        sb->full = 1;
        sb->len = sb->cap - 1;
        sb->buf[sb->len] = '\0';
    } else {
        sb->len += (size_t)n;
    }
}

void sb_json_string(sbuf_t *sb, const char *s) {
    sb_printf(sb, "\"");
    for (const unsigned char *p = (const unsigned char *)s; *p; p++) {
        if (*p == '"' || *p == '\\')
            sb_printf(sb, "\\%c", *p);
        else if (*p < 0x20)
            sb_printf(sb, "\\u%04x", *p);
        else
            sb_printf(sb, "%c", *p);
    }
    sb_printf(sb, "\"");
}

void sb_json_number(sbuf_t *sb, double x) {
    char num[40];
    fmt_json_number(num, sizeof num, x);
    sb_printf(sb, "%s", num);
}
