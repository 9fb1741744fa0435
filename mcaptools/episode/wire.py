"""Byte layouts of the MCAP records mcapprog reads and writes by hand (MCAP spec, little-endian).

Shared by the record writer (records.py), the rewrite (rewrite.py) and the reader (reader.py),
so that each offset and length is derived from one struct instead of a literal.
"""

from __future__ import annotations

import struct

MAGIC = b"\x89MCAP0\r\n"
RECORD_PREFIX = struct.Struct("<BQ")  # opcode, record length (of what follows)
MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # + channel, sequence, log_time, publish_time; payload follows
MESSAGE_FIXED = MESSAGE_HEADER.size - RECORD_PREFIX.size  # record length of an empty message
# An uncompressed chunk (compression string of length 0): + start, end, size, crc, len(compression), records len
CHUNK_HEADER = struct.Struct("<BQQQQIIQ")
CHUNK_FIXED = CHUNK_HEADER.size - RECORD_PREFIX.size  # record length of a chunk without records
MESSAGE_INDEX_HEADER = struct.Struct("<BQHI")  # + channel, byte length of the (log_time, offset) pairs
DATA_END = struct.Struct("<BQI")  # + data-section CRC
FOOTER = struct.Struct("<BQQQI")  # + summary start, summary-offset start, summary CRC
FOOTER_CRC_PREFIX = struct.Struct("<BQQQ")  # the footer bytes the summary CRC covers


def chunk_records_offset(compression: str) -> int:
    """Bytes from a chunk record's start to its first inner record."""
    return CHUNK_HEADER.size + len(compression.encode())
