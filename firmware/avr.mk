# Arduino.mk settings for the Uno build of wmr_dob_fw (called by `make -C firmware avr`).
BOARD_TAG        = uno
ARDUINO_DIR      = /usr/share/arduino
ARDUINO_SKETCHBOOK = $(CURDIR)
USER_LIB_PATH    = $(CURDIR)/no-libraries
LOCAL_INO_SRCS   = wmr_dob_fw/wmr_dob_fw.ino
LOCAL_CPP_SRCS   = $(wildcard wmr_dob_fw/src/*.cpp)
TARGET           = wmr_dob_fw
# Debian's core (1.8.7) needs DECIMAL_DIG, which its avr-libc does not define
CPPFLAGS        += -DDECIMAL_DIG=17 -Iwmr_dob_fw
include $(ARDUINO_MK)
