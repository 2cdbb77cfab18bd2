#include "options.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const struct {
    const char *name;
    int kind;
} FAULT_KINDS[] = {{"drop-after", FAULT_DROP_AFTER}, {"stall-after", FAULT_STALL_AFTER},
                   {"corrupt-after", FAULT_CORRUPT_AFTER}, {"bad-version", FAULT_BAD_VERSION}};
#define N_FAULT_KINDS (sizeof FAULT_KINDS / sizeof FAULT_KINDS[0])

int fault_parse(const char *spec, fault_t *f, char *err, size_t errlen) {
    memset(f, 0, sizeof *f);
    while (*spec == ' ' || *spec == '\t') spec++;
    char s[128];
    snprintf(s, sizeof s, "%s", spec);
    size_t n = strlen(s);
    while (n && (s[n - 1] == ' ' || s[n - 1] == '\t')) s[--n] = '\0';
    if (strcmp(s, "bad-version") == 0) {
        f->kind = FAULT_BAD_VERSION;
        return 0;
    }
    char *eq = strchr(s, '=');
    if (eq) {
        *eq = '\0';
        for (size_t i = 0; i < N_FAULT_KINDS; i++) {
            if (FAULT_KINDS[i].kind == FAULT_BAD_VERSION || strcmp(s, FAULT_KINDS[i].name) != 0) continue;
            char *end;
            errno = 0;
            long long v = strtoll(eq + 1, &end, 10);
            if (errno || end == eq + 1 || *end || v < 1 || v > 0x7FFFFFFFLL) {
                snprintf(err, errlen, "--fault %s=N needs a whole number of samples N >= 1, got '%s'", s, eq + 1);
                return -1;
            }
            f->kind = FAULT_KINDS[i].kind;
            f->after = (uint32_t)v;
            return 0;
        }
    }
    snprintf(err, errlen,
             "unknown fault '%s' (choose from drop-after=N, stall-after=N, corrupt-after=N, bad-version)", spec);
    return -1;
}

void fault_spec(const fault_t *f, char *buf, size_t len) {
    const char *name = "?";
    for (size_t i = 0; i < N_FAULT_KINDS; i++)
        if (FAULT_KINDS[i].kind == f->kind) name = FAULT_KINDS[i].name;
    if (f->kind == FAULT_BAD_VERSION)
        snprintf(buf, len, "%s", name);
    else
        snprintf(buf, len, "%s=%u", name, f->after);
}
