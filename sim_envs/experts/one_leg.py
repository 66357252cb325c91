"""Scripted expert for one_leg: push the tabletop into the fixture corner, grasp, insert and screw a leg.

Skills (see experts.base): push +x against the back wall, push -y against the right wall (each push
re-aims through the tabletop's centre every step and re-plans its contact face from the current
heading), grasp the leg top-down, carry its bottom over the tabletop's free-corner hole, lower it
until the thread engages, screw it in with regrasps, release and retreat. Without a failure mode the
expert re-checks its work and retries a push, grasp or insertion that did not succeed; with a failure
mode it carries on blindly after the fault, like a demonstrator who did not notice:

- noise_burst: 15-35 steps of large Gaussian action noise (gripper included) from a random step 40-250;
- missed_grasp: the grasp lands 3-4 cm beside the leg, the fingers close on air;
- dropped_grasp: the gripper opens 2-12 steps into the carry and the leg falls;
- misalignment: the leg is lowered 16-24 mm off the hole axis, the thread cannot engage, it is let go;
- early_stop: the demonstrator stops (holds still) before grasping, carrying, inserting or screwing;
- skip_phase: the push into the fixture or the screwing is left out.
"""

from __future__ import annotations

import numpy as np

from sim_envs.experts.base import Carry, Expert, Grasp, Push, Release, Screw, ThreadInsert
from sim_envs.tasks.base import body_axis, wrap_angle, yaw_of
from sim_envs.tasks.one_leg import (
    ASSEMBLED_TOP_XY,
    HOLE_XY,
    LEG_HALF_LENGTH,
    TOP_HALF,
    TOP_HALF_THICKNESS,
)

Z_SAFE = 0.12
Z_LIFT = 0.16  # TCP height carrying the leg: its bottom clears the tabletop
GRASP_BELOW_TOP = 0.03  # TCP this far below the leg's top end when grasping
MAX_TRIES = 4
SEAT_TOLERANCE = 0.004  # m: how snugly the expert wants the tabletop in the fixture corner


class OneLegExpert(Expert):
    def _reset_script(self) -> None:
        task = self.task = self.env.assembly
        fm, rng = self.failure_mode, self.rng
        self.stop_at = rng.choice(["leg_close", "leg_carry", "leg_insert", "screw_turn"]) if fm == "early_stop" else None
        skip = rng.choice(["push", "screw"]) if fm == "skip_phase" else None
        self.noise_step = int(rng.integers(40, 250)) if fm == "noise_burst" else None
        self.drop_step = int(rng.integers(2, 12)) if fm == "dropped_grasp" else None
        self.faulty_part = "leg" if fm in ("missed_grasp", "dropped_grasp", "misalignment") else None
        angle = rng.uniform(-np.pi, np.pi)
        self.grasp_offset = np.zeros(2)
        self.hole_offset = np.zeros(2)
        if fm == "missed_grasp":
            self.grasp_offset = np.array([1.0, 0.0]) * rng.choice([-1, 1]) * rng.uniform(0.03, 0.04)
        if fm == "misalignment":
            self.hole_offset = rng.uniform(0.016, 0.024) * np.array([np.cos(angle), np.sin(angle)])

        self.push_rounds = 0
        top_xy, squared, surface_z = self._top_xy, self._squared, self._surface_z
        leg = {"point": self._leg_bottom, "held": task.leg_grasped, "target_xy": self._hole_target}
        self.add(
            Push(self, "px", part_xy=top_xy, reach=self._face_reach, direction=(1.0, 0.0), heading=0.0,
                 goal_xy=ASSEMBLED_TOP_XY, settled=squared, then="py_above", z_safe=Z_SAFE),
            Push(self, "py", part_xy=top_xy, reach=self._face_reach, direction=(0.0, -1.0), heading=np.pi / 2,
                 goal_xy=ASSEMBLED_TOP_XY, settled=squared, then=self._after_pushes, z_safe=Z_SAFE),
            Grasp(self, "leg", point=self._leg_grasp_point, held=task.leg_grasped, lift_z=Z_LIFT,
                  then="leg_carry", z_safe=Z_SAFE, max_tries=MAX_TRIES),
            Carry(self, "leg", **leg, lower_z=lambda: surface_z() + 0.02, then="leg_insert"),
            ThreadInsert(self, "leg", **leg, floor_z=lambda: surface_z() - task.threads[0].floor_depth,
                         engaged=lambda: task.engaged_thread is not None,
                         then="leg_release" if skip == "screw" else "screw_open",
                         give_up="leg_release",  # a demonstrator who did not notice lets go of the leg
                         retry="leg_lower", max_tries=MAX_TRIES, max_press=0.004),
            Screw(self, "screw", threads=task.threads, then="leg_release"),
            Release(self, "leg", retreat_z=0.2),
        )
        self.go("leg_above" if skip == "push" else "px_above")

    # ----- privileged state ------------------------------------------------------------------------
    def _top(self) -> tuple[np.ndarray, float]:
        d = self.env.data
        return d.xpos[self.task.top_body].copy(), yaw_of(d.xquat[self.task.top_body])

    def _top_xy(self) -> np.ndarray:
        return self._top()[0][:2]

    def _squared(self) -> bool:
        return abs(wrap_angle(self._top()[1], np.pi / 2)) < 0.03

    def _surface_z(self) -> float:
        return float(self._top()[0][2] + TOP_HALF_THICKNESS)

    def _face_reach(self) -> float:
        """Distance from the tabletop centre to its face along a world axis, given its heading."""
        _, yaw = self._top()
        return TOP_HALF / np.cos(wrap_angle(yaw, np.pi / 2))

    def _after_pushes(self) -> str:
        """Re-check the tabletop's seat; push again along the axis that is off, or go on to the leg."""
        pos, yaw = self._top()
        error = pos[:2] - ASSEMBLED_TOP_XY
        # The env accepts 1 cm, but later screwing torques the tabletop: insist on a snug fit.
        seated = error[0] > -SEAT_TOLERANCE and error[1] < SEAT_TOLERANCE and abs(wrap_angle(yaw, np.pi / 2)) < 0.05
        self.push_rounds += 1
        if self.recover and not seated and self.push_rounds < MAX_TRIES:
            return "px_above" if error[0] <= -SEAT_TOLERANCE else "py_above"
        return "leg_above"

    def _leg_bottom(self) -> np.ndarray:
        d = self.env.data
        return d.xpos[self.task.leg_body] - LEG_HALF_LENGTH * body_axis(d, self.task.leg_body)

    def _leg_grasp_point(self) -> np.ndarray:
        d = self.env.data
        top = d.xpos[self.task.leg_body] + LEG_HALF_LENGTH * body_axis(d, self.task.leg_body)
        return np.array([top[0] + self.grasp_offset[0], top[1] + self.grasp_offset[1], top[2] - GRASP_BELOW_TOP])

    def _hole_target(self) -> np.ndarray:
        """The hole nearest the fixture's open corner (smallest x, largest y), in world xy (+ a fault's offset)."""
        pos, yaw = self._top()
        c, s = np.cos(yaw), np.sin(yaw)
        holes = [pos[:2] + np.array([c * x - s * y, s * x + c * y]) for x, y in HOLE_XY]
        return max(holes, key=lambda h: h[1] - h[0]) + self.hole_offset
