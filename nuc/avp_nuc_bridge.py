#!/usr/bin/env python3
"""avp NUC bridge: drives a Franka Panda with panda-py from the avp host's setpoints over UDP.

Copy this folder onto the NUC (the real-time PC connected to the arm) and run

    python3 avp_nuc_bridge.py --robot 172.16.0.2            # the arm's FCI address
    python3 avp_nuc_bridge.py --fake                        # no robot: a simulated arm

It listens on UDP port 47800 (--port), answers the host's Hello, streams RobotState at 1 kHz to
it, and tracks its Setpoints with panda-py's CartesianImpedance controller at 1 kHz. The rules
(the same as avp_hil::nuc, the host's emulated NUC):

- commands (Setpoint, Hold, Recover) are numbered; one not newer than the last applied is
  dropped (UDP reorders);
- Idle until a Hello, then Holding the pose the arm is at;
- a valid Setpoint within 1 cm / 0.05 rad of the held pose starts Tracking; a farther one is
  refused (SETPOINT_REJECTED), so a host whose plan drifted cannot yank the arm;
- while Tracking, no Setpoint for 50 ms -> Holding the last commanded pose (WATCHDOG);
- a Franka reflex or error -> Error, reported in RobotState.errors, until the host sends Recover.

See README.md in this folder.
"""

import argparse
import math
import socket
import sys
import threading
import time

import avp_nuc_codec as codec

WATCHDOG_S = 0.050
STATE_RATE_HZ = 1000
RESUME_MAX_DISTANCE_M = 0.01
RESUME_MAX_ANGLE_RAD = 0.05
BRIDGE_NAME = "panda-py"


# --- small quaternion helpers (x, y, z, w) ----------------------------------------------

def quat_angle(a, b):
    """Angle (rad) of the rotation between unit quaternions a and b."""
    dot = abs(sum(x * y for x, y in zip(a, b)))
    return 2.0 * math.acos(min(1.0, dot))


def quat_normalized(q):
    n = math.sqrt(sum(x * x for x in q))
    return [x / n for x in q] if n > 0.5 else None


def setpoint_valid(sp):
    floats = sp["position"] + sp["orientation"] + sp["linear_velocity"] + sp["angular_velocity"]
    floats.append(sp["gripper"])
    if not all(math.isfinite(v) for v in floats):
        return False
    norm2 = sum(v * v for v in sp["orientation"])
    return abs(norm2 - 1.0) < 1e-3 and 0.0 <= sp["gripper"] <= 1.0


# --- robots ------------------------------------------------------------------------------

class FakeRobot:
    """A first-order arm (tau 20 ms), for trying the bridge without hardware."""

    def __init__(self):
        self.position = [0.45, 0.0, 0.30]
        self.orientation = [1.0, 0.0, 0.0, 0.0]  # tool pointing down
        self.gripper = 0.0
        self.target = (list(self.position), list(self.orientation), 0.0)
        self.flags = 0
        self.last = time.monotonic()

    def command(self, position, orientation, gripper):
        self.target = (list(position), list(orientation), gripper)

    def step(self):
        now = time.monotonic()
        dt, self.last = now - self.last, now
        k = min(1.0, dt / 0.02)
        p, q, g = self.target
        self.position = [a + (b - a) * k for a, b in zip(self.position, p)]
        # nlerp is fine for a fake: small steps, renormalised.
        sign = 1.0 if sum(a * b for a, b in zip(self.orientation, q)) >= 0 else -1.0
        mixed = [a + (sign * b - a) * k for a, b in zip(self.orientation, q)]
        self.orientation = quat_normalized(mixed) or self.orientation
        step = 1.25 * dt
        self.gripper += max(-step, min(step, g - self.gripper))

    def measured(self):
        return list(self.position), list(self.orientation), [0.0] * 7, self.gripper

    def errors(self):
        return self.flags

    def recover(self):
        self.flags = 0

    def close(self):
        pass


class PandaRobot:
    """The real arm through panda-py: CartesianImpedance at 1 kHz, gripper in a thread."""

    # libfranka Errors attributes -> avp error bits.
    ERROR_BITS = {
        "joint_reflex": codec.REFLEX,
        "cartesian_reflex": codec.REFLEX,
        "force_control_safety_violation": codec.REFLEX,
        "instability_detected": codec.REFLEX,
        "joint_position_limits_violation": codec.JOINT_LIMIT,
        "joint_velocity_violation": codec.JOINT_LIMIT,
        "joint_motion_generator_position_limits_violation": codec.JOINT_LIMIT,
        "tau_j_range_violation": codec.JOINT_LIMIT,
        "self_collision_avoidance_violation": codec.CARTESIAN_LIMIT,
        "cartesian_position_limits_violation": codec.CARTESIAN_LIMIT,
        "cartesian_velocity_violation": codec.CARTESIAN_LIMIT,
        "cartesian_motion_generator_velocity_limits_violation": codec.CARTESIAN_LIMIT,
        "cartesian_motion_generator_acceleration_discontinuity": codec.CARTESIAN_LIMIT,
        "max_goal_pose_deviation_violation": codec.CARTESIAN_LIMIT,
        "communication_constraints_violation": codec.COMMUNICATION,
        "power_limit_violation": codec.OTHER,
    }

    def __init__(self, host, max_width=0.08):
        import panda_py  # noqa: WPS433 (imported here so --fake needs no panda-py)
        from panda_py import controllers, libfranka

        self._controllers = controllers
        self.panda = panda_py.Panda(host)
        self.controller_ok = False
        self._start_controller()
        self.max_width = max_width
        self.gripper_flags = 0
        self._gripper_target = None
        self._gripper_width = None
        self._gripper_lock = threading.Lock()
        try:
            self.gripper = libfranka.Gripper(host)
            state = self.gripper.read_once()
            self.max_width = state.max_width or max_width
            self._gripper_width = state.width
            threading.Thread(target=self._gripper_loop, daemon=True).start()
        except Exception as e:  # no hand, or a hand without FCI: report, keep the arm
            print(f"gripper unavailable: {e}", file=sys.stderr)
            self.gripper = None
            self.gripper_flags = codec.GRIPPER

    def _start_controller(self):
        self.controller = self._controllers.CartesianImpedance()
        self.panda.start_controller(self.controller)
        self.controller_ok = True

    def command(self, position, orientation, gripper):
        try:
            self.controller.set_control(list(position), list(orientation))
        except Exception as e:
            print(f"set_control failed: {e}", file=sys.stderr)
            self.controller_ok = False
        with self._gripper_lock:
            self._gripper_target = gripper

    def step(self):
        pass  # libfranka runs the 1 kHz loop in its own thread

    def measured(self):
        state = self.panda.get_state()
        position = [float(v) for v in self.panda.get_position()]
        orientation = [float(v) for v in self.panda.get_orientation()]  # x, y, z, w
        q = [float(v) for v in state.q]
        width = self._gripper_width if self._gripper_width is not None else self.max_width
        closure = 1.0 - max(0.0, min(1.0, width / self.max_width))
        return position, orientation, q, closure

    def errors(self):
        flags = self.gripper_flags
        if not self.controller_ok:
            flags |= codec.CONTROLLER
        try:
            state = self.panda.get_state()
        except Exception:
            return flags | codec.COMMUNICATION
        for errs in (state.current_errors, state.last_motion_errors):
            for name, bit in self.ERROR_BITS.items():
                if getattr(errs, name, False):
                    flags |= bit
            if bool(errs) and not flags & ~codec.GRIPPER:
                flags |= codec.OTHER
        if "Reflex" in str(state.robot_mode):
            flags |= codec.REFLEX
        return flags

    def recover(self):
        self.panda.recover()
        self._start_controller()
        position, orientation, _, _ = self.measured()
        self.command(position, orientation, None)

    def _gripper_loop(self):
        sent = None
        while True:
            with self._gripper_lock:
                target = self._gripper_target
            try:
                self._gripper_width = self.gripper.read_once().width
                if target is not None and (sent is None or abs(target - sent) > 0.05):
                    # Gripper.move blocks until the fingers stop; that is why it has a thread.
                    self.gripper.move(self.max_width * (1.0 - target), 0.1)
                    sent = target
                else:
                    time.sleep(0.01)
                self.gripper_flags &= ~codec.GRIPPER
            except Exception as e:
                print(f"gripper error: {e}", file=sys.stderr)
                self.gripper_flags |= codec.GRIPPER
                time.sleep(0.1)

    def close(self):
        try:
            self.panda.stop_controller()
        except Exception:
            pass


# --- the protocol state machine (mirrors hil/src/nuc/core.rs) ----------------------------

class BridgeCore:
    def __init__(self, robot, watchdog_s=WATCHDOG_S):
        self.robot = robot
        self.mode = "Idle"
        self.watchdog_s = watchdog_s
        self.last_seq = None
        self.last_command = (0, 0)
        self.last_setpoint_at = 0.0
        self.flags = 0
        self.state_seq = 0
        position, orientation, _, gripper = robot.measured()
        self.held = (position, orientation, gripper)

    def _fresh(self, seq, t_host_us):
        if not codec.seq_newer(seq, self.last_seq):
            return False
        self.last_seq = seq
        self.last_command = (seq, t_host_us)
        return True

    def _hold_at(self, pose):
        self.held = pose
        self.robot.command(*pose)
        self.mode = "Holding"

    def _hold_measured(self):
        position, orientation, _, gripper = self.robot.measured()
        self._hold_at((position, orientation, gripper))

    def handle(self, msg, now):
        """Applies one command; returns 'hello', 'bye' or None."""
        kind = msg["type"]
        if kind == "Hello":
            self.last_seq = None
            if self.mode != "Error":
                self._hold_measured()
            return "hello"
        if kind == "Bye":
            if self.mode != "Error":
                self._hold_at(self.held)
                self.mode = "Idle"
            return "bye"
        if kind == "Hold":
            if self._fresh(msg["seq"], msg["t_host_us"]) and self.mode == "Tracking":
                self._hold_at(self.held)
        elif kind == "Recover":
            if self._fresh(msg["seq"], msg["t_host_us"]):
                self.robot.recover()
                self.flags = 0
                self._hold_measured()
        elif kind == "Setpoint":
            self._on_setpoint(msg, now)
        return None

    def _on_setpoint(self, sp, now):
        if not self._fresh(sp["seq"], sp["t_host_us"]):
            return
        if not setpoint_valid(sp) or self.mode not in ("Tracking", "Holding"):
            self.flags |= codec.SETPOINT_REJECTED
            return
        pose = (sp["position"], quat_normalized(sp["orientation"]), sp["gripper"])
        if self.mode == "Holding":
            dist = math.dist(pose[0], self.held[0])
            if dist > RESUME_MAX_DISTANCE_M or quat_angle(pose[1], self.held[1]) > RESUME_MAX_ANGLE_RAD:
                self.flags |= codec.SETPOINT_REJECTED
                return
            self.mode = "Tracking"
            self.flags = 0
        self.held = pose
        self.robot.command(*pose)
        self.last_setpoint_at = now

    def tick(self, now):
        """Watchdog, then the state to send."""
        if self.mode == "Tracking" and now - self.last_setpoint_at > self.watchdog_s:
            self._hold_at(self.held)
            self.flags |= codec.WATCHDOG
        self.robot.step()
        robot_flags = self.robot.errors()
        faults = robot_flags & ~(codec.WATCHDOG | codec.SETPOINT_REJECTED | codec.GRIPPER)
        if faults and self.mode != "Idle":
            self.mode = "Error"
        position, orientation, q, gripper = self.robot.measured()
        state = {
            "type": "State",
            "seq": self.state_seq,
            "t_nuc_us": int(now * 1e6),
            "last_command_seq": self.last_command[0],
            "last_command_t_host_us": self.last_command[1],
            "position": position,
            "orientation": orientation,
            "joint_positions": q,
            "gripper": gripper,
            "errors": robot_flags | self.flags,
            "mode": self.mode,
        }
        self.state_seq = (self.state_seq + 1) & 0xFFFFFFFF
        return state


# --- the UDP loop ------------------------------------------------------------------------

def serve(robot, bind, port, rate_hz=STATE_RATE_HZ, max_runtime=None):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((bind, port))
    sock.setblocking(False)
    print(f"avp NUC bridge listening on {sock.getsockname()[0]}:{sock.getsockname()[1]}", flush=True)
    core = BridgeCore(robot)
    peer = None
    period = 1.0 / rate_hz
    start = time.monotonic()
    next_tick = start
    while max_runtime is None or time.monotonic() - start < max_runtime:
        now = time.monotonic() - start
        # Drain every pending command before the tick.
        while True:
            try:
                data, sender = sock.recvfrom(512)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            try:
                msg = codec.decode_host_to_nuc(data)
            except (codec.FrameError, ValueError):
                continue
            if peer is not None and sender != peer and msg["type"] != "Hello":
                continue
            event = core.handle(msg, now)
            if event == "hello":
                peer = sender
                hello = {
                    "type": "Hello",
                    "protocol_version": codec.PROTOCOL_VERSION,
                    "t_host_us": msg["t_host_us"],
                    "bridge": BRIDGE_NAME if not isinstance(robot, FakeRobot) else "panda-py-fake",
                    "state_rate_hz": int(rate_hz),
                    "watchdog_ms": int(WATCHDOG_S * 1000),
                }
                sock.sendto(codec.encode_nuc_to_host(hello), peer)
            elif event == "bye":
                peer = None
        state = core.tick(now)
        if peer is not None:
            try:
                sock.sendto(codec.encode_nuc_to_host(state), peer)
            except OSError:
                pass  # a lost datagram; the host counts the gap
        next_tick += period
        delay = next_tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -10 * period:
            next_tick = time.monotonic()  # fell behind: do not burst
    sock.close()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", help="the arm's FCI hostname or IP (e.g. 172.16.0.2)")
    parser.add_argument("--fake", action="store_true", help="simulate the arm (no panda-py needed)")
    parser.add_argument("--bind", default="0.0.0.0", help="address to listen on (default 0.0.0.0)")
    parser.add_argument("--port", type=int, default=47800, help="UDP port (default 47800; 0: any)")
    parser.add_argument("--rate", type=float, default=STATE_RATE_HZ, help="state rate, Hz (default 1000)")
    parser.add_argument("--max-runtime", type=float, default=None, help="exit after this many seconds")
    args = parser.parse_args(argv)
    err = codec.self_test()
    if err:
        print(f"codec self-test failed: {err}", file=sys.stderr)
        return 1
    if args.fake == bool(args.robot):
        parser.error("give exactly one of --robot HOST or --fake")
    try:
        robot = FakeRobot() if args.fake else PandaRobot(args.robot)
    except ImportError:
        print("panda-py is not installed: pip install panda-python (see README.md)", file=sys.stderr)
        return 1
    try:
        serve(robot, args.bind, args.port, args.rate, args.max_runtime)
    except KeyboardInterrupt:
        pass
    finally:
        robot.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
