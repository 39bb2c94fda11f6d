#!/usr/bin/env python3
"""avp NUC bridge: drives a Franka Panda with panda-py from the avp host's setpoints over UDP.

Copy this folder onto the NUC (the real-time PC connected to the arm) and run

    python3 avp_nuc_bridge.py --robot 172.16.0.2 --bind 10.0.0.5 --key-file ~/.avp/nuc.key
    python3 avp_nuc_bridge.py --fake --bind 127.0.0.1 --key-file KEY   # a simulated arm

It listens on UDP port 47800 (--port) of the address --bind names (no default: say which
network may reach the arm), authenticates every datagram with the pre-shared key of --key-file
(64 hex digits; the file must not be readable by group or others), answers the host's Hello,
streams RobotState at 1 kHz to it, and tracks its Setpoints with panda-py's CartesianImpedance
controller at 1 kHz. The rules (the same as avp_hil::nuc, the host's emulated NUC):

- every datagram carries an HMAC-SHA256 tag; a session starts only when a command
  authenticated with the key of both hellos' nonces arrives, so a replayed Hello opens nothing;
- commands (Setpoint, Hold, Recover, Bye) are numbered, strictly increasing within a session;
  an old or repeated one is dropped and counted, never applied;
- Idle until a session opens, then Holding the pose the arm is at;
- a valid Setpoint within 1 cm / 0.05 rad of the held pose starts Tracking; a farther one is
  refused (SETPOINT_REJECTED), so a host whose plan drifted cannot yank the arm;
- while Tracking, a setpoint whose step exceeds the Panda's Cartesian velocity or acceleration
  limits for its time step, or that leaves the workspace box, is refused and held on;
- while Tracking, no Setpoint for 50 ms -> Holding the last commanded pose (WATCHDOG);
- a Franka reflex or error -> Error, reported in RobotState.errors, until the host sends Recover;
- at most MAX_DATAGRAMS_PER_TICK datagrams are read per 1 ms tick, so a flood cannot starve
  the watchdog.

See README.md in this folder.
"""

import argparse
import math
import os
import secrets
import socket
import stat
import sys
import threading
import time

import avp_nuc_codec as codec

WATCHDOG_S = 0.050
STATE_RATE_HZ = 1000
RESUME_MAX_DISTANCE_M = 0.01
RESUME_MAX_ANGLE_RAD = 0.05
BRIDGE_NAME = "panda-py"
# Datagrams read per tick at most: the rest wait in the socket buffer (the kernel drops what
# does not fit), so the tick, its watchdog and its state keep their period under a flood.
MAX_DATAGRAMS_PER_TICK = 16
# Hellos answered but not yet confirmed by a command under their session key.
PENDING_SESSIONS = 4


def load_key(path):
    """The pre-shared key of a key file; raises KeyFileError with a one-line message."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise KeyFileError(f"key file {path}: {e.strerror}") from e
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(
            f"key file {path} is accessible by group or others (mode {stat.S_IMODE(st.st_mode):04o}); "
            f"chmod 600 {path}"
        )
    try:
        with open(path, encoding="ascii") as f:
            return codec.parse_key(f.read())
    except (OSError, UnicodeDecodeError, codec.KeyError_) as e:
        raise KeyFileError(f"key file {path}: {e}") from e


class KeyFileError(Exception):
    pass


# --- small quaternion helpers (x, y, z, w) ----------------------------------------------

def quat_angle(a, b):
    """Angle (rad) of the rotation between unit quaternions a and b."""
    dot = abs(sum(x * y for x, y in zip(a, b)))
    return 2.0 * math.acos(min(1.0, dot))


def quat_normalized(q):
    n = math.sqrt(sum(x * x for x in q))
    return [x / n for x in q] if n > 0.5 else None


def _sub(a, b):
    return [x - y for x, y in zip(a, b)]


def _norm(v):
    return math.sqrt(sum(x * x for x in v))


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
    """Commands in (already authenticated and in order, see Gate), states out."""

    def __init__(self, robot, watchdog_s=WATCHDOG_S, workspace=None):
        self.robot = robot
        self.mode = "Idle"
        self.watchdog_s = watchdog_s
        self.workspace = workspace or (codec.DEFAULT_WORKSPACE_MIN, codec.DEFAULT_WORKSPACE_MAX)
        self.last_command = (0, 0)
        self.last_setpoint_at = 0.0
        self.flags = 0
        self.state_seq = 0
        self.refusal = "None"
        self.refused_setpoints = 0
        self.refused_datagrams = 0
        # The last applied setpoint while tracking: (position, orientation, t_host_us) and the
        # velocity (linear m/s, angular rad/s) of the step that led to it, for the step check.
        self.reference = None
        self.reference_velocity = None
        position, orientation, _, gripper = robot.measured()
        self.held = (position, orientation, gripper)

    def _hold_at(self, pose):
        self.held = pose
        self.robot.command(*pose)
        self.mode = "Holding"
        self.reference = None
        self.reference_velocity = None

    def _hold_measured(self):
        position, orientation, _, gripper = self.robot.measured()
        self._hold_at((position, orientation, gripper))

    def open_session(self):
        """A session was opened (a command under a new session key): hold where the arm is."""
        self.refusal = "None"
        self.refused_setpoints = 0
        self.last_command = (0, 0)
        if self.mode != "Error":
            self._hold_measured()

    def handle(self, msg, now):
        """Applies one authenticated, in-order command; returns 'bye' or None."""
        kind = msg["type"]
        self.last_command = (msg["seq"], msg["t_host_us"])
        if kind == "Bye":
            if self.mode != "Error":
                self._hold_at(self.held)
                self.mode = "Idle"
            return "bye"
        if kind == "Hold":
            if self.mode == "Tracking":
                self._hold_at(self.held)
        elif kind == "Recover":
            self.robot.recover()
            self.flags = 0
            self._hold_measured()
        elif kind == "Setpoint":
            self._on_setpoint(msg, now)
        return None

    def _refuse(self, reason):
        self.flags |= codec.SETPOINT_REJECTED
        self.refusal = reason
        self.refused_setpoints = (self.refused_setpoints + 1) & 0xFFFFFFFF
        if self.mode == "Tracking":
            self._hold_at(self.held)

    def _step_refusal(self, position, orientation, t_host_us):
        """(why the step from the reference exceeds the Panda's limits or None, the step's
        (velocity, rotation rate, duration) or None when it was shorter than STEP_MIN_DT_S:
        then only the velocity is checked, as if 1 ms, and the reference stays)."""
        p0, q0, t0 = self.reference
        true_dt = (t_host_us - t0) * 1e-6
        dt = max(true_dt, codec.STEP_MIN_DT_S)
        v = [d / dt for d in _sub(position, p0)]
        w = quat_angle(orientation, q0) / dt
        if _norm(v) > codec.PANDA_MAX_LINEAR_VELOCITY or w > codec.PANDA_MAX_ANGULAR_VELOCITY:
            return "Velocity", None
        if true_dt < codec.STEP_MIN_DT_S:
            return None, None
        if self.reference_velocity is not None:
            v0, w0, dt0 = self.reference_velocity
            between = 0.5 * (dt0 + dt)
            if (_norm(_sub(v, v0)) / between > codec.PANDA_MAX_LINEAR_ACCELERATION
                    or abs(w - w0) / between > codec.PANDA_MAX_ANGULAR_ACCELERATION):
                return "Acceleration", None
        return None, (v, w, dt)

    def _on_setpoint(self, sp, now):
        if not setpoint_valid(sp):
            return self._refuse("Invalid")
        if self.mode not in ("Tracking", "Holding"):
            return self._refuse("NotReady")
        pose = (sp["position"], quat_normalized(sp["orientation"]), sp["gripper"])
        lo, hi = self.workspace
        if not all(a <= x <= b for x, a, b in zip(pose[0], lo, hi)):
            return self._refuse("Workspace")
        velocity = None
        resumed = self.mode == "Holding"
        if resumed:
            dist = math.dist(pose[0], self.held[0])
            if dist > RESUME_MAX_DISTANCE_M or quat_angle(pose[1], self.held[1]) > RESUME_MAX_ANGLE_RAD:
                return self._refuse("ResumeTooFar")
            self.mode = "Tracking"
            self.flags = 0
        elif self.reference is not None:
            reason, velocity = self._step_refusal(pose[0], pose[1], sp["t_host_us"])
            if reason:
                return self._refuse(reason)
        # The reference moves on after at least STEP_MIN_DT_S (or on a resume): velocities and
        # accelerations are judged over steps of at least 1 ms, not f32 noise over shorter ones.
        if resumed or velocity is not None or self.reference is None:
            self.reference = (pose[0], pose[1], sp["t_host_us"])
            self.reference_velocity = velocity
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
            "refusal": self.refusal,
            "refused_setpoints": self.refused_setpoints,
            "refused_datagrams": self.refused_datagrams & 0xFFFFFFFF,
        }
        self.state_seq = (self.state_seq + 1) & 0xFFFFFFFF
        return state


# --- authentication, the handshake, command numbers (mirrors hil/src/nuc.rs) -------------

class Session:
    def __init__(self, host_nonce, nuc_nonce, key, peer):
        self.host_nonce = host_nonce
        self.nuc_nonce = nuc_nonce
        self.key = key
        self.peer = peer
        self.last_seq = 0


# One counter per reason a datagram is dropped (the emulator's NucStats has the same ones).
REFUSAL_COUNTERS = ("malformed", "wrong_version", "bad_mac", "no_session", "stale", "wrong_peer",
                    "hello_replay")


class Gate:
    """Every datagram passes here: framing, MAC, handshake, strictly increasing numbers, peer.

    on_datagram() returns (event, msg, reply): event None (dropped, or a hello answered),
    "open" (a session just opened; msg is its first command) or "command"; reply is a
    (datagram, address) to send, or None.
    """

    def __init__(self, psk, bridge_name, rate_hz=STATE_RATE_HZ, nonce=secrets.token_bytes):
        self.psk = psk
        self.hello = codec.hello_key(psk)
        self.bridge_name = bridge_name
        self.rate_hz = rate_hz
        self.nonce = nonce
        self.active = None
        self.pending = []  # Sessions answered, not yet confirmed; newest last
        self.counters = {k: 0 for k in REFUSAL_COUNTERS + ("hellos_answered", "sessions_opened")}

    def refused(self):
        return sum(self.counters[k] for k in REFUSAL_COUNTERS)

    def _refuse(self, why):
        self.counters[why] += 1
        return None, None, None

    def _nuc_hello(self, session, t_host_us):
        hello = {
            "type": "Hello",
            "protocol_version": codec.PROTOCOL_VERSION,
            "t_host_us": t_host_us,
            "host_nonce": session.host_nonce,
            "nuc_nonce": session.nuc_nonce,
            "bridge": self.bridge_name,
            "state_rate_hz": int(self.rate_hz),
            "watchdog_ms": int(WATCHDOG_S * 1000),
        }
        return codec.encode_nuc_to_host(hello, self.hello)

    def on_datagram(self, data, sender):
        try:
            covered, tag = codec.unframe(data)
        except codec.FrameError as e:
            return self._refuse("wrong_version" if e.kind == "UnknownVersion" else "malformed")
        if codec.is_hello(covered):
            if not self.hello.verify(codec.HOST_TO_NUC_DIR, covered, tag):
                return self._refuse("bad_mac")
            try:
                msg = codec.deserialize("HostToNuc", covered[1:])
            except codec.FrameError:
                return self._refuse("malformed")
            return self._on_hello(msg, sender)
        session, opened = None, False
        if self.active and self.active.key.verify(codec.HOST_TO_NUC_DIR, covered, tag):
            session = self.active
        else:
            for p in self.pending:
                if p.key.verify(codec.HOST_TO_NUC_DIR, covered, tag):
                    session, opened = p, True
                    break
        if session is None:
            return self._refuse("bad_mac" if self.active or self.pending else "no_session")
        try:
            msg = codec.deserialize("HostToNuc", covered[1:])
        except codec.FrameError:
            return self._refuse("malformed")
        # From another address: a capture replayed (or relayed) by someone else. From the
        # session's address, an old number: a late duplicate or a replay with a forged source.
        if sender != session.peer:
            return self._refuse("wrong_peer")
        if msg["type"] == "Hello" or not codec.seq_newer(msg["seq"], session.last_seq):
            return self._refuse("stale")
        session.last_seq = msg["seq"]
        if opened:
            self.active, self.pending = session, []
            self.counters["sessions_opened"] += 1
        if msg["type"] == "Bye":
            self.active = None
        return ("open" if opened else "command"), msg, None

    def _on_hello(self, msg, sender):
        if msg["protocol_version"] != codec.PROTOCOL_VERSION:
            return self._refuse("wrong_version")
        nonce = msg["host_nonce"]
        if self.active and self.active.host_nonce == nonce:
            # The hello that opened the session again: from its host (late, or repeated)
            # answer it again and change nothing; from anyone else it is a replayed capture,
            # refused unanswered (no reflection).
            if sender != self.active.peer:
                return self._refuse("hello_replay")
            return None, None, (self._nuc_hello(self.active, msg["t_host_us"]), sender)
        session = next((p for p in self.pending if p.host_nonce == nonce and p.peer == sender), None)
        if session is None:
            nuc_nonce = self.nonce(codec.NONCE_LEN)
            session = Session(nonce, nuc_nonce, codec.session_key(self.psk, nonce, nuc_nonce), sender)
            self.pending = (self.pending + [session])[-PENDING_SESSIONS:]
        self.counters["hellos_answered"] += 1
        return None, None, (self._nuc_hello(session, msg["t_host_us"]), sender)

    def seal_state(self, state):
        return codec.encode_nuc_to_host(state, self.active.key)


# --- the UDP loop ------------------------------------------------------------------------

def serve(robot, bind, port, psk, rate_hz=STATE_RATE_HZ, max_runtime=None, workspace=None):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((bind, port))
    sock.setblocking(False)
    print(f"avp NUC bridge listening on {sock.getsockname()[0]}:{sock.getsockname()[1]}", flush=True)
    core = BridgeCore(robot, workspace=workspace)
    gate = Gate(psk, BRIDGE_NAME if not isinstance(robot, FakeRobot) else "panda-py-fake", rate_hz)
    period = 1.0 / rate_hz
    start = time.monotonic()
    next_tick = start
    while max_runtime is None or time.monotonic() - start < max_runtime:
        now = time.monotonic() - start
        # At most MAX_DATAGRAMS_PER_TICK before the tick: a flood cannot starve the watchdog.
        for _ in range(MAX_DATAGRAMS_PER_TICK):
            try:
                data, sender = sock.recvfrom(512)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            event, msg, reply = gate.on_datagram(data, sender)
            if reply is not None:
                try:
                    sock.sendto(*reply)
                except OSError:
                    pass
            if event == "open":
                core.open_session()
            if event is not None:
                core.handle(msg, now)
        core.refused_datagrams = gate.refused()
        state = core.tick(now)
        if gate.active is not None:
            try:
                sock.sendto(gate.seal_state(state), gate.active.peer)
            except OSError:
                pass  # a lost datagram; the host counts the gap
        next_tick += period
        delay = next_tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -10 * period:
            next_tick = time.monotonic()  # fell behind: do not burst
    sock.close()
    return gate, core


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", help="the arm's FCI hostname or IP (e.g. 172.16.0.2)")
    parser.add_argument("--fake", action="store_true", help="simulate the arm (no panda-py needed)")
    parser.add_argument("--bind", required=True,
                        help="address to listen on: the NUC's address on the host's network (no default)")
    parser.add_argument("--key-file", required=True,
                        help="the pre-shared key: 64 hex digits, mode 0600 (e.g. `openssl rand -hex 32`)")
    parser.add_argument("--workspace-min", type=float, nargs=3, default=codec.DEFAULT_WORKSPACE_MIN,
                        metavar=("X", "Y", "Z"), help="lower corner of the workspace box, m (base frame)")
    parser.add_argument("--workspace-max", type=float, nargs=3, default=codec.DEFAULT_WORKSPACE_MAX,
                        metavar=("X", "Y", "Z"), help="upper corner of the workspace box, m (base frame)")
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
        psk = load_key(args.key_file)
    except KeyFileError as e:
        print(f"avp NUC bridge: {e}", file=sys.stderr)
        return 2
    try:
        robot = FakeRobot() if args.fake else PandaRobot(args.robot)
    except ImportError:
        print("panda-py is not installed: pip install panda-python (see README.md)", file=sys.stderr)
        return 1
    try:
        serve(robot, args.bind, args.port, psk, args.rate, args.max_runtime,
              (args.workspace_min, args.workspace_max))
    except KeyboardInterrupt:
        pass
    finally:
        robot.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
