"""The robot-PC driver node: serves the FR3 command plane for the two arms of one rig with
franky. Every command is validated, checked against the safety envelope (with the arm's live
state) and answered at once (accept or reject; a repeated command id is answered from memory
and never executed twice); arm motions run asynchronously in franky with force guards as
reactions, gripper actions through franky's gripper futures. A loop at the state rate
publishes state, reports each command's end on the status key, and stops the arm when the
commanding planner's own liveliness token disappears, a deadline passes or the robot state
goes stale. One planner holds the rig at a time (the rig lease, `plane.LeaseBook`): every
command but a stop from another planner is refused, naming the holder."""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import zenoh

from . import mapping, plane
from .kinematics import matrix_pose
from .safety import Envelope, Refusal

log = logging.getLogger("agdo_fr3_driver")


class ArmDriver:
    """One arm: its franky robot and gripper, its keys, and the command bookkeeping."""

    def __init__(self, arm, robot, gripper, franky, session, keys, envelope, stale_after_s=0.3):
        self.arm, self.robot, self.gripper, self.franky = arm, robot, gripper, franky
        self.keys, self.envelope, self.stale_after_s = keys, envelope, stale_after_s
        self.lock = threading.RLock()
        self.seen: dict[str, dict] = {}
        self.motion_cmd = None
        self.fired: list[int] = []
        self.gripper_cmd = None
        self.gripper_future = None
        self.motion_result: list = []
        self.gripper_seen = (0.0, False)
        self.seq = 0
        self.session = session
        # Key prefix of a simulated cell's grasp queryables, when the arms are simulated
        # without cloth (see `_grasp_in_world`).
        self.world_grasp = None
        self.last_state_ok = time.monotonic()
        # Set by RigDriver from its lease book: is planner `name` present, who holds the rig.
        self.planner_alive = lambda name: True
        self.lease_holder = lambda: None
        self.status_pub = session.declare_publisher(
            keys.arm(arm, "status"),
            encoding=plane.encoding(plane.STATUS_SCHEMA),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self.state_pub = session.declare_publisher(
            keys.arm(arm, "state"), encoding=plane.encoding(plane.STATE_SCHEMA), express=True
        )
        self.queryable = session.declare_queryable(keys.arm(arm, "cmd"), self.on_query)
        self.token = session.liveliness().declare_token(keys.arm(arm, "alive"))

    # -- status ------------------------------------------------------------------------
    def errors(self) -> list[str]:
        try:
            return mapping.error_flags(self.robot.state.current_errors)
        except Exception:  # the state may be unreadable while the connection is down
            return []

    def publish(self, cid, status, reason=None, guard=None):
        event = plane.status_event(cid, self.arm, status, self.errors(), reason, guard)
        self.seen[cid] = event
        self.status_pub.put(json.dumps(event))
        log.info("%s %s %s %s", self.arm, cid, status, reason or "")

    # -- commands ------------------------------------------------------------------------
    def on_query(self, query):
        try:
            payload = query.payload
            if payload is None or str(query.encoding) != plane.encoding(plane.CMD_SCHEMA):
                raise plane.CommandError(f"expected encoding {plane.encoding(plane.CMD_SCHEMA)}, got {query.encoding}")
            raw = payload.to_bytes()
            if len(raw) > plane.MAX_MESSAGE_BYTES:
                raise plane.CommandError(f"command of {len(raw)} bytes, more than {plane.MAX_MESSAGE_BYTES}")
            cmd = plane.parse_command(json.loads(raw))
        except (ValueError, plane.CommandError) as e:
            query.reply_err(str(e))
            query.drop()
            return
        with self.lock:
            answer = self.on_command(cmd)
        query.reply(query.key_expr, json.dumps(answer), encoding=plane.encoding(plane.REPLY_SCHEMA))
        query.drop()

    def reject(self, cmd, reason):
        self.publish(cmd["command_id"], "rejected", reason)
        return plane.reply(cmd["command_id"], self.arm, False, reason, last_status="rejected")

    def current(self):
        state = self.robot.state
        tcp = np.array(self.robot.current_cartesian_state.pose.end_effector_pose.matrix)
        return list(state.q), tcp, state

    def on_command(self, cmd):
        cid, kind = cmd["command_id"], cmd["action"]["type"]
        last = self.seen.get(cid)
        if last is not None:
            # A stop is never ignored: a repeated one still halts what runs now.
            if kind == "stop" and self.motion_cmd is not None:
                self._stop_quietly()
                self.publish(self.motion_cmd["command_id"], "canceled", f"stopped by {cid}")
                self.motion_cmd = None
            if last["status"] in plane.TERMINAL:
                self.status_pub.put(json.dumps(last))
            return plane.reply(cid, self.arm, last["status"] != "rejected", last.get("reason"), True, last["status"])
        if cmd["arm"] != self.arm:
            return self.reject(cmd, f"command for the {cmd['arm']} arm sent to the {self.arm} arm")
        if kind == "stop":
            if self.motion_cmd is not None:
                self.robot.stop()
                self.publish(self.motion_cmd["command_id"], "canceled", f"stopped by {cid}")
                self.motion_cmd = None
            return self.finish_now(cmd)
        if kind == "gripper_stop":
            if self.gripper_cmd is not None:
                self.gripper.stop()
                self.publish(self.gripper_cmd["command_id"], "canceled", f"stopped by {cid}")
                self.gripper_cmd = self.gripper_future = None
            return self.finish_now(cmd)
        refusal = plane.lease_refusal(self.keys.rig, self.lease_holder(), cmd.get("planner"))
        if refusal is not None:
            return self.reject(cmd, refusal)
        if kind == "recover_errors":
            if self.motion_cmd is not None:
                return self.reject(cmd, "cannot recover errors while moving")
            if not self.robot.recover_from_errors():
                return self.reject(cmd, "automatic error recovery failed")
            return self.finish_now(cmd)
        try:
            q, tcp, state = self.current()
        except Exception as e:
            return self.reject(cmd, f"robot state unreadable: {e}")
        if kind in plane.MOVES:
            if mapping.robot_mode(state.robot_mode) == "reflex" or self.errors():
                return self.reject(cmd, f"arm is in reflex ({', '.join(self.errors())}); send recover_errors first")
            if self.motion_cmd is not None:
                return self.reject(cmd, f"arm is busy with {self.motion_cmd['command_id']}; send stop first")
            if not self.planner_alive(cmd.get("planner")):
                return self.reject(cmd, "no planner liveliness token; motions are refused")
        elif self.gripper_cmd is not None:
            return self.reject(cmd, f"gripper is busy with {self.gripper_cmd['command_id']}; send gripper_stop first")
        try:
            targets = self.envelope.check(cmd, q, tcp)
        except Refusal as e:
            return self.reject(cmd, str(e))
        self.publish(cid, "accepted")
        try:
            if kind in plane.MOVES:
                self.fired = []
                self.start_motion(mapping.motion(self.franky, cmd, targets, self.fired))
                self.motion_cmd = cmd
            elif kind == "gripper_grasp" and self.world_grasp is not None:
                self.gripper_future = self._grasp_in_world(cmd["action"], matrix_pose(tcp)["position"])
                self.gripper_cmd = cmd
            else:
                self.gripper_future = mapping.gripper_call(self.gripper, cmd["action"])
                self.gripper_cmd = cmd
        except Exception as e:
            self.publish(cid, "aborted", f"franky refused the command: {e}")
            return plane.reply(cid, self.arm, True, last_status="aborted")
        self.publish(cid, "executing")
        return plane.reply(cid, self.arm, True, last_status="accepted")

    def _grasp_in_world(self, action, tcp_position):
        """A simulator whose fingers meet no cloth (franky-sim beside the simulated cell): ask
        the cell's world what lies between the fingers, then close to that width, as a real
        hand stops on the cloth it holds. The query carries where the arm is now, so the world
        closes the hand only once its mirror of the arm has caught up with that pose, however
        late the state samples reach it. Returns a future like franky's."""
        future = _Pending()

        def work():
            try:
                ask = {"opening": self.gripper_seen[0], "tcp_position": tcp_position}
                replies = self.session.get(f"{self.world_grasp}/{self.arm}", payload=json.dumps(ask), timeout=120.0)
                answer = None
                for reply in replies:
                    if reply.ok is not None:
                        answer = json.loads(reply.ok.payload.to_bytes())
                    break
                if answer is None:
                    raise RuntimeError("the simulated cell did not answer")
                width = max(float(answer.get("width", 0.0)), 0.0)
                future.follow(self.gripper.move_async(width, action["speed"]))
            except Exception as e:  # noqa: BLE001 - any failure aborts the gripper command
                future.fail(e)

        threading.Thread(target=work, daemon=True, name=f"{self.arm}-world-grasp").start()
        return future

    def start_motion(self, motion):
        """Run the motion synchronously in a worker thread; its end (or exception) is the outcome."""
        result: list = []
        self.motion_result = result

        def work():
            try:
                self.robot.move(motion)
                result.append(None)
            except Exception as e:  # a reflex or another control error ends the motion
                result.append(e)

        threading.Thread(target=work, daemon=True, name=f"{self.arm}-motion").start()

    def finish_now(self, cmd):
        self.publish(cmd["command_id"], "accepted")
        self.publish(cmd["command_id"], "succeeded")
        return plane.reply(cmd["command_id"], self.arm, True, last_status="succeeded")

    # -- the loop --------------------------------------------------------------------------
    def tick(self):
        with self.lock:
            now = plane.now_ms()
            ended = []
            try:
                q, tcp, state = self.current()
                self.last_state_ok = time.monotonic()
            except Exception as e:
                state = None
                if time.monotonic() - self.last_state_ok > self.stale_after_s and self.motion_cmd is not None:
                    ended.append((self.motion_cmd, "aborted", f"robot state stale: {e}", None))
                    self.motion_cmd = None
            if self.motion_cmd is not None:
                cmd = self.motion_cmd
                if not self.planner_alive(cmd.get("planner")):
                    self._stop_quietly()
                    ended.append((cmd, "aborted", "planner liveliness token vanished; arm stopped", None))
                elif now > cmd["deadline_ms"]:
                    self._stop_quietly()
                    ended.append((cmd, "aborted", "deadline passed; arm stopped", None))
                elif self.motion_result:
                    error = self.motion_result[0]
                    if error is None:
                        guard = self.fired[0] if self.fired else None
                        ended.append((cmd, "succeeded", f"force guard {guard} fired" if guard is not None else None, guard))
                    else:
                        ended.append((cmd, "aborted", f"motion failed: {error}", None))
                if ended and ended[-1][0] is cmd:
                    self.motion_cmd = None
            if self.gripper_cmd is not None:
                cmd = self.gripper_cmd
                try:
                    if self.gripper_future.wait(0):
                        ok = self.gripper_future.get()
                        reason = None if ok else f"{cmd['action']['type']} did not succeed"
                        ended.append((cmd, "succeeded" if ok else "aborted", reason, None))
                    elif now > cmd["deadline_ms"]:
                        self.gripper.stop()
                        ended.append((cmd, "aborted", "deadline passed; gripper stopped", None))
                except Exception as e:
                    ended.append((cmd, "aborted", f"gripper failed: {e}", None))
                if ended and ended[-1][0] is cmd:
                    self.gripper_cmd = self.gripper_future = None
            if state is not None:
                self.seq += 1
                self.state_pub.put(json.dumps(self.state_message(q, tcp, state)))
            for cmd, status, reason, guard in ended:
                self.publish(cmd["command_id"], status, reason, guard)

    def _stop_quietly(self):
        try:
            self.robot.stop()
        except Exception as e:
            log.error("%s: stop failed: %s", self.arm, e)

    def state_message(self, q, tcp, state):
        # The gripper is read only while it runs no command: a read racing an in-flight
        # command on the same connection can swallow the command's answer.
        if self.gripper_cmd is None:
            try:
                g = self.gripper.state
                self.gripper_seen = (float(g.width), bool(g.is_grasped))
            except Exception as e:
                log.warning("%s: gripper state unreadable: %s", self.arm, e)
        width, grasped = self.gripper_seen
        active = self.motion_cmd or self.gripper_cmd
        return {
            "arm": self.arm,
            "seq": self.seq,
            "stamp_ms": plane.now_ms(),
            "mode": mapping.robot_mode(state.robot_mode),
            "q": [float(v) for v in q],
            "dq": [float(v) for v in state.dq],
            "tcp": matrix_pose(tcp),
            "gripper": {"width": width, "is_grasped": grasped},
            "errors": self.errors(),
            "active_command": active["command_id"] if active else None,
            "lease_holder": self.lease_holder(),
        }

    def close(self):
        with self.lock:
            if self.motion_cmd is not None:
                self._stop_quietly()
        self.token.undeclare()
        self.queryable.undeclare()


class _Pending:
    """A future for a gripper action that starts once an answer arrives."""

    def __init__(self):
        self._inner = None
        self._error = None
        self._set = threading.Event()

    def follow(self, inner):
        self._inner = inner
        self._set.set()

    def fail(self, error):
        self._error = error
        self._set.set()

    def wait(self, timeout):
        if not self._set.is_set():
            return False
        if self._error is not None:
            return True
        return self._inner.wait(timeout)

    def get(self):
        if self._error is not None:
            raise self._error
        return self._inner.get()


class RigDriver:
    """Both arms of a rig on one Zenoh session, with the rig lease, the planner deadman and the
    state loop."""

    def __init__(self, session, keys, arms: dict, franky, envelope: Envelope, state_rate_hz=50.0):
        self.session, self.keys = session, keys
        self._lease = plane.LeaseBook()
        self._planner_lock = threading.Lock()
        self.drivers = [
            ArmDriver(arm, robot, gripper, franky, session, keys, envelope) for arm, (robot, gripper) in arms.items()
        ]
        for d in self.drivers:
            d.planner_alive = self.planner_alive
            d.lease_holder = self.lease_holder
        self.planner_sub = session.liveliness().declare_subscriber(
            keys.planner_alive_all(), self._on_planner, history=True
        )
        self.period = 1.0 / state_rate_hz
        self.running = False
        self.thread = None

    def _on_planner(self, sample):
        name = self.keys.planner_of(str(sample.key_expr))
        if name is None:
            log.warning("planner token with a bad name ignored: %s", sample.key_expr)
            return
        put = sample.kind == zenoh.SampleKind.PUT
        with self._planner_lock:
            self._lease.apply(name, put)
            holder = self._lease.holder()
        log.info("planner %s %s; lease holder %s", name, "present" if put else "gone", holder)

    def planner_alive(self, name) -> bool:
        with self._planner_lock:
            return name is not None and self._lease.is_present(name)

    def lease_holder(self):
        with self._planner_lock:
            return self._lease.holder()

    def run(self):
        self.running = True
        next_tick = time.monotonic()
        while self.running:
            for d in self.drivers:
                try:
                    d.tick()
                except Exception as e:
                    log.exception("%s: tick failed: %s", d.arm, e)
            next_tick += self.period
            time.sleep(max(0.0, next_tick - time.monotonic()))

    def start(self):
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def close(self):
        self.running = False
        if self.thread is not None:
            self.thread.join()
        for d in self.drivers:
            d.close()
        self.planner_sub.undeclare()
