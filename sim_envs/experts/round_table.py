"""Scripted expert for round_table: push the tabletop into the corner, screw the leg in, screw the base on.

Skills (see experts.base): push the round tabletop +x against the back wall, -y against the right
wall, then diagonally into the corner (each push aims through its centre every step); grasp the leg
top-down, carry it over the tabletop's hole, lower it until its thread engages, screw it in with
regrasps (open, turn back, close, turn clockwise along the planned helix) until seated, release.
Then grasp the base by its hub, carry it high over the leg, lower it onto the leg's stud until its
thread engages, screw it on the same way, release and retreat. Without a failure mode the expert
checks its work and retries a push, grasp or insertion that did not succeed; with a failure mode it
carries on blindly after the fault, like a demonstrator who did not notice:

- noise_burst: 15-35 steps of large Gaussian action noise (gripper included), starting 0-5 steps into
  carrying or inserting the leg or the base;
- missed_grasp: the grasp of the leg or the base lands 4-5 cm beside it, the fingers close on air;
- dropped_grasp: the hand opens 2-12 steps into carrying the leg or the base, which falls;
- misalignment: the leg is lowered 18-26 mm off the hole axis, or the base 12-18 mm off the leg's
  axis: the thread cannot engage, the part is let go where it is;
- early_stop: the demonstrator stops (holds still) while lifting, inserting or screwing either part;
- skip_phase: the push into the corner, the screwing of the base, or the whole base is left out.
  (Not the leg's screwing: turning the base on an inserted leg screws the leg in as well.)
"""

from __future__ import annotations

import numpy as np

from sim_envs.experts.base import Carry, Expert, Grasp, Release, Screw, ThreadInsert
from sim_envs.tasks.round_table import (
    ASSEMBLED_TOP_XY,
    BASE_TOP,
    TOP_HALF_THICKNESS,
    TOP_RADIUS,
)

Z_SAFE = 0.17  # TCP travel height: a carried leg or base clears the screwed-in leg (9.4 cm) and the base (5 cm)
LEG_GRASP_BELOW_TOP = 0.03  # TCP this far below the leg's top end
HUB_GRASP_BELOW_TOP = 0.015  # TCP this far below the hub's top: fingertips above the foot disc
MAX_SCREW_TURNS = 5  # regrasp turns before giving up (seating a thread takes three)
MAX_TRIES = 3


class RoundTableExpert(Expert):
    def _reset_script(self) -> None:
        task = self.task = self.env.assembly
        fm, rng = self.failure_mode, self.rng
        self.faulty_part = str(rng.choice(["leg", "base"])) if fm in ("missed_grasp", "dropped_grasp", "misalignment") else None
        self.stop_at = (
            str(rng.choice(["leg_lift", "leg_insert", "leg_screw_turn", "base_lift", "base_insert", "base_screw_turn"]))
            if fm == "early_stop" else None
        )
        self.skip = str(rng.choice(["push", "base_screw", "base"])) if fm == "skip_phase" else None
        # A burst of shaking starts 0-5 steps into carrying or inserting a part (see `go`).
        self.noise_state = str(rng.choice(["leg_carry", "leg_insert", "base_carry", "base_insert"])) if fm == "noise_burst" else None
        self.noise_delay = int(rng.integers(0, 6))
        self.drop_step = int(rng.integers(2, 12)) if fm == "dropped_grasp" else None
        # The leg lands on the tabletop beside the hole; the base on the leg's end beside the stud.
        self.draw_fault_offsets(missed_grasp=(0.04, 0.05), misalignment={"leg": (0.018, 0.026), "base": (0.012, 0.018)})
        self.add_corner_pushes(self._top_xy, TOP_RADIUS, ASSEMBLED_TOP_XY, then="leg_above", z_safe=Z_SAFE,
                               max_rounds=MAX_TRIES)
        leg = {"point": task.leg_bottom, "held": task.leg_grasped, "target_xy": self._hole_xy}
        base = {"point": self._base_pos, "held": task.base_grasped, "target_xy": self._stud_xy}
        after_leg_insert = "leg_release" if self.skip == "leg_screw" else "leg_screw_open"
        self.add(
            Grasp(self, "leg", point=lambda: self._grasp_point("leg"), held=task.leg_grasped, lift_z=Z_SAFE,
                  then="leg_carry", z_safe=Z_SAFE, max_tries=MAX_TRIES),
            Carry(self, "leg", **leg, lower_z=lambda: self._top_surface_z() + 0.02, then="leg_insert"),
            ThreadInsert(self, "leg", **leg, floor_z=lambda: self._top_surface_z() - task.leg_thread.floor_depth,
                         engaged=lambda: task.leg_thread.engaged, then=after_leg_insert, give_up="leg_release",
                         retry="leg_lower", max_tries=MAX_TRIES, max_press=0.004),
            Screw(self, "leg_screw", threads=[task.leg_thread], then="leg_release", max_turns=MAX_SCREW_TURNS),
            Release(self, "leg", retreat_z=Z_SAFE, then="stopped" if self.skip == "base" else "base_above"),
            Grasp(self, "base", point=lambda: self._grasp_point("base"), held=task.base_grasped, lift_z=Z_SAFE,
                  then="base_carry", z_safe=Z_SAFE, max_tries=MAX_TRIES),
            Carry(self, "base", **base, lower_z=lambda: self._stud_seat_z() + 0.02, then="base_insert"),
            ThreadInsert(self, "base", **base, floor_z=self._stud_seat_z, engaged=lambda: task.base_thread.engaged,
                         then="base_release" if self.skip == "base_screw" else "base_screw_open", give_up="base_release", retry="base_lower", max_tries=MAX_TRIES,
                         max_press=0.004),
            Screw(self, "base_screw", threads=[task.base_thread], then="base_release", max_turns=MAX_SCREW_TURNS),
            Release(self, "base", retreat_z=Z_SAFE + 0.05),
        )
        self.go("leg_above" if self.skip == "push" else "px_above")

    def go(self, state: str | None) -> None:
        super().go(state)
        if self.noise_state is not None and self.state == self.noise_state and self.noise_step is None:
            self.noise_step = self.steps + 1 + self.noise_delay  # checked at the start of the next act()

    # ----- privileged state ------------------------------------------------------------------------
    def _top_xy(self) -> np.ndarray:
        return self.part_pos(self.task.top_body)[:2]

    def _top_surface_z(self) -> float:
        return float(self.part_pos(self.task.top_body)[2] + TOP_HALF_THICKNESS)

    def _hole_xy(self) -> np.ndarray:
        return self._top_xy() + self.place_offset["leg"]

    def _base_pos(self) -> np.ndarray:
        """The base's seating point (its origin: the socket's ceiling)."""
        return self.part_pos(self.task.base_body)

    def _stud_seat(self) -> np.ndarray:
        """Where the stud's seat (the base thread's follower floor) is now, world frame."""
        return self.part_pos(self.task.base_thread.follower_body)

    def _stud_xy(self) -> np.ndarray:
        return self._stud_seat()[:2] + self.place_offset["base"]

    def _stud_seat_z(self) -> float:
        return float(self._stud_seat()[2])

    def _grasp_point(self, part: str) -> np.ndarray:
        if part == "leg":
            return self.grasp_point_below(part, self.task.leg_top(), LEG_GRASP_BELOW_TOP)
        top = self._base_pos() + BASE_TOP * self.part_axis(self.task.base_body)
        return self.grasp_point_below(part, top, HUB_GRASP_BELOW_TOP)
