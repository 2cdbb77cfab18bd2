/* CRC-32 (ISO-HDLC, zlib's crc32): poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF. */
#ifndef TM_CRC32_H
#define TM_CRC32_H

#include <stddef.h>
#include <stdint.h>

/* CRC of `len` bytes continuing from `crc` (0 to start), as zlib.crc32(data, crc). */
uint32_t crc32_update(uint32_t crc, const uint8_t *data, size_t len);

#endif
