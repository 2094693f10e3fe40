# The Uno (ATmega328P) build of wmr_dob_fw with avr-gcc and Debian's Arduino core
# (packages gcc-avr avr-libc arduino-core-avr), the flags of the core's platform.txt.
# Called by `make -C firmware avr`; OBJDIR is where objects, the .elf and the .hex go.
CORE    ?= /usr/share/arduino/hardware/arduino/avr
OBJDIR  ?= build/avr
MCU     := atmega328p
DEFS    := -mmcu=$(MCU) -DF_CPU=16000000L -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR
# Debian's core 1.8.7 needs DECIMAL_DIG, which its avr-libc does not define
INC     := -I$(CORE)/cores/arduino -I$(CORE)/variants/standard -DDECIMAL_DIG=17
CFLAGS  := -Os -g -std=gnu11 -ffunction-sections -fdata-sections -flto -fno-fat-lto-objects -w
CXXCORE := -Os -g -std=gnu++11 -fpermissive -fno-exceptions -ffunction-sections -fdata-sections \
           -fno-threadsafe-statics -flto -w
# Our own code: every warning on (the core above is compiled quietly, as the IDE does)
CXXOURS := -Os -g -std=gnu++11 -fno-exceptions -ffunction-sections -fdata-sections \
           -fno-threadsafe-statics -flto -Wall -Wextra

CORE_SRC := $(wildcard $(CORE)/cores/arduino/*.c $(CORE)/cores/arduino/*.cpp $(CORE)/cores/arduino/*.S)
CORE_OBJ := $(patsubst $(CORE)/cores/arduino/%,$(OBJDIR)/core/%.o,$(CORE_SRC))
OUR_SRC  := $(wildcard wmr_dob_fw/src/*.cpp)
OUR_OBJ  := $(patsubst wmr_dob_fw/src/%.cpp,$(OBJDIR)/src/%.o,$(OUR_SRC)) $(OBJDIR)/wmr_dob_fw.ino.o

$(OBJDIR)/wmr_dob_fw.hex: $(OBJDIR)/wmr_dob_fw.elf
	avr-objcopy -O ihex -R .eeprom $< $@

$(OBJDIR)/wmr_dob_fw.elf: $(OUR_OBJ) $(OBJDIR)/core.a
	avr-gcc -w -Os -g -flto -fuse-linker-plugin -Wl,--gc-sections -mmcu=$(MCU) -o $@ $(OUR_OBJ) $(OBJDIR)/core.a -lm

$(OBJDIR)/core.a: $(CORE_OBJ)
	avr-gcc-ar rcs $@ $^

$(OBJDIR)/core/%.c.o: $(CORE)/cores/arduino/%.c
	@mkdir -p $(dir $@)
	avr-gcc -c $(CFLAGS) $(DEFS) $(INC) $< -o $@

$(OBJDIR)/core/%.cpp.o: $(CORE)/cores/arduino/%.cpp
	@mkdir -p $(dir $@)
	avr-g++ -c $(CXXCORE) $(DEFS) $(INC) $< -o $@

$(OBJDIR)/core/%.S.o: $(CORE)/cores/arduino/%.S
	@mkdir -p $(dir $@)
	avr-gcc -c -g -x assembler-with-cpp -flto $(DEFS) $(INC) $< -o $@

$(OBJDIR)/src/%.o: wmr_dob_fw/src/%.cpp $(wildcard wmr_dob_fw/src/*.h)
	@mkdir -p $(dir $@)
	avr-g++ -c $(CXXOURS) $(DEFS) $(INC) $< -o $@

# The sketch is C++ that includes Arduino.h itself and defines what it uses before using it.
$(OBJDIR)/wmr_dob_fw.ino.o: wmr_dob_fw/wmr_dob_fw.ino $(wildcard wmr_dob_fw/src/*.h)
	@mkdir -p $(dir $@)
	avr-g++ -c -x c++ $(CXXOURS) $(DEFS) $(INC) -Iwmr_dob_fw $< -o $@
