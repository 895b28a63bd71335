"""The zenoh attachment carried by every command and state sample.

Layout (36 bytes, little-endian, struct format `<2sBBQq16s`):

| offset | size | field |
|---|---|---|
| 0 | 2 | magic `b"AP"` |
| 2 | 1 | protocol version (1) |
| 3 | 1 | flags (reserved, 0) |
| 4 | 8 | uint64 sequence number, +1 per sample from one sender |
| 12 | 8 | int64 source timestamp, ns since the Unix epoch (`time.time_ns()`) |
| 20 | 16 | sender id (the sending zenoh session's id, 16 bytes) |

A sample whose attachment is missing or malformed is refused by the receiver.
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
    """16 bytes from a zenoh session id (`session.info.zid()`), zero-padded on the right."""
    text = str(zid)
    raw = bytes.fromhex(text if len(text) % 2 == 0 else "0" + text)  # zids drop leading zeros
    return raw[:16].ljust(16, b"\0")
