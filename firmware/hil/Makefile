# The HIL harness: a small C program linked against simavr (Debian: simavr, libsimavr-dev,
# libelf-dev, pkg-config). `make -C firmware/hil` builds build/plate_hil.
CC      := gcc
CFLAGS  := -O2 -std=gnu11 -Wall -Wextra -Werror $(shell pkg-config --cflags simavr)
LDLIBS  := $(shell pkg-config --libs simavr) -lelf -lm
BUILD   := build

all: $(BUILD)/plate_hil

$(BUILD):
	mkdir -p $@

$(BUILD)/plate_hil: plate_hil.c ../snnctl_plate/plate_config.h Makefile | $(BUILD)
	$(CC) $(CFLAGS) -o $@ plate_hil.c $(LDLIBS)

clean:
	rm -rf $(BUILD)

.PHONY: all clean
