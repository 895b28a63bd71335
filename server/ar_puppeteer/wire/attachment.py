"""The zenoh attachment carried by every command and state sample.

Layout (36 bytes, little-endian, struct format `<2sBBQq16s`):

| offset | size | field |
|---|---|---|
| 0 | 2 | magic `b"AP"` |
| 2 | 1 | protocol version (1) |
| 3 | 1 | flags (reserved, 0) |
| 4 | 8 | uint64 sequence number, +1 per sample from one sender |
| 12 | 8 | int64 source timestamp, ns since the Unix epoch (`time.time_ns()`) |
| 20 | 16 | sender id: the sending zenoh session's id as a 128-bit big-endian number |

The sender id is `int(str(zid), 16).to_bytes(16, "big")`: its hex is the session id zenoh
prints, left-padded with zeros to 32 digits (zenoh drops leading zeros when printing). Beware
`bytes(zid)`: the same 16 bytes in little-endian order. A sample whose attachment is missing or
malformed is refused by the receiver.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from ar_puppeteer.wire import PROTOCOL_VERSION

_FMT = struct.Struct("<2sBBQq16s")
SIZE = _FMT.size  # 36
MAGIC = b"AP"


class AttachmentError(ValueError):
    pass


@dataclass(frozen=True)
class Attachment:
    seq: int
    stamp_ns: int
    sender: bytes  # 16 bytes

    @property
    def sender_hex(self) -> str:
        return self.sender.hex()

    def encode(self) -> bytes:
        return _FMT.pack(MAGIC, PROTOCOL_VERSION, 0, self.seq, self.stamp_ns, self.sender)

    @staticmethod
    def decode(raw: bytes | None) -> "Attachment":
        if raw is None:
            raise AttachmentError("no attachment")
        if len(raw) != SIZE:
            raise AttachmentError(f"attachment is {len(raw)} bytes, expected {SIZE}")
        magic, version, _flags, seq, stamp_ns, sender = _FMT.unpack(raw)
        if magic != MAGIC:
            raise AttachmentError(f"attachment magic {magic!r}, expected {MAGIC!r}")
        if version != PROTOCOL_VERSION:
            raise AttachmentError(f"protocol version {version}, this build speaks {PROTOCOL_VERSION}")
        return Attachment(seq=seq, stamp_ns=stamp_ns, sender=sender)


def sender_id(zid) -> bytes:
    """The 16 sender bytes of a zenoh session id (`session.info.zid()` or its string)."""
    value = int(str(zid), 16)
    if not 0 < value < 1 << 128:
        raise ValueError(f"zenoh session id {zid!s} is not 1 to 16 bytes")
    return value.to_bytes(16, "big")
