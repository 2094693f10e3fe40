# Host build of the firmware's protocol, PI and MCU logic, and their unit tests.
# `make -C firmware test` (the top-level `make test` calls it). The sketch itself is built with
# the Arduino IDE or arduino-cli (see README.md).
CXX      ?= g++
CXXFLAGS ?= -std=c++17 -O2 -Wall -Wextra -Werror -Wshadow -fno-exceptions
SRC      := wmr_dob_fw/src
BUILD    := build
OBJS     := $(BUILD)/wmr_protocol.o $(BUILD)/wheel_pi.o $(BUILD)/mcu_core.o

.PHONY: test clean

test: $(BUILD)/test_firmware
	./$(BUILD)/test_firmware test/vectors.csv

$(BUILD)/%.o: $(SRC)/%.cpp $(wildcard $(SRC)/*.h) | $(BUILD)
	$(CXX) $(CXXFLAGS) -c $< -o $@

$(BUILD)/test_firmware: test/test_firmware.cpp $(OBJS) | $(BUILD)
	$(CXX) $(CXXFLAGS) -fexceptions $< $(OBJS) -o $@

$(BUILD):
	mkdir -p $(BUILD)

clean:
	rm -rf $(BUILD)
