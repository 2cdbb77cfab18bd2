/* Text helpers: number formats as Python prints them, UTF-8 checks, JSON strings, bounded appends. */
#ifndef TM_TEXT_H
#define TM_TEXT_H

#include <stddef.h>

/* Python's f"{x:g}": as C's %g, but every NaN is "nan" (glibc prints "-nan" for a negative one). */
void fmt_g(char *buf, size_t len, double x);
/* Python's repr(float): the shortest %.Ng that reads back to x ("0.1", "1e-06", "200.0"). */
void fmt_repr(char *buf, size_t len, double x);
/* A double for JSON: repr, or null if not finite. */
void fmt_json_number(char *buf, size_t len, double x);

/* 1 if s[0..n) is valid UTF-8 (no overlongs, no surrogates). */
int utf8_valid(const char *s, size_t n);
/* Copy src[0..n) to dst as one printable line: valid UTF-8 is kept, control characters and invalid
 * bytes become '?', cut on a character boundary to fit dst (always terminated). Returns the length. */
size_t text_one_line(char *dst, size_t dstlen, const char *src, size_t n);

/* A bounded string builder: appends never overflow, `full` notes a cut. */
typedef struct {
    char *buf;
    size_t cap;
    size_t len;
    int full;
} sbuf_t;

void sb_init(sbuf_t *sb, char *buf, size_t cap);
void sb_printf(sbuf_t *sb, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
void sb_json_string(sbuf_t *sb, const char *s); /* "..." with JSON escapes */
void sb_json_number(sbuf_t *sb, double x);

#endif
