# twomass-target: the reference real-time target of rig protocol v1 (C11, libc, libm, pthreads).
#
#   make -C target             target/twomass-target
#   make -C target sanitize    target/twomass-target-sanitize (-fsanitize=address,undefined)
#   make -C target clean

CC ?= cc
# -ffp-contract=off: no fused multiply-add, so the arithmetic is the numba kernel's, operation by operation
CFLAGS ?= -O2 -g
WARN = -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion -Wstrict-prototypes -Wmissing-prototypes
BASE = -std=c11 -D_POSIX_C_SOURCE=200809L -ffp-contract=off -fno-fast-math $(WARN)
LDLIBS = -lm -lpthread

SRC = main.c options.c server.c session.c loop.c ring.c plan.c msg.c frame.c crc32.c proto.c config.c config_table.c toml.c \
      text.c hal.c hal_twin.c hal_template.c expm.c
HDR = $(wildcard *.h)
OBJ = $(SRC:.c=.o)
SAN_DIR = sanitize
SAN_OBJ = $(addprefix $(SAN_DIR)/,$(SRC:.c=.o))
SAN_FLAGS = -O1 -g -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined

.PHONY: all sanitize clean

all: twomass-target

twomass-target: $(OBJ)
	$(CC) $(CFLAGS) $(LDFLAGS) -o $@ $(OBJ) $(LDLIBS)

%.o: %.c $(HDR) Makefile
	$(CC) $(BASE) $(CFLAGS) -c -o $@ $<

sanitize: twomass-target-sanitize

twomass-target-sanitize: $(SAN_OBJ)
	$(CC) $(SAN_FLAGS) $(LDFLAGS) -o $@ $(SAN_OBJ) $(LDLIBS)

$(SAN_DIR)/%.o: %.c $(HDR) Makefile
	@mkdir -p $(SAN_DIR)
	$(CC) $(BASE) $(SAN_FLAGS) -c -o $@ $<

clean:
	rm -rf $(OBJ) $(SAN_DIR) twomass-target twomass-target-sanitize
