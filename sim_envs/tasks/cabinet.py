"""FurnitureBench's `cabinet`: two sliding doors into their rails, a 90-degree flip, a screwed-on top.

Parts are simple primitives at (approximately) FurnitureBench's cabinet sizes, in the body's own frame
(x: back, y: the cabinet's left, z: up, as it stands when assembled):
  - cabinet_body: a 7 x 14 x 10 cm box (depth x width x height) with a threaded hole in the centre of its
    top face (a `ScrewThread`) and two rail lips along the top and bottom edges of its front face;
  - cabinet_door_left, cabinet_door_right: 8 mm thick panels (6.8 x 8.8 cm) that slide along the front
    face between the lips, through one entrance at the right end (y = -7 cm). The left door goes in
    first and slides to the far end, the right door follows into the right half;
  - cabinet_top: a 6.4 x 13.6 x 1 cm plate with a threaded peg underneath.
The doors and the top are presented in stands (fixtures on the table, each placed by the randomisation);
the body starts lying on its left side (rails vertical, their entrance up, top face towards the fixture's
back wall). The U-shaped fixture is one_leg's.

Rails (`Rail`) work the way `ScrewThread` does: a follower inside the body slides along the rail; a
door whose leading edge sits at the entrance, aligned with the track, engages (a weld to the follower),
so from then on it can only slide along the rail. Once it reaches its home position at the end of its
travel, a latch holds it there (a snap-fit), so the doors stay put when the body is flipped.

The flip is physical: pushed from behind near its upper edge (the robot reaches over the low back wall),
the body tips over its front lower edge by 90 degrees and lands upright, doors and all, the rails now
horizontal. The eleven phases, each latched in order by the env:

1. push_body:          the body, lying on its side, sits in the fixture corner (pose check below);
2. grasp_left_door:    the left door is lifted out of its stand (bottom > 15 mm above the stand) between
                       both finger pads;
3. insert_left_door:   the left door engaged in the rail;
4. slide_left_door:    the left door slid home and latched;
5-7.                   the same for the right door;
8. flip_body:          the body stands upright (top face up; it has been tipped by 90 degrees);
9. grasp_top:          the top is lifted off its stand (plate > 15 mm above it) between both pads;
10. insert_top:        the top's thread engaged in the body's hole;
11. screw_top:         the top is screwed in by a full turn: seated and lined up with the body (below).

Assembled pose (POSITION_TOLERANCE / ORIENTATION_COSINE of tasks.base): body upright in the fixture
corner (within 1 cm, front facing the open side of the fixture, heading cosine >= 0.94); each door
latched in its rail within 2 mm of its home pose in the body frame; top within 5 mm (xy) of the hole
axis, 2 mm of its seated depth, axis cosine with the body's up >= 0.94 and heading cosine >= 0.94 with
the body's (modulo 180 degrees: the plate is symmetric).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from sim_envs.tasks.base import (
    FIXTURE_BACK_X,
    FIXTURE_RIGHT_Y,
    ORIENTATION_COSINE,
    POSITION_TOLERANCE,
    AssemblyTask,
    ScrewThread,
    fixture_mjcf,
    furniture_default_mjcf,
    materials_mjcf,
    wrap_angle,
)

# ----- body (frame at the centre of its main box) -------------------------------------------------
BODY_HALF = np.array([0.035, 0.07, 0.05])  # depth, width, height
HOLE_HALF = 0.014  # square threaded hole in the top face
HOLE_DEPTH = 0.02
LIP_HALF_HEIGHT = 0.0025
LIP_DEPTH = 0.011  # how far the lips stand out of the front face
DOOR_GAP = 0.001  # clearance between a door and the front face, and between a door and each lip
# The invisible outline box the body touches the table and the walls with: it spans the lips too, so a
# door's weight acts inside the body's footprint.
OUTLINE_CENTRE = np.array([-LIP_DEPTH / 2, 0.0, 0.0])
OUTLINE_HALF = np.array([BODY_HALF[0] + LIP_DEPTH / 2, BODY_HALF[1], BODY_HALF[2]])

# ----- doors (frame at the panel's centre; installed, its axes are the body's) -----------------------
DOOR_HALF = np.array([0.004, 0.034, BODY_HALF[2] - 2 * LIP_HALF_HEIGHT - DOOR_GAP])
TRACK_X = -BODY_HALF[0] - DOOR_GAP - DOOR_HALF[0]  # door centre plane, body frame
ENTRANCE = np.array([TRACK_X, -BODY_HALF[1], 0.0])  # leading-edge centre of a door as it enters the rail
# Leading edge of each door at home (a 1 mm gap to the far end and between the doors).
DOOR_HOME_LEAD = {"cabinet_door_left": BODY_HALF[1] - 0.0005, "cabinet_door_right": -0.0005}

# ----- top (frame at the plate's centre) ------------------------------------------------------------
TOP_HALF = np.array([0.032, 0.068, 0.005])
PEG_RADIUS = 0.0125
PEG_HALF_LENGTH = 0.008  # seated, the plate rests 2 mm above the body: the fingers holding it clear the body
TOP_TO_PEG_END = TOP_HALF[2] + 2 * PEG_HALF_LENGTH
THREAD_PITCH = 0.008
# The top is home after one full turn (it then lines up with the body again); the thread runs on for
# another 1.5 mm so its end stop never fights the turn (the hand's press squeezes the helix a little).
THREAD_TRAVEL = THREAD_PITCH + 0.0015
THREAD_FLOOR_DEPTH = 0.006  # the peg's end meets the thread's floor this far below the body's top face
TOP_SEATED_DEPTH = THREAD_FLOOR_DEPTH + THREAD_PITCH

# ----- stands (fixtures the doors and the top are presented in) --------------------------------------
STAND_BASE = 0.003  # floor thickness under a door's slot
DOOR_SLOT_HALF = np.array([DOOR_HALF[0] + 0.0005, DOOR_HALF[2] + 0.002])  # slot half width / length
DOOR_SLOT_DEPTH = 0.012
DOOR_STAND_HALF = np.array([0.015, DOOR_SLOT_HALF[1] + 0.006])  # across / along the slot
TOP_STAND_HALF = 0.025
TOP_STAND_HEIGHT = 0.03
TOP_STAND_HOLE = 0.015

# ----- fixture poses --------------------------------------------------------------------------------
# The body lying on its right side: its axes in world (columns x, y, z) at heading 0 -- back towards the
# fixture's right wall, left side down, top towards the back wall. Doors stand in their stands the same way.
LYING = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# Upright, assembled: front facing the open (+y) side of the fixture, left side towards the back wall.
UPRIGHT = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
CORNER_LYING = np.array([FIXTURE_BACK_X - BODY_HALF[2], FIXTURE_RIGHT_Y + BODY_HALF[0], BODY_HALF[1]])
CORNER_UPRIGHT = np.array([FIXTURE_BACK_X - BODY_HALF[1], FIXTURE_RIGHT_Y + BODY_HALF[0], BODY_HALF[2]])

BODY_NOMINAL = np.array([0.565, 0.12])
DOOR_STAND_NOMINAL = {"cabinet_door_left": np.array([0.38, -0.25]), "cabinet_door_right": np.array([0.55, -0.25])}
TOP_STAND_NOMINAL = np.array([0.36, 0.30])

# Collision bits (contype, conaffinity). Scene: table (1, 3), robot (2, 1).
WALL_BITS = (4, 6)  # fixture walls: robot, the body's outline, doors and top
BODY_BITS = (8, 18)  # the body's boxes: robot, doors and top -- not the table, not the walls
OUTLINE_BITS = (4, 1)  # the body's invisible outline box: the table and the walls only (few contacts)
PART_BITS = (18, 18)  # doors and top: table, robot, walls, the body's boxes, each other, the stands
STAND_BITS = (32, 18)  # stands: robot, doors and top
SEAT_BITS = (64, 0)  # the top stand's seat: the top's plate only


def _mat2quat(mat: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, float).reshape(-1))
    return q


def _yaw_mat(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box(name: str, c, s, extra: str = "") -> str:
    n = f'name="{name}" ' if name else ""
    return f'<geom {n}type="box" pos="{c[0]:.5f} {c[1]:.5f} {c[2]:.5f}" size="{s[0]:.5f} {s[1]:.5f} {s[2]:.5f}" {extra}/>'


@dataclass
class Rail:
    """A straight rail: once engaged, the part can only slide along it, and it latches at home.

    A follower body (child of `host`) on a slide joint along the host's y axis carries the part. When
    the part's leading edge is at the `entrance` (a point of the host frame) -- within `max_offset`
    across the rail and `entry_window` along it -- with the part's axes within `max_tilt` of the host's
    (or turned 180 degrees about the rail axis: the panels are symmetric), the rail engages: the follower
    is put where the part's leading edge is and an initially inactive weld ties the part to it. The slide
    joint's range ends at `travel`, the part's home; there an initially inactive joint equality (the
    latch, a snap-fit) holds it. Slide damping makes the rail a viscous groove.
    """

    name: str
    host: str
    part: str
    entrance: tuple[float, float, float]
    lead: float  # from the part's origin to its leading edge, along its local +y (the rail axis)
    travel: float
    max_offset: float = 0.004
    entry_window: tuple[float, float] = (-0.002, 0.008)
    max_tilt: float = np.deg2rad(6.0)
    damping: float = 2.0
    # Near-hard impedance, as ScrewThread's: with MuJoCo's default the weld is a soft spring.
    solimp: tuple[float, ...] = ScrewThread.solimp

    @property
    def follower(self) -> str:
        return f"{self.name}_follower"

    def mjcf_body(self) -> str:
        x, y, z = self.entrance
        return f"""
        <body name="{self.follower}" pos="{x} {y} {z}">
          <inertial pos="0 0 0" mass="0.005" diaginertia="1e-6 1e-6 1e-6"/>
          <joint name="{self.name}_slide" type="slide" axis="0 1 0" range="0 {self.travel}" armature="0.01" damping="{self.damping}"/>
        </body>"""

    def mjcf_equality(self) -> str:
        imp = " ".join(map(str, self.solimp))
        return f"""
        <weld name="{self.name}_engage" body1="{self.follower}" body2="{self.part}" active="false" solref="0.004 1" solimp="{imp}"/>
        <joint name="{self.name}_latch" joint1="{self.name}_slide" polycoef="{self.travel} 0 0 0 0" active="false" solref="0.004 1" solimp="{imp}"/>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.model, self.data = model, data
        self.host_body = model.body(self.host).id
        self.part_body = model.body(self.part).id
        self.weld = model.equality(f"{self.name}_engage").id
        self.latch = model.equality(f"{self.name}_latch").id
        joint = model.joint(f"{self.name}_slide").id
        self.slide_qpos, self.slide_dof = model.jnt_qposadr[joint], model.jnt_dofadr[joint]

    def reset(self) -> None:
        self.data.eq_active[self.weld] = 0
        self.data.eq_active[self.latch] = 0

    @property
    def engaged(self) -> bool:
        return bool(self.data.eq_active[self.weld])

    @property
    def latched(self) -> bool:
        return bool(self.data.eq_active[self.latch])

    @property
    def position(self) -> float:
        """How far along the rail the part has slid since it engaged (m, 0 .. travel)."""
        return float(self.data.qpos[self.slide_qpos])

    def part_in_rail_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """The part's leading-edge centre relative to the entrance, and its rotation, in the host frame."""
        d = self.data
        h_rot = d.xmat[self.host_body].reshape(3, 3)
        p_rot = d.xmat[self.part_body].reshape(3, 3)
        lead = d.xpos[self.part_body] + self.lead * p_rot[:, 1]
        return h_rot.T @ (lead - d.xpos[self.host_body]) - np.asarray(self.entrance), h_rot.T @ p_rot

    def try_engage(self) -> bool:
        """Engage the rail if the part's leading edge sits aligned at the entrance. Returns engaged."""
        if self.engaged:
            return True
        local, rel = self.part_in_rail_frame()
        cos_tilt = np.cos(self.max_tilt)
        aligned = rel[1, 1] > cos_tilt and abs(rel[0, 0]) > cos_tilt
        across = max(abs(local[0]), abs(local[2]))
        if aligned and across < self.max_offset and self.entry_window[0] < local[1] < self.entry_window[1]:
            d, m = self.data, self.model
            d.qpos[self.slide_qpos] = np.clip(local[1], 0.0, self.travel)
            d.qvel[self.slide_dof] = 0.0
            # Centred in the track, axes along the host's (or turned about the rail axis).
            flipped = rel[0, 0] < 0
            m.eq_data[self.weld, 0:3] = 0.0
            m.eq_data[self.weld, 3:6] = [0.0, -self.lead, 0.0]
            m.eq_data[self.weld, 6:10] = [0.0, 0.0, 1.0, 0.0] if flipped else [1.0, 0.0, 0.0, 0.0]
            d.eq_active[self.weld] = 1
        return self.engaged

    def try_latch(self) -> bool:
        """Latch the part at home once it is within 1 mm of the end of its travel. Returns latched."""
        if self.engaged and not self.latched and self.position > self.travel - 0.001:
            self.data.eq_active[self.latch] = 1
        return self.latched


# The parts' plain-colour materials: name -> rgba.
MATERIALS = {
    "cabinet_wood": "0.82 0.72 0.56 1",
    "door_mat": "0.62 0.48 0.34 1",
    "top_mat": "0.72 0.58 0.42 1",
    "rail_mat": "0.55 0.55 0.6 1",
    "stand_mat": "0.35 0.4 0.5 1",
}


class CabinetTask(AssemblyTask):
    name = "cabinet"
    description = (
        "Push the cabinet body into the corner of the fixture, slide the left and then the right door into "
        "its rails, flip the body upright, then insert the top and screw it on."
    )
    max_episode_steps = 1500
    part_names = ("cabinet_body", "cabinet_door_left", "cabinet_door_right", "cabinet_top")
    door_names = ("cabinet_door_left", "cabinet_door_right")
    phase_names = (
        "push_body",
        "grasp_left_door",
        "insert_left_door",
        "slide_left_door",
        "grasp_right_door",
        "insert_right_door",
        "slide_right_door",
        "flip_body",
        "grasp_top",
        "insert_top",
        "screw_top",
    )

    def __init__(self):
        super().__init__()
        self.rails = {
            door: Rail(
                name=f"rail_{door.rsplit('_', 1)[1]}",
                host="cabinet_body",
                part=door,
                entrance=tuple(ENTRANCE),
                lead=DOOR_HALF[1],
                travel=float(DOOR_HOME_LEAD[door] - ENTRANCE[1]),
            )
            for door in self.door_names
        }
        self.thread = ScrewThread(
            name="top_hole",
            host="cabinet_body",
            part="cabinet_top",
            pos=(0.0, 0.0, BODY_HALF[2]),
            part_half_length=TOP_TO_PEG_END,
            hole_half_width=HOLE_HALF,
            floor_depth=THREAD_FLOOR_DEPTH,
            travel=THREAD_TRAVEL,
            pitch=THREAD_PITCH,
        )

    # ----- model ------------------------------------------------------------------------------------
    def _body_geoms(self) -> str:
        bx, by, bz = BODY_HALF
        z_lo, z_hi = bz - HOLE_DEPTH, bz
        zc, zh = (z_lo + z_hi) / 2, (z_hi - z_lo) / 2
        main_h = (2 * bz - HOLE_DEPTH) / 2
        band = (by - HOLE_HALF) / 2
        boxes = [
            ((0.0, 0.0, -bz + main_h), (bx, by, main_h)),
            ((0.0, HOLE_HALF + band, zc), (bx, band, zh)),
            ((0.0, -HOLE_HALF - band, zc), (bx, band, zh)),
            (((bx + HOLE_HALF) / 2, 0.0, zc), ((bx - HOLE_HALF) / 2, HOLE_HALF, zh)),
            ((-(bx + HOLE_HALF) / 2, 0.0, zc), ((bx - HOLE_HALF) / 2, HOLE_HALF, zh)),
        ]
        out = [_box("", c, s, 'class="cabinet_body" material="cabinet_wood" mass="0.05"') for c, s in boxes]
        lip_x = -bx - LIP_DEPTH / 2
        for side, sz in (("upper", 1), ("lower", -1)):
            c = (lip_x, 0.0, sz * (bz - LIP_HALF_HEIGHT))
            out.append(_box(f"cabinet_lip_{side}", c, (LIP_DEPTH / 2, by, LIP_HALF_HEIGHT), 'class="cabinet_body" material="rail_mat" mass="0.01"'))
        out.append(
            _box(
                "cabinet_outline",
                OUTLINE_CENTRE,
                OUTLINE_HALF,
                f'contype="{OUTLINE_BITS[0]}" conaffinity="{OUTLINE_BITS[1]}" group="3" rgba="0 0 0 0" mass="0"',
            )
        )
        return "\n".join(out)

    @staticmethod
    def _door_stand_geoms() -> str:
        (sa, sl), (wa, wl) = DOOR_SLOT_HALF, DOOR_STAND_HALF
        top = STAND_BASE + DOOR_SLOT_DEPTH
        zc, zh = (STAND_BASE + top) / 2, DOOR_SLOT_DEPTH / 2
        # The slot runs along the stand's local x (the door's height), across its local y (its thickness).
        boxes = [
            ((0.0, 0.0, STAND_BASE / 2), (wl, wa, STAND_BASE / 2)),
            ((0.0, (sa + wa) / 2, zc), (wl, (wa - sa) / 2, zh)),
            ((0.0, -(sa + wa) / 2, zc), (wl, (wa - sa) / 2, zh)),
            (((sl + wl) / 2, 0.0, zc), ((wl - sl) / 2, sa, zh)),
            ((-(sl + wl) / 2, 0.0, zc), ((wl - sl) / 2, sa, zh)),
        ]
        return "\n".join(_box("", c, s, 'material="stand_mat"') for c, s in boxes)

    @staticmethod
    def _top_stand_geoms() -> str:
        """A block with a hole for the top's peg (visual) and a flat seat the plate rests on (collision):
        the peg never touches the hole's walls, and one seat box makes 4 contacts instead of 16."""
        w, h, hole = TOP_STAND_HALF, TOP_STAND_HEIGHT, TOP_STAND_HOLE
        band = (w - hole) / 2
        visual = 'material="stand_mat" contype="0" conaffinity="0"'
        boxes = [
            ((0.0, hole + band, h / 2), (w, band, h / 2)),
            ((0.0, -hole - band, h / 2), (w, band, h / 2)),
            ((hole + band, 0.0, h / 2), (band, hole, h / 2)),
            ((-hole - band, 0.0, h / 2), (band, hole, h / 2)),
        ]
        seat = _box("top_stand_seat", (0.0, 0.0, h - 0.0025), (w, w, 0.0025),
                    f'contype="{SEAT_BITS[0]}" conaffinity="{SEAT_BITS[1]}" group="3" rgba="0 0 0 0"')
        return "\n".join([*(_box("", c, s, visual) for c, s in boxes), seat])

    def mjcf(self) -> str:
        lying = " ".join(f"{v:.6f}" for v in _mat2quat(LYING))
        rails = "\n".join(r.mjcf_body() for r in self.rails.values())
        equalities = "\n".join(r.mjcf_equality() for r in self.rails.values()) + self.thread.mjcf_equality()
        doors = "\n".join(
            f"""
    <body name="{door}" pos="{DOOR_STAND_NOMINAL[door][0]} {DOOR_STAND_NOMINAL[door][1]} {STAND_BASE + DOOR_HALF[1]}" quat="{lying}" childclass="cabinet">
      <freejoint name="{door}_free"/>
      <geom name="{door}_panel" type="box" size="{DOOR_HALF[0]} {DOOR_HALF[1]} {DOOR_HALF[2]}" mass="0.04" material="door_mat"/>
      <geom type="box" pos="{-DOOR_HALF[0] - 0.001} {-DOOR_HALF[1] + 0.008} 0" size="0.001 0.003 0.02" material="rail_mat" contype="0" conaffinity="0" mass="0"/>
    </body>"""
            for door in self.door_names
        )
        stands = "\n".join(
            f"""
    <body name="{door}_stand" mocap="true" pos="{DOOR_STAND_NOMINAL[door][0]} {DOOR_STAND_NOMINAL[door][1]} 0" childclass="cabinet_stand">
      {self._door_stand_geoms()}
    </body>"""
            for door in self.door_names
        )
        return f"""
<mujoco>
  {materials_mjcf(MATERIALS)}
  {furniture_default_mjcf("cabinet", *PART_BITS)}
  {furniture_default_mjcf("cabinet_body", *BODY_BITS)}
  {furniture_default_mjcf("cabinet_stand", *STAND_BITS)}
  <worldbody>
    {fixture_mjcf(*WALL_BITS)}
    <body name="cabinet_body" pos="{BODY_NOMINAL[0]} {BODY_NOMINAL[1]} {BODY_HALF[1]}" quat="{lying}" childclass="cabinet">
      <freejoint name="cabinet_body_free"/>
      {self._body_geoms()}
      {rails}
      {self.thread.mjcf_body()}
    </body>
    {doors}
    <body name="cabinet_top" pos="{TOP_STAND_NOMINAL[0]} {TOP_STAND_NOMINAL[1]} {TOP_STAND_HEIGHT + TOP_HALF[2]}" childclass="cabinet">
      <freejoint name="cabinet_top_free"/>
      <geom name="top_plate" type="box" size="{TOP_HALF[0]} {TOP_HALF[1]} {TOP_HALF[2]}" mass="0.05" material="top_mat" conaffinity="{PART_BITS[1] | SEAT_BITS[0]}"/>
      <geom name="top_peg" type="cylinder" pos="0 0 {-TOP_HALF[2] - PEG_HALF_LENGTH}" size="{PEG_RADIUS} {PEG_HALF_LENGTH}" mass="0.005" material="rail_mat" friction="1.0 0.01 0.002" condim="6"/>
    </body>
    {stands}
    <body name="cabinet_top_stand" mocap="true" pos="{TOP_STAND_NOMINAL[0]} {TOP_STAND_NOMINAL[1]} 0" childclass="cabinet_stand">
      {self._top_stand_geoms()}
    </body>
  </worldbody>
  <equality>
    {equalities}
  </equality>
</mujoco>"""

    def bind(self, model, data) -> None:
        super().bind(model, data)
        for rail in self.rails.values():
            rail.bind(model, data)
        self.thread.bind(model, data)
        self.body_body, self.left_body, self.right_body, self.top_body = self.part_bodies
        self.door_bodies = {door: model.body(door).id for door in self.door_names}
        self.part_geoms = {name: self.body_geoms(b) for name, b in zip(self.part_names, self.part_bodies)}
        self.stand_mocap = {
            name: int(model.body_mocapid[model.body(f"{name}_stand").id]) for name in (*self.door_names, "cabinet_top")
        }

    # ----- initial layout -------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator, randomness: str) -> dict[str, tuple[np.ndarray, float]]:
        """(xy, heading) of the body and of the three stands (keyed by the part they hold).

        low: within +-1.5 cm of their nominal spots, headings 0; med: +-5 cm and headings +-45 deg;
        high: the body anywhere in the fixture's opening (heading +-45 deg: pushed into the corner it
        squares up on its nearest face, and only one face is the right one), the stands anywhere
        reachable outside the fixture and the body's pushing corridor, any heading, at least 17 cm apart.
        """
        if randomness in ("low", "med"):
            r, yaw = (0.015, 0.0) if randomness == "low" else (0.05, np.pi / 4)
            nominal = {"cabinet_body": BODY_NOMINAL, **DOOR_STAND_NOMINAL, "cabinet_top": TOP_STAND_NOMINAL}
            return {
                name: (p + rng.uniform(-r, r, 2), float(rng.uniform(-yaw, yaw)) if yaw else 0.0)
                for name, p in nominal.items()
            }
        layout = {"cabinet_body": (np.array([rng.uniform(0.52, 0.61), rng.uniform(0.06, 0.20)]), float(rng.uniform(-np.pi / 4, np.pi / 4)))}
        while True:
            spots = [self._sample_outside(rng) for _ in range(3)]
            if all(np.linalg.norm(a - b) > 0.17 for i, a in enumerate(spots) for b in spots[i + 1 :]):
                break
        for name, p in zip((*self.door_names, "cabinet_top"), spots):
            layout[name] = (p, float(rng.uniform(-np.pi / 2, np.pi / 2)))
        return layout

    @staticmethod
    def _sample_outside(rng: np.random.Generator) -> np.ndarray:
        """A reachable spot for a stand beside the fixture, clear of its walls and of the body's push
        corridor (y in [-0.15, 0.30])."""
        margin = 0.06
        while True:
            p = np.array([rng.uniform(0.30, 0.66), rng.uniform(-0.40, 0.44)])
            right_side = p[1] < -0.15 - margin
            left_side = p[1] > 0.30 + margin and p[0] < FIXTURE_BACK_X - 0.1 - margin
            if (right_side or left_side) and 0.40 < np.linalg.norm(p) < 0.68:
                return p

    def reset(self, rng, randomness) -> None:
        layout = self.sample_layout(rng, randomness)
        xy, yaw = layout["cabinet_body"]
        self._place(self.part_names.index("cabinet_body"), [xy[0], xy[1], BODY_HALF[1] + 1e-4], _yaw_mat(yaw) @ LYING)
        for door in self.door_names:
            xy, yaw = layout[door]
            self._set_stand(door, xy, yaw)
            lift = STAND_BASE + DOOR_HALF[1] + 1e-4
            self._place(self.part_names.index(door), [xy[0], xy[1], lift], _yaw_mat(yaw) @ LYING)
        xy, yaw = layout["cabinet_top"]
        self._set_stand("cabinet_top", xy, yaw)
        self._place(self.part_names.index("cabinet_top"), [xy[0], xy[1], TOP_STAND_HEIGHT + TOP_HALF[2] + 1e-4], _yaw_mat(yaw))
        for rail in self.rails.values():
            rail.reset()
        self.thread.reset()

    def _place(self, index: int, pos, rot: np.ndarray) -> None:
        adr = self.part_qpos[index]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = _mat2quat(rot)
        self.data.qvel[self.part_dof[index] : self.part_dof[index] + 6] = 0.0

    def _set_stand(self, part: str, xy: np.ndarray, yaw: float) -> None:
        i = self.stand_mocap[part]
        self.data.mocap_pos[i] = [xy[0], xy[1], 0.0]
        self.data.mocap_quat[i] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]

    def update(self) -> None:
        for door in self.door_names:
            rail = self.rails[door]
            if rail.try_engage():
                rail.try_latch()
        self.thread.try_engage()

    # ----- geometry helpers -----------------------------------------------------------------------
    def body_rot(self) -> np.ndarray:
        return self.data.xmat[self.body_body].reshape(3, 3)

    def to_body_frame(self, point: np.ndarray) -> np.ndarray:
        return self.body_rot().T @ (point - self.data.xpos[self.body_body])

    def _lowest_z(self, body: int, half: np.ndarray, offset=(0.0, 0.0, 0.0)) -> float:
        """Lowest world z of a box of half sizes `half` centred at `offset` in `body`'s frame."""
        rot = self.data.xmat[body].reshape(3, 3)
        centre = self.data.xpos[body] + rot @ np.asarray(offset)
        return float(centre[2] - np.abs(rot[2]) @ half)

    def stand_top_z(self, part: str) -> float:
        return STAND_BASE + DOOR_SLOT_DEPTH if part in self.door_names else TOP_STAND_HEIGHT

    # ----- progress and success -------------------------------------------------------------------
    def _body_pose_near(self, centre: np.ndarray, rot: np.ndarray) -> bool:
        d = self.data
        r = self.body_rot()
        return bool(
            np.linalg.norm(d.xpos[self.body_body][:2] - centre[:2]) < POSITION_TOLERANCE
            and abs(d.xpos[self.body_body][2] - centre[2]) < POSITION_TOLERANCE
            and r[:, 1] @ rot[:, 1] >= ORIENTATION_COSINE
            and r[:, 2] @ rot[:, 2] >= ORIENTATION_COSINE
        )

    def body_in_corner_lying(self) -> bool:
        return self._body_pose_near(CORNER_LYING, LYING)

    def body_upright(self) -> bool:
        return bool(self.body_rot()[2, 2] >= ORIENTATION_COSINE)

    def body_assembled(self) -> bool:
        return self._body_pose_near(CORNER_UPRIGHT, UPRIGHT)

    def door_home(self, door: str) -> bool:
        """Latched in its rail, within 2 mm of its home pose in the body frame."""
        rail = self.rails[door]
        if not rail.latched:
            return False
        local, rel = rail.part_in_rail_frame()
        home = np.array([0.0, rail.travel, 0.0])
        return bool(np.linalg.norm(local - home) < 0.002 and rel[1, 1] >= ORIENTATION_COSINE and abs(rel[0, 0]) >= ORIENTATION_COSINE)

    def top_peg_end(self) -> np.ndarray:
        d = self.data
        return d.xpos[self.top_body] - TOP_TO_PEG_END * d.xmat[self.top_body].reshape(3, 3)[:, 2]

    def top_heading_error(self) -> float:
        """The top's heading relative to the body's, modulo 180 degrees (rad, 0 .. pi/2)."""
        rel = self.body_rot().T @ self.data.xmat[self.top_body].reshape(3, 3)
        return abs(wrap_angle(float(np.arctan2(rel[1, 0], rel[0, 0])), np.pi))

    def top_assembled(self) -> bool:
        local = self.to_body_frame(self.top_peg_end())
        seated_z = BODY_HALF[2] - TOP_SEATED_DEPTH
        up = self.data.xmat[self.top_body].reshape(3, 3)[:, 2] @ self.body_rot()[:, 2]
        return bool(
            self.thread.engaged
            and np.hypot(local[0], local[1]) < 0.005
            and abs(local[2] - seated_z) < 0.002
            and up >= ORIENTATION_COSINE
            and np.cos(self.top_heading_error()) >= ORIENTATION_COSINE
        )

    def assembled_parts(self) -> dict[str, bool]:
        return {
            "cabinet_body": self.body_assembled(),
            **{door: self.door_home(door) for door in self.door_names},
            "cabinet_top": self.top_assembled(),
        }

    def held(self, part: str) -> bool:
        """Between both finger pads and lifted more than 15 mm above its stand."""
        if part == "cabinet_top":
            bottom = self._lowest_z(self.top_body, TOP_HALF)
        else:
            bottom = self._lowest_z(self.door_bodies[part], DOOR_HALF)
        return self.pads_hold(self.part_geoms[part], bottom - self.stand_top_z(part))

    def phase_checks(self):
        left, right = self.door_names
        return (
            self.body_in_corner_lying,
            lambda: self.held(left),
            lambda: self.rails[left].engaged,
            lambda: self.door_home(left),
            lambda: self.held(right),
            lambda: self.rails[right].engaged,
            lambda: self.door_home(right),
            self.body_upright,
            lambda: self.held("cabinet_top"),
            lambda: self.thread.engaged,
            self.top_assembled,
        )
