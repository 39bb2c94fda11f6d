#!/usr/bin/env python3
"""The avp host <-> NUC wire format in plain Python 3 (standard library only).

Implements protocol/README.md section 11: one authenticated frame per UDP datagram,
datagram = COBS(version || postcard(message) || tag || CRC-32C) || 0x00 with
tag = HMAC-SHA256(key, direction || version || postcard(message))[:16], and the messages
HostToNuc, NucToHost.

    python3 avp_nuc_codec.py self-test                          # the README's example datagram
    python3 avp_nuc_codec.py decode KEYHEX SESSION HEX [ENUM]   # one datagram -> JSON on stdout
    python3 avp_nuc_codec.py encode KEYHEX SESSION JSON         # a message as JSON -> datagram hex

KEYHEX is the 64-hex-digit pre-shared key; SESSION is HOSTNONCE:NUCNONCE (hex) for the session
key, or "-" when only hellos are expected. The JSON form is {"type": "<Variant>", ...fields};
floats are f32 on the wire, nonces hex strings.
"""

import hashlib
import hmac
import json
import struct
import sys

PROTOCOL_VERSION = 2  # the NUC link's version byte (NUC_LINK_VERSION; the edge link has its own)
TAG_LEN = 16
NONCE_LEN = 16
KEY_LEN = 32
HOST_TO_NUC_DIR = 1
NUC_TO_HOST_DIR = 2

# Variant indices (wire order) and field layouts. Keep in step with protocol/src/nuc_link.rs.
HOST_TO_NUC = ["Hello", "Setpoint", "Hold", "Recover", "Bye"]
NUC_TO_HOST = ["Hello", "State"]
CONTROLLER_MODES = ["Idle", "Tracking", "Holding", "Error"]
REFUSALS = ["None", "Invalid", "NotReady", "ResumeTooFar", "Velocity", "Acceleration", "Workspace"]

# The Panda's Cartesian limits (Franka's "Robot and interface specifications"); the NUC refuses a
# setpoint whose step exceeds them for its time step (never shorter than STEP_MIN_DT_S).
PANDA_MAX_LINEAR_VELOCITY = 1.7
PANDA_MAX_ANGULAR_VELOCITY = 2.5
PANDA_MAX_LINEAR_ACCELERATION = 13.0
PANDA_MAX_ANGULAR_ACCELERATION = 25.0
STEP_MIN_DT_S = 0.001
DEFAULT_WORKSPACE_MIN = [-0.855, -0.855, -0.2]
DEFAULT_WORKSPACE_MAX = [0.855, 0.855, 1.19]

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
    ("HostToNuc", "Hello"): [("protocol_version", "u8"), ("t_host_us", "u64"), ("host_nonce", "nonce")],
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
    ("HostToNuc", "Bye"): [("seq", "u32"), ("t_host_us", "u64")],
    ("NucToHost", "Hello"): [
        ("protocol_version", "u8"),
        ("t_host_us", "u64"),
        ("host_nonce", "nonce"),
        ("nuc_nonce", "nonce"),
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
        ("refusal", "refusal"),
        ("refused_setpoints", "u32"),
        ("refused_datagrams", "u32"),
    ],
}

VARINT_MAX = {"u16": (1 << 16) - 1, "u32": (1 << 32) - 1, "u64": (1 << 64) - 1}

# The README's example (protocol/README.md section 11, "readme-test: nuc-*" blocks): a Setpoint
# sealed with the session key of EXAMPLE_KEY_HEX and the two example nonces. test_codec.py
# checks these against the README itself.
EXAMPLE_KEY_HEX = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f"
EXAMPLE_HOST_NONCE = bytes(range(0xA0, 0xB0))
EXAMPLE_NUC_NONCE = bytes(range(0xB0, 0xC0))
EXAMPLE_SETPOINT_HEX = (
    "14 02 01 e9 07 c0 84 3d 66 66 e6 3e 06 81 15 bd 9a 99 99 3e 01 03 80 3f 01 01 01 01 01 01"
    " 01 01 01 01 01 05 cd cc cc 3d 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 05 9a 99 19 3e"
    " 01 17 40 3f 37 7b 9a d5 c5 7c 49 de 37 1b b2 83 74 c9 62 cb 5b 43 5e 36 00"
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
    elif kind == "refusal":
        w.varint(REFUSALS.index(value), "u32")
    elif kind == "nonce":
        value = bytes(value)
        if len(value) != NONCE_LEN:
            raise ValueError(f"a nonce is {NONCE_LEN} bytes")
        w.buf += value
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
    if kind == "refusal":
        index = r.varint("u32")
        if index >= len(REFUSALS):
            raise FrameError("Malformed", f"unknown refusal {index}")
        return REFUSALS[index]
    if kind == "nonce":
        return bytes(r.take(NONCE_LEN))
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


# --- keys and MACs -----------------------------------------------------------------------

class KeyError_(ValueError):
    """A key file that is not a key (one line, for the command line)."""


def parse_key(text):
    """The 32-byte key of a key file's text: 64 hex digits, whitespace around them ignored."""
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_LEN or len(text) != 2 * KEY_LEN:
        raise KeyError_("the key must be 64 hexadecimal digits (32 bytes), e.g. from `openssl rand -hex 32`")
    if key == bytes(KEY_LEN):
        raise KeyError_("the key is all zeros")
    return key


class MacKey:
    """A derived key: HMAC-SHA256 with the pads absorbed once (copy() per datagram)."""

    def __init__(self, key):
        self._mac = hmac.new(key, digestmod=hashlib.sha256)

    def tag(self, direction, covered):
        mac = self._mac.copy()
        mac.update(bytes([direction]))
        mac.update(covered)
        return mac.digest()[:TAG_LEN]

    def verify(self, direction, covered, tag):
        return hmac.compare_digest(self.tag(direction, covered), tag)


def _derive(psk, label, *parts):
    mac = hmac.new(psk, label, hashlib.sha256)
    for p in parts:
        mac.update(p)
    return mac.digest()


def hello_key_bytes(psk):
    return _derive(psk, b"avp-nuc hello")


def session_key_bytes(psk, host_nonce, nuc_nonce):
    return _derive(psk, b"avp-nuc session", host_nonce, nuc_nonce)


def hello_key(psk):
    """The key both hellos are authenticated with."""
    return MacKey(hello_key_bytes(psk))


def session_key(psk, host_nonce, nuc_nonce):
    """The key of the session the two nonces opened."""
    return MacKey(session_key_bytes(psk, host_nonce, nuc_nonce))


# --- framing -----------------------------------------------------------------------------

MIN_BODY = 1 + 1 + TAG_LEN + 4


def frame(body_message, direction, key, version=PROTOCOL_VERSION):
    """A complete authenticated datagram, delimiter included, for postcard bytes `body_message`."""
    covered = bytes([version]) + body_message
    body = covered + key.tag(direction, covered)
    return cobs_encode(body + struct.pack("<I", crc32c(body))) + b"\x00"


def unframe(datagram, version=PROTOCOL_VERSION):
    """(covered, tag) of one datagram (trailing 0x00 optional): COBS, length, CRC, version.
    The MAC is not checked yet; see verify()."""
    if datagram.endswith(b"\x00"):
        datagram = datagram[:-1]
    if len(datagram) > 256:
        raise FrameError("Oversize")
    body = cobs_decode(datagram)
    if len(body) < MIN_BODY:
        raise FrameError("Truncated")
    signed, crc = body[:-4], body[-4:]
    if crc32c(signed) != struct.unpack("<I", crc)[0]:
        raise FrameError("BadCrc")
    if signed[0] != version:
        raise FrameError("UnknownVersion", str(signed[0]))
    return signed[:-TAG_LEN], signed[-TAG_LEN:]


def is_hello(covered):
    """A Hello (variant 0) is authenticated with the hello key, anything else with the session key."""
    return len(covered) > 1 and covered[1] == 0


def verify(covered, tag, direction, key):
    """The postcard bytes if the MAC is right; raises FrameError('BadMac') if not."""
    if key is None or not key.verify(direction, covered, tag):
        raise FrameError("BadMac")
    return covered[1:]


def _direction(enum):
    return HOST_TO_NUC_DIR if enum == "HostToNuc" else NUC_TO_HOST_DIR


def encode(enum, msg, key):
    """One datagram for a message dict; `key` the hello key for a Hello, else the session key."""
    return frame(serialize(enum, msg), _direction(enum), key)


def decode(enum, datagram, hello, session):
    """The message dict in one datagram, its MAC checked with `hello` for a Hello and `session`
    (None: no session) otherwise; raises FrameError (kind "BadMac" for a failed MAC)."""
    covered, tag = unframe(datagram)
    key = hello if is_hello(covered) else session
    return deserialize(enum, verify(covered, tag, _direction(enum), key))


def encode_host_to_nuc(msg, key):
    return encode("HostToNuc", msg, key)


def decode_host_to_nuc(datagram, hello, session):
    return decode("HostToNuc", datagram, hello, session)


def encode_nuc_to_host(msg, key):
    return encode("NucToHost", msg, key)


def decode_nuc_to_host(datagram, hello, session):
    return decode("NucToHost", datagram, hello, session)


def seq_newer(seq, last):
    """Whether command number `seq` may be applied after `last` (None or 0: nothing yet):
    strictly greater, no wrap, no restart (README section 11). Old or repeated: refused."""
    return seq > (last or 0)


# --- command line ------------------------------------------------------------------------

def _f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _close(a, b):
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return _f32(a) == _f32(b)
    return a == b


def example_keys():
    psk = parse_key(EXAMPLE_KEY_HEX)
    return hello_key(psk), session_key(psk, EXAMPLE_HOST_NONCE, EXAMPLE_NUC_NONCE)


def self_test():
    """Decodes the README's example datagram and re-encodes it; returns an error or None."""
    wire = bytes.fromhex(EXAMPLE_SETPOINT_HEX)
    hello, session = example_keys()
    msg = decode_host_to_nuc(wire, hello, session)
    for k, v in EXAMPLE_SETPOINT.items():
        if not _close(v, msg[k]):
            return f"field {k}: decoded {msg[k]!r}, expected {v!r}"
    if encode_host_to_nuc(msg, session) != wire:
        return "re-encoding the example does not give the same bytes"
    try:
        decode_host_to_nuc(wire, hello, hello)
        return "the example verified with the wrong key"
    except FrameError as e:
        if e.kind != "BadMac":
            return f"wrong key gave {e.kind}, not BadMac"
    if crc32c(b"123456789") != 0xE3069283:
        return "CRC-32C check value wrong"
    return None


def _guess_enum(datagram, hello, session):
    for enum in ("NucToHost", "HostToNuc"):
        try:
            return enum, decode(enum, datagram, hello, session)
        except FrameError as e:
            if e.kind not in ("Malformed", "BadMac"):
                raise
            continue
    raise FrameError("Malformed", "neither a HostToNuc nor a NucToHost with this key")


def _json_ready(msg):
    return {k: (v.hex() if isinstance(v, bytes) else v) for k, v in msg.items()}


def _from_json(msg):
    return {k: (bytes.fromhex(v) if k.endswith("_nonce") else v) for k, v in msg.items()}


def _cli_keys(key_hex, session):
    psk = parse_key(key_hex)
    if session == "-":
        return hello_key(psk), None
    host, nuc = session.split(":")
    return hello_key(psk), session_key(psk, bytes.fromhex(host), bytes.fromhex(nuc))


def main(argv):
    if len(argv) >= 2 and argv[1] == "self-test":
        err = self_test()
        print("self-test: " + ("FAILED: " + err if err else "ok"))
        return 1 if err else 0
    if len(argv) >= 5 and argv[1] == "decode":
        hello, session = _cli_keys(argv[2], argv[3])
        enum = argv[5] if len(argv) > 5 else None
        wire = bytes.fromhex(argv[4])
        try:
            msg = decode(enum, wire, hello, session) if enum else _guess_enum(wire, hello, session)[1]
        except FrameError as e:
            print(json.dumps({"error": e.kind}))
            return 1
        print(json.dumps(_json_ready(msg)))
        return 0
    if len(argv) >= 5 and argv[1] == "encode":
        hello, session = _cli_keys(argv[2], argv[3])
        msg = _from_json(json.loads(argv[4]))
        enum = "NucToHost" if msg["type"] == "State" or "bridge" in msg else "HostToNuc"
        key = hello if msg["type"] == "Hello" else session
        print(encode(enum, msg, key).hex())
        return 0
    print(__doc__.strip(), file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
