"""Plain CDR (XCDR1) primitives for the ROS 2 messages the `ros2` backend exchanges.

ROS 2 and zenoh-bridge-ros2dds carry a message as a 4-byte encapsulation header (`00 01 00 00`:
plain CDR, little-endian; `00 00 00 00` is big-endian) followed by the fields in declaration
order, each primitive aligned to its own size counted from the end of that header; a string is
a uint32 length that counts its terminating NUL, then the bytes and the NUL; a sequence is a
uint32 count, then its elements (an empty float64 sequence adds no padding).

`Writer` always writes little-endian. `Reader` reads either byte order and checks every length
against what is left of the buffer before it allocates or slices anything, because a payload
from the network is untrusted: whatever is malformed raises `DecodeError` and nothing else.
"""

from __future__ import annotations

import struct

import numpy as np

LE_HEADER = b"\x00\x01\x00\x00"
_NS = 1_000_000_000


class DecodeError(ValueError):
    pass


def split_time_ns(t_ns: int) -> tuple[int, int]:
    """builtin_interfaces Time/Duration (int32 sec, uint32 nanosec) of an int ns value."""
    sec, nsec = divmod(int(t_ns), _NS)
    if not -2**31 <= sec < 2**31:
        raise ValueError(f"{t_ns} ns does not fit an int32 seconds field")
    return sec, nsec


class Writer:
    """Appends aligned little-endian fields after the encapsulation header."""

    __slots__ = ("_buf",)

    def __init__(self):
        self._buf = bytearray(LE_HEADER)

    def _align(self, n: int) -> None:
        self._buf += b"\0" * (-(len(self._buf) - 4) % n)

    def u32(self, value: int) -> None:
        self._align(4)
        self._buf += struct.pack("<I", value)

    def time(self, t_ns: int) -> None:
        self._align(4)
        self._buf += struct.pack("<iI", *split_time_ns(t_ns))

    def string(self, text: str) -> None:
        raw = text.encode() + b"\0"
        self.u32(len(raw))
        self._buf += raw

    def strings(self, texts) -> None:
        self.u32(len(texts))
        for text in texts:
            self.string(text)

    def f64s(self, values) -> None:
        vals = values if isinstance(values, (list, tuple)) else np.asarray(values, np.float64).ravel().tolist()
        self.u32(len(vals))
        if vals:
            self._align(8)
            self._buf += struct.pack(f"<{len(vals)}d", *vals)

    def bytes(self) -> bytes:
        return bytes(self._buf)


class Reader:
    """Reads the fields back, in order; every read is bounds-checked."""

    __slots__ = ("_b", "_at", "_e")

    def __init__(self, raw: bytes):
        b = bytes(raw)
        if len(b) < 4 or b[0] != 0 or b[1] not in (0, 1):
            raise DecodeError(f"encapsulation header {b[:4].hex() or 'missing'} is not plain CDR")
        self._b, self._at, self._e = b, 4, "<" if b[1] == 1 else ">"

    def _align(self, n: int) -> None:
        self._at += -(self._at - 4) % n

    def _need(self, n: int, what: str) -> None:
        if n > len(self._b) - self._at:
            raise DecodeError(f"{what} ({n} bytes at offset {self._at}) overruns {len(self._b)} bytes")

    def u32(self, what: str = "uint32") -> int:
        self._align(4)
        self._need(4, what)
        (v,) = struct.unpack_from(self._e + "I", self._b, self._at)
        self._at += 4
        return v

    def time(self, what: str = "time") -> int:
        self._align(4)
        self._need(8, what)
        sec, nsec = struct.unpack_from(self._e + "iI", self._b, self._at)
        self._at += 8
        return sec * _NS + nsec

    def string(self, what: str = "string") -> str:
        n = self.u32(what)
        self._need(n, what)
        raw = self._b[self._at:self._at + max(n - 1, 0)]
        self._at += n
        try:
            return raw.decode()
        except UnicodeDecodeError as exc:
            raise DecodeError(f"{what} is not UTF-8: {exc}") from None

    def strings(self, what: str = "strings") -> tuple[str, ...]:
        n = self.u32(what)
        if n > (len(self._b) - self._at) // 4:   # each string needs at least its length field
            raise DecodeError(f"{n} {what} cannot fit in {len(self._b) - self._at} bytes")
        return tuple(self.string(what) for _ in range(n))

    def f64s(self, what: str = "float64 sequence") -> np.ndarray:
        n = self.u32(what)
        if not n:
            return np.zeros(0)
        self._align(8)
        self._need(8 * n, what)
        out = np.frombuffer(self._b, self._e + "f8", n, self._at).astype(np.float64)
        self._at += 8 * n
        return out

    def count(self, min_item_bytes: int, what: str) -> int:
        """A sequence count, refused if even minimal items could not fit."""
        n = self.u32(what)
        if n > (len(self._b) - self._at) // min_item_bytes:
            raise DecodeError(f"{n} {what} cannot fit in {len(self._b) - self._at} bytes")
        return n
