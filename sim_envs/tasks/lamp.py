"""FurnitureBench's `lamp`: push the lamp base into the fixture corner, screw in the bulb, cover it with the hood.

Parts are simple primitives at (approximately) FurnitureBench's lamp sizes:
  - lamp_base: a round foot (11 cm diameter, 2.5 cm high) carrying a square collar (4.4 cm wide,
    2.5 cm high) with a threaded socket in its centre (a `ScrewThread`);
  - lamp_bulb: a 23 mm screw base (2.6 cm long) under a 4 cm wide, 4 cm tall glass body;
  - lamp_hood: an open-bottomed octagonal shade (8.4 cm wide, 8 cm tall) with a top plate and a
    2.8 cm knob to grasp it by. Assembled, the hood covers the collar and the bulb and its rim rests
    on the foot.
The U-shaped fixture is the same as one_leg's (same place, same walls); the foot's assembled pose
touches its back and right walls. The seven phases, each latched in order by the env:

1. push_base:   the base sits in the fixture corner (pose check below);
2. grasp_bulb:  the bulb is lifted (bottom > 15 mm above the table) between both finger pads;
3. insert_bulb: the bulb's thread engaged in the base's socket;
4. screw_bulb:  the bulb is screwed fully in (its seated pose, within 3 mm in depth);
5. grasp_hood:  the hood is lifted (rim > 15 mm above the table) with both pads on its knob;
6. place_hood:  the hood rests on the base around the bulb (pose check below);
7. release:     all parts assembled, the robot touches neither bulb nor hood, gripper opened.

Assembled pose (POSITION_TOLERANCE / ORIENTATION_COSINE of tasks.base, as for one_leg): base within
1 cm (xy and z) of its corner pose and upright (every heading is equivalent: the foot is round);
bulb within 5 mm (xy) of the socket axis, 3 mm of the seated depth, its axis cosine with the base's
normal >= 0.94; hood within 1 cm of its resting pose on the base (xy on the socket axis, rim on
the foot), axis cosine with the base's normal >= 0.94.
"""

from __future__ import annotations

import numpy as np

from sim_envs.tasks.base import (
    FIXTURE_BACK_X,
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

# lamp_base: body origin at the foot's centre
FOOT_RADIUS = 0.055
FOOT_HALF_HEIGHT = 0.0125
COLLAR_HALF = 0.022  # square collar, outer half side
SOCKET_HALF = 0.0135  # square socket, half side
COLLAR_HALF_HEIGHT = 0.0125
COLLAR_TOP = FOOT_HALF_HEIGHT + 2 * COLLAR_HALF_HEIGHT  # socket mouth height in the base frame

# lamp_bulb: body origin at the screw base's centre
SCREW_RADIUS = 0.0115
SCREW_HALF_LENGTH = 0.013
GLASS_RADIUS = 0.02
GLASS_HALF_LENGTH = 0.02
BULB_TOP = SCREW_HALF_LENGTH + 2 * GLASS_HALF_LENGTH  # from the bulb origin

# lamp_hood: body origin at the shade's centre
SHADE_INNER = 0.036  # apothem of the octagonal shade's inner faces
SHADE_WALL_HALF = 0.0025
SHADE_HALF_HEIGHT = 0.04
TOP_PLATE_HALF = 0.002
KNOB_RADIUS = 0.014
KNOB_HALF_LENGTH = 0.018
KNOB_CENTRE = SHADE_HALF_HEIGHT + 2 * TOP_PLATE_HALF + KNOB_HALF_LENGTH
HOOD_TOP = KNOB_CENTRE + KNOB_HALF_LENGTH  # knob top, from the hood origin
SHADE_OUTER = SHADE_INNER + 2 * SHADE_WALL_HALF
RIM_FOOT_LIFT = 0.001  # the shade's panels end this far above its rim (see _shade_panels)

# Collision bits (contype, conaffinity). The scene's table is contype 1 / conaffinity 3 and the robot
# 2 / 1. The foot's cylinder does not touch the table (see tasks.base.round_foot_mjcf).
PART_BITS = (1, 7)  # parts: table, robot, each other, walls, the foot
FOOT_BITS = (4, 6)  # foot cylinder: robot, walls, parts -- not the table
WALL_BITS = (4, 6)  # fixture walls: robot, the foot, parts

ASSEMBLED_BASE_XY = np.array([FIXTURE_BACK_X - FOOT_RADIUS, FIXTURE_RIGHT_Y + FOOT_RADIUS])
# Hood origin above the base origin when its rim rests on the foot.
HOOD_ON_BASE_Z = FOOT_HALF_HEIGHT + SHADE_HALF_HEIGHT

BASE_NOMINAL = np.array([0.45, 0.06])
BULB_NOMINAL = np.array([0.45, -0.22])
HOOD_NOMINAL = np.array([0.36, 0.36])


def _collar_boxes() -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(centre, half size) of the four walls of the square collar around the socket."""
    z = FOOT_HALF_HEIGHT + COLLAR_HALF_HEIGHT
    mid, half_wall = (SOCKET_HALF + COLLAR_HALF) / 2, (COLLAR_HALF - SOCKET_HALF) / 2
    return [
        ((0.0, mid, z), (COLLAR_HALF, half_wall, COLLAR_HALF_HEIGHT)),
        ((0.0, -mid, z), (COLLAR_HALF, half_wall, COLLAR_HALF_HEIGHT)),
        ((mid, 0.0, z), (half_wall, SOCKET_HALF, COLLAR_HALF_HEIGHT)),
        ((-mid, 0.0, z), (half_wall, SOCKET_HALF, COLLAR_HALF_HEIGHT)),
    ]


def _shade_panels() -> list[tuple[tuple[float, float, float], float, tuple[float, float, float]]]:
    """(centre, heading, half size) of the eight panels of the octagonal shade.

    The panels stop RIM_FOOT_LIFT above the rim: the hood stands on `_rim_feet` (a box standing on a
    plane makes four contacts, so eight panels on the table were ~28 contacts, most of the lamp's
    physics time); tipped over, the panels touch whatever it lies on as before.
    """
    r = SHADE_INNER + SHADE_WALL_HALF
    half_width = np.tan(np.pi / 8) * SHADE_OUTER
    half_height = SHADE_HALF_HEIGHT - RIM_FOOT_LIFT / 2
    return [
        ((r * np.cos(a), r * np.sin(a), RIM_FOOT_LIFT / 2), a, (SHADE_WALL_HALF, half_width, half_height))
        for a in np.arange(8) * np.pi / 4
    ]


def _rim_feet() -> list[tuple[float, float, float]]:
    """Centres of the eight invisible spheres (radius SHADE_WALL_HALF) under the panels' middles that
    carry the hood on its rim (sphere bottoms at the rim, -SHADE_HALF_HEIGHT): one contact each."""
    r = SHADE_INNER + SHADE_WALL_HALF
    z = -SHADE_HALF_HEIGHT + SHADE_WALL_HALF
    return [(r * np.cos(a), r * np.sin(a), z) for a in np.arange(8) * np.pi / 4]


def _box(c, s, extra: str = "") -> str:
    return f'<geom type="box" pos="{c[0]:.5f} {c[1]:.5f} {c[2]:.5f}" size="{s[0]:.5f} {s[1]:.5f} {s[2]:.5f}" {extra}/>'


# The parts' plain-colour materials: name -> rgba.
MATERIALS = {
    "lamp_wood": "0.8 0.7 0.55 1",
    "lamp_metal": "0.7 0.7 0.72 1",
    "glass_mat": "0.95 0.95 0.8 1",
    "hood_mat": "0.35 0.55 0.45 1",
}


class LampTask(AssemblyTask):
    name = "lamp"
    description = (
        "Push the lamp base into the corner of the fixture, screw the bulb into the base, "
        "then place the hood onto the bulb."
    )
    max_episode_steps = 1100
    part_names = ("lamp_base", "lamp_bulb", "lamp_hood")
    axisymmetric_parts = ("lamp_bulb",)
    phase_names = ("push_base", "grasp_bulb", "insert_bulb", "screw_bulb", "grasp_hood", "place_hood", "release")

    def __init__(self):
        super().__init__()
        self.thread = ScrewThread(
            name="socket",
            host="lamp_base",
            part="lamp_bulb",
            pos=(0.0, 0.0, COLLAR_TOP),
            part_half_length=SCREW_HALF_LENGTH,
            hole_half_width=SOCKET_HALF,
            floor_depth=0.01,
        )

    def mjcf(self) -> str:
        collar = "\n".join(_box(c, s, 'material="lamp_metal" mass="0.02"') for c, s in _collar_boxes())
        shade = "\n".join(
            _box(c, s, f'euler="0 0 {a:.5f}" material="hood_mat" mass="0.012"') for c, a, s in _shade_panels()
        )
        feet = "\n".join(
            f'<geom type="sphere" pos="{x:.5f} {y:.5f} {z:.5f}" size="{SHADE_WALL_HALF}" mass="0" group="3" rgba="0 0 0 0"/>'
            for x, y, z in _rim_feet()
        )
        return f"""
<mujoco>
  {materials_mjcf(MATERIALS)}
  {furniture_default_mjcf("lamp", *PART_BITS)}
  <worldbody>
    {fixture_mjcf(*WALL_BITS)}
    <body name="lamp_base" pos="{BASE_NOMINAL[0]} {BASE_NOMINAL[1]} {FOOT_HALF_HEIGHT}" childclass="lamp">
      <freejoint name="lamp_base_free"/>
      {round_foot_mjcf("foot", FOOT_RADIUS, FOOT_HALF_HEIGHT, *FOOT_BITS, 'mass="0.3" material="lamp_wood"')}
      {collar}
      {self.thread.mjcf_body()}
    </body>
    <body name="lamp_bulb" pos="{BULB_NOMINAL[0]} {BULB_NOMINAL[1]} {SCREW_HALF_LENGTH}" childclass="lamp">
      <!-- condim 6: rolling friction, so a dropped bulb lying on its side stops instead of rolling away -->
      <freejoint name="lamp_bulb_free"/>
      <geom name="bulb_screw" type="cylinder" size="{SCREW_RADIUS} {SCREW_HALF_LENGTH}" mass="0.02" material="lamp_metal"/>
      <geom name="bulb_glass" type="cylinder" pos="0 0 {SCREW_HALF_LENGTH + GLASS_HALF_LENGTH}" size="{GLASS_RADIUS} {GLASS_HALF_LENGTH}" mass="0.03" material="glass_mat" friction="1.0 0.01 0.001" condim="6"/>
    </body>
    <body name="lamp_hood" pos="{HOOD_NOMINAL[0]} {HOOD_NOMINAL[1]} {SHADE_HALF_HEIGHT}" childclass="lamp">
      <freejoint name="lamp_hood_free"/>
      {shade}
      {feet}
      <geom name="hood_top" type="cylinder" pos="0 0 {SHADE_HALF_HEIGHT + TOP_PLATE_HALF}" size="{SHADE_OUTER} {TOP_PLATE_HALF}" mass="0.02" material="hood_mat"/>
      <geom name="hood_knob" type="cylinder" pos="0 0 {KNOB_CENTRE}" size="{KNOB_RADIUS} {KNOB_HALF_LENGTH}" mass="0.015" material="lamp_metal" friction="1.0 0.01 0.001"/>
    </body>
  </worldbody>
  <equality>
    {self.thread.mjcf_equality()}
  </equality>
</mujoco>"""

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self.thread.bind(model, data)
        self.base_body, self.bulb_body, self.hood_body = self.part_bodies
        self.bulb_geoms = self.body_geoms(self.bulb_body)
        self.hood_geoms = self.body_geoms(self.hood_body)
        self.knob_geoms = {model.geom("hood_knob").id}

    # ----- initial layout -------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator, randomness: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base xy, bulb xy, hood xy) for a randomisation level (headings are drawn in `reset`).

        low: every part within +-1.5 cm of its nominal spot; med: +-5 cm (and +-45 deg headings);
        high: the base anywhere in the fixture's opening, bulb and hood anywhere reachable outside the
        fixture and the base's pushing corridor, at least 17 cm apart (so the hand reaching down for
        one never lands on the other).
        """
        if randomness in ("low", "med"):
            r = 0.015 if randomness == "low" else 0.05
            return tuple(p + rng.uniform(-r, r, 2) for p in (BASE_NOMINAL, BULB_NOMINAL, HOOD_NOMINAL))
        base = np.array([rng.uniform(0.38, 0.52), rng.uniform(0.02, 0.14)])
        while True:
            bulb = self._sample_outside(rng, margin=GLASS_RADIUS)
            hood = self._sample_outside(rng, margin=SHADE_OUTER)
            if np.linalg.norm(bulb - hood) > 0.17:
                return base, bulb, hood

    @staticmethod
    def _sample_outside(rng: np.random.Generator, margin: float) -> np.ndarray:
        """A reachable spot for a part of radius `margin` beside the fixture, clear of its walls and of
        the base's push corridor (y in [-0.14, 0.30])."""
        left_wall_start = FIXTURE_BACK_X - 0.1
        while True:
            p = np.array([rng.uniform(0.30, 0.70), rng.uniform(-0.38, 0.44)])
            right_side = p[1] < -0.14 - margin
            left_side = p[1] > 0.30 + margin and p[0] < left_wall_start - margin - 0.01
            if (right_side or left_side) and 0.38 < np.linalg.norm(p) < 0.68:
                return p

    def reset(self, rng, randomness) -> None:
        base, bulb, hood = self.sample_layout(rng, randomness)
        yaws = self.draw_yaws(rng, randomness, 3)
        self.place_part("lamp_base", [base[0], base[1], FOOT_HALF_HEIGHT], float(yaws[0]))
        self.place_part("lamp_bulb", [bulb[0], bulb[1], SCREW_HALF_LENGTH + 1e-4], float(yaws[1]))
        self.place_part("lamp_hood", [hood[0], hood[1], SHADE_HALF_HEIGHT + 1e-4], float(yaws[2]))
        self.thread.reset()

    def update(self) -> None:
        self.thread.try_engage()

    # ----- progress and success -------------------------------------------------------------------
    def base_assembled(self) -> bool:
        d = self.data
        pos = d.xpos[self.base_body]
        return bool(
            np.linalg.norm(pos[:2] - ASSEMBLED_BASE_XY) < POSITION_TOLERANCE
            and abs(pos[2] - FOOT_HALF_HEIGHT) < POSITION_TOLERANCE
            and body_axis(d, self.base_body)[2] >= ORIENTATION_COSINE
        )

    def _in_base_frame(self, point: np.ndarray) -> np.ndarray:
        d = self.data
        return d.xmat[self.base_body].reshape(3, 3).T @ (point - d.xpos[self.base_body])

    def _aligned_with_base(self, body: int) -> bool:
        return bool(body_axis(self.data, body) @ body_axis(self.data, self.base_body) >= ORIENTATION_COSINE)

    def bulb_bottom(self) -> np.ndarray:
        d = self.data
        return d.xpos[self.bulb_body] - SCREW_HALF_LENGTH * body_axis(d, self.bulb_body)

    def bulb_assembled(self) -> bool:
        local = self._in_base_frame(self.bulb_bottom())
        seated_z = COLLAR_TOP - self.thread.floor_depth - self.thread.travel
        return bool(
            np.hypot(local[0], local[1]) < 0.005
            and abs(local[2] - seated_z) < 0.003
            and self._aligned_with_base(self.bulb_body)
        )

    def hood_assembled(self) -> bool:
        local = self._in_base_frame(self.data.xpos[self.hood_body])
        return bool(
            np.hypot(local[0], local[1]) < POSITION_TOLERANCE
            and abs(local[2] - HOOD_ON_BASE_Z) < POSITION_TOLERANCE
            and self._aligned_with_base(self.hood_body)
        )

    def assembled_parts(self) -> dict[str, bool]:
        return {"lamp_base": self.base_assembled(), "lamp_bulb": self.bulb_assembled(), "lamp_hood": self.hood_assembled()}

    def bulb_grasped(self) -> bool:
        return self.pads_hold(self.bulb_geoms, float(self.bulb_bottom()[2]))

    def hood_grasped(self) -> bool:
        d = self.data
        rim_z = d.xpos[self.hood_body][2] - SHADE_HALF_HEIGHT * abs(body_axis(d, self.hood_body)[2])
        return self.pads_hold(self.knob_geoms, float(rim_z))

    def released(self) -> bool:
        return self.hand_clear(self.bulb_geoms | self.hood_geoms, 2 * KNOB_RADIUS + 0.005)

    def phase_checks(self):
        return (
            self.base_assembled,
            self.bulb_grasped,
            lambda: self.thread.engaged,
            self.bulb_assembled,
            self.hood_grasped,
            self.hood_assembled,
            lambda: all(self.assembled_parts().values()) and self.released(),
        )
