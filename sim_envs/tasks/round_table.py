"""FurnitureBench's `round_table`: push the round tabletop into the corner, screw a leg into it and a base onto the leg.

Parts are simple primitives at (approximately) FurnitureBench's round-table sizes, assembled upside
down as in FurnitureBench (the tabletop lies face down, the leg stands on it, the base caps the leg):
  - round_table_top: a 16 cm disc, 2 cm thick, with a threaded square hole in its centre (a `ScrewThread`);
  - round_table_leg: a 9 cm column of 25 mm diameter; its top end carries a threaded stud (the second
    `ScrewThread`, whose follower rides on the leg);
  - round_table_base: a 10 cm foot disc, 2 cm thick, with a square socket from below through the disc
    and a 4 cm hub on top to grasp it by. Its body origin is the socket's ceiling, the point that
    seats on the leg's stud.
The U-shaped fixture is one_leg's (same walls, same place); the tabletop's assembled pose touches its
back and right walls. The eight phases, each latched in order by the env:

1. push_tabletop: the tabletop sits in the fixture corner (pose check below);
2. grasp_leg:     the leg is lifted (bottom > 15 mm above the table) between both finger pads;
3. insert_leg:    the leg's thread engaged in the tabletop's hole;
4. screw_leg:     the leg is screwed fully in (its seated pose, within 2 mm in depth);
5. grasp_base:    the base is lifted (bottom > 15 mm above the table) with both pads on its hub;
6. insert_base:   the base's thread engaged on the leg's stud;
7. screw_base:    the base is screwed fully on (its seated pose, within 2 mm in depth);
8. release:       all parts assembled, the robot touches neither leg nor base, gripper opened.

Assembled pose (POSITION_TOLERANCE / ORIENTATION_COSINE of tasks.base, as for one_leg): tabletop
within 1 cm (xy and z) of its corner pose and upright (every heading is equivalent: it is round); leg
within 5 mm (xy) of the hole axis, 2 mm of the seated depth, axis cosine with the tabletop's normal
>= 0.94; base within 5 mm (xy) of the leg's axis, 2 mm of its seated height on the leg, axis cosine
with the leg's >= 0.94.
"""

from __future__ import annotations

import numpy as np

from sim_envs.tasks.base import (
    FIXTURE_BACK_X,
    FIXTURE_LEFT_Y,
    FIXTURE_RIGHT_Y,
    ORIENTATION_COSINE,
    POSITION_TOLERANCE,
    AssemblyTask,
    ScrewThread,
    body_axis,
    fixture_mjcf,
    furniture_default_mjcf,
    materials_mjcf,
    round_foot_mjcf,
)

# round_table_top: body origin at the disc's centre
TOP_RADIUS = 0.08
TOP_HALF_THICKNESS = 0.01
HOLE_HALF = 0.014  # square threaded hole in the centre
BOTTOM_PLATE = 0.002

# round_table_leg: body origin at the column's centre
LEG_RADIUS = 0.0125
LEG_HALF_LENGTH = 0.045
STUD_HEIGHT = 0.0115  # the stud's seat (the follower's floor) above the leg's top end, before screwing
STUD_RADIUS = 0.0085
STUD_SEAT_HALF = 0.009  # the stud's square seat: inside the socket (HOLE_HALF) with room to turn

# round_table_base: body origin at the socket's ceiling (= the foot disc's top face, centre)
FOOT_RADIUS = 0.05
FOOT_THICKNESS = 0.02  # = the socket's depth
HUB_RADIUS = 0.02
HUB_HEIGHT = 0.03
BASE_TOP = HUB_HEIGHT  # hub top above the base origin

# Collision bits (contype, conaffinity): the table is 1 / 3, the robot 2 / 1 and the threads' follower
# floors 1 / 3. Each round part has a solid cylinder for the robot, the walls and the other disc
# (DISC_BITS), which the leg must not touch (it would fill the hole), and boxes around its square hole
# for the leg (HOLE_BITS). The discs rest on the table on invisible box soles (the parts' default bits,
# SOLE_BITS: the table, never the leg; see tasks.base.round_foot_mjcf).
DISC_BITS = (16, 22)  # robot, walls, each other -- not the table, not the leg
HOLE_BITS = (8, 8)  # the leg
SOLE_BITS = (2, 0)  # the table (and walls, the other disc)
WALL_BITS = (4, 6)  # robot, discs, leg
LEG_BITS = (9, 12)  # table, robot, walls, hole boxes, follower floors
CEILING_BITS = (8, 9)  # the socket's ceiling: the leg and the stud's seat

ASSEMBLED_TOP_XY = np.array([FIXTURE_BACK_X - TOP_RADIUS, FIXTURE_RIGHT_Y + TOP_RADIUS])

TABLETOP_NOMINAL = np.array([0.46, 0.07])
LEG_NOMINAL = np.array([0.48, -0.22])
BASE_NOMINAL = np.array([0.36, 0.37])
PUSH_CORRIDOR_Y = (-0.14, 0.30)  # the tabletop's way into the corner, and the hand pushing it


def disc_with_hole_boxes(radius: float, hole_half: float, z_lo: float, z_hi: float) -> list[tuple[tuple, tuple]]:
    """(centre, half size) of boxes filling a disc of `radius` minus a centred square hole, z_lo..z_hi.

    A square frame around the hole out to the disc's inscribed square, plus a cap on each side
    reaching the rim (as wide as the circle allows at cos(22.5 deg) of the radius).
    """
    inner = radius / np.sqrt(2)
    cap_out, cap_half_width = radius * np.cos(np.pi / 8), radius * np.sin(np.pi / 8)
    zc, zh = (z_lo + z_hi) / 2, (z_hi - z_lo) / 2
    mid, half = (hole_half + inner) / 2, (inner - hole_half) / 2
    cap_mid, cap_half = (inner + cap_out) / 2, (cap_out - inner) / 2
    boxes = []
    for s in (1, -1):
        boxes.append(((0.0, s * mid, zc), (inner, half, zh)))  # frame, full width along x
        boxes.append(((s * mid, 0.0, zc), (half, hole_half, zh)))  # frame, between the strips
        boxes.append(((s * cap_mid, 0.0, zc), (cap_half, cap_half_width, zh)))
        boxes.append(((0.0, s * cap_mid, zc), (cap_half_width, cap_half, zh)))
    return boxes


def _box(c, s, bits: tuple[int, int], extra: str = "") -> str:
    return (
        f'<geom type="box" pos="{c[0]:.5f} {c[1]:.5f} {c[2]:.5f}" size="{s[0]:.5f} {s[1]:.5f} {s[2]:.5f}" '
        f'contype="{bits[0]}" conaffinity="{bits[1]}" {extra}/>'
    )


# The parts' plain-colour materials: name -> rgba.
MATERIALS = {
    "round_wood": "0.82 0.68 0.5 1",
    "leg_mat": "0.7 0.55 0.4 1",
    "base_mat": "0.45 0.32 0.22 1",
    "stud_mat": "0.65 0.65 0.68 1",
}


class RoundTableTask(AssemblyTask):
    name = "round_table"
    description = (
        "Push the round tabletop into the corner of the fixture, screw the leg into the tabletop, "
        "then screw the round base onto the leg."
    )
    max_episode_steps = 1500
    part_names = ("round_table_top", "round_table_leg", "round_table_base")
    axisymmetric_parts = ("round_table_leg",)
    phase_names = (
        "push_tabletop", "grasp_leg", "insert_leg", "screw_leg", "grasp_base", "insert_base", "screw_base", "release",
    )

    def __init__(self):
        super().__init__()
        self.leg_thread = ScrewThread(
            name="top_hole",
            host="round_table_top",
            part="round_table_leg",
            pos=(0.0, 0.0, TOP_HALF_THICKNESS),
            part_half_length=LEG_HALF_LENGTH,
            hole_half_width=HOLE_HALF,
        )
        # The base's socket ceiling (its origin) seats on the stud: the "part bottom" is the origin itself.
        self.base_thread = ScrewThread(
            name="leg_stud",
            host="round_table_leg",
            part="round_table_base",
            pos=(0.0, 0.0, LEG_HALF_LENGTH + STUD_HEIGHT),
            part_half_length=0.0,
            hole_half_width=STUD_SEAT_HALF,
            floor_depth=0.0,
        )
        self.threads = (self.leg_thread, self.base_thread)

    def mjcf(self) -> str:
        hole_material = 'material="round_wood" mass="0" group="3"'
        top_boxes = "\n".join(
            _box(c, s, HOLE_BITS, hole_material)
            for c, s in disc_with_hole_boxes(TOP_RADIUS, HOLE_HALF, -TOP_HALF_THICKNESS + BOTTOM_PLATE, TOP_HALF_THICKNESS)
        )
        top_plate = _box((0, 0, -TOP_HALF_THICKNESS + BOTTOM_PLATE / 2), (HOLE_HALF, HOLE_HALF, BOTTOM_PLATE / 2), HOLE_BITS, hole_material)
        base_material = 'material="base_mat" mass="0" group="3"'
        base_boxes = "\n".join(
            _box(c, s, HOLE_BITS, base_material)
            for c, s in disc_with_hole_boxes(FOOT_RADIUS, HOLE_HALF, -FOOT_THICKNESS, 0.0)
        )
        ceiling = _box((0, 0, 0.001), (HOLE_HALF, HOLE_HALF, 0.001), CEILING_BITS, base_material)
        # Two sole strips clear of the socket mouth (a single sole would close it).
        strip_x, strip_w = FOOT_RADIUS * 0.6, 0.008
        strip_y = HOLE_HALF + 0.003 + strip_w
        base_soles = "\n".join(
            _box((0, s * strip_y, -FOOT_THICKNESS + 0.001), (strip_x, strip_w, 0.001), SOLE_BITS, 'mass="0" group="3" rgba="0 0 0 0"')
            for s in (1, -1)
        )
        return f"""
<mujoco>
  {materials_mjcf(MATERIALS)}
  {furniture_default_mjcf("round_table", *SOLE_BITS)}
  <worldbody>
    {fixture_mjcf(*WALL_BITS)}
    <body name="round_table_top" pos="{TABLETOP_NOMINAL[0]} {TABLETOP_NOMINAL[1]} {TOP_HALF_THICKNESS}" childclass="round_table">
      <freejoint name="round_table_top_free"/>
      <inertial pos="0 0 0" mass="0.4" diaginertia="6.5e-4 6.5e-4 1.28e-3"/>
      {round_foot_mjcf("tabletop_disc", TOP_RADIUS, TOP_HALF_THICKNESS, *DISC_BITS, 'material="round_wood"')}
      {top_boxes}
      {top_plate}
      {self.leg_thread.mjcf_body()}
    </body>
    <body name="round_table_leg" pos="{LEG_NOMINAL[0]} {LEG_NOMINAL[1]} {LEG_HALF_LENGTH}" childclass="round_table">
      <!-- condim 6: rolling friction, so a dropped leg lying on its side stops instead of rolling away -->
      <freejoint name="round_table_leg_free"/>
      <geom name="leg" type="cylinder" size="{LEG_RADIUS} {LEG_HALF_LENGTH}" mass="0.06" material="leg_mat" friction="1.0 0.01 0.002" condim="6" contype="{LEG_BITS[0]}" conaffinity="{LEG_BITS[1]}"/>
      <geom name="leg_stud" type="cylinder" pos="0 0 {LEG_HALF_LENGTH + STUD_HEIGHT / 2}" size="{STUD_RADIUS} {STUD_HEIGHT / 2}" material="stud_mat" contype="0" conaffinity="0" mass="0"/>
      {self.base_thread.mjcf_body()}
    </body>
    <body name="round_table_base" pos="{BASE_NOMINAL[0]} {BASE_NOMINAL[1]} {FOOT_THICKNESS}" childclass="round_table">
      <freejoint name="round_table_base_free"/>
      <geom name="base_foot" type="cylinder" pos="0 0 {-FOOT_THICKNESS / 2}" size="{FOOT_RADIUS} {FOOT_THICKNESS / 2}" mass="0.12" material="base_mat" contype="{DISC_BITS[0]}" conaffinity="{DISC_BITS[1]}"/>
      <geom name="base_hub" type="cylinder" pos="0 0 {HUB_HEIGHT / 2}" size="{HUB_RADIUS} {HUB_HEIGHT / 2}" mass="0.04" material="base_mat" friction="1.0 0.01 0.001" contype="{DISC_BITS[0]}" conaffinity="{DISC_BITS[1]}"/>
      {base_boxes}
      {ceiling}
      {base_soles}
    </body>
  </worldbody>
  <equality>
    {self.leg_thread.mjcf_equality()}
    {self.base_thread.mjcf_equality()}
  </equality>
</mujoco>"""

    def bind(self, model, data) -> None:
        super().bind(model, data)
        for t in self.threads:
            t.bind(model, data)
            # A hard end stop: with the default limit softness a 0.05 Nm turn drove the thread 2.5 mm
            # past its travel, out of the seated tolerance (0.6 mm with this one).
            slide = model.joint(f"{t.name}_slide").id
            model.jnt_solref[slide] = (0.004, 1.0)
            model.jnt_solimp[slide] = t.solimp
        self.top_body, self.leg_body, self.base_body = self.part_bodies
        self.leg_geoms = self.body_geoms(self.leg_body)
        self.base_geoms = self.body_geoms(self.base_body)
        self.hub_geoms = {model.geom("base_hub").id}

    # ----- initial layout -------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator, randomness: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tabletop xy, leg xy, base xy) for a randomisation level (headings are drawn in `reset`).

        low: every part within +-1.5 cm of its nominal spot; med: +-5 cm (and +-45 deg headings);
        high: the tabletop anywhere in the fixture's opening, leg and base anywhere reachable beside
        the fixture and outside the tabletop's pushing corridor, at least 17 cm apart.
        """
        if randomness in ("low", "med"):
            r = 0.015 if randomness == "low" else 0.05
            return tuple(p + rng.uniform(-r, r, 2) for p in (TABLETOP_NOMINAL, LEG_NOMINAL, BASE_NOMINAL))
        top = np.array([rng.uniform(0.42, 0.52), rng.uniform(0.02, 0.14)])
        while True:
            leg = self._sample_beside_fixture(rng, margin=LEG_RADIUS)
            base = self._sample_beside_fixture(rng, margin=FOOT_RADIUS)
            if np.linalg.norm(leg - base) > 0.17:
                return top, leg, base

    @staticmethod
    def _sample_beside_fixture(rng: np.random.Generator, margin: float) -> np.ndarray:
        """A reachable spot for a part of radius `margin` right of the push corridor, or left of it
        and in front of the fixture's left wall."""
        left_wall_start = FIXTURE_BACK_X - 0.1
        low, high = PUSH_CORRIDOR_Y
        while True:
            p = np.array([rng.uniform(0.30, 0.70), rng.uniform(-0.38, FIXTURE_LEFT_Y + 0.12)])
            right_side = p[1] < low - margin
            left_side = p[1] > high + margin and p[0] < left_wall_start - margin - 0.01
            if (right_side or left_side) and 0.38 < np.linalg.norm(p) < 0.68:
                return p

    def reset(self, rng, randomness) -> None:
        top, leg, base = self.sample_layout(rng, randomness)
        yaws = self.draw_yaws(rng, randomness, 3)
        self.place_part("round_table_top", [top[0], top[1], TOP_HALF_THICKNESS], float(yaws[0]))
        self.place_part("round_table_leg", [leg[0], leg[1], LEG_HALF_LENGTH + 1e-4], float(yaws[1]))
        self.place_part("round_table_base", [base[0], base[1], FOOT_THICKNESS + 1e-4], float(yaws[2]))
        for t in self.threads:
            t.reset()

    def update(self) -> None:
        for t in self.threads:
            t.try_engage()

    # ----- progress and success -------------------------------------------------------------------
    def _local(self, frame_body: int, point: np.ndarray) -> np.ndarray:
        d = self.data
        return d.xmat[frame_body].reshape(3, 3).T @ (point - d.xpos[frame_body])

    def _aligned(self, body_a: int, body_b: int) -> bool:
        return bool(body_axis(self.data, body_a) @ body_axis(self.data, body_b) >= ORIENTATION_COSINE)

    def leg_bottom(self) -> np.ndarray:
        d = self.data
        return d.xpos[self.leg_body] - LEG_HALF_LENGTH * body_axis(d, self.leg_body)

    def leg_top(self) -> np.ndarray:
        d = self.data
        return d.xpos[self.leg_body] + LEG_HALF_LENGTH * body_axis(d, self.leg_body)

    def tabletop_assembled(self) -> bool:
        d = self.data
        pos = d.xpos[self.top_body]
        return bool(
            np.linalg.norm(pos[:2] - ASSEMBLED_TOP_XY) < POSITION_TOLERANCE
            and abs(pos[2] - TOP_HALF_THICKNESS) < POSITION_TOLERANCE
            and body_axis(d, self.top_body)[2] >= ORIENTATION_COSINE
        )

    def _seated(self, thread: ScrewThread, point: np.ndarray) -> bool:
        """`point` (the part's seating point, world) is on the host's thread axis at the fully screwed depth."""
        local = self._local(thread.host_body, point)
        seated_z = thread.pos[2] - thread.floor_depth - thread.travel
        return bool(
            np.hypot(local[0] - thread.pos[0], local[1] - thread.pos[1]) < 0.005
            and abs(local[2] - seated_z) < 0.002
            and self._aligned(thread.part_body, thread.host_body)
        )

    def leg_assembled(self) -> bool:
        return self._seated(self.leg_thread, self.leg_bottom())

    def base_assembled(self) -> bool:
        return self._seated(self.base_thread, self.data.xpos[self.base_body].copy())

    def assembled_parts(self) -> dict[str, bool]:
        return {
            "round_table_top": self.tabletop_assembled(),
            "round_table_leg": self.leg_assembled(),
            "round_table_base": self.base_assembled(),
        }

    def leg_grasped(self) -> bool:
        d = self.data
        bottom_z = d.xpos[self.leg_body][2] - LEG_HALF_LENGTH * abs(body_axis(d, self.leg_body)[2])
        return self.pads_hold(self.leg_geoms, float(bottom_z))

    def base_grasped(self) -> bool:
        d = self.data
        bottom_z = d.xpos[self.base_body][2] - FOOT_THICKNESS * abs(body_axis(d, self.base_body)[2])
        return self.pads_hold(self.hub_geoms, float(bottom_z))

    def released(self) -> bool:
        return self.hand_clear(self.leg_geoms | self.base_geoms, 2 * HUB_RADIUS + 0.005)

    def phase_checks(self):
        return (
            self.tabletop_assembled,
            self.leg_grasped,
            lambda: self.leg_thread.engaged,
            self.leg_assembled,
            self.base_grasped,
            lambda: self.base_thread.engaged,
            self.base_assembled,
            lambda: all(self.assembled_parts().values()) and self.released(),
        )
