#!/usr/bin/env python3
"""Unit tests of the NUC codec and the bridge's state machine; plain python3, no panda-py.

    python3 test_codec.py        (or: python3 -m unittest test_codec)
"""

import math
import os
import stat
import tempfile
import unittest

import avp_nuc_bridge as bridge
import avp_nuc_codec as codec

README = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "protocol", "README.md")


def readme_block(name):
    """Hex bytes of the fenced block after <!-- readme-test: name --> (text after # ignored)."""
    with open(README, encoding="utf-8") as f:
        text = f.read()
    start = text.index(f"<!-- readme-test: {name} -->")
    block = text[start:].split("```", 2)[1]
    hexes = []
    for line in block.splitlines()[1:]:
        hexes += line.split("#")[0].split()
    return bytes(int(h, 16) for h in hexes)


PSK = codec.parse_key(codec.EXAMPLE_KEY_HEX)
HELLO = codec.hello_key(PSK)
SESSION = codec.session_key(PSK, codec.EXAMPLE_HOST_NONCE, codec.EXAMPLE_NUC_NONCE)


def setpoint(seq, x=0.45, gripper=0.0, t_host_us=None):
    return {
        "type": "Setpoint",
        "seq": seq,
        "t_host_us": seq * 1000 if t_host_us is None else t_host_us,
        "position": [x, 0.0, 0.30],
        "orientation": [1.0, 0.0, 0.0, 0.0],
        "linear_velocity": [0.0, 0.0, 0.0],
        "angular_velocity": [0.0, 0.0, 0.0],
        "gripper": gripper,
    }


class Framing(unittest.TestCase):
    def test_crc32c_check_value(self):
        self.assertEqual(codec.crc32c(b"123456789"), 0xE3069283)

    def test_cobs_round_trip_and_no_zeros(self):
        for data in [b"", b"\x00", b"\x00\x00", b"\x11\x00\x22", bytes(range(1, 255)), bytes(range(1, 256)) * 2]:
            enc = codec.cobs_encode(data)
            self.assertNotIn(0, enc)
            self.assertEqual(codec.cobs_decode(enc), data)
        # Input ending exactly after a 0xFF group: no trailing 0x01 (README section 3).
        self.assertEqual(len(codec.cobs_encode(bytes(range(1, 255)))), 255)

    def test_varints(self):
        w = codec.Writer()
        w.varint(1000)
        self.assertEqual(bytes(w.buf), b"\xe8\x07")
        self.assertEqual(codec.Reader(b"\xe8\x07").varint("u32"), 1000)
        with self.assertRaises(codec.FrameError):
            codec.Reader(b"\xff\xff\xff\xff\x7f").varint("u32")  # 2^35 - 1 overflows u32

    def test_readme_example_decodes(self):
        self.assertIsNone(codec.self_test())
        wire = bytes.fromhex(codec.EXAMPLE_SETPOINT_HEX)
        if os.path.exists(README):
            self.assertEqual(readme_block("nuc-setpoint-wire"), wire)
            body = readme_block("nuc-setpoint-body")
            self.assertEqual(codec.cobs_decode(wire[:-1]), body)
            self.assertEqual(readme_block("nuc-hello-key"), codec.hello_key_bytes(PSK))
            self.assertEqual(
                readme_block("nuc-session-key"),
                codec.session_key_bytes(PSK, codec.EXAMPLE_HOST_NONCE, codec.EXAMPLE_NUC_NONCE),
            )
        msg = codec.decode_host_to_nuc(wire, HELLO, SESSION)
        self.assertEqual(msg["seq"], 1001)
        self.assertAlmostEqual(msg["gripper"], 0.75)

    def test_state_round_trip_and_sizes(self):
        state = {
            "type": "State",
            "seq": 2**32 - 1,
            "t_nuc_us": 2**64 - 1,
            "last_command_seq": 2**32 - 1,
            "last_command_t_host_us": 2**64 - 1,
            "position": [0.5, -0.25, 0.125],
            "orientation": [0.0, 0.0, 0.0, 1.0],
            "joint_positions": [0.0] * 7,
            "gripper": 1.0,
            "errors": 2**32 - 1,
            "mode": "Error",
            "refusal": "Workspace",
            "refused_setpoints": 2**32 - 1,
            "refused_datagrams": 2**32 - 1,
        }
        wire = codec.encode_nuc_to_host(state, SESSION)
        self.assertEqual(len(wire), 131)  # the widest NucToHost datagram
        self.assertEqual(codec.decode_nuc_to_host(wire, HELLO, SESSION), state)

    def test_corruption_and_errors(self):
        wire = bytearray(codec.encode_host_to_nuc(setpoint(5), SESSION))
        wire[10] ^= 0x40
        with self.assertRaises(codec.FrameError) as e:
            codec.decode_host_to_nuc(bytes(wire), HELLO, SESSION)
        self.assertIn(e.exception.kind, ("BadCrc", "Cobs"))
        other = codec.frame(codec.serialize("HostToNuc", setpoint(5)), 1, SESSION, version=1)
        with self.assertRaises(codec.FrameError) as e:
            codec.decode_host_to_nuc(other, HELLO, SESSION)
        self.assertEqual(e.exception.kind, "UnknownVersion")
        bye = {"type": "Bye", "seq": 1, "t_host_us": 0}
        extra = codec.frame(codec.serialize("HostToNuc", bye) + b"\x01", 1, SESSION)
        with self.assertRaises(codec.FrameError) as e:
            codec.decode_host_to_nuc(extra, HELLO, SESSION)
        self.assertEqual(e.exception.kind, "Malformed")
        with self.assertRaises(codec.FrameError):
            codec.decode_host_to_nuc(b"\x00", HELLO, SESSION)

    def test_mac_refuses_wrong_key_direction_and_no_session(self):
        wire = codec.encode_host_to_nuc(setpoint(5), SESSION)
        other = codec.session_key(PSK, codec.EXAMPLE_HOST_NONCE, bytes(16))
        wrong_psk = codec.session_key(bytes(range(1, 33)), codec.EXAMPLE_HOST_NONCE, codec.EXAMPLE_NUC_NONCE)
        for key in (other, wrong_psk, HELLO, None):
            with self.assertRaises(codec.FrameError) as e:
                codec.decode_host_to_nuc(wire, HELLO, key)
            self.assertEqual(e.exception.kind, "BadMac")
        # The same bytes read as NUC -> host (a reflection): the direction byte differs.
        covered, tag = codec.unframe(wire)
        self.assertFalse(SESSION.verify(codec.NUC_TO_HOST_DIR, covered, tag))

    def test_seq_newer_is_strict_without_restart(self):
        self.assertTrue(codec.seq_newer(5, None))
        self.assertTrue(codec.seq_newer(6, 5))
        self.assertFalse(codec.seq_newer(5, 5))
        self.assertFalse(codec.seq_newer(4, 6))
        self.assertFalse(codec.seq_newer(0, 2**32 - 1))  # no wrap
        self.assertFalse(codec.seq_newer(3, 50_000))  # far behind: refused, not a restart
        self.assertFalse(codec.seq_newer(0, None))  # commands start at 1

    def test_key_file_permissions(self):
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "nuc.key")
            with open(path, "w") as f:
                f.write(codec.EXAMPLE_KEY_HEX + "\n")
            os.chmod(path, 0o600)
            self.assertEqual(bridge.load_key(path), PSK)
            os.chmod(path, 0o640)
            with self.assertRaises(bridge.KeyFileError) as e:
                bridge.load_key(path)
            self.assertIn("chmod 600", str(e.exception))
            os.chmod(path, 0o604)
            with self.assertRaises(bridge.KeyFileError):
                bridge.load_key(path)
            with self.assertRaises(bridge.KeyFileError):
                bridge.load_key(os.path.join(d, "missing"))


def host_hello(nonce, t=0):
    return codec.encode_host_to_nuc(
        {"type": "Hello", "protocol_version": codec.PROTOCOL_VERSION, "t_host_us": t, "host_nonce": nonce}, HELLO)


class Host:
    """A genuine host: says hello through a Gate and seals commands under its session key."""

    def __init__(self, gate, addr=("127.0.0.1", 5000), nonce=b"\x11" * 16):
        self.gate, self.addr, self.nonce, self.seq = gate, addr, nonce, 0
        _, _, (reply, to) = gate.on_datagram(host_hello(nonce), addr)
        hello = codec.decode_nuc_to_host(reply, HELLO, None)
        assert to == addr and hello["host_nonce"] == nonce
        self.key = codec.session_key(PSK, nonce, hello["nuc_nonce"])

    def seal(self, msg):
        return codec.encode_host_to_nuc(msg, self.key)

    def next(self, msg):
        self.seq += 1
        return self.seal(dict(msg, seq=self.seq))


class Authentication(unittest.TestCase):
    """The Gate: handshake, MACs, strictly increasing numbers, one refusal counter each."""

    def setUp(self):
        self.gate = bridge.Gate(PSK, "test")
        self.host = Host(self.gate)
        event, msg, _ = self.gate.on_datagram(self.host.next({"type": "Hold", "t_host_us": 1}), self.host.addr)
        self.assertEqual((event, msg["seq"]), ("open", 1))

    def deliver(self, datagram, sender=("127.0.0.1", 6666)):
        return self.gate.on_datagram(datagram, sender)[0]

    def test_rogue_datagrams_are_refused_and_counted(self):
        rogue = ("127.0.0.1", 6666)
        sp = self.host.next(setpoint(0))
        self.assertEqual(self.deliver(sp, self.host.addr), "command")
        # No key: the old unauthenticated format, and a forged tag.
        v1 = codec.frame(codec.serialize("HostToNuc", setpoint(50)), 1, SESSION, version=1)
        self.assertIsNone(self.deliver(v1))
        wrong = codec.session_key(bytes(range(1, 33)), b"\x11" * 16, self.gate.active.nuc_nonce)
        self.assertIsNone(self.deliver(codec.encode_host_to_nuc(setpoint(99), wrong)))
        # A replay of a captured datagram from another address; old numbers from the
        # session's address (a replay with a forged source, a late duplicate).
        self.assertIsNone(self.deliver(sp, rogue))
        self.assertIsNone(self.deliver(sp, self.host.addr))
        self.assertIsNone(self.deliver(self.host.seal(setpoint(1)), self.host.addr))
        # Recover without the session key.
        self.assertIsNone(self.deliver(codec.encode_host_to_nuc({"type": "Recover", "seq": 100, "t_host_us": 0}, HELLO)))
        # A fresh number under the right key but from another address.
        self.assertIsNone(self.deliver(self.host.next(setpoint(0)), rogue))
        c = self.gate.counters
        self.assertEqual(
            {k: c[k] for k in bridge.REFUSAL_COUNTERS},
            {"malformed": 0, "wrong_version": 1, "bad_mac": 2, "no_session": 0, "stale": 2, "wrong_peer": 2,
             "hello_replay": 0},
        )
        self.assertEqual(self.gate.refused(), 7)
        # The genuine session goes on.
        self.assertEqual(self.deliver(self.host.next(setpoint(0)), self.host.addr), "command")

    def test_hello_hijack_opens_nothing(self):
        active = self.gate.active
        # A forged hello (wrong key) is refused; the session's hello replayed from another
        # address is refused unanswered, from the session's host answered again; an old
        # captured hello is answered, and never confirmed.
        forged = codec.encode_host_to_nuc(
            {"type": "Hello", "protocol_version": 2, "t_host_us": 0, "host_nonce": b"\x22" * 16},
            codec.hello_key(bytes(range(1, 33))))
        self.assertIsNone(self.deliver(forged))
        self.assertEqual(self.gate.on_datagram(host_hello(b"\x11" * 16), ("127.0.0.1", 6666)), (None, None, None))
        reply = self.gate.on_datagram(host_hello(b"\x11" * 16), self.host.addr)[2]
        self.assertEqual(reply[1], self.host.addr)
        self.assertIsNone(self.deliver(host_hello(b"\x33" * 16)))
        self.assertIs(self.gate.active, active)
        self.assertEqual(self.gate.counters["bad_mac"], 1)
        self.assertEqual(self.gate.counters["hello_replay"], 1)
        self.assertEqual(self.gate.counters["sessions_opened"], 1)
        self.assertEqual(self.deliver(self.host.next(setpoint(0)), self.host.addr), "command")

    def test_recover_without_a_session_is_refused(self):
        gate = bridge.Gate(PSK, "test")
        recover = codec.encode_host_to_nuc({"type": "Recover", "seq": 1, "t_host_us": 0}, SESSION)
        self.assertEqual(gate.on_datagram(recover, ("127.0.0.1", 1))[0], None)
        self.assertEqual(gate.counters["no_session"], 1)

    def test_a_new_session_ends_the_old_key(self):
        old = self.host
        new = Host(self.gate, nonce=b"\x44" * 16)
        self.assertEqual(self.deliver(new.next({"type": "Hold", "t_host_us": 0}), new.addr), "open")
        self.assertIsNone(self.deliver(old.next(setpoint(0)), old.addr))
        self.assertEqual(self.gate.counters["bad_mac"], 1)


class BridgeRules(unittest.TestCase):
    """The bridge's state machine on the fake arm (mirrors hil/src/nuc/core.rs tests)."""

    def setUp(self):
        self.core = bridge.BridgeCore(bridge.FakeRobot())

    def test_open_track_and_watchdog(self):
        self.assertEqual(self.core.mode, "Idle")
        self.core.open_session()
        self.assertEqual(self.core.mode, "Holding")
        self.core.handle(setpoint(1, x=0.455), 0.001)
        self.assertEqual(self.core.mode, "Tracking")
        s = self.core.tick(0.04)
        self.assertEqual((s["mode"], s["last_command_seq"]), ("Tracking", 1))
        s = self.core.tick(0.052)
        self.assertEqual(s["mode"], "Holding")
        self.assertTrue(s["errors"] & codec.WATCHDOG)
        codec.decode_nuc_to_host(codec.encode_nuc_to_host(s, SESSION), HELLO, SESSION)

    def test_far_setpoint_refused(self):
        self.core.open_session()
        self.core.handle(setpoint(5, x=0.60), 0.0)
        self.assertEqual(self.core.mode, "Holding")
        s = self.core.tick(0.001)
        self.assertTrue(s["errors"] & codec.SETPOINT_REJECTED)
        self.assertEqual((s["refusal"], s["refused_setpoints"]), ("ResumeTooFar", 1))
        self.core.handle(setpoint(6), 0.002)
        self.assertEqual(self.core.mode, "Tracking")
        bad = setpoint(7)
        bad["position"][0] = math.nan
        self.core.handle(bad, 0.004)
        s = self.core.tick(0.005)
        self.assertTrue(s["errors"] & codec.SETPOINT_REJECTED)
        self.assertEqual(s["refusal"], "Invalid")

    def test_steps_beyond_the_panda_limits_and_the_workspace_are_refused_and_held(self):
        self.core.open_session()
        self.core.handle(setpoint(1, x=0.45), 0.0)
        self.core.handle(setpoint(2, x=0.4505), 0.001)  # 0.5 m/s: fine
        self.assertEqual(self.core.mode, "Tracking")
        self.core.handle(setpoint(3, x=0.4535), 0.002)  # 3 m/s in 1 ms
        s = self.core.tick(0.002)
        self.assertEqual((s["mode"], s["refusal"]), ("Holding", "Velocity"))
        self.assertAlmostEqual(self.core.held[0][0], 0.4505)
        # Acceleration: 0 -> 1.5 m/s within 1 ms is 1500 m/s^2.
        self.core.handle(setpoint(4, x=0.4505), 0.003)
        self.core.handle(setpoint(5, x=0.4505), 0.004)
        self.core.handle(setpoint(6, x=0.452), 0.005)
        s = self.core.tick(0.005)
        self.assertEqual((s["mode"], s["refusal"]), ("Holding", "Acceleration"))
        core = bridge.BridgeCore(bridge.FakeRobot(), workspace=([0.0, -0.5, 0.0], [0.4505, 0.5, 1.0]))
        core.open_session()
        core.handle(setpoint(1, x=0.4504), 0.0)
        core.handle(setpoint(2, x=0.4506), 0.001)
        s = core.tick(0.001)
        self.assertEqual((s["mode"], s["refusal"], s["refused_setpoints"]), ("Holding", "Workspace", 1))

    def test_reflex_until_recover(self):
        self.core.open_session()
        self.core.robot.flags = codec.REFLEX
        self.assertEqual(self.core.tick(0.001)["mode"], "Error")
        self.core.handle({"type": "Recover", "seq": 1, "t_host_us": 1}, 0.002)
        s = self.core.tick(0.003)
        self.assertEqual((s["mode"], s["errors"]), ("Holding", 0))


if __name__ == "__main__":
    unittest.main(verbosity=1)
