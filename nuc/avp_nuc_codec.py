#!/usr/bin/env python3
"""The avp host <-> NUC wire format in plain Python 3 (no dependencies).

Implements protocol/README.md: frame = COBS(version || postcard(message) || CRC-32C) || 0x00,
one frame per UDP datagram, and the messages of its section 11 (HostToNuc, NucToHost).

    python3 avp_nuc_codec.py self-test      # decode the README's example frames
    python3 avp_nuc_codec.py decode HEX     # one datagram (hex) -> JSON on stdout
    python3 avp_nuc_codec.py encode JSON    # a message as JSON -> datagram hex on stdout

The JSON form is {"type": "<Variant>", ...fields}; floats are f32 on the wire.
"""

import json
import struct
import sys

PROTOCOL_VERSION = 1

# Variant indices (wire order) and field layouts. Keep in step with protocol/src/nuc_link.rs.
HOST_TO_NUC = ["Hello", "Setpoint", "Hold", "Recover", "Bye"]
NUC_TO_HOST = ["Hello", "State"]
CONTROLLER_MODES = ["Idle", "Tracking", "Holding", "Error"]

# Error bits of RobotState.errors.
REFLEX = 1 << 0
JOINT_LIMIT = 1 << 1
CARTESIAN_LIMIT = 1 << 2
COMMUNICATION = 1 << 3
WATCHDOG = 1 << 4
GRIPPER = 1 << 5
SETPOINT_REJECTED = 1 << 6
CONTROLLER = 1 << 7
OTHER = 1 << 31

# (field, kind) in wire order. Kinds: u8, u16, u32, u64 (varints but u8), f32, str24, and
# fixed arrays written as ("f32", n).
LAYOUTS = {
    ("HostToNuc", "Hello"): [("protocol_version", "u8"), ("t_host_us", "u64")],
    ("HostToNuc", "Setpoint"): [
        ("seq", "u32"),
        ("t_host_us", "u64"),
        ("position", ("f32", 3)),
        ("orientation", ("f32", 4)),
        ("linear_velocity", ("f32", 3)),
        ("angular_velocity", ("f32", 3)),
        ("gripper", "f32"),
    ],
    ("HostToNuc", "Hold"): [("seq", "u32"), ("t_host_us", "u64")],
    ("HostToNuc", "Recover"): [("seq", "u32"), ("t_host_us", "u64")],
    ("HostToNuc", "Bye"): [],
    ("NucToHost", "Hello"): [
        ("protocol_version", "u8"),
        ("t_host_us", "u64"),
        ("bridge", "str24"),
        ("state_rate_hz", "u16"),
        ("watchdog_ms", "u16"),
    ],
    ("NucToHost", "State"): [
        ("seq", "u32"),
        ("t_nuc_us", "u64"),
        ("last_command_seq", "u32"),
        ("last_command_t_host_us", "u64"),
        ("position", ("f32", 3)),
        ("orientation", ("f32", 4)),
        ("joint_positions", ("f32", 7)),
        ("gripper", "f32"),
        ("errors", "u32"),
        ("mode", "mode"),
    ],
}

VARINT_MAX = {"u16": (1 << 16) - 1, "u32": (1 << 32) - 1, "u64": (1 << 64) - 1}

# The README's example frames (protocol/README.md section 11, "readme-test: nuc-*" blocks):
# a Setpoint and a RobotState. test_codec.py checks these against the README itself.
EXAMPLE_SETPOINT_HEX = (
    "14 01 01 e9 07 c0 84 3d 66 66 e6 3e 06 81 15 bd 9a 99 99 3e 01 03 80 3f 01 01 01 01 01 01"
    " 01 01 01 01 01 05 cd cc cc 3d 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 05 9a 99 19 3e"
    " 01 07 40 3f d0 f6 f5 eb 00"
)
EXAMPLE_SETPOINT = {
    "type": "Setpoint",
    "seq": 1001,
    "t_host_us": 1000000,
    "position": [0.45, -0.0365, 0.3],
    "orientation": [1.0, 0.0, 0.0, 0.0],
    "linear_velocity": [0.1, 0.0, 0.0],
    "angular_velocity": [0.0, 0.0, 0.15],
    "gripper": 0.75,
}


class FrameError(ValueError):
    """A rejected frame; .kind is one of the README's section 7 names."""

    def __init__(self, kind, detail=""):
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind


# --- CRC-32C -----------------------------------------------------------------------------

def _crc_table():
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ (0x82F63B78 if c & 1 else 0)
        table.append(c)
    return table


_CRC_TABLE = _crc_table()


def crc32c(data):
    """CRC-32C (Castagnoli): reflected, init and xorout 0xFFFFFFFF."""
    crc = 0xFFFFFFFF
    for b in data:
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ b) & 0xFF]
    return crc ^ 0xFFFFFFFF


# --- COBS --------------------------------------------------------------------------------

def cobs_encode(data):
    """COBS without the trailing delimiter (README section 3)."""
    out = bytearray([0])  # placeholder for the first code byte
    code_at = 0
    code = 1
    full = False  # the last group written was a full 0xFF group
    for b in data:
        full = False
        if b == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
            continue
        out.append(b)
        code += 1
        if code == 0xFF:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
            full = True
    if full:
        # Input ended right after a 0xFF group: no trailing 0x01 group.
        out.pop()
    else:
        out[code_at] = code
    return bytes(out)


def cobs_decode(frame):
    """Inverse of cobs_encode; raises FrameError('Cobs') on invalid input."""
    out = bytearray()
    i = 0
    n = len(frame)
    while i < n:
        code = frame[i]
        if code == 0:
            raise FrameError("Cobs", "zero byte inside a frame")
        i += 1
        end = i + code - 1
        if end > n:
            raise FrameError("Cobs", "code byte runs past the end")
        chunk = frame[i:end]
        if 0 in chunk:
            raise FrameError("Cobs", "zero byte inside a frame")
        out += chunk
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --- postcard ----------------------------------------------------------------------------

class Writer:
    def __init__(self):
        self.buf = bytearray()

    def varint(self, v, kind="u64"):
        if not 0 <= v <= VARINT_MAX.get(kind, VARINT_MAX["u64"]):
            raise ValueError(f"{v} does not fit {kind}")
        while True:
            byte = v & 0x7F
            v >>= 7
            if v:
                self.buf.append(byte | 0x80)
            else:
                self.buf.append(byte)
                return

    def u8(self, v):
        if not 0 <= v <= 255:
            raise ValueError(f"{v} does not fit u8")
        self.buf.append(v)

    def f32(self, v):
        self.buf += struct.pack("<f", v)

    def string(self, s, capacity):
        b = s.encode("utf-8")
        if len(b) > capacity:
            raise ValueError(f"string longer than {capacity} bytes")
        self.varint(len(b), "u32")
        self.buf += b


class Reader:
    def __init__(self, data):
        self.data = data
        self.i = 0

    def take(self, n):
        if self.i + n > len(self.data):
            raise FrameError("Malformed", "message ends early")
        b = self.data[self.i:self.i + n]
        self.i += n
        return b

    def varint(self, kind="u64"):
        shift = 0
        v = 0
        limit = {"u16": 3, "u32": 5, "u64": 10}[kind]
        for _ in range(limit):
            (byte,) = self.take(1)
            v |= (byte & 0x7F) << shift
            if not byte & 0x80:
                if v > VARINT_MAX[kind]:
                    raise FrameError("Malformed", f"varint overflows {kind}")
                return v
            shift += 7
        raise FrameError("Malformed", f"varint too long for {kind}")

    def u8(self):
        return self.take(1)[0]

    def f32(self):
        return struct.unpack("<f", self.take(4))[0]

    def string(self, capacity):
        n = self.varint("u32")
        if n > capacity:
            raise FrameError("Malformed", "string too long")
        try:
            return self.take(n).decode("utf-8")
        except UnicodeDecodeError as e:
            raise FrameError("Malformed", "invalid UTF-8") from e

    def done(self):
        return self.i == len(self.data)


def _write_field(w, kind, value):
    if kind == "u8":
        w.u8(value)
    elif kind in ("u16", "u32", "u64"):
        w.varint(value, kind)
    elif kind == "f32":
        w.f32(value)
    elif kind == "str24":
        w.string(value, 24)
    elif kind == "mode":
        w.varint(CONTROLLER_MODES.index(value), "u32")
    else:
        elem, n = kind
        if len(value) != n:
            raise ValueError(f"expected {n} values, got {len(value)}")
        for v in value:
            _write_field(w, elem, v)


def _read_field(r, kind):
    if kind == "u8":
        return r.u8()
    if kind in ("u16", "u32", "u64"):
        return r.varint(kind)
    if kind == "f32":
        return r.f32()
    if kind == "str24":
        return r.string(24)
    if kind == "mode":
        index = r.varint("u32")
        if index >= len(CONTROLLER_MODES):
            raise FrameError("Malformed", f"unknown controller mode {index}")
        return CONTROLLER_MODES[index]
    elem, n = kind
    return [_read_field(r, elem) for _ in range(n)]


def serialize(enum, msg):
    """postcard bytes of a message dict {"type": variant, ...} of enum "HostToNuc"/"NucToHost"."""
    variants = HOST_TO_NUC if enum == "HostToNuc" else NUC_TO_HOST
    w = Writer()
    w.varint(variants.index(msg["type"]), "u32")
    for name, kind in LAYOUTS[(enum, msg["type"])]:
        _write_field(w, kind, msg[name])
    return bytes(w.buf)


def deserialize(enum, data):
    variants = HOST_TO_NUC if enum == "HostToNuc" else NUC_TO_HOST
    r = Reader(data)
    index = r.varint("u32")
    if index >= len(variants):
        raise FrameError("Malformed", f"unknown {enum} variant {index}")
    msg = {"type": variants[index]}
    for name, kind in LAYOUTS[(enum, msg["type"])]:
        msg[name] = _read_field(r, kind)
    if not r.done():
        raise FrameError("Malformed", "bytes left over after the message")
    return msg


# --- framing -----------------------------------------------------------------------------

def frame(body_message, version=PROTOCOL_VERSION):
    """A complete frame, delimiter included, for postcard bytes `body_message`."""
    body = bytes([version]) + body_message
    return cobs_encode(body + struct.pack("<I", crc32c(body))) + b"\x00"


def unframe(datagram, version=PROTOCOL_VERSION):
    """The postcard bytes of one datagram (trailing 0x00 optional); README section 7 checks."""
    if datagram.endswith(b"\x00"):
        datagram = datagram[:-1]
    body = cobs_decode(datagram)
    if len(body) < 6:
        raise FrameError("Truncated")
    covered, crc = body[:-4], body[-4:]
    if crc32c(covered) != struct.unpack("<I", crc)[0]:
        raise FrameError("BadCrc")
    if covered[0] != version:
        raise FrameError("UnknownVersion", str(covered[0]))
    return covered[1:]


def encode(enum, msg):
    """One datagram for a message dict."""
    return frame(serialize(enum, msg))


def decode(enum, datagram):
    """The message dict in one datagram; raises FrameError."""
    return deserialize(enum, unframe(datagram))


def encode_host_to_nuc(msg):
    return encode("HostToNuc", msg)


def decode_host_to_nuc(datagram):
    return decode("HostToNuc", datagram)


def encode_nuc_to_host(msg):
    return encode("NucToHost", msg)


def decode_nuc_to_host(datagram):
    return decode("NucToHost", datagram)


def seq_newer(seq, last):
    """Whether command/state number `seq` is newer than `last` (None: nothing yet), modulo 2^32
    (README sections 7 and 11: anything ahead by at most 2^31, or a restart at 0, is newer)."""
    if last is None:
        return True
    ahead = (seq - last) & 0xFFFFFFFF
    if seq == 0 and last != 0:
        return True
    if 0 < ahead <= 1 << 31:
        return True
    behind = (last - seq) & 0xFFFFFFFF
    return behind > 16


# --- command line ------------------------------------------------------------------------

def _f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _close(a, b):
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return _f32(a) == _f32(b)
    return a == b


def self_test():
    """Decodes the README's example datagram and re-encodes it; returns an error or None."""
    wire = bytes.fromhex(EXAMPLE_SETPOINT_HEX)
    msg = decode_host_to_nuc(wire)
    for k, v in EXAMPLE_SETPOINT.items():
        if not _close(v, msg[k]):
            return f"field {k}: decoded {msg[k]!r}, expected {v!r}"
    if encode_host_to_nuc(msg) != wire:
        return "re-encoding the example does not give the same bytes"
    if crc32c(b"123456789") != 0xE3069283:
        return "CRC-32C check value wrong"
    return None


def _guess_enum(datagram):
    body = unframe(datagram)
    for enum in ("NucToHost", "HostToNuc"):
        try:
            return enum, deserialize(enum, body)
        except FrameError:
            continue
    raise FrameError("Malformed", "neither a HostToNuc nor a NucToHost")


def main(argv):
    if len(argv) >= 2 and argv[1] == "self-test":
        err = self_test()
        print("self-test: " + ("FAILED: " + err if err else "ok"))
        return 1 if err else 0
    if len(argv) >= 3 and argv[1] == "decode":
        enum = argv[3] if len(argv) > 3 else None
        wire = bytes.fromhex(argv[2])
        try:
            msg = decode(enum, wire) if enum else _guess_enum(wire)[1]
        except FrameError as e:
            print(json.dumps({"error": e.kind}))
            return 1
        print(json.dumps(msg))
        return 0
    if len(argv) >= 3 and argv[1] == "encode":
        msg = json.loads(argv[2])
        enum = "NucToHost" if msg["type"] == "State" or "bridge" in msg else "HostToNuc"
        print(encode(enum, msg).hex())
        return 0
    print(__doc__.strip(), file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
