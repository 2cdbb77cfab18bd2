/* A TOML subset parser: what twomass configuration files use (target/README.md says why it is
 * hand-written). Supported: comments, [table] and [a.b] headers, bare/quoted/dotted keys, numbers
 * (decimal, hex/octal/binary integers, floats, inf, nan, underscores), booleans, single-line
 * basic and literal strings, arrays (over several lines, nested, trailing comma) and inline tables.
 * Not supported (an error naming the line): multi-line strings, dates and times, arrays of tables.
 * Defining a key or a table twice is an error, as in TOML. */
#ifndef TM_TOML_H
#define TM_TOML_H

#include <stddef.h>

#define TOML_PATH_MAX 256   /* longest dotted key path */
#define TOML_ARRAY_ITEMS 16 /* numbers kept of an array (its length is counted in full) */
#define TOML_TEXT_MAX 64    /* characters kept of a value as written (for messages) */

typedef enum { TOML_NUMBER, TOML_BOOL, TOML_STRING, TOML_ARRAY, TOML_TABLE } toml_kind_t;

typedef struct {
    toml_kind_t kind;
    double num;   /* NUMBER */
    int is_int;   /* NUMBER written as an integer */
    int boolean;  /* BOOL */
    size_t n;     /* ARRAY: number of items */
    int numeric;  /* ARRAY: every item is a number (not a bool) */
    double items[TOML_ARRAY_ITEMS];
    char text[TOML_TEXT_MAX]; /* the value as written, cut */
} toml_value_t;

/* Called for each table (a [header], an inline table; kind TOML_TABLE) and each value, with the
 * full dotted path ("sim.plant.k"). Returns 0 to go on; non-zero stops the parse, with `err` set. */
typedef int (*toml_callback)(void *ctx, const char *path, const toml_value_t *v, char *err, size_t errlen);

/* Parse text[0..len). Returns 0, or -1 with `err` = "line N: what is wrong" (syntax) or the
 * callback's message (prefixed by nothing). `*syntax` says which (1: a syntax error). */
int toml_parse(const char *text, size_t len, toml_callback cb, void *ctx, int *syntax, char *err, size_t errlen);

#endif
