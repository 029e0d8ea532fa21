// Serial protocol v1 between haptics-driver (host) and the haptic glove board.
// The full specification is firmware/README.md; services/haptics_driver/protocol.py is the
// host side and must stay byte-for-byte compatible with this file.
#pragma once
#include <stdint.h>

#define HG_START0 0xA5
#define HG_START1 0x5A
#define HG_VERSION 1
#define HG_TYPE_SET_PWM 0x01  // host -> board: one duty (0-255) per motor
#define HG_TYPE_STATUS 0x81   // board -> host: counters, sent every HG_STATUS_PERIOD_MS
#define HG_MAX_PAYLOAD 16
#define HG_HEADER_BYTES 6     // start0 start1 version type length seq
#define HG_STATUS_PAYLOAD 8   // motors, flags, frames_ok u16, frames_bad u16, watchdog_trips u16

// CRC-8, polynomial 0x07, initial value 0x00, no reflection, no final XOR (CRC-8/SMBUS),
// over version, type, length, seq and the payload (not the start marker).
static inline uint8_t hg_crc8_update(uint8_t crc, uint8_t byte) {
  crc ^= byte;
  for (uint8_t i = 0; i < 8; i++) {
    crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
  }
  return crc;
}
