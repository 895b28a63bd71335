"""The zenoh attachment carried by every command and state sample.

Layout (36 bytes, little-endian, struct format `<2sBBQq16s`; 52 with a command's tag):

| offset | size | field |
|---|---|---|
| 0 | 2 | magic `b"AP"` |
| 2 | 1 | protocol version (1) |
| 3 | 1 | flags: bit 0 set = a 16-byte tag follows (commands); other bits 0 |
| 4 | 8 | uint64 sequence number, +1 per sample from one sender |
| 12 | 8 | int64 source timestamp, ns since the Unix epoch (`time.time_ns()`) |
| 20 | 16 | sender id: the sending zenoh session's id as a 128-bit big-endian number |
| 36 | 16 | (flag bit 0 only) the command's tag under its binding's key (`wire/auth.py`) |

The sender id is `int(str(zid), 16).to_bytes(16, "big")`: its hex is the session id zenoh
prints, left-padded with zeros to 32 digits (zenoh drops leading zeros when printing). Beware
`bytes(zid)`: the same 16 bytes in little-endian order. A sample whose attachment is missing or
malformed is refused by the receiver. A leader whose bind went unanswered takes a random
sender id instead (docs/protocol.md, "A lost bind reply"): the id names a sender, it is no
session proof.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from ar_puppeteer.wire import PROTOCOL_VERSION
from ar_puppeteer.wire.auth import TAG_SIZE, command_tag

_FMT = struct.Struct("<2sBBQq16s")
SIZE = _FMT.size  # 36: the header, all a state sample carries
MAGIC = b"AP"
FLAG_TAG = 0x01
TAGGED_SIZE = SIZE + TAG_SIZE  # 52: a command


class AttachmentError(ValueError):
    pass


@dataclass(frozen=True)
class Attachment:
    seq: int
    stamp_ns: int
    sender: bytes  # 16 bytes
    tag: bytes = b""   # a command's 16-byte tag, b"" on untagged samples
    header: bytes = field(default=b"", compare=False, repr=False)   # as received: what the tag covers

    @property
    def sender_hex(self) -> str:
        return self.sender.hex()

    def encode(self) -> bytes:
        flags = FLAG_TAG if self.tag else 0
        return _FMT.pack(MAGIC, PROTOCOL_VERSION, flags, self.seq, self.stamp_ns, self.sender) + self.tag

    @staticmethod
    def signed(seq: int, stamp_ns: int, sender: bytes, payload: bytes, key: bytes) -> bytes:
        """A command's attachment bytes: the header with the tag flag, then the tag over that
        header and `payload` under `key` (`wire/auth.py`)."""
        header = _FMT.pack(MAGIC, PROTOCOL_VERSION, FLAG_TAG, seq, stamp_ns, sender)
        return header + command_tag(key, header, payload)

    @staticmethod
    def decode(raw: bytes | None) -> "Attachment":
        if raw is None:
            raise AttachmentError("no attachment")
        if len(raw) not in (SIZE, TAGGED_SIZE):
            raise AttachmentError(f"attachment is {len(raw)} bytes, expected {SIZE} "
                                  f"(or {TAGGED_SIZE} with a tag)")
        magic, version, flags, seq, stamp_ns, sender = _FMT.unpack_from(raw)
        if magic != MAGIC:
            raise AttachmentError(f"attachment magic {magic!r}, expected {MAGIC!r}")
        if version != PROTOCOL_VERSION:
            raise AttachmentError(f"protocol version {version}, this build speaks {PROTOCOL_VERSION}")
        if flags != (FLAG_TAG if len(raw) == TAGGED_SIZE else 0):
            raise AttachmentError(f"attachment flags {flags:#04x} do not match its {len(raw)} bytes")
        return Attachment(seq=seq, stamp_ns=stamp_ns, sender=sender, tag=raw[SIZE:],
                          header=raw[:SIZE])


def sender_id(zid) -> bytes:
    """The 16 sender bytes of a zenoh session id (`session.info.zid()` or its string)."""
    value = int(str(zid), 16)
    if not 0 < value < 1 << 128:
        raise ValueError(f"zenoh session id {zid!s} is not 1 to 16 bytes")
    return value.to_bytes(16, "big")
