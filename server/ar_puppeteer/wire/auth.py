"""Per-binding command authentication: the follower's bind reply gives the bound leader a fresh
random key, and every command carries a tag only a holder of that key can compute.

Why: a certificate says a session may act as a leader, not which one. The sender id in a
command's attachment is public (the leader's liveliness token names it), so without this any
other holder of the leader certificate could write it and take the arm over within the
sequence window. A bind reply goes to the querier only (zenoh routes a reply back to the session
that asked; the access control lets only the follower serve `follower/bind`), so the key is
known to the follower and the bound leader alone; it travels once, inside TLS, in that reply.

- key: 32 random bytes (`secrets`), new for every binding, never reused across follower starts.
- tag: keyed BLAKE2b with a 16-byte output (RFC 7693: BLAKE2's keyed mode is a MAC, no HMAC
  construction needed) over the attachment header (36 bytes: magic, version, flags, sequence,
  stamp, sender) and the CDR payload, personalised `ap-command-v1` so it can never equal a
  bind proof. 128 bits: a forger's chance per attempt is 2^-128, and every attempt is one
  command over the network (at most ~10^5/s), so a longer tag would buy nothing while 16 bytes
  keep the attachment at 52. Not HMAC-SHA256: on this platform (CPython 3.11, OpenSSL 3.0) one
  `hmac.digest(key, msg, "sha256")` costs ~4-5x a keyed BLAKE2b call (bench/link.py measures
  both in one run); BLAKE2 is built into CPython's hashlib.
- bind proof: the bound leader re-binds (after a realign) with a tag over its request's fields
  under the current key (personalised `ap-bind-v1`), so a bind request that only names its
  sender id cannot re-bind it.

One implementation for every sender (the leader, `FollowerClient`, replay) and the follower's
check; compared with `hmac.compare_digest` (constant time). Pure: no zenoh here.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

KEY_SIZE = 32   # bytes
TAG_SIZE = 16   # bytes
_COMMAND = b"ap-command-v1"
_BIND = b"ap-bind-v1"


def new_key() -> bytes:
    return secrets.token_bytes(KEY_SIZE)


def command_tag(key: bytes, header: bytes, payload: bytes) -> bytes:
    """The 16-byte tag of a command: its attachment header and its payload bytes."""
    mac = hashlib.blake2b(header, digest_size=TAG_SIZE, key=key, person=_COMMAND)
    mac.update(payload)
    return mac.digest()


def command_tag_ok(key: bytes | None, header: bytes, payload: bytes, tag: bytes) -> bool:
    if key is None or len(tag) != TAG_SIZE:
        return False
    return hmac.compare_digest(command_tag(key, header, payload), tag)


def bind_proof(key: bytes, boot_id: str, sender_hex: str, seq: int) -> str:
    """Hex tag over a bind request's fields: a re-bind by the holder of the binding's key."""
    msg = f"{boot_id}|{sender_hex}|{int(seq)}".encode()
    return hashlib.blake2b(msg, digest_size=TAG_SIZE, key=key, person=_BIND).hexdigest()


def bind_proof_ok(key: bytes | None, boot_id: str, sender_hex: str, seq: int, proof) -> bool:
    if key is None or not isinstance(proof, str):
        return False
    return hmac.compare_digest(bind_proof(key, boot_id, sender_hex, seq).encode(),
                               proof.encode("utf-8", "replace"))
