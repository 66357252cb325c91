"""Scripted expert for lamp: push the base into the corner, screw in the bulb, put the hood over it.

States: push the round base +x against the back wall, -y against the right wall, then diagonally
into the corner (each push aims through the base's centre every step); grasp the bulb top-down by its glass, carry it at a safe
height over the socket, lower it until the thread engages, then screw: open, turn the hand back,
regrasp, turn clockwise while descending along the planned helix (pitch / 2pi per radian), until
the bulb is seated; release. Then grasp the hood by its knob, carry it high over the base, lower
it until its rim rests on the foot, release and retreat. Without a failure mode the expert checks
its work and retries a push, grasp, insertion or hood placement that did not succeed; with a
failure mode it carries on blindly after the fault, like a demonstrator who did not notice.
"""

from __future__ import annotations

import numpy as np

from sim_envs.experts.base import CLOSE, OPEN, Expert, Goal
from sim_envs.tasks.base import yaw_of
from sim_envs.tasks.lamp import (
    ASSEMBLED_BASE_XY,
    BULB_TOP,
    COLLAR_TOP,
    FOOT_RADIUS,
    HOOD_ON_BASE_Z,
    HOOD_TOP,
    SCREW_HALF_LENGTH,
)

Z_SAFE = 0.17  # TCP travel height: fingertips clear the hood (11 cm tall) standing on the table
Z_HOOD_CARRY = 0.27  # TCP height carrying the hood: its rim clears the screwed-in bulb
Z_PUSH = 0.013  # TCP height while pushing: fingertips 4 mm above the table
PAD_HALF = 0.012  # finger pad half thickness in the pushing direction
BULB_GRASP_BELOW_TOP = 0.02  # TCP this far below the bulb's top: pads on the glass
KNOB_GRASP_BELOW_TOP = 0.02  # TCP this far below the knob's top: fingertips above the hood's top plate
SCREW_YAW_START, SCREW_YAW_END = 2.2, -0.6  # heading range of one turn (keeps joint 7 within limits)
SCREW_YAW_STEP = 0.25
MAX_SCREW_TURNS = 5  # regrasp turns before giving up (seating the bulb takes three)
MAX_TRIES = 3
# Pushes of the round foot, in order: (direction, hand heading with the pads facing it). Against the
# back wall, then along it against the right wall, then diagonally into the corner: the -y push lets
# the foot drift off the back wall by up to a centimetre, the diagonal push seats it against both.
PUSHES = {
    "px": (np.array([1.0, 0.0]), 0.0),
    "py": (np.array([0.0, -1.0]), np.pi / 2),
    "pc": (np.array([1.0, -1.0]) / np.sqrt(2), -np.pi / 4),
}
CORNER_TOLERANCE = 0.004  # the expert's own check of the push, tighter than the task's 1 cm


class LampExpert(Expert):
    def _reset_script(self) -> None:
        self.task = self.env.assembly
        self.recover = self.failure_mode is None
        self.tries = {"push": 0, "bulb": 0, "insert": 0, "hood": 0, "place": 0, "turn": 0}
        self.hold = None
        self.grip_offset: dict[str, np.ndarray] = {}
        self.dropped = False
        self.last_gripper = CLOSE
        fm, rng = self.failure_mode, self.rng
        # Which part a grasp/alignment fault hits.
        self.faulty_part = str(rng.choice(["bulb", "hood"])) if fm in ("missed_grasp", "dropped_grasp", "misalignment") else None
        self.stop_at = (
            rng.choice(["bulb_lift", "bulb_insert", "screw_turn", "hood_carry", "hood_lower"]) if fm == "early_stop" else None
        )
        self.skip = rng.choice(["push", "screw", "hood"]) if fm == "skip_phase" else None
        self.noise_step = int(rng.integers(40, 400)) if fm == "noise_burst" else None
        self.drop_step = int(rng.integers(2, 12)) if fm == "dropped_grasp" else None
        direction = rng.uniform(-np.pi, np.pi)
        unit = np.array([np.cos(direction), np.sin(direction)])
        # Fingers close along world y at heading 0: a 3.5-4.5 cm offset along x closes them beside the part.
        self.grasp_offset = {"bulb": np.zeros(2), "hood": np.zeros(2)}
        self.place_offset = {"bulb": np.zeros(2), "hood": np.zeros(2)}
        if fm == "missed_grasp":
            self.grasp_offset[self.faulty_part] = np.array([rng.choice([-1, 1]) * rng.uniform(0.035, 0.045), 0.0])
        if fm == "misalignment":
            # The bulb lands on the collar rim beside the socket; the hood half off the foot.
            reach = rng.uniform(0.012, 0.018) if self.faulty_part == "bulb" else rng.uniform(0.045, 0.06)
            self.place_offset[self.faulty_part] = reach * unit
        self._go("bulb_above" if self.skip == "push" else "px_above")

    def _go(self, state: str) -> None:
        self.state, self.t = state, 0
        if self.stop_at is not None and state == self.stop_at:
            self.state, self.hold = "stopped", None

    def _goal(self) -> Goal:
        if self.noise_step is not None and self.steps == self.noise_step:
            self.start_noise_burst()
        self.t += 1
        goal = getattr(self, f"_state_{self.state}")()
        self.last_gripper = goal.gripper
        return goal

    # ----- privileged state ------------------------------------------------------------------------
    def _pos(self, body: int) -> np.ndarray:
        return self.env.data.xpos[body].copy()

    def _base(self) -> np.ndarray:
        return self._pos(self.task.base_body)

    def _current(self, gripper: float) -> Goal:
        """Hold the controller's target as it was when this state began."""
        target, rel = self.env.tcp_target
        if self.hold is None:
            self.hold = (target, yaw_of(rel))
        return Goal(self.hold[0], self.hold[1], gripper)

    def _carried_goal(self, part: str, point: np.ndarray, goal_xy: np.ndarray, goal_z: float) -> np.ndarray:
        """TCP position that brings `point` (on the carried `part`, world frame) to (goal_xy, goal_z).

        The TCP-to-part offset is re-measured every step while the part is held; once it is not (a
        dropped part) the last offset is kept, so the hand goes on as if it still carried it.
        """
        held = self.task.bulb_grasped() if part == "bulb" else self.task.hood_grasped()
        if held or part not in self.grip_offset:
            self.grip_offset[part] = self.tcp_pos() - point
        return np.array([goal_xy[0], goal_xy[1], goal_z]) + self.grip_offset[part]

    def _gripper_while_carrying(self, part: str) -> float:
        """Closed, except that a dropped_grasp fault opens the hand on its part and keeps it open."""
        if self.drop_step is None or part != self.faulty_part:
            return CLOSE
        self.dropped = self.dropped or self.t >= self.drop_step
        return OPEN if self.dropped else CLOSE

    # ----- push the base into the corner ------------------------------------------------------------
    def _push_start(self, push: str, z: float) -> np.ndarray:
        """TCP 3 cm before the foot's side opposite the push direction."""
        u, _ = PUSHES[push]
        base = self._base()
        return np.array([*(base[:2] - u * (FOOT_RADIUS + PAD_HALF + 0.03)), z])

    def _push_states(self, push: str, stage: str) -> Goal:
        """One push of the foot (through its centre, re-aimed every step): above -> down -> push -> retreat."""
        u, heading = PUSHES[push]
        if stage == "above":
            g = Goal(self._push_start(push, Z_SAFE), heading, CLOSE, 0.025)
            if self.target_reached(g, tol=0.01):
                self._go(f"{push}_down")
            return g
        if stage == "down":
            g = Goal(self._push_start(push, Z_PUSH), heading, CLOSE, 0.025)
            if self.target_reached(g, tol=0.005):
                self._go(f"{push}_push")
            return g
        if stage == "push":
            base = self._base()
            remaining = float((ASSEMBLED_BASE_XY - base[:2]) @ u)
            press = 0.01 if remaining > 0.01 else 0.004
            g = Goal(np.array([*(base[:2] - u * (FOOT_RADIUS + PAD_HALF - press)), Z_PUSH]), heading, CLOSE, 0.01)
            if (remaining < 0.003 and self.t > 3) or self.t > 80:
                self._go(f"{push}_retreat")
            return g
        if self.t == 1:
            tcp = self.tcp_pos()
            self.retreat_to = np.array([*(tcp[:2] - 0.03 * u), Z_SAFE])
        g = Goal(self.retreat_to, heading, CLOSE, 0.025)
        if self.target_reached(g, tol=0.02):
            order = list(PUSHES)
            if push != order[-1]:
                self._go(f"{order[order.index(push) + 1]}_above")
            else:
                self.tries["push"] += 1
                error = np.linalg.norm(self._base()[:2] - ASSEMBLED_BASE_XY)
                retry = self.recover and error > CORNER_TOLERANCE and self.tries["push"] < MAX_TRIES
                self._go(f"{order[0]}_above" if retry else "bulb_above")
        return g

    def _state_px_above(self) -> Goal:
        return self._push_states("px", "above")

    def _state_px_down(self) -> Goal:
        return self._push_states("px", "down")

    def _state_px_push(self) -> Goal:
        return self._push_states("px", "push")

    def _state_px_retreat(self) -> Goal:
        return self._push_states("px", "retreat")

    def _state_py_above(self) -> Goal:
        return self._push_states("py", "above")

    def _state_py_down(self) -> Goal:
        return self._push_states("py", "down")

    def _state_py_push(self) -> Goal:
        return self._push_states("py", "push")

    def _state_py_retreat(self) -> Goal:
        return self._push_states("py", "retreat")

    def _state_pc_above(self) -> Goal:
        return self._push_states("pc", "above")

    def _state_pc_down(self) -> Goal:
        return self._push_states("pc", "down")

    def _state_pc_push(self) -> Goal:
        return self._push_states("pc", "push")

    def _state_pc_retreat(self) -> Goal:
        return self._push_states("pc", "retreat")

    # ----- top-down grasps ---------------------------------------------------------------------------
    def _grasp_point(self, part: str) -> np.ndarray:
        if part == "bulb":
            top = self.task.bulb_bottom() + (SCREW_HALF_LENGTH + BULB_TOP) * self._axis(self.task.bulb_body)
            below = BULB_GRASP_BELOW_TOP
        else:
            top = self._pos(self.task.hood_body) + HOOD_TOP * self._axis(self.task.hood_body)
            below = KNOB_GRASP_BELOW_TOP
        off = self.grasp_offset[part]
        return np.array([top[0] + off[0], top[1] + off[1], top[2] - below])

    def _axis(self, body: int) -> np.ndarray:
        return self.env.data.xmat[body].reshape(3, 3)[:, 2].copy()

    def _grasp_states(self, part: str, stage: str) -> Goal:
        """Reach above `part`, descend, close, lift; retry (without a failure mode) if it is not held."""
        if stage == "above":
            p = self._grasp_point(part)
            g = Goal(np.array([p[0], p[1], max(p[2] + 0.07, Z_SAFE)]), 0.0, OPEN, 0.025)
            if self.target_reached(g, tol=0.01):
                self._go(f"{part}_down")
            return g
        if stage == "down":
            g = Goal(self._grasp_point(part), 0.0, OPEN, 0.015)
            if self.target_reached(g, tol=0.004):
                self.hold = None
                self._go(f"{part}_close")
            return g
        if stage == "close":
            g = self._current(CLOSE)
            if self.t >= 5:
                self._go(f"{part}_lift")
            return g
        target, _ = self.env.tcp_target
        lift_z = Z_SAFE if part == "bulb" else Z_HOOD_CARRY
        g = Goal(np.array([target[0], target[1], lift_z]), 0.0, CLOSE, 0.02)
        if self.target_reached(g, tol=0.01):
            self.tries[part] += 1
            held = self.task.bulb_grasped() if part == "bulb" else self.task.hood_grasped()
            if self.recover and not held and self.tries[part] < MAX_TRIES:
                self._go(f"{part}_above")
            else:
                self._go(f"{part}_carry")
        return g

    def _state_bulb_above(self) -> Goal:
        return self._grasp_states("bulb", "above")

    def _state_bulb_down(self) -> Goal:
        return self._grasp_states("bulb", "down")

    def _state_bulb_close(self) -> Goal:
        return self._grasp_states("bulb", "close")

    def _state_bulb_lift(self) -> Goal:
        return self._grasp_states("bulb", "lift")

    def _state_hood_above(self) -> Goal:
        return self._grasp_states("hood", "above")

    def _state_hood_down(self) -> Goal:
        return self._grasp_states("hood", "down")

    def _state_hood_close(self) -> Goal:
        return self._grasp_states("hood", "close")

    def _state_hood_lift(self) -> Goal:
        return self._grasp_states("hood", "lift")

    # ----- carry and insert the bulb ------------------------------------------------------------------
    def _socket_xy(self) -> np.ndarray:
        return self._base()[:2] + self.place_offset["bulb"]

    def _state_bulb_carry(self) -> Goal:
        target, _ = self.env.tcp_target
        p = self._carried_goal("bulb", self.task.bulb_bottom(), self._socket_xy(), 0.0)
        g = Goal(np.array([p[0], p[1], target[2]]), 0.0, self._gripper_while_carrying("bulb"), 0.02)
        if self.target_reached(g, tol=0.006) or self.t > 60:
            self._go("bulb_lower")
        return g

    def _state_bulb_lower(self) -> Goal:
        mouth = self._base()[2] + COLLAR_TOP
        goal = self._carried_goal("bulb", self.task.bulb_bottom(), self._socket_xy(), mouth + 0.02)
        g = Goal(goal, 0.0, self._gripper_while_carrying("bulb"), 0.015)
        if self.target_reached(g, tol=0.004) or self.t > 40:
            self._go("bulb_insert")
        return g

    def _state_bulb_insert(self) -> Goal:
        floor = self._base()[2] + COLLAR_TOP - self.task.thread.floor_depth
        goal = self._carried_goal("bulb", self.task.bulb_bottom(), self._socket_xy(), floor - 0.002)
        g = Goal(goal, 0.0, self._gripper_while_carrying("bulb"), 0.003)
        if self.task.thread.engaged:
            self.hold = None
            self._go("bulb_release" if self.skip == "screw" else "screw_open")
        elif self.t > 40:
            self.tries["insert"] += 1
            if self.recover and self.tries["insert"] < MAX_TRIES:
                self._go("bulb_lower")
            else:
                self.hold = None
                self._go("bulb_release" if self.skip == "screw" else "screw_open")
        return g

    # ----- screw the bulb in --------------------------------------------------------------------------
    def _screw_done(self) -> bool:
        thread = self.task.thread
        return thread.engaged and thread.descent > thread.travel - 3e-4

    def _state_screw_open(self) -> Goal:
        g = self._current(OPEN)
        if self.t >= 4:
            self._go("screw_rotate_back")
        return g

    def _state_screw_rotate_back(self) -> Goal:
        g = Goal(self.hold[0], SCREW_YAW_START, OPEN)
        if self.target_reached(g, tol=0.01, yaw_tol=0.03) or self.t > 30:
            self._go("screw_close")
        return g

    def _state_screw_close(self) -> Goal:
        g = Goal(self.hold[0], SCREW_YAW_START, CLOSE)
        if self.t >= 5:
            target, rel = self.env.tcp_target
            self.turn_start = (target, yaw_of(rel))
            self._go("screw_turn")
        return g

    def _state_screw_turn(self) -> Goal:
        start_pos, start_yaw = self.turn_start
        _, rel = self.env.tcp_target
        yaw_now = yaw_of(rel)
        yaw_goal = max(yaw_now - SCREW_YAW_STEP, SCREW_YAW_END)
        # Planned helix: descend pitch / 2pi per radian turned, from the regrasp height.
        z = start_pos[2] - self.task.thread.pitch / (2 * np.pi) * (start_yaw - yaw_goal)
        g = Goal(np.array([start_pos[0], start_pos[1], z]), yaw_goal, CLOSE)
        if self._screw_done():
            self.hold = None
            self._go("bulb_release")
        elif yaw_now <= SCREW_YAW_END + 0.02:
            self.hold = None
            self.tries["turn"] += 1
            self._go("screw_open" if self.tries["turn"] < MAX_SCREW_TURNS else "bulb_release")
        return g

    def _state_bulb_release(self) -> Goal:
        g = self._current(OPEN)
        if self.t >= 4:
            self._go("bulb_retreat")
        return g

    def _state_bulb_retreat(self) -> Goal:
        g = Goal(np.array([self.hold[0][0], self.hold[0][1], Z_SAFE]), self.hold[1], OPEN, 0.02)
        if self.target_reached(g, tol=0.01):
            self.hold = None
            self._go("stopped" if self.skip == "hood" else "hood_above")
        return g

    # ----- carry and place the hood -------------------------------------------------------------------
    def _hood_goal_xy(self) -> np.ndarray:
        return self._base()[:2] + self.place_offset["hood"]

    def _state_hood_carry(self) -> Goal:
        p = self._carried_goal("hood", self._pos(self.task.hood_body), self._hood_goal_xy(), 0.0)
        g = Goal(np.array([p[0], p[1], Z_HOOD_CARRY]), 0.0, self._gripper_while_carrying("hood"), 0.02)
        if self.target_reached(g, tol=0.006) or self.t > 60:
            self._go("hood_lower")
        return g

    def _state_hood_lower(self) -> Goal:
        rest_z = self._base()[2] + HOOD_ON_BASE_Z
        goal = self._carried_goal("hood", self._pos(self.task.hood_body), self._hood_goal_xy(), rest_z + 0.002)
        g = Goal(goal, 0.0, self._gripper_while_carrying("hood"), 0.01)
        if self.target_reached(g, tol=0.003) or self.t > 50:
            self.hold = None
            self._go("hood_release")
        return g

    def _state_hood_release(self) -> Goal:
        g = self._current(OPEN)
        if self.t >= 5:
            self._go("retreat")
        return g

    def _state_retreat(self) -> Goal:
        g = Goal(np.array([self.hold[0][0], self.hold[0][1], Z_SAFE + 0.05]), self.hold[1], OPEN, 0.02)
        if self.target_reached(g, tol=0.01):
            self.tries["place"] += 1
            if self.recover and not self.task.hood_assembled() and self.tries["place"] < MAX_TRIES:
                self.hold = None
                self._go("hood_above")
        return g

    def _state_stopped(self) -> Goal:
        return self._current(self.last_gripper)
