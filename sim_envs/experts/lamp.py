"""Scripted expert for lamp: push the base into the corner, screw in the bulb, put the hood over it.

Skills (see experts.base): push the round base +x against the back wall, -y against the right wall,
then diagonally into the corner (each push aims through the base's centre every step); grasp the bulb
top-down by its glass, carry it at a safe height over the socket, lower it until the thread engages, then screw: open, turn the hand back,
regrasp, turn clockwise while descending along the planned helix (pitch / 2pi per radian), until
the bulb is seated; release. Then grasp the hood by its knob, carry it high over the base, lower
it until its rim rests on the foot, release and retreat. Without a failure mode the expert checks
its work and retries a push, grasp, insertion or hood placement that did not succeed; with a
failure mode it carries on blindly after the fault, like a demonstrator who did not notice.
"""

from __future__ import annotations

import numpy as np

from sim_envs.experts.base import Carry, Expert, Grasp, Release, Screw, ThreadInsert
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
BULB_GRASP_BELOW_TOP = 0.02  # TCP this far below the bulb's top: pads on the glass
KNOB_GRASP_BELOW_TOP = 0.02  # TCP this far below the knob's top: fingertips above the hood's top plate
MAX_SCREW_TURNS = 5  # regrasp turns before giving up (seating the bulb takes three)
MAX_TRIES = 3


class LampExpert(Expert):
    def _reset_script(self) -> None:
        task = self.task = self.env.assembly
        self.place_rounds = 0
        fm, rng = self.failure_mode, self.rng
        # Which part a grasp/alignment fault hits.
        self.faulty_part = str(rng.choice(["bulb", "hood"])) if fm in ("missed_grasp", "dropped_grasp", "misalignment") else None
        self.stop_at = (
            rng.choice(["bulb_lift", "bulb_insert", "screw_turn", "hood_carry", "hood_lower"]) if fm == "early_stop" else None
        )
        skip = rng.choice(["push", "screw", "hood"]) if fm == "skip_phase" else None
        self.noise_step = int(rng.integers(40, 400)) if fm == "noise_burst" else None
        self.drop_step = int(rng.integers(2, 12)) if fm == "dropped_grasp" else None
        # The bulb lands on the collar rim beside the socket; the hood half off the foot.
        self.draw_fault_offsets(missed_grasp=(0.035, 0.045), misalignment={"bulb": (0.012, 0.018), "hood": (0.045, 0.06)})
        self.add_corner_pushes(self._base_xy, FOOT_RADIUS, ASSEMBLED_BASE_XY, then="bulb_above", z_safe=Z_SAFE,
                               max_rounds=MAX_TRIES)
        bulb = {"point": task.bulb_bottom, "held": task.bulb_grasped, "target_xy": self._socket_xy}
        hood = {"point": lambda: self.part_pos(task.hood_body), "held": task.hood_grasped, "target_xy": self._hood_goal_xy}
        after_insert = "bulb_release" if skip == "screw" else "screw_open"
        self.add(
            Grasp(self, "bulb", point=lambda: self._grasp_point("bulb"), held=task.bulb_grasped, lift_z=Z_SAFE,
                  then="bulb_carry", z_safe=Z_SAFE, max_tries=MAX_TRIES),
            Carry(self, "bulb", **bulb, lower_z=lambda: self._base()[2] + COLLAR_TOP + 0.02, then="bulb_insert"),
            ThreadInsert(self, "bulb", **bulb, floor_z=lambda: self._base()[2] + COLLAR_TOP - task.thread.floor_depth,
                         engaged=lambda: task.thread.engaged, then=after_insert, give_up=after_insert,
                         retry="bulb_lower", max_tries=MAX_TRIES),
            Screw(self, "screw", threads=[task.thread], then="bulb_release", max_turns=MAX_SCREW_TURNS),
            Release(self, "bulb", retreat_z=Z_SAFE, then="stopped" if skip == "hood" else "hood_above"),
            Grasp(self, "hood", point=lambda: self._grasp_point("hood"), held=task.hood_grasped, lift_z=Z_HOOD_CARRY,
                  then="hood_carry", z_safe=Z_SAFE, max_tries=MAX_TRIES),
            Carry(self, "hood", **hood, travel_z=Z_HOOD_CARRY, lower_z=lambda: self._base()[2] + HOOD_ON_BASE_Z + 0.002,
                  then="hood_release", lower_step=0.01, lower_tol=0.003, lower_timeout=50),
            Release(self, "hood", retreat_z=Z_SAFE + 0.05, then=self._after_place, open_steps=5),
        )
        self.go("bulb_above" if skip == "push" else "px_above")

    # ----- privileged state ------------------------------------------------------------------------
    def _base(self) -> np.ndarray:
        return self.part_pos(self.task.base_body)

    def _base_xy(self) -> np.ndarray:
        return self._base()[:2]

    def _grasp_point(self, part: str) -> np.ndarray:
        if part == "bulb":
            top = self.task.bulb_bottom() + (SCREW_HALF_LENGTH + BULB_TOP) * self.part_axis(self.task.bulb_body)
            return self.grasp_point_below(part, top, BULB_GRASP_BELOW_TOP)
        top = self.part_pos(self.task.hood_body) + HOOD_TOP * self.part_axis(self.task.hood_body)
        return self.grasp_point_below(part, top, KNOB_GRASP_BELOW_TOP)

    def _socket_xy(self) -> np.ndarray:
        return self._base()[:2] + self.place_offset["bulb"]

    def _hood_goal_xy(self) -> np.ndarray:
        return self._base()[:2] + self.place_offset["hood"]

    # ----- the expert's own checks ------------------------------------------------------------------
    def _after_place(self) -> str | None:
        """Once retreated from the hood: place it again if it is not on the base (None: stay)."""
        self.place_rounds += 1
        if self.recover and not self.task.hood_assembled() and self.place_rounds < MAX_TRIES:
            return "hood_above"
        return None
