#!/usr/bin/env bash
# Builds the glove firmware (arduino-mk) and the simavr harness into a cache directory keyed
# by the hash of their sources, and prints that directory. A second call with unchanged
# sources only prints it. Needs: gcc-avr avr-libc arduino-core-avr arduino-mk libsimavr-dev.
#
#   firmware/build.sh            -> <dir> holding haptic_glove.elf, haptic_glove.hex, glove_sim
#   BUNNY_FIRMWARE_BUILD_DIR=... to put the cache elsewhere (default: firmware/build)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cache="${BUNNY_FIRMWARE_BUILD_DIR:-$here/build}"

hash="$(cd "$here" && cat build.sh haptic_glove/Makefile haptic_glove/*.ino haptic_glove/*.h sim/*.c \
  | sha256sum | cut -c1-16)"
out="$cache/$hash"
if [[ -x "$out/glove_sim" && -f "$out/haptic_glove.elf" ]]; then
  echo "$out"
  exit 0
fi

tmp="$(mktemp -d "$cache.tmp.XXXXXX" 2>/dev/null || { mkdir -p "$cache"; mktemp -d "$cache.tmp.XXXXXX"; })"
trap 'rm -rf "$tmp"' EXIT
log="$tmp/build.log"
if ! make -C "$here/haptic_glove" OBJDIR="$tmp/obj" >"$log" 2>&1; then
  cat "$log" >&2
  echo "firmware/build.sh: firmware build failed" >&2
  exit 1
fi
cp "$tmp/obj/haptic_glove.elf" "$tmp/haptic_glove.elf" 2>/dev/null || cp "$tmp/obj/haptic_glove_.elf" "$tmp/haptic_glove.elf"
cp "$tmp/obj/haptic_glove.hex" "$tmp/haptic_glove.hex" 2>/dev/null || cp "$tmp/obj/haptic_glove_.hex" "$tmp/haptic_glove.hex"
grep -A1 -E '^(Program|Data):' "$log" | grep -E 'Program|Data' >"$tmp/size.txt" || true
# The harness: simavr's headers live in /usr/include/simavr; -lutil for openpty().
${CC:-cc} -O2 -Wall -Wextra -o "$tmp/glove_sim" "$here/sim/glove_sim.c" -lsimavr -lutil >>"$log" 2>&1 || {
  cat "$log" >&2
  echo "firmware/build.sh: harness build failed" >&2
  exit 1
}
rm -rf "$tmp/obj"
mkdir -p "$cache"
# Atomic publish: concurrent builds of the same sources both succeed, one of them wins.
if ! mv -T "$tmp" "$out" 2>/dev/null; then
  rm -rf "$tmp"
fi
trap - EXIT
echo "$out"
