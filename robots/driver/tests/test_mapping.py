"""Unit tests of the driver's command handling with franky replaced at the edge: a recording
stand-in for the franky module, robot, gripper and the Zenoh session. The real franky and
franky-sim are exercised by the Rust integration test `python_driver_moves_two_franky_sim_arms_where_commanded`."""

import json
import threading
import time
import types
import unittest

import numpy as np

from agdo_fr3_driver import kinematics, mapping, plane
from agdo_fr3_driver.driver import ArmDriver
from agdo_fr3_driver.safety import Envelope, Refusal



def lcg(state: int) -> tuple[int, float]:
    """The next state and number, uniform in [0, 1), of the sequence agdo-robots' tests use."""
    state = (state * 6364136223846793005 + 1442695040888963407) & 0xFFFF_FFFF_FFFF_FFFF
    return state, (state >> 11) / float(1 << 53)

class Cond:
    def __init__(self, text):
        self.text = text

    def __or__(self, other):
        return Cond(f"({self.text}) | ({other.text})")


class Measure:
    def __init__(self, name):
        self.name = name

    def __gt__(self, v):
        return Cond(f"{self.name} > {v}")

    def __lt__(self, v):
        return Cond(f"{self.name} < {v}")

    def __mul__(self, other):
        return Measure(f"{self.name}*{other.name}")

    def __add__(self, other):
        return Measure(f"{self.name}+{other.name}")


class Recorder:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs, self.reactions, self.callbacks = args, kwargs, [], []

    def add_reaction(self, r):
        self.reactions.append(r)

    def register_callback(self, cb):
        self.callbacks.append(cb)


def fake_franky():
    names = ["CartesianMotion", "CartesianWaypointMotion", "CartesianWaypoint", "JointMotion", "JointState",
             "CartesianStopMotion", "JointStopMotion", "CartesianPoseReaction", "JointPositionReaction",
             "RelativeDynamicsFactor", "Affine"]
    ns = types.SimpleNamespace(**{n: type(n, (Recorder,), {}) for n in names})
    ns.ReferenceType = types.SimpleNamespace(Absolute="Absolute", Relative="Relative")
    ns.Measure = types.SimpleNamespace(FORCE_X=Measure("Fx"), FORCE_Y=Measure("Fy"), FORCE_Z=Measure("Fz"))
    return ns


class Errors:
    cartesian_reflex = False
    joint_reflex = False


class FakeRobot:
    def __init__(self):
        self.q = list(kinematics.START_POSE)
        self.moves, self.stops = [], 0
        self.release = threading.Event()
        self.errors = Errors()

    @property
    def state(self):
        return types.SimpleNamespace(q=self.q, dq=[0.0] * 7, robot_mode=types.SimpleNamespace(name="Idle"),
                                     current_errors=self.errors)

    @property
    def current_cartesian_state(self):
        m = kinematics.forward(self.q)
        return types.SimpleNamespace(pose=types.SimpleNamespace(end_effector_pose=types.SimpleNamespace(matrix=m)))

    def move(self, motion):
        self.moves.append(motion)
        self.release.wait(5)

    def stop(self):
        self.stops += 1
        self.release.set()

    def recover_from_errors(self):
        self.errors = Errors()
        return True


class Future:
    def __init__(self, value):
        self.value = value

    def wait(self, _timeout):
        return True

    def get(self):
        return self.value


class FakeGripper:
    state = types.SimpleNamespace(width=0.08, is_grasped=False)

    def __init__(self):
        self.calls = []

    def move_async(self, width, speed):
        self.calls.append(("move", width, speed))
        return Future(True)

    def grasp_async(self, *args):
        self.calls.append(("grasp",) + args)
        return Future(False)


class Pub:
    def __init__(self):
        self.messages = []

    def put(self, payload):
        self.messages.append(json.loads(payload))


class FakeSession:
    def __init__(self):
        self.pubs = {}

    def declare_publisher(self, key, **_):
        return self.pubs.setdefault(key, Pub())

    def declare_queryable(self, key, cb):
        return types.SimpleNamespace(undeclare=lambda: None)

    def liveliness(self):
        return types.SimpleNamespace(declare_token=lambda k: types.SimpleNamespace(undeclare=lambda: None))


def command(action, cid="c1", arm="left", timeout_ms=5000, planner=None):
    now = plane.now_ms()
    msg = {"command_id": cid, "arm": arm, "issued_at_ms": now, "deadline_ms": now + timeout_ms, "action": action}
    if planner is not None:
        msg["planner"] = planner
    return plane.parse_command(msg)


def down(p):
    return {"position": p, "orientation": [1.0, 0.0, 0.0, 0.0]}


class PlaneTests(unittest.TestCase):
    def test_commands_are_validated(self):
        ok = {"type": "move_cartesian", "pose": down([0.4, 0.0, 0.2])}
        self.assertEqual(command(ok)["action"]["reference"], "absolute")
        with self.assertRaises(plane.CommandError):
            command({"type": "move_cartesian", "pose": down([0.4, 0.0, 0.2]), "speed": 2})
        with self.assertRaises(plane.CommandError):
            command({"type": "move_cartesian", "pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 2]}})
        with self.assertRaises(plane.CommandError):
            command(ok, arm="middle")
        with self.assertRaises(plane.CommandError):
            command(ok, cid="a/b")


class EnvelopeTests(unittest.TestCase):
    def setUp(self):
        self.env = Envelope()
        self.q = kinematics.START_POSE
        self.tcp = kinematics.forward(self.q)

    def test_targets_and_refusals(self):
        targets = self.env.check(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.15])}), self.q, self.tcp)
        self.assertAlmostEqual(targets[0][2, 3], 0.15)
        with self.assertRaisesRegex(Refusal, "table"):
            self.env.check(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.0])}), self.q, self.tcp)
        with self.assertRaisesRegex(Refusal, "workspace"):
            self.env.check(command({"type": "move_cartesian", "pose": down([0.45, 0.7, 0.2])}), self.q, self.tcp)
        with self.assertRaisesRegex(Refusal, "force"):
            self.env.check(command({"type": "gripper_grasp", "width": 0.01, "speed": 0.1, "force": 300}), self.q, self.tcp)
        with self.assertRaisesRegex(Refusal, "joint 1"):
            self.env.check(command({"type": "move_joints", "q": [3.0, 0, 0, -1.5, 0, 1.5, 0]}), self.q, self.tcp)

    def test_relative_targets_resolve_in_the_base_frame(self):
        rel = {"type": "move_cartesian", "reference": "relative",
               "pose": {"position": [0.0, 0.0, -0.1], "orientation": [0.0, 0.0, 0.0, 1.0]}}
        target = self.env.check(command(rel), self.q, self.tcp)[0]
        np.testing.assert_allclose(target[:3, 3], self.tcp[:3, 3] + [0, 0, -0.1], atol=1e-9)

    def test_kinematics_match_the_start_pose(self):
        np.testing.assert_allclose(self.tcp[:3, 3], [0.307, 0.0, 0.487], atol=2e-3)
        q = kinematics.inverse(kinematics.forward([0.3, -0.2, -0.4, -2.2, 0.2, 2.1, 0.9]), self.q)
        np.testing.assert_allclose(kinematics.forward(q)[:3, 3], kinematics.forward([0.3, -0.2, -0.4, -2.2, 0.2, 2.1, 0.9])[:3, 3], atol=2e-4)

    def test_reachable_poses_are_found_from_nearby_joints(self):
        # As agdo-robots' test: poses the arm can take, hand within 30 degrees of down, over
        # the table, found from joints near them (the closest attempt followed on).
        lo, hi = (np.array(v) for v in kinematics.LIMITS["v5_9_or_later"])
        state, tried, missed = 17, 0, []
        while tried < 40:
            q = []
            for i in range(7):
                state, u = lcg(state)
                q.append(lo[i] + (0.05 + 0.9 * u) * (hi[i] - lo[i]))
            target = kinematics.forward(q)
            if -target[2, 2] < 0.87 or target[2, 3] < 0 or target[0, 3] < 0.15:
                continue
            tried += 1
            start = []
            for i in range(7):
                state, u = lcg(state)
                start.append(q[i] + 0.6 * (u - 0.5))
            try:
                kinematics.inverse(target, start)
            except kinematics.IkError as e:
                missed.append(f"{target[:3, 3]}: {e}")
        self.assertEqual(missed, [])


class MappingTests(unittest.TestCase):
    def test_cartesian_motion_with_guards(self):
        franky = fake_franky()
        cmd = command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.15]),
                       "dynamics": {"velocity": 0.1, "acceleration": 0.2, "jerk": 0.3},
                       "guards": [{"axis": "z", "above_n": 5.0}, {"axis": "norm", "above_n": 8.0}]})
        target = kinematics.pose_matrix(cmd["action"]["pose"])
        fired = []
        m = mapping.motion(franky, cmd, [target], fired)
        self.assertIsInstance(m, franky.CartesianMotion)
        affine, ref, factor = m.args
        np.testing.assert_allclose(affine.args[0], [0.45, 0.1, 0.15])
        self.assertEqual(ref, "Absolute")
        self.assertEqual(factor.args, (0.1, 0.2, 0.3))
        self.assertEqual([r.args[0].text for r in m.reactions], ["(Fz > 5.0) | (Fz < -5.0)", "Fx*Fx+Fy*Fy+Fz*Fz > 64.0"])
        self.assertIsInstance(m.reactions[0].args[1], franky.CartesianStopMotion)
        m.reactions[1].callbacks[0](None, 0, 0)
        self.assertEqual(fired, [1])

    def test_waypoints_and_joints(self):
        franky = fake_franky()
        cmd = command({"type": "move_cartesian_waypoints", "waypoints": [{"pose": down([0.4, 0, 0.2])}, {"pose": down([0.5, 0, 0.2])}]})
        targets = [kinematics.pose_matrix(w["pose"]) for w in cmd["action"]["waypoints"]]
        m = mapping.motion(franky, cmd, targets, [])
        self.assertEqual([w.args[0].args[0][0] for w in m.args[0]], [0.4, 0.5])
        j = mapping.motion(franky, command({"type": "move_joints", "q": kinematics.START_POSE}), [], [])
        np.testing.assert_allclose(j.args[0].args[0], kinematics.START_POSE)


class DriverTests(unittest.TestCase):
    def setUp(self):
        self.franky, self.robot, self.gripper, self.session = fake_franky(), FakeRobot(), FakeGripper(), FakeSession()
        self.driver = ArmDriver("left", self.robot, self.gripper, self.franky, self.session,
                                plane.RigKeys("agdo", "t"), Envelope())
        self.status = self.session.pubs["agdo/t/arm/left/status"].messages

    def statuses(self, cid):
        return [m["status"] for m in self.status if m["command_id"] == cid]

    def wait_for(self, pred):
        for _ in range(200):
            self.driver.tick()
            if pred():
                return
            time.sleep(0.005)
        self.fail("condition never held")

    def test_accepts_executes_once_and_reports(self):
        cmd = command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.15])})
        reply = self.driver.on_command(cmd)
        self.assertTrue(reply["accepted"])
        again = self.driver.on_command(cmd)
        self.assertTrue(again["duplicate"])
        self.wait_for(lambda: len(self.robot.moves) == 1)
        self.robot.release.set()
        self.wait_for(lambda: "succeeded" in self.statuses("c1"))
        self.assertEqual(self.statuses("c1"), ["accepted", "executing", "succeeded"])
        self.assertEqual(len(self.robot.moves), 1)
        state = self.session.pubs["agdo/t/arm/left/state"].messages[-1]
        self.assertEqual(state["mode"], "idle")

    def test_refusals_and_deadman(self):
        reply = self.driver.on_command(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.0])}, cid="low"))
        self.assertFalse(reply["accepted"])
        self.assertIn("table", reply["reason"])
        self.driver.planner_alive = lambda name: False
        reply = self.driver.on_command(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.2])}, cid="np"))
        self.assertIn("planner", reply["reason"])
        self.driver.planner_alive = lambda name: True
        self.driver.on_command(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.2])}, cid="m"))
        self.driver.planner_alive = lambda name: False
        self.wait_for(lambda: "aborted" in self.statuses("m"))
        self.assertGreaterEqual(self.robot.stops, 1)
        self.robot.errors.cartesian_reflex = True
        self.driver.planner_alive = lambda name: True
        reply = self.driver.on_command(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.2])}, cid="r"))
        self.assertIn("reflex", reply["reason"])
        self.assertTrue(self.driver.on_command(command({"type": "recover_errors"}, cid="rec"))["accepted"])

    def test_only_the_lease_holder_commands_and_its_own_token_is_the_deadman(self):
        book = plane.LeaseBook()
        self.driver.lease_holder = book.holder
        self.driver.planner_alive = book.is_present
        book.apply("a", True)
        book.apply("b", True)
        reply = self.driver.on_command(command({"type": "gripper_move", "width": 0.05, "speed": 0.1}, cid="x", planner="b"))
        self.assertFalse(reply["accepted"])
        self.assertIn("held by planner `a`", reply["reason"])
        self.assertTrue(self.driver.on_command(command({"type": "stop"}, cid="s", planner="b"))["accepted"])
        self.driver.on_command(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.2])}, cid="ma", planner="a"))
        self.assertEqual(self.statuses("ma"), ["accepted", "executing"])
        # Planner b comes and goes twice: a's motion goes on.
        book.apply("b", False)
        book.apply("b", True)
        book.apply("b", False)
        self.driver.tick()
        self.assertNotIn("aborted", self.statuses("ma"))
        # a declared twice and deleted once is still there; the second delete stops the arm.
        book.apply("a", True)
        book.apply("a", False)
        self.driver.tick()
        self.assertNotIn("aborted", self.statuses("ma"))
        book.apply("a", False)
        self.wait_for(lambda: "aborted" in self.statuses("ma"))
        self.assertGreaterEqual(self.robot.stops, 1)
        self.assertIsNone(book.holder())
        key = plane.RigKeys("agdo", "t")
        self.assertEqual(key.planner_of("agdo/t/planner/alive/ws-1"), "ws-1")
        self.assertIsNone(key.planner_of("agdo/t/planner/alive/ws-1\n"))
        with self.assertRaises(plane.CommandError):
            command({"type": "stop"}, cid="bad\n")

    def test_deadline_stops_the_arm(self):
        self.driver.on_command(command({"type": "move_cartesian", "pose": down([0.45, 0.1, 0.2])}, cid="d", timeout_ms=50))
        self.wait_for(lambda: "aborted" in self.statuses("d"))
        self.assertIn("deadline", self.status[-1]["reason"])
        self.assertGreaterEqual(self.robot.stops, 1)

    def test_gripper_calls(self):
        self.driver.on_command(command({"type": "gripper_move", "width": 0.05, "speed": 0.1}, cid="g"))
        self.wait_for(lambda: "succeeded" in self.statuses("g"))
        self.driver.on_command(command({"type": "gripper_grasp", "width": 0.02, "speed": 0.1, "force": 20}, cid="gg"))
        self.wait_for(lambda: "aborted" in self.statuses("gg"))
        self.assertEqual(self.gripper.calls, [("move", 0.05, 0.1), ("grasp", 0.02, 0.1, 20, 0.005, 0.005)])

    def test_a_grasp_in_the_world_says_where_the_arm_is_and_closes_to_what_it_caught(self):
        asked = []

        def get(key, payload, timeout):
            asked.append((key, json.loads(payload)))
            ok = types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: b'{"width": 0.004}'))
            return [types.SimpleNamespace(ok=ok)]

        self.session.get = get
        self.driver.world_grasp = "agdo/t/world/grasp"
        self.driver.tick()  # the hand's opening is read
        self.driver.on_command(command({"type": "gripper_grasp", "width": 0.0, "speed": 0.1, "force": 20}, cid="w"))
        self.wait_for(lambda: "succeeded" in self.statuses("w"))
        key, ask = asked[0]
        self.assertEqual(key, "agdo/t/world/grasp/left")
        np.testing.assert_allclose(ask["tcp_position"], kinematics.forward(self.robot.q)[:3, 3])
        self.assertEqual(ask["opening"], 0.08)
        self.assertEqual(self.gripper.calls, [("move", 0.004, 0.1)])


if __name__ == "__main__":
    unittest.main()
