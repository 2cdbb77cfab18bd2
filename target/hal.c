#include "hal.h"

#include <string.h>

static const hal_ops_t *const HALS[] = {&HAL_TWIN, &HAL_TEMPLATE};

const hal_ops_t *hal_find(const char *name) {
    for (size_t i = 0; i < sizeof HALS / sizeof HALS[0]; i++)
        if (strcmp(HALS[i]->name, name) == 0) return HALS[i];
    return NULL;
}

const char *hal_names(void) { return "twin, template"; }
