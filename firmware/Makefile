# Build the snnctl reference plate firmware with the Debian avr toolchain (gcc-avr, avr-libc,
# binutils-avr): `make -C firmware`. The sketch is compiled as C++ (-x c++), as the Arduino IDE
# would, but against avr-libc only (it defines its own main(); see the sketch's header).
#
# Targets (in build/):
#   snnctl_plate.elf / .hex            the header's default timing (streaming, 50 Hz)
#   snnctl_plate_streaming.elf / .hex  PLATE_TIMING_STREAMING
#   snnctl_plate_lockstep.elf / .hex   PLATE_TIMING_LOCKSTEP
# Each link prints avr-size and fails unless flash (text + data) leaves at least half of the
# Uno's application flash (32768 - 512 bootloader bytes) and RAM (data + bss) at least half of
# its 2048 bytes free.

MCU        := atmega328p
F_CPU      := 16000000UL
SKETCH     := snnctl_plate/snnctl_plate.ino
HEADER     := snnctl_plate/plate_config.h
BUILD      := build
CXX        := avr-g++
SIZE       := avr-size
OBJCOPY    := avr-objcopy

FLASH_BYTES      := 32768
BOOTLOADER_BYTES := 512
RAM_BYTES        := 2048
# At most half of each may be used.
FLASH_BUDGET     := $(shell echo $$(( ($(FLASH_BYTES) - $(BOOTLOADER_BYTES)) / 2 )))
RAM_BUDGET       := $(shell echo $$(( $(RAM_BYTES) / 2 )))

CXXFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu++11 -Wall -Wextra -Werror \
            -ffunction-sections -fdata-sections -fno-exceptions -fno-threadsafe-statics
LDFLAGS  := -mmcu=$(MCU) -Wl,--gc-sections

VARIANTS := snnctl_plate snnctl_plate_streaming snnctl_plate_lockstep
DEFS_snnctl_plate           :=
DEFS_snnctl_plate_streaming := -DPLATE_TIMING=PLATE_TIMING_STREAMING
DEFS_snnctl_plate_lockstep  := -DPLATE_TIMING=PLATE_TIMING_LOCKSTEP

all: $(foreach v,$(VARIANTS),$(BUILD)/$(v).elf $(BUILD)/$(v).hex)

$(BUILD):
	mkdir -p $@

$(BUILD)/%.elf: $(SKETCH) $(HEADER) Makefile | $(BUILD)
	$(CXX) $(CXXFLAGS) $(DEFS_$*) -x c++ $(SKETCH) -x none $(LDFLAGS) -o $@
	@$(SIZE) --format=berkeley $@ | awk -v f=$(FLASH_BUDGET) -v r=$(RAM_BUDGET) -v n=$* \
	  'NR == 2 { flash = $$1 + $$2; ram = $$2 + $$3; \
	    printf "%s: flash %d bytes (budget %d), RAM %d bytes static (budget %d)\n", \
	           n, flash, f, ram, r; \
	    if (flash > f || ram > r) { print n ": does not leave half of flash and RAM free"; exit 1 } }' \
	  || (rm -f $@; exit 1)

$(BUILD)/%.hex: $(BUILD)/%.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

clean:
	rm -rf $(BUILD)

.PHONY: all clean
.SECONDARY:

# --- optional: link the sketch the way the Arduino IDE does (needs Debian's arduino-core-avr) -
# The IDE prepends `#include <Arduino.h>`, compiles the core into core.a with LTO and links the
# sketch's object before the archive. This target does the same (without the IDE's ctags
# prototype generation) to show that no core object -- and none of its ISRs (TIMER0_OVF,
# USART_RX/UDRE) -- is pulled into the link. `make -C firmware ide-check`
ARDUINO_CORE ?= /usr/share/arduino/hardware/arduino/avr
IDE_DEFS  := -mmcu=$(MCU) -DF_CPU=16000000L -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR \
             -I$(ARDUINO_CORE)/cores/arduino -I$(ARDUINO_CORE)/variants/standard
IDE_CXX   := -c -g -Os -w -std=gnu++11 -fpermissive -fno-exceptions -ffunction-sections \
             -fdata-sections -fno-threadsafe-statics -Wno-error=narrowing -flto
IDE_CC    := -c -g -Os -w -std=gnu11 -ffunction-sections -fdata-sections -flto -fno-fat-lto-objects
IDE_BUILD := $(BUILD)/ide
ide-check: | $(BUILD)
	@test -d $(ARDUINO_CORE)/cores/arduino || { echo "ide-check: no Arduino core at $(ARDUINO_CORE) (apt-get install --no-install-recommends arduino-core-avr)"; exit 1; }
	rm -rf $(IDE_BUILD) && mkdir -p $(IDE_BUILD)/core $(IDE_BUILD)/sketch
	for f in $(ARDUINO_CORE)/cores/arduino/*.c; do avr-gcc $(IDE_CC) $(IDE_DEFS) $$f -o $(IDE_BUILD)/core/$$(basename $$f).o || exit 1; done
	@# Debian's avr-gcc 5.4 cannot compile WString.cpp (the IDE ships gcc 7.3): such files are
	@# left out of the archive and named; the sketch references none of them anyway.
	for f in $(ARDUINO_CORE)/cores/arduino/*.cpp; do avr-g++ $(IDE_CXX) $(IDE_DEFS) $$f -o $(IDE_BUILD)/core/$$(basename $$f).o 2>/dev/null || echo "ide-check: core file $$(basename $$f) does not compile with this avr-gcc; left out"; done
	avr-gcc-ar rcs $(IDE_BUILD)/core.a $(IDE_BUILD)/core/*.o
	cp snnctl_plate/plate_config.h $(IDE_BUILD)/sketch/
	{ echo '#include <Arduino.h>'; echo '#line 1 "snnctl_plate.ino"'; cat $(SKETCH); } > $(IDE_BUILD)/sketch/snnctl_plate.ino.cpp
	avr-g++ $(IDE_CXX) $(IDE_DEFS) $(IDE_BUILD)/sketch/snnctl_plate.ino.cpp -o $(IDE_BUILD)/sketch.o
	avr-gcc -w -Os -g -flto -fuse-linker-plugin -Wl,--gc-sections -mmcu=$(MCU) -o $(IDE_BUILD)/snnctl_plate.elf $(IDE_BUILD)/sketch.o $(IDE_BUILD)/core.a -lm -Wl,--trace-symbol=__vector_16 -Wl,--trace-symbol=__vector_18 -Wl,--trace-symbol=__vector_19 -Wl,-Map,$(IDE_BUILD)/snnctl_plate.map
	@if grep -q "core.a(" $(IDE_BUILD)/snnctl_plate.map; then echo "ide-check: core objects were linked:"; grep "core.a(" $(IDE_BUILD)/snnctl_plate.map | head; exit 1; fi
	@$(SIZE) $(IDE_BUILD)/snnctl_plate.elf
	@echo "ide-check: the sketch links with the Arduino core archive; no core object (and no core ISR) is pulled in"

.PHONY: ide-check
