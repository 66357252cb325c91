"""What an assembly task is, plus the reusable physical mechanisms tasks are built from.

A task contributes an MJCF fragment (its parts with free joints, fixtures, mechanisms), places its parts
for a randomisation level, runs its mechanisms once per control step, and judges progress through an
ordered list of phases and a per-part assembled-pose check. `FrankaAssemblyEnv` only orchestrates:
it latches phases in order and reports success when every phase is done and every part is assembled.
New tasks (lamp, round_table, cabinet) subclass `AssemblyTask` and reuse `ScrewThread`, the U-shaped
wall fixture (`fixture_mjcf`) and, for wide round parts standing on the table, `round_foot_mjcf`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

# Pose tolerances of FurnitureBench's assembled-pose check.
POSITION_TOLERANCE = 0.01
ORIENTATION_COSINE = 0.94

RANDOMNESS_LEVELS = ("low", "med", "high")

# The U-shaped fixture fixed to the table: its inner corner (back wall, right wall) is where every
# task's first part is pushed to.
FIXTURE_BACK_X = 0.70  # inner face of the back wall
FIXTURE_RIGHT_Y = -0.10  # inner face of the right wall
FIXTURE_LEFT_Y = 0.32
WALL_HALF_THICKNESS = 0.01
WALL_HALF_HEIGHT = 0.02


def furniture_default_mjcf(class_name: str, contype: int, conaffinity: int) -> str:
    """A `<default>` section: the geom class of a task's parts, with the contact parameters every
    task's furniture shares (wood-like friction, a stiff 4 ms contact) and the task's collision bits."""
    return f"""
  <default>
    <default class="{class_name}">
      <geom contype="{contype}" conaffinity="{conaffinity}" friction="0.6 0.005 0.0001" solref="0.004 1"/>
    </default>
  </default>"""


def materials_mjcf(rgba: dict[str, str]) -> str:
    """An `<asset>` section of plain-colour materials: name -> "r g b a"."""
    lines = "".join(f'\n    <material name="{name}" rgba="{colour}"/>' for name, colour in rgba.items())
    return f"\n  <asset>{lines}\n  </asset>"


def fixture_mjcf(contype: int, conaffinity: int) -> str:
    """The fixture's three walls as worldbody geoms (material `fixture_mat` of the scene, robot.py),
    with the task's collision bits (walls need not collide with the table or with each other)."""
    wall = f'type="box" material="fixture_mat" contype="{contype}" conaffinity="{conaffinity}" friction="0.3 0.005 0.0001"'
    back_len = (FIXTURE_LEFT_Y - FIXTURE_RIGHT_Y) / 2 + 2 * WALL_HALF_THICKNESS
    h = WALL_HALF_HEIGHT
    return f"""
    <geom name="fixture_back" {wall} pos="{FIXTURE_BACK_X + WALL_HALF_THICKNESS} {(FIXTURE_LEFT_Y + FIXTURE_RIGHT_Y) / 2} {h}" size="{WALL_HALF_THICKNESS} {back_len} {h}"/>
    <geom name="fixture_right" {wall} pos="{FIXTURE_BACK_X - 0.1} {FIXTURE_RIGHT_Y - WALL_HALF_THICKNESS} {h}" size="0.1 {WALL_HALF_THICKNESS} {h}"/>
    <geom name="fixture_left" {wall} pos="{FIXTURE_BACK_X - 0.05} {FIXTURE_LEFT_Y + WALL_HALF_THICKNESS} {h}" size="0.05 {WALL_HALF_THICKNESS} {h}"/>"""


def round_foot_mjcf(name: str, radius: float, half_height: float, contype: int, conaffinity: int, attrs: str = "") -> str:
    """An upright cylinder centred at its body's origin that rests on the table through a square sole.

    MuJoCo's plane-cylinder collider sporadically reports a contact as deep as the radius for a wide
    upright cylinder (it launched a lamp foot off the table), so the cylinder's own bits must exclude the
    table's (contype 1 / conaffinity 3 in robot.py; e.g. 4 / 6): it still collides with the robot, the
    walls and other parts. An invisible 2 mm box sole inscribed in it, with the body's default bits,
    carries it on the table instead (box-plane contacts are exact). `attrs` go on the cylinder.
    """
    sole = radius / np.sqrt(2) - 1e-4
    return f"""
      <geom name="{name}" type="cylinder" size="{radius} {half_height}" contype="{contype}" conaffinity="{conaffinity}" {attrs}/>
      <geom name="{name}_sole" type="box" pos="0 0 {-half_height + 0.001}" size="{sole} {sole} 0.001" mass="0" group="3" rgba="0 0 0 0"/>"""


def yaw_of(quat: np.ndarray) -> float:
    """Heading (rotation about world z) of a body whose local z is roughly vertical."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def without_twist(quat: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w x y z, w >= 0) with their rotation about the body's own z axis removed.

    Writing q = swing * twist, with twist a rotation about the body z axis (applied first), this returns
    swing: the shortest-arc rotation taking the world z axis onto the body's z axis, (n, (xw - yz)/n,
    (xz + yw)/n, 0) with n = |(w, z)|. When n = 0 (the body is upside down) the twist is undefined and q is
    returned as is.
    """
    w, x, y, z = np.moveaxis(np.asarray(quat, dtype=np.float64), -1, 0)
    n = np.hypot(w, z)
    safe = np.where(n > 1e-9, n, 1.0)
    swing = np.stack([n, (x * w - y * z) / safe, (x * z + y * w) / safe, np.zeros_like(n)], axis=-1)
    return np.where((n > 1e-9)[..., None], swing, quat)


def body_axis(data: mujoco.MjData, body: int, axis: int = 2) -> np.ndarray:
    return data.xmat[body].reshape(3, 3)[:, axis].copy()


def wrap_angle(a: float, period: float = 2 * np.pi) -> float:
    return float((a + period / 2) % period - period / 2)


class AssemblyTask(ABC):
    """Base class of the furniture tasks. Subclasses set the ClassVars and implement the abstract methods."""

    name: ClassVar[str]
    description: ClassVar[str]
    max_episode_steps: ClassVar[int]
    part_names: ClassVar[tuple[str, ...]]  # bodies with a free joint, in environment_state order
    # Parts that are solids of revolution about their body z axis (a leg, a bulb). Their rotation about that
    # axis is invisible (to cameras too) and says nothing about the task, yet a random heading at reset and
    # the turns of screwing would make it the observation's largest variation: environment_state reports
    # their orientation without it (see part_poses).
    axisymmetric_parts: ClassVar[tuple[str, ...]] = ()
    phase_names: ClassVar[tuple[str, ...]]

    def __init__(self):
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None

    @abstractmethod
    def mjcf(self) -> str:
        """A `<mujoco>` document whose sections are merged into the scene (see robot.build_model)."""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Resolve names to ids once the scene is compiled. Subclasses extend this."""
        self.model, self.data = model, data
        self.part_bodies = np.array([model.body(n).id for n in self.part_names])
        self._axisymmetric_rows = [self.part_names.index(n) for n in self.axisymmetric_parts]
        self.part_qpos = np.array([model.jnt_qposadr[model.body_jntadr[b]] for b in self.part_bodies])
        self.part_dof = np.array([model.jnt_dofadr[model.body_jntadr[b]] for b in self.part_bodies])
        self._lin_vel_dofs = (self.part_dof[:, None] + np.arange(3)).reshape(-1)
        self._geom_masks: dict[frozenset[int], np.ndarray] = {}
        self.pad_geoms = [model.geom(f"panda_{s}finger_pad").id for s in ("left", "right")]
        self.robot_geoms = {g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name.startswith("panda_")}
        self.finger_qpos = model.jnt_qposadr[model.joint("panda_finger_joint1").id]

    @abstractmethod
    def reset(self, rng: np.random.Generator, randomness: str) -> None:
        """Place the parts (write data.qpos) for a randomisation level and reset mechanisms."""

    def update(self) -> None:
        """Run the task's mechanisms after each control step's physics (e.g. thread engagement)."""

    @abstractmethod
    def phase_checks(self) -> tuple[Callable[[], bool], ...]:
        """One check per phase, in `phase_names` order: is that phase achieved in the current state?"""

    def phase_done(self, phase: int) -> bool:
        """Whether phase `phase` (0-based) is achieved in the current state; called in order by the env."""
        checks = self.phase_checks()
        if not 0 <= phase < len(checks):
            raise IndexError(f"{self.name} has {len(self.phase_names)} phases, got phase index {phase}")
        return bool(checks[phase]())

    @abstractmethod
    def assembled_parts(self) -> dict[str, bool]:
        """Per part: is it within pose tolerance of its assembled pose?"""

    @staticmethod
    def draw_yaws(rng: np.random.Generator, randomness: str, n: int) -> np.ndarray:
        """`n` part headings: 0 at low, uniform within +-45 deg at med, any at high."""
        yaw_range = 0.0 if randomness == "low" else (np.pi / 4 if randomness == "med" else np.pi)
        return rng.uniform(-yaw_range, yaw_range, n) if yaw_range else np.zeros(n)

    def place_part(self, name: str, pos, yaw: float = 0.0) -> None:
        i = self.part_names.index(name)
        adr = self.part_qpos[i]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        self.data.qvel[self.part_dof[i] : self.part_dof[i] + 6] = 0.0

    def part_poses(self) -> np.ndarray:
        """(n_parts, 7) world poses: position and unit quaternion (w, x, y, z) with w >= 0; the quaternion of an
        axisymmetric part is its tilt alone (`without_twist`)."""
        poses = np.empty((len(self.part_bodies), 7))
        poses[:, :3], poses[:, 3:] = self.data.xpos[self.part_bodies], self.data.xquat[self.part_bodies]
        poses[:, 3:] *= np.where(poses[:, 3:4] < 0, -1.0, 1.0)
        for i in self._axisymmetric_rows:
            poses[i, 3:] = without_twist(poses[i, 3:])
        return poses

    def part_speeds(self) -> np.ndarray:
        lin = self.data.qvel[self._lin_vel_dofs]
        return np.sqrt((lin * lin).reshape(-1, 3).sum(axis=1))

    def _geom_mask(self, geoms) -> np.ndarray:
        key = frozenset(geoms)
        mask = self._geom_masks.get(key)
        if mask is None:
            mask = self._geom_masks[key] = np.zeros(self.model.ngeom, bool)
            mask[list(key)] = True
        return mask

    def contacting(self, geoms_a: set[int], geoms_b: set[int]) -> bool:
        """Whether any active contact is between a geom of `geoms_a` and one of `geoms_b`."""
        d = self.data
        if d.ncon == 0:
            return False
        a, b = self._geom_mask(geoms_a), self._geom_mask(geoms_b)
        g1, g2 = d.contact.geom1, d.contact.geom2
        return bool((a[g1] & b[g2]).any() or (a[g2] & b[g1]).any())

    def pads_hold(self, geoms: set[int], lowest_z: float) -> bool:
        """A part is held: lifted (its lowest point `lowest_z` more than 15 mm above the table) and
        touched by both finger pads on `geoms`."""
        return bool(
            lowest_z > 0.015
            and self.contacting({self.pad_geoms[0]}, geoms)
            and self.contacting({self.pad_geoms[1]}, geoms)
        )

    def hand_clear(self, geoms: set[int], min_width: float) -> bool:
        """The robot touches none of `geoms` and the gripper is open wider than `min_width`."""
        width = 2 * float(self.data.qpos[self.finger_qpos])
        return not self.contacting(self.robot_geoms, geoms) and width > min_width

    def body_geoms(self, body: int) -> set[int]:
        m = self.model
        return set(range(m.body_geomadr[body], m.body_geomadr[body] + m.body_geomnum[body]))


@dataclass
class ScrewThread:
    """A threaded hole: rotation of the inserted part is coupled to its descent.

    A follower body inside the hole (child of `host`) has a slide-z and a hinge-z joint tied by a joint
    equality (slide = pitch / 2pi * hinge, right-hand thread: turning clockwise seen from above screws
    in). Its floor geom stops the part at `floor_depth` below the host's top surface. When the part's
    bottom rests on the floor, upright (tilt < `max_tilt`) and centred (< `max_offset`), the thread
    engages: an initially inactive weld ties the part to the follower, so from then on the part can
    only move along the helix, down by at most `travel`. Hinge friction makes the thread self-locking.
    """

    name: str
    host: str
    part: str
    pos: tuple[float, float, float]  # hole axis at the host's top surface, in the host frame
    part_half_length: float  # from the part's origin to its bottom end along its local z
    hole_half_width: float
    pitch: float = 0.008
    travel: float = 0.010
    floor_depth: float = 0.006
    max_tilt: float = np.deg2rad(5.0)
    max_offset: float = 0.004
    friction: float = 0.03
    # Near-hard impedance for the helix and the weld: with MuJoCo's default (0.9 .. 0.95) both are springs,
    # a part sank ~5 mm without turning and its own weight lifted it 5 mm out of its seat. The timestep is
    # too coarse for a stiffer solref (MuJoCo keeps time constants >= 2 timesteps); at 6.25 ms this keeps
    # a round_table base pulled up with 5 N within 1.6 mm of its seat (0.99 .. 0.999 let it rise 1.9 mm).
    solimp: tuple[float, ...] = (0.995, 0.9995, 0.001, 0.5, 2.0)

    @property
    def follower(self) -> str:
        return f"{self.name}_follower"

    def mjcf_body(self) -> str:
        x, y, z = self.pos
        w = self.hole_half_width - 0.0005
        return f"""
        <body name="{self.follower}" pos="{x} {y} {z - self.floor_depth}">
          <inertial pos="0 0 0" mass="0.005" diaginertia="1e-6 1e-6 1e-6"/>
          <joint name="{self.name}_slide" type="slide" axis="0 0 1" range="{-self.travel} 0" armature="0.01" damping="0.2"/>
          <joint name="{self.name}_hinge" type="hinge" axis="0 0 1" armature="0.0005" damping="0.002" frictionloss="{self.friction}"/>
          <geom name="{self.name}_floor" type="box" pos="0 0 -0.001" size="{w} {w} 0.001" rgba="0.6 0.6 0.65 1" contype="1" conaffinity="3"/>
        </body>"""

    def mjcf_equality(self) -> str:
        k = self.pitch / (2 * np.pi)
        imp = " ".join(map(str, self.solimp))
        return f"""
        <joint name="{self.name}_helix" joint1="{self.name}_slide" joint2="{self.name}_hinge" polycoef="0 {k:.8f} 0 0 0" solref="0.004 1" solimp="{imp}"/>
        <weld name="{self.name}_engage" body1="{self.follower}" body2="{self.part}" active="false" solref="0.004 1" solimp="{imp}"/>"""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.model, self.data = model, data
        self.follower_body = model.body(self.follower).id
        self.host_body = model.body(self.host).id
        self.part_body = model.body(self.part).id
        self.weld = model.equality(f"{self.name}_engage").id
        self.slide_qpos = model.jnt_qposadr[model.joint(f"{self.name}_slide").id]

    def reset(self) -> None:
        self.data.eq_active[self.weld] = 0

    @property
    def engaged(self) -> bool:
        return bool(self.data.eq_active[self.weld])

    @property
    def descent(self) -> float:
        """How far the thread has been screwed in (m, 0 .. travel)."""
        return float(-self.data.qpos[self.slide_qpos])

    def part_bottom_in_follower(self) -> tuple[np.ndarray, float]:
        """Part bottom point in the follower frame, and the part's tilt from the hole axis (rad)."""
        d = self.data
        f_rot = d.xmat[self.follower_body].reshape(3, 3)
        p_rot = d.xmat[self.part_body].reshape(3, 3)
        bottom = d.xpos[self.part_body] - self.part_half_length * p_rot[:, 2]
        local = f_rot.T @ (bottom - d.xpos[self.follower_body])
        tilt = float(np.arccos(np.clip(f_rot[:, 2] @ p_rot[:, 2], -1.0, 1.0)))
        return local, tilt

    def try_engage(self) -> bool:
        """Engage the thread if the part sits upright and centred on the floor. Returns engaged."""
        if self.engaged:
            return True
        d = self.data
        offset = d.xpos[self.part_body] - self.part_half_length * d.xmat[self.part_body][2::3] - d.xpos[self.follower_body]
        if offset @ offset > self.max_offset**2 + 0.002**2:  # cheap exit: too far from the floor's centre
            return False
        local, tilt = self.part_bottom_in_follower()
        if tilt < self.max_tilt and np.hypot(local[0], local[1]) < self.max_offset and -0.001 < local[2] < 0.002:
            d, m = self.data, self.model
            # The weld holds the part centred and upright on the floor at its current heading.
            f_quat, p_quat, rel = d.xquat[self.follower_body], d.xquat[self.part_body], np.empty(4)
            mujoco.mju_mulQuat(rel, np.array([f_quat[0], *-f_quat[1:]]), p_quat)
            heading = yaw_of(rel)
            m.eq_data[self.weld, 3:6] = [0.0, 0.0, self.part_half_length + 0.0005]
            m.eq_data[self.weld, 6:10] = [np.cos(heading / 2), 0.0, 0.0, np.sin(heading / 2)]
            m.eq_data[self.weld, 0:3] = 0.0
            d.eq_active[self.weld] = 1
        return self.engaged
