"""FurnitureBench's `one_leg`: push the square tabletop into the fixture corner, then screw in one leg.

Parts are simple primitives at (approximately) FurnitureBench's square-table sizes: a 16 x 16 x 2 cm
tabletop with four threaded corner holes and 8 cm legs of 25 mm diameter. The U-shaped fixture is
fixed to the table; its inner corner (back wall at x = 0.70 m, right wall at y = -0.10 m) defines the
tabletop's assembled pose. The five phases, each latched in order by the env:

1. push_tabletop: the tabletop sits in the fixture corner (pose check below);
2. grasp_leg:     the leg is lifted (bottom > 15 mm above the table) between both finger pads;
3. insert_leg:    the leg's thread engaged in one of the tabletop's holes (see `ScrewThread`);
4. screw_leg:     the leg is screwed fully in (its seated pose, within 2 mm in depth);
5. release:       both parts assembled and the robot no longer touches the leg, gripper opened.

Assembled pose: tabletop within 1 cm (xy) of the corner pose, upright, heading within acos(0.94) of it
modulo 90 deg (the tabletop is square); leg within 5 mm (xy) of a hole axis, 2 mm of the seated depth,
its axis cosine with the tabletop normal >= 0.94.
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
    wrap_angle,
    yaw_of,
)

TOP_HALF = 0.08  # tabletop half side
TOP_HALF_THICKNESS = 0.01
HOLE_OFFSET = 0.055  # hole axes at (+-, +-) HOLE_OFFSET from the tabletop centre
HOLE_HALF = 0.014  # square collision hole (visual and collision)
BOTTOM_PLATE = 0.002
LEG_RADIUS = 0.0125
LEG_HALF_LENGTH = 0.04

ASSEMBLED_TOP_XY = np.array([FIXTURE_BACK_X - TOP_HALF, FIXTURE_RIGHT_Y + TOP_HALF])
TABLETOP_NOMINAL = np.array([0.46, 0.07])
LEG_NOMINAL = np.array([0.48, -0.22])

HOLE_XY = tuple((sx * HOLE_OFFSET, sy * HOLE_OFFSET) for sx in (1, -1) for sy in (1, -1))


def _tabletop_boxes() -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(centre, half size) of the boxes making a slab with four square through-cuts over a bottom plate."""
    edges = sorted({-TOP_HALF, TOP_HALF} | {s * HOLE_OFFSET + t * HOLE_HALF for s in (1, -1) for t in (1, -1)})
    bands = list(zip(edges[:-1], edges[1:]))
    hole_bands = {i for i, (a, b) in enumerate(bands) if any(a < s * HOLE_OFFSET < b for s in (1, -1))}
    z_lo, z_hi = -TOP_HALF_THICKNESS + BOTTOM_PLATE, TOP_HALF_THICKNESS
    zc, zh = (z_lo + z_hi) / 2, (z_hi - z_lo) / 2
    boxes = [((0.0, 0.0, -TOP_HALF_THICKNESS + BOTTOM_PLATE / 2), (TOP_HALF, TOP_HALF, BOTTOM_PLATE / 2))]
    for j, (y0, y1) in enumerate(bands):
        if j not in hole_bands:
            boxes.append(((0.0, (y0 + y1) / 2, zc), (TOP_HALF, (y1 - y0) / 2, zh)))
            continue
        for i, (x0, x1) in enumerate(bands):
            if i not in hole_bands:
                boxes.append((((x0 + x1) / 2, (y0 + y1) / 2, zc), ((x1 - x0) / 2, (y1 - y0) / 2, zh)))
    return boxes


# The parts' plain-colour materials: name -> rgba.
MATERIALS = {
    "furniture_wood": "0.85 0.75 0.6 1",
    "leg_mat": "0.75 0.62 0.45 1",
}


class OneLegTask(AssemblyTask):
    name = "one_leg"
    description = "Push the square tabletop into the corner of the fixture, then insert a leg into a hole and screw it in."
    max_episode_steps = 700
    part_names = ("square_table_top", "square_table_leg")
    axisymmetric_parts = ("square_table_leg",)
    phase_names = ("push_tabletop", "grasp_leg", "insert_leg", "screw_leg", "release")

    def __init__(self):
        super().__init__()
        self.threads = [
            ScrewThread(
                name=f"hole{i}",
                host="square_table_top",
                part="square_table_leg",
                pos=(x, y, TOP_HALF_THICKNESS),
                part_half_length=LEG_HALF_LENGTH,
                hole_half_width=HOLE_HALF,
            )
            for i, (x, y) in enumerate(HOLE_XY)
        ]

    def mjcf(self) -> str:
        boxes = "\n".join(
            f'<geom type="box" pos="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}" size="{s[0]:.4f} {s[1]:.4f} {s[2]:.4f}" material="furniture_wood"/>'
            for c, s in _tabletop_boxes()
        )
        followers = "\n".join(t.mjcf_body() for t in self.threads)
        equalities = "\n".join(t.mjcf_equality() for t in self.threads)
        # Collision bits: 1 parts and table, 2 robot, 4 fixture vs the tabletop's outline box (so the
        # fixture touches one box instead of every slab box: far fewer contacts), 8 fixture vs the leg.
        # Sparse constraint Jacobians: measured ~9% less physics time than dense in this scene (few contacts;
        # the four threads' followers add 8 DOFs that most constraint rows do not touch).
        return f"""
<mujoco>
  <option jacobian="sparse"/>
  {materials_mjcf(MATERIALS)}
  {furniture_default_mjcf("furniture", contype=1, conaffinity=3)}
  <worldbody>
    {fixture_mjcf(contype=12, conaffinity=6)}
    <body name="square_table_top" pos="{TABLETOP_NOMINAL[0]} {TABLETOP_NOMINAL[1]} {TOP_HALF_THICKNESS}" childclass="furniture">
      <freejoint name="square_table_top_free"/>
      <inertial pos="0 0 0" mass="0.25" diaginertia="5.4e-4 5.4e-4 1.07e-3"/>
      {boxes}
      <geom name="tabletop_outline" type="box" size="{TOP_HALF} {TOP_HALF} {TOP_HALF_THICKNESS}" contype="4" conaffinity="4" group="3" rgba="0 0 0 0" mass="0"/>
      {followers}
    </body>
    <body name="square_table_leg" pos="{LEG_NOMINAL[0]} {LEG_NOMINAL[1]} {LEG_HALF_LENGTH}" childclass="furniture">
      <freejoint name="square_table_leg_free"/>
      <geom name="leg" type="cylinder" size="{LEG_RADIUS} {LEG_HALF_LENGTH}" mass="0.05" material="leg_mat" friction="1.0 0.01 0.002" condim="6" contype="9" conaffinity="11"/>
    </body>
  </worldbody>
  <equality>
    {equalities}
  </equality>
</mujoco>"""

    def bind(self, model, data) -> None:
        super().bind(model, data)
        for t in self.threads:
            t.bind(model, data)
        self.top_body, self.leg_body = self.part_bodies
        self._follower_bodies = np.array([t.follower_body for t in self.threads])
        self.leg_geoms = self.body_geoms(self.leg_body)

    # ----- initial layout -------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator, randomness: str) -> tuple[np.ndarray, float, np.ndarray]:
        """(tabletop xy, tabletop yaw, leg xy) for a randomisation level.

        low: both parts within +-1.5 cm of their nominal spots; med: +-5 cm and tabletop yaw +-45 deg;
        high: tabletop anywhere in the fixture's opening with any heading, leg anywhere reachable
        outside the fixture and the tabletop's pushing corridor.
        """
        if randomness == "low":
            return (
                TABLETOP_NOMINAL + rng.uniform(-0.015, 0.015, 2),
                0.0,
                LEG_NOMINAL + rng.uniform(-0.015, 0.015, 2),
            )
        if randomness == "med":
            return (
                TABLETOP_NOMINAL + rng.uniform(-0.05, 0.05, 2),
                float(rng.uniform(-np.pi / 4, np.pi / 4)),
                LEG_NOMINAL + rng.uniform(-0.05, 0.05, 2),
            )
        top = np.array([rng.uniform(0.42, 0.52), rng.uniform(0.02, 0.14)])
        yaw = float(rng.uniform(-np.pi, np.pi))
        while True:
            # beside the fixture on either side, clear of its walls and of the tabletop's pushing corridor
            if rng.uniform() < 0.7:
                leg = np.array([rng.uniform(0.30, 0.70), rng.uniform(-0.36, -0.14)])
            else:
                leg = np.array([rng.uniform(0.30, 0.56), rng.uniform(0.36, 0.44)])
            if 0.38 < np.linalg.norm(leg) < 0.72:
                return top, yaw, leg

    def reset(self, rng, randomness) -> None:
        top, yaw, leg = self.sample_layout(rng, randomness)
        self.place_part("square_table_top", [top[0], top[1], TOP_HALF_THICKNESS], yaw)
        self.place_part("square_table_leg", [leg[0], leg[1], LEG_HALF_LENGTH + 1e-4], float(rng.uniform(-np.pi, np.pi)))
        for t in self.threads:
            t.reset()

    def update(self) -> None:
        if any(t.engaged for t in self.threads):
            return
        d = self.data
        bottom = d.xpos[self.leg_body] - LEG_HALF_LENGTH * d.xmat[self.leg_body][2::3]
        # only the hole nearest the leg's bottom can engage
        gap = d.xpos[self._follower_bodies, :2] - bottom[:2]
        self.threads[int(np.argmin((gap * gap).sum(axis=1)))].try_engage()

    # ----- progress and success -------------------------------------------------------------------
    @property
    def engaged_thread(self) -> ScrewThread | None:
        return next((t for t in self.threads if t.engaged), None)

    def tabletop_assembled(self) -> bool:
        d = self.data
        pos = d.xpos[self.top_body]
        upright = body_axis(d, self.top_body)[2] >= ORIENTATION_COSINE
        heading_error = wrap_angle(yaw_of(d.xquat[self.top_body]), np.pi / 2)
        return bool(
            np.linalg.norm(pos[:2] - ASSEMBLED_TOP_XY) < POSITION_TOLERANCE
            and abs(pos[2] - TOP_HALF_THICKNESS) < POSITION_TOLERANCE
            and upright
            and np.cos(heading_error) >= ORIENTATION_COSINE
        )

    def leg_assembled(self) -> bool:
        d = self.data
        rot = d.xmat[self.top_body].reshape(3, 3)
        leg_axis = body_axis(d, self.leg_body)
        bottom = d.xpos[self.leg_body] - LEG_HALF_LENGTH * leg_axis
        local = rot.T @ (bottom - d.xpos[self.top_body])
        seated_z = TOP_HALF_THICKNESS - self.threads[0].floor_depth - self.threads[0].travel
        xy_error = min(np.hypot(local[0] - x, local[1] - y) for x, y in HOLE_XY)
        return bool(xy_error < 0.005 and abs(local[2] - seated_z) < 0.002 and leg_axis @ rot[:, 2] >= ORIENTATION_COSINE)

    def assembled_parts(self) -> dict[str, bool]:
        return {"square_table_top": self.tabletop_assembled(), "square_table_leg": self.leg_assembled()}

    def leg_grasped(self) -> bool:
        d = self.data
        bottom_z = d.xpos[self.leg_body][2] - LEG_HALF_LENGTH * abs(body_axis(d, self.leg_body)[2])
        return self.pads_hold(self.leg_geoms, float(bottom_z))

    def phase_checks(self):
        return (
            self.tabletop_assembled,
            self.leg_grasped,
            lambda: self.engaged_thread is not None,
            self.leg_assembled,
            lambda: all(self.assembled_parts().values()) and self.hand_clear(self.leg_geoms, 2 * LEG_RADIUS + 0.005),
        )
