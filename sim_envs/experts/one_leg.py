"""Scripted expert for one_leg: push the tabletop into the fixture corner, grasp, insert and screw a leg.

States: push +x against the back wall, push -y against the right wall (each push re-aims through the
tabletop's centre every step and re-plans its contact face from the current heading), grasp the leg
top-down, carry its bottom over the tabletop's free-corner hole, lower it until the thread engages,
then screw: open, turn the hand back, regrasp, turn clockwise while descending along the planned
helix (pitch / 2pi per radian), until the thread is seated; release and retreat. Without a failure
mode the expert re-checks its work and retries a push, grasp or insertion that did not succeed; with
a failure mode it carries on blindly after the fault, like a demonstrator who did not notice:

- noise_burst: 15-35 steps of large Gaussian action noise (gripper included) from a random step 40-250;
- missed_grasp: the grasp lands 3-4 cm beside the leg, the fingers close on air;
- dropped_grasp: the gripper opens 2-12 steps into the carry and the leg falls;
- misalignment: the leg is lowered 16-24 mm off the hole axis, the thread cannot engage, it is let go;
- early_stop: the demonstrator stops (holds still) before grasping, carrying, inserting or screwing;
- skip_phase: the push into the fixture or the screwing is left out.
"""

from __future__ import annotations

import numpy as np

from sim_envs.experts.base import CLOSE, OPEN, Expert, Goal
from sim_envs.tasks.base import body_axis, wrap_angle, yaw_of
from sim_envs.tasks.one_leg import (
    ASSEMBLED_TOP_XY,
    HOLE_XY,
    LEG_HALF_LENGTH,
    TOP_HALF,
    TOP_HALF_THICKNESS,
)

Z_SAFE = 0.12
Z_PUSH = 0.013  # TCP height while pushing: fingertips 4 mm above the table
PAD_HALF = 0.012  # finger pad half thickness in the pushing direction
GRASP_BELOW_TOP = 0.03  # TCP this far below the leg's top end when grasping
SCREW_YAW_START, SCREW_YAW_END = 2.2, -0.6  # heading range of one turn (keeps joint 7 within limits)
SCREW_YAW_STEP = 0.25
MAX_TRIES = 4
SEAT_TOLERANCE = 0.004  # m: how snugly the expert wants the tabletop in the fixture corner


class OneLegExpert(Expert):
    def _reset_script(self) -> None:
        self.task = self.env.assembly
        self.thread_pitch = self.task.threads[0].pitch
        self.recover = self.failure_mode is None
        self.tries = {"push": 0, "grasp": 0, "insert": 0}
        self.hold = None
        self.last_gripper = CLOSE
        fm, rng = self.failure_mode, self.rng
        self.stop_after = rng.choice(["grasp_leg", "carry", "insert", "screw_turn"]) if fm == "early_stop" else None
        self.skip = rng.choice(["push", "screw"]) if fm == "skip_phase" else None
        self.noise_step = int(rng.integers(40, 250)) if fm == "noise_burst" else None
        self.drop_step = int(rng.integers(2, 12)) if fm == "dropped_grasp" else None
        angle = rng.uniform(-np.pi, np.pi)
        if fm == "missed_grasp":
            self.grasp_offset = np.array([1.0, 0.0]) * rng.choice([-1, 1]) * rng.uniform(0.03, 0.04)
        else:
            self.grasp_offset = np.zeros(2)
        if fm == "misalignment":
            self.hole_offset = rng.uniform(0.016, 0.024) * np.array([np.cos(angle), np.sin(angle)])
        else:
            self.hole_offset = np.zeros(2)
        self._go("leg_above" if self.skip == "push" else "px_above")

    def _go(self, state: str) -> None:
        self.state, self.t = state, 0
        if self.stop_after is not None and state == self.stop_after:
            self.state, self.hold = "stopped", None

    def _goal(self) -> Goal:
        if self.noise_step is not None and self.steps == self.noise_step:
            self.start_noise_burst()
        self.t += 1
        goal = getattr(self, f"_state_{self.state}")()
        self.last_gripper = goal.gripper
        return goal

    # ----- privileged state ------------------------------------------------------------------------
    def _top(self) -> tuple[np.ndarray, float]:
        d = self.env.data
        return d.xpos[self.task.top_body].copy(), yaw_of(d.xquat[self.task.top_body])

    def _leg_bottom(self) -> np.ndarray:
        d = self.env.data
        return d.xpos[self.task.leg_body] - LEG_HALF_LENGTH * body_axis(d, self.task.leg_body)

    def _hole_xy(self) -> np.ndarray:
        """The hole nearest the fixture's open corner (smallest x, largest y), in world xy."""
        pos, yaw = self._top()
        c, s = np.cos(yaw), np.sin(yaw)
        holes = [pos[:2] + np.array([c * x - s * y, s * x + c * y]) for x, y in HOLE_XY]
        return max(holes, key=lambda h: h[1] - h[0])

    def _current(self, gripper: float) -> Goal:
        target, rel = self.env.tcp_target
        if self.hold is None:
            self.hold = (target, yaw_of(rel))
        return Goal(self.hold[0], self.hold[1], gripper)

    # ----- push the tabletop into the corner --------------------------------------------------------
    def _face_reach(self) -> float:
        """Distance from the tabletop centre to its face along a world axis, given its heading."""
        _, yaw = self._top()
        return TOP_HALF / np.cos(wrap_angle(yaw, np.pi / 2))

    def _state_px_above(self) -> Goal:
        pos, _ = self._top()
        g = Goal(np.array([pos[0] - self._face_reach() - PAD_HALF - 0.02, pos[1], Z_SAFE]), 0.0, CLOSE, 0.025)
        if self.target_reached(g, tol=0.01):
            self._go("px_down")
        return g

    def _state_px_down(self) -> Goal:
        pos, _ = self._top()
        g = Goal(np.array([pos[0] - self._face_reach() - PAD_HALF - 0.02, pos[1], Z_PUSH]), 0.0, CLOSE, 0.025)
        if self.target_reached(g, tol=0.005):
            self._go("px_push")
        return g

    def _state_px_push(self) -> Goal:
        pos, yaw = self._top()
        press = 0.01 if pos[0] < ASSEMBLED_TOP_XY[0] - 0.01 else 0.004
        g = Goal(np.array([pos[0] - self._face_reach() - PAD_HALF + press, pos[1], Z_PUSH]), 0.0, CLOSE, 0.01)
        squared = abs(wrap_angle(yaw, np.pi / 2)) < 0.03
        if (pos[0] > ASSEMBLED_TOP_XY[0] - 0.003 and squared and self.t > 3) or self.t > 80:
            self._go("px_retreat")
        return g

    def _retreat_goal(self, offset) -> np.ndarray:
        if self.t == 1:
            target, _ = self.env.tcp_target
            self.retreat_to = np.array([target[0] + offset[0], target[1] + offset[1], Z_SAFE])
        return self.retreat_to

    def _state_px_retreat(self) -> Goal:
        g = Goal(self._retreat_goal((-0.03, 0.0)), 0.0, CLOSE, 0.025)
        if self.target_reached(g, tol=0.02):
            self._go("py_above")
        return g

    def _state_py_above(self) -> Goal:
        pos, _ = self._top()
        g = Goal(np.array([pos[0], pos[1] + self._face_reach() + PAD_HALF + 0.02, Z_SAFE]), np.pi / 2, CLOSE, 0.025)
        if self.target_reached(g, tol=0.01):
            self._go("py_down")
        return g

    def _state_py_down(self) -> Goal:
        pos, _ = self._top()
        g = Goal(np.array([pos[0], pos[1] + self._face_reach() + PAD_HALF + 0.02, Z_PUSH]), np.pi / 2, CLOSE, 0.025)
        if self.target_reached(g, tol=0.005):
            self._go("py_push")
        return g

    def _state_py_push(self) -> Goal:
        pos, yaw = self._top()
        press = 0.01 if pos[1] > ASSEMBLED_TOP_XY[1] + 0.01 else 0.004
        g = Goal(np.array([pos[0], pos[1] + self._face_reach() + PAD_HALF - press, Z_PUSH]), np.pi / 2, CLOSE, 0.01)
        squared = abs(wrap_angle(yaw, np.pi / 2)) < 0.03
        if (pos[1] < ASSEMBLED_TOP_XY[1] + 0.003 and squared and self.t > 3) or self.t > 80:
            self._go("py_retreat")
        return g

    def _state_py_retreat(self) -> Goal:
        g = Goal(self._retreat_goal((0.0, 0.03)), np.pi / 2, CLOSE, 0.025)
        if self.target_reached(g, tol=0.02):
            self.tries["push"] += 1
            pos, yaw = self._top()
            error = pos[:2] - ASSEMBLED_TOP_XY
            # The env accepts 1 cm, but later screwing torques the tabletop: insist on a snug fit.
            seated = error[0] > -SEAT_TOLERANCE and error[1] < SEAT_TOLERANCE and abs(wrap_angle(yaw, np.pi / 2)) < 0.05
            if self.recover and not seated and self.tries["push"] < MAX_TRIES:
                self._go("px_above" if error[0] <= -SEAT_TOLERANCE else "py_above")
            else:
                self._go("leg_above")
        return g

    # ----- grasp the leg ----------------------------------------------------------------------------
    def _leg_grasp_point(self) -> np.ndarray:
        d = self.env.data
        top = d.xpos[self.task.leg_body] + LEG_HALF_LENGTH * body_axis(d, self.task.leg_body)
        return np.array([top[0] + self.grasp_offset[0], top[1] + self.grasp_offset[1], top[2] - GRASP_BELOW_TOP])

    def _state_leg_above(self) -> Goal:
        p = self._leg_grasp_point()
        g = Goal(np.array([p[0], p[1], max(p[2] + 0.07, Z_SAFE)]), 0.0, OPEN, 0.025)
        if self.target_reached(g, tol=0.01):
            self._go("leg_down")
        return g

    def _state_leg_down(self) -> Goal:
        g = Goal(self._leg_grasp_point(), 0.0, OPEN, 0.015)
        if self.target_reached(g, tol=0.004):
            self.hold = None
            self._go("leg_close")
        return g

    def _state_leg_close(self) -> Goal:
        g = self._current(CLOSE)
        if self.t >= 5:
            self._go("leg_lift")
        return g

    def _state_leg_lift(self) -> Goal:
        target, _ = self.env.tcp_target
        g = Goal(np.array([target[0], target[1], 0.16]), 0.0, CLOSE, 0.02)
        if self.target_reached(g, tol=0.01):
            self.tries["grasp"] += 1
            if self.recover and not self.task.leg_grasped() and self.tries["grasp"] < MAX_TRIES:
                self._go("leg_above")
            else:
                self._go("carry")
        return g

    # ----- carry and insert -------------------------------------------------------------------------
    def _leg_aligned_goal(self, bottom_z: float) -> np.ndarray:
        """TCP position that puts the leg's bottom centre at (hole xy, bottom_z), given the current grasp."""
        tcp, bottom = self.tcp_pos(), self._leg_bottom()
        hole = self._hole_xy() + self.hole_offset
        return np.array([hole[0] + tcp[0] - bottom[0], hole[1] + tcp[1] - bottom[1], bottom_z + tcp[2] - bottom[2]])

    def _gripper_while_carrying(self) -> float:
        if self.drop_step is not None and self.t >= self.drop_step:
            return OPEN
        return CLOSE

    def _state_carry(self) -> Goal:
        surface = self._top()[0][2] + TOP_HALF_THICKNESS
        g = Goal(self._leg_aligned_goal(surface + 0.02), 0.0, self._gripper_while_carrying(), 0.02)
        if self.target_reached(g, tol=0.004) or self.t > 60:
            self._go("insert")
        return g

    def _state_insert(self) -> Goal:
        thread = self.task.threads[0]
        floor = self._top()[0][2] + TOP_HALF_THICKNESS - thread.floor_depth
        goal = self._leg_aligned_goal(floor - 0.002)
        goal[2] = max(goal[2], self.tcp_pos()[2] - 0.004)  # press gently: never command far below the TCP
        g = Goal(goal, 0.0, self._gripper_while_carrying(), 0.003)
        if self.task.engaged_thread is not None:
            self.hold = None
            self._go("screw_open")
        elif self.t > 40:
            self.tries["insert"] += 1
            if self.recover and self.tries["insert"] < MAX_TRIES:
                self._go("carry")
            else:  # a demonstrator who did not notice lets go of the leg where it is
                self.hold = None
                self._go("release")
        if self.skip == "screw" and self.state == "screw_open":
            self._go("release")
        return g

    # ----- screw ------------------------------------------------------------------------------------
    def _screw_done(self) -> bool:
        thread = self.task.engaged_thread
        return thread is not None and thread.descent > thread.travel - 3e-4

    def _state_screw_open(self) -> Goal:
        g = self._current(OPEN)
        if self.t >= 4:
            self._go("screw_rotate_back")
        return g

    def _state_screw_rotate_back(self) -> Goal:
        g = Goal(self.hold[0], SCREW_YAW_START, OPEN)
        if self.target_reached(g, tol=0.01, yaw_tol=0.03):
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
        z = start_pos[2] - self.thread_pitch / (2 * np.pi) * (start_yaw - yaw_goal)
        g = Goal(np.array([start_pos[0], start_pos[1], z]), yaw_goal, CLOSE)
        if self._screw_done():
            self.hold = None
            self._go("release")
        elif yaw_now <= SCREW_YAW_END + 0.02:
            self.hold = None
            self._go("screw_open")
        return g

    # ----- release ----------------------------------------------------------------------------------
    def _state_release(self) -> Goal:
        g = self._current(OPEN)
        if self.t >= 4:
            self._go("retreat")
        return g

    def _state_retreat(self) -> Goal:
        g = Goal(np.array([self.hold[0][0], self.hold[0][1], 0.2]), self.hold[1], OPEN, 0.02)
        return g

    def _state_stopped(self) -> Goal:
        return self._current(self.last_gripper)
