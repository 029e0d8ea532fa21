#!/usr/bin/env bash
# CI: install the AVR toolchain and simavr (only what is missing), then build the firmware
# and the emulation harness (firmware/build.sh, cached by source hash). The emulation tests
# (tests/test_haptics_emulation.py) use the same cache.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
packages=(gcc-avr avr-libc arduino-core-avr arduino-mk libsimavr-dev simavr)

missing=()
command -v avr-gcc >/dev/null || missing+=(gcc-avr avr-libc)
[[ -f /usr/share/arduino/Arduino.mk ]] || missing+=(arduino-mk)
[[ -d /usr/share/arduino/hardware/arduino/avr/cores/arduino ]] || missing+=(arduino-core-avr)
[[ -f /usr/include/simavr/sim_avr.h ]] || missing+=(libsimavr-dev)
command -v simavr >/dev/null || missing+=(simavr)
if ((${#missing[@]})); then
  sudo=""
  [[ $(id -u) -eq 0 ]] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${packages[@]}"
fi

out="$("$here/build.sh")"
echo "firmware built: $out"
cat "$out/size.txt" 2>/dev/null || true
