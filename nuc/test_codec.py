#!/usr/bin/env python3
"""Unit tests of the NUC codec and the bridge's state machine; plain python3, no panda-py.

    python3 test_codec.py        (or: python3 -m unittest test_codec)
"""

import math
import os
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


def setpoint(seq, x=0.45, gripper=0.0):
    return {
        "type": "Setpoint",
        "seq": seq,
        "t_host_us": seq,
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
        msg = codec.decode_host_to_nuc(wire)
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
        }
        wire = codec.encode_nuc_to_host(state)
        self.assertEqual(len(wire), 104)  # the widest NucToHost datagram
        self.assertEqual(codec.decode_nuc_to_host(wire), state)

    def test_corruption_and_errors(self):
        wire = bytearray(codec.encode_host_to_nuc(setpoint(5)))
        wire[10] ^= 0x40
        with self.assertRaises(codec.FrameError) as e:
            codec.decode_host_to_nuc(bytes(wire))
        self.assertIn(e.exception.kind, ("BadCrc", "Cobs"))
        other = codec.frame(codec.serialize("HostToNuc", setpoint(5)), version=2)
        with self.assertRaises(codec.FrameError) as e:
            codec.decode_host_to_nuc(other)
        self.assertEqual(e.exception.kind, "UnknownVersion")
        extra = codec.frame(codec.serialize("HostToNuc", {"type": "Bye"}) + b"\x01")
        with self.assertRaises(codec.FrameError) as e:
            codec.decode_host_to_nuc(extra)
        self.assertEqual(e.exception.kind, "Malformed")
        with self.assertRaises(codec.FrameError):
            codec.decode_host_to_nuc(b"\x00")

    def test_seq_newer(self):
        self.assertTrue(codec.seq_newer(5, None))
        self.assertTrue(codec.seq_newer(6, 5))
        self.assertFalse(codec.seq_newer(5, 5))
        self.assertFalse(codec.seq_newer(4, 6))
        self.assertTrue(codec.seq_newer(0, 2**32 - 1))
        self.assertTrue(codec.seq_newer(3, 50_000))  # far behind: a restart


class BridgeRules(unittest.TestCase):
    """The bridge's state machine on the fake arm (mirrors hil/src/nuc/core.rs tests)."""

    def setUp(self):
        self.core = bridge.BridgeCore(bridge.FakeRobot())

    def test_hello_track_and_watchdog(self):
        self.assertEqual(self.core.mode, "Idle")
        self.assertEqual(self.core.handle({"type": "Hello", "protocol_version": 1, "t_host_us": 0}, 0.0), "hello")
        self.assertEqual(self.core.mode, "Holding")
        self.core.handle(setpoint(1, x=0.455), 0.001)
        self.assertEqual(self.core.mode, "Tracking")
        s = self.core.tick(0.04)
        self.assertEqual((s["mode"], s["last_command_seq"]), ("Tracking", 1))
        s = self.core.tick(0.052)
        self.assertEqual(s["mode"], "Holding")
        self.assertTrue(s["errors"] & codec.WATCHDOG)
        codec.decode_nuc_to_host(codec.encode_nuc_to_host(s))  # a state the codec can send

    def test_far_setpoint_refused_stale_dropped(self):
        self.core.handle({"type": "Hello", "protocol_version": 1, "t_host_us": 0}, 0.0)
        self.core.handle(setpoint(5, x=0.60), 0.0)
        self.assertEqual(self.core.mode, "Holding")
        self.assertTrue(self.core.tick(0.001)["errors"] & codec.SETPOINT_REJECTED)
        self.core.handle(setpoint(6), 0.002)
        self.assertEqual(self.core.mode, "Tracking")
        self.core.handle(setpoint(4, x=0.46), 0.003)
        self.assertEqual(self.core.held[0][0], 0.45)  # the late one was dropped
        bad = setpoint(7)
        bad["position"][0] = math.nan
        self.core.handle(bad, 0.004)
        self.assertTrue(self.core.tick(0.005)["errors"] & codec.SETPOINT_REJECTED)

    def test_reflex_until_recover(self):
        self.core.handle({"type": "Hello", "protocol_version": 1, "t_host_us": 0}, 0.0)
        self.core.robot.flags = codec.REFLEX
        self.assertEqual(self.core.tick(0.001)["mode"], "Error")
        self.core.handle({"type": "Recover", "seq": 1, "t_host_us": 1}, 0.002)
        s = self.core.tick(0.003)
        self.assertEqual((s["mode"], s["errors"]), ("Holding", 0))


if __name__ == "__main__":
    unittest.main(verbosity=1)
