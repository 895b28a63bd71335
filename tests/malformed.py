"""Malformed leader inputs, each certainly invalid, for the robustness tests (zenoh and headset).

Every generator cycles through the cases issue #9 names (huge integers, nesting 1000 deep,
UTF-16 and byte-order marks, `v` that is not the integer 1, source ids with a trailing
newline) and the other refusal reasons, with random variations from a seeded generator.
"""

from __future__ import annotations

import json
import random

VALID_EVENT = {"v": 1, "source": "fuzz", "grasp": False,
               "pose": {"position": [0.3, 0.0, 0.5], "wxyz": [1.0, 0.0, 0.0, 0.0]}}
VALID_XR = {"t": "input", "seq": 1, "ms": 10.0,
            "right": {"p": [0.1, 1.0, -0.3], "q": [0.0, 0.0, 0.0, 1.0], "a": False}}


def _huge(rng: random.Random) -> str:
    return str(rng.randint(1, 9)) + "".join(rng.choice("0123456789")
                                            for _ in range(rng.randint(17, 1200)))


def _deep(rng: random.Random, opener: str = "[") -> str:
    depth = rng.choice([9, 50, 999, 1000, 1500])
    if opener == "{":
        return '{"a":' * depth + "1" + "}" * depth
    return "[" * depth + "]" * depth


def _mutations(rng: random.Random, valid: dict, keys: list[tuple[str, ...]]):
    """(name, payload) cases built from a valid message."""
    text = json.dumps(valid)
    path = rng.choice(keys)

    def with_value(raw: str) -> str:
        # replace the value at `path` by raw JSON text
        obj = json.loads(text)
        holder = obj
        for k in path[:-1]:
            holder = holder[k]
        holder[path[-1]] = "__X__"
        return json.dumps(obj).replace('"__X__"', raw)

    cases = [
        ("huge_int", lambda: with_value(_huge(rng))),
        ("huge_negative_int", lambda: with_value("-" + _huge(rng))),
        ("deep_list", lambda: with_value(_deep(rng, "["))),
        ("deep_object", lambda: with_value(_deep(rng, "{"))),
        ("utf16_bom", lambda: text.encode("utf-16")),
        ("utf16_le", lambda: text.encode("utf-16-le")),
        ("utf32", lambda: text.encode("utf-32")),
        ("utf8_bom", lambda: b"\xef\xbb\xbf" + text.encode()),
        ("nul", lambda: text[: rng.randint(1, len(text) - 1)] + "\x00" + text[-1]),
        ("truncated", lambda: text[: rng.randint(1, len(text) - 1)]),
        ("not_utf8", lambda: bytes(rng.randint(0x80, 0xFF) for _ in range(rng.randint(1, 40)))
         + b"\xff"),
        ("nan", lambda: with_value(rng.choice(["NaN", "Infinity", "-Infinity", "1e999"]))),
        ("wrong_type", lambda: with_value(rng.choice(['"x y"', "{}", '[true]', "[[1]]"]))),
        ("unknown_key", lambda: text[:-1] + f', "k{rng.randint(0, 10**6)}": 1}}'),
        ("not_object", lambda: rng.choice(["[]", "1", '"s"', "null", "true", "[{}]"])),
        ("too_large", lambda: text[:-1] + ', "pad": "' + "x" * rng.randint(4100, 9000) + '"}'),
        ("garbage", lambda: "".join(rng.choice("{}[]:,\"abc123 ") for _ in range(60))
         + "{"),
    ]
    return cases


def leader_inputs(n: int, seed: int = 9):
    """n malformed `leader/input` payloads (bytes or str)."""
    rng = random.Random(seed)
    keys = [("gripper",), ("grasp",), ("pose", "position"), ("pose", "wxyz"), ("v",),
            ("source",)]
    specials = [
        '{"v": true}', '{"v": 1.0}', '{"v": "1"}', '{"v": 2}', '{"source": "ho\\n"}',
        '{"source": "a b"}', '{"source": ""}', '{"source": "' + "s" * 65 + '"}',
        '{"gripper": ' + "9" * 400 + "}", '{"pose": ' + "[" * 1000 + "]" * 1000 + "}",
        '{"pose": {"position": [0, 0, 0], "wxyz": [2, 0, 0, 0]}}',
        '{"pose": {"position": [0, 0, 1000], "wxyz": [1, 0, 0, 0]}}', '{"gripper": 1.5}',
        '{"record": "pause"}', '{"task": "\\ud800"}', '{"grasp": 1}',
    ]
    out = []
    for i in range(n):
        if i < len(specials):
            out.append(specials[i])
            continue
        _, make = rng.choice(_mutations(rng, VALID_EVENT, keys))
        out.append(make())
    return out


def headset_messages(n: int, seed: int = 11):
    """n malformed headset WebSocket messages (str for text frames, bytes for binary)."""
    rng = random.Random(seed)
    keys = [("seq",), ("ms",), ("right", "p"), ("right", "q"), ("right", "a"),
            ("right", "trigger"), ("right",), ("t",)]   # "{}" / '"x"' are wrong for each
    specials = [
        '{"t": "input", "seq": ' + "9" * 400 + "}",
        '{"t": "input", "right": ' + "[" * 1000 + "]" * 1000 + "}",
        "\ufeff" + json.dumps(VALID_XR), json.dumps(VALID_XR).encode("utf-16"),
        '{"t": "input", "ms": -5}', '{"t": "input", "seq": true}', b"\x00\x01binary",
    ]
    out = []
    for i in range(n):
        if i < len(specials):
            out.append(specials[i])
            continue
        _, make = rng.choice(_mutations(rng, VALID_XR, keys))
        payload = make()
        if isinstance(payload, str) and len(payload) > 15000:
            payload = payload[:15000]          # the socket's frame limit is 16 KiB
        out.append(payload)
    return out
