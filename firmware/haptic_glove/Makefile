# Debian's arduino-mk; build with `make` here or firmware/build.sh (cached by source hash).
BOARD_TAG    = uno
ARDUINO_DIR  = /usr/share/arduino
# Debian's Arduino core 1.8.7 does not compile WString.cpp against this avr-libc without it.
CPPFLAGS    += -DDECIMAL_DIG=17
OBJDIR      ?= build-uno
include /usr/share/arduino/Arduino.mk
