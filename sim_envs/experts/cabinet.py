"""Scripted expert for cabinet: doors into the rails, flip the body upright, screw the top on.

Skills (see experts.base, plus two of this task's own): push the lying body -y against the right wall,
then +x against the back wall (through its centre, its footprint re-measured every step, the hand
tilted so the fingertips lead: the body is taller than the fingers); for each
door, the left one first: grasp it top-down across its thickness out of its stand, carry its leading
edge over the rail entrance with the hand turned to the track, lower and press it until the rail
engages, slide it down the rail while holding it, let go (it slides home under its own weight) and, if
it has not latched, press its trailing edge down with closed fingers (`SlideHome`). Then tip the body
over its front lower edge by pushing its upper edge from behind, the hand reaching over the back wall
(`Tip`), push the upright body back into the corner (with the side of the hand), grasp the top across
its width, carry its peg over the hole at the heading that leaves it aligned with the body after one
full turn, press until the thread engages, screw it in with regrasps on its flats (lifting the open
hand over the plate's corners while turning back) until it lines up with the body, release and retreat. Without a failure mode the expert re-checks its work and retries
a push, grasp, insertion or flip that did not succeed; with a failure mode it carries on blindly
after the fault, like a demonstrator who did not notice:

- noise_burst: 15-35 steps of large Gaussian action noise (gripper included) from a random step 40-700;
- missed_grasp: the grasp of one door or of the top lands beside it (along the hand's x), the
  fingers close on air;
- dropped_grasp: the hand opens 2-12 steps into carrying a door or the top, which falls;
- misalignment: a door is lowered 15-25 mm off the rail entrance, or the top's peg 15-25 mm off the
  hole: nothing engages, and the part is let go there;
- early_stop: the demonstrator stops (holds still) while carrying or inserting a door, tipping the
  body, carrying the top or screwing;
- skip_phase: the push into the fixture, the right door or the screwing is left out.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim_envs.experts.base import (
    CLOSE,
    FINGERTIP_BELOW_TCP,
    OPEN,
    PAD_HALF,
    Carry,
    Expert,
    Goal,
    Grasp,
    Next,
    Push,
    Release,
    Screw,
    Skill,
    ThreadInsert,
    _resolve,
)
from sim_envs.robot import NEUTRAL_QUAT, quat_conj, quat_mul
from sim_envs.tasks.base import wrap_angle, yaw_of
from sim_envs.tasks.cabinet import (
    BODY_HALF,
    CORNER_LYING,
    CORNER_UPRIGHT,
    DOOR_HALF,
    ENTRANCE,
    OUTLINE_CENTRE,
    OUTLINE_HALF,
    TOP_HALF,
)

Z_SAFE = 0.24  # TCP travel height: a carried door (hanging 5 cm below the TCP) clears the lying body
Z_PUSH_SAFE = 0.17
DOOR_GRASP_BELOW_TOP = 0.021  # TCP below a door's upper edge: the pads hold its top 3 cm
# TCP this far below the top plate's upper face: the pads cover its sides but for the lowest 1 mm, so
# they stay 3 mm clear of the body's top face when the plate is screwed home (2 mm above it).
TOP_GRASP_BELOW = 0.0
HAND_ABOVE_TCP = 0.048  # the hand's collision box starts this far above the TCP
SCREW_YAW_START, SCREW_YAW_END = 2.4, -1.2  # wider than 180 deg: the plate is regrasped on its flats
SCREW_YAW_STEP = 0.25  # Screw's default turning step (rad per control step)
REGRASP_LIFT = 0.02  # the open fingers rise 1 cm above the plate to turn back over its corners
# The lying body (14 cm) is taller than the fingers: push it with the hand tilted, fingertips leading
# (the arm reaches that pose for +x pushes from x = 0.44 m on, for -y pushes everywhere on the table).
PUSH_TILT = np.deg2rad(25.0)
# The upright body is pushed along its 14 cm length with the hand's side (its box leads the pads by
# 18 mm): a push at 6-10 cm height cannot tip it over that long a footprint.
PALM_LEAD = 0.03 - PAD_HALF
TIP_DONE_TILT = np.deg2rad(45.0)  # past its tipping angle (35 deg) the body falls upright by itself
MAX_TRIES = 3
MAX_SCREW_TURNS = 6
SEAT_TOLERANCE = 0.004
DOORS = ("left", "right")


def _support(rot: np.ndarray, direction, centre: np.ndarray, half: np.ndarray) -> float:
    """Distance from the body origin to the far side of a box of the body along `direction` (world xy)."""
    local = rot.T @ np.array([direction[0], direction[1], 0.0])
    return float(centre @ local + np.abs(local) @ half)


def retreat_up(skill: Skill, gripper: float, speed: float, min_steps: int = 0) -> Goal:
    """A skill's last stage: straight up to Z_SAFE from where it began, at the entry heading; then on to
    `skill.then` once there (and at least `min_steps` steps in)."""
    ex = skill.ex
    if ex.t == 1:
        skill.retreat_from = ex.env.tcp_target
    x, y, _ = skill.retreat_from[0]
    g = Goal(np.array([x, y, Z_SAFE]), ex.entry[1], gripper, speed)
    if ex.target_reached(g, tol=0.01) and ex.t > min_steps:
        ex.go(_resolve(skill.then))
    return g


class SlideHome(Skill):
    """Slide an engaged door down its vertical rail: lower it while holding (until the fingertips near
    the entrance face), let go (it slides on under its weight), and if it has not latched press its
    trailing edge down with closed fingers, the hand turned a quarter so the pads fit the track."""

    stages = ("slide", "let_go", "press", "retreat")

    def __init__(self, expert, name, *, door: str, then: Next):
        super().__init__(expert, name)
        self.door, self.then = door, then

    def slide(self) -> Goal:
        ex = self.ex
        x, y, _ = ex.entry[0]
        g = Goal(np.array([x, y, ex.entrance_world()[2] + FINGERTIP_BELOW_TCP + 0.005]), ex.entry[1], CLOSE, 0.01)
        if ex.target_reached(g, tol=0.003) or ex.t > 30:
            self.go("let_go")
        return g

    def let_go(self) -> Goal:
        ex = self.ex
        if ex.t == 1:
            self.anchor = ex.entry
        (x, y, z), yaw = self.anchor
        g = Goal(np.array([x, y, z + (0.03 if ex.t > 4 else 0.0)]), yaw, OPEN, 0.02)
        if ex.t > 8:
            self.go("retreat" if ex.task.rails[ex.door_name(self.door)].latched else "press")
        return g

    def press(self) -> Goal:
        ex = self.ex
        rail = ex.task.rails[ex.door_name(self.door)]
        rot = ex.task.body_rot()
        # Pads in front of the front face: their inner side just clear of it, over the door's edge.
        xy = (ex.body_pos() + rot @ np.array([-BODY_HALF[0] - 0.0005 - PAD_HALF, 0.0, 0.0]))[:2]
        trailing = ex.door_trailing(self.door)
        lowest = ex.entrance_world()[2] - HAND_ABOVE_TCP + 0.008  # the hand stays above the body
        z = max(trailing[2] + FINGERTIP_BELOW_TCP - 0.004, lowest)
        g = Goal(np.array([xy[0], xy[1], max(z, ex.env.tcp_target[0][2] - 0.01)]), ex.track_heading() + np.pi / 2, CLOSE, 0.01)
        if ex.env.tcp_target[0][2] > trailing[2] + 0.02:  # still above the door: approach it first
            g = Goal(np.array([xy[0], xy[1], trailing[2] + 0.015]), g.yaw, CLOSE, 0.02)
        if rail.latched or ex.t > 40:
            self.go("retreat")
        return g

    def retreat(self) -> Goal:
        return retreat_up(self, OPEN, 0.02)


def _rotate_about(point: np.ndarray, origin: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """`point` turned by `angle` about the line through `origin` along the unit vector `axis` (Rodrigues)."""
    v = point - origin
    c, s = np.cos(angle), np.sin(angle)
    return origin + v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1 - c)


class Tip(Skill):
    """Tip the lying body upright over its lower edge on the robot's side: reach over the back wall
    behind its upper edge, then push the far face just below that edge towards the robot, moving the
    pads along the arc that point of the body follows as it turns (the pads' high friction would
    otherwise drag the body down against the turn), until the body is past its tipping angle; retreat
    and let it fall upright."""

    stages = ("above", "down", "tip", "retreat")

    def __init__(self, expert, name, *, then: Next, tilt: Callable[[], float]):
        super().__init__(expert, name)
        self.then, self.tilt = then, tilt

    def _contact_goal(self, press: float, turn: float = 0.0) -> tuple[np.ndarray, float]:
        """TCP with the pads on the far face 15 mm below its upper edge, `press` into it, where that
        point will be once the body has turned `turn` further about its pivot edge."""
        ex = self.ex
        rot, pos = ex.task.body_rot(), ex.body_pos()
        edge = pos + rot @ np.array([0.0, -BODY_HALF[1], BODY_HALF[2]])
        pivot = pos + rot @ np.array([0.0, BODY_HALF[1], -BODY_HALF[2]])
        normal, up_face, axis = rot[:, 2], -rot[:, 1], rot[:, 0]
        contact = _rotate_about(edge - 0.015 * up_face, pivot, axis, turn)
        normal = _rotate_about(normal, np.zeros(3), axis, turn)
        tcp = contact + normal * (PAD_HALF - press) + [0.0, 0.0, FINGERTIP_BELOW_TCP + 0.005]
        return tcp, float(np.arctan2(normal[1], normal[0]))

    def above(self) -> Goal:
        tcp, yaw = self._contact_goal(-0.02)
        g = Goal(np.array([tcp[0], tcp[1], Z_SAFE]), yaw, CLOSE, 0.025)
        if self.ex.target_reached(g, tol=0.01):
            self.go("down")
        return g

    def down(self) -> Goal:
        tcp, yaw = self._contact_goal(-0.02)
        g = Goal(tcp, yaw, CLOSE, 0.02)
        if self.ex.target_reached(g, tol=0.004):
            self.go("tip")
        return g

    def tip(self) -> Goal:
        tcp, yaw = self._contact_goal(0.006, turn=0.08)
        g = Goal(tcp, yaw, CLOSE, 0.012)
        if self.tilt() > TIP_DONE_TILT or self.ex.t > 80:
            self.go("retreat")
        return g

    def retreat(self) -> Goal:
        return retreat_up(self, CLOSE, 0.025, min_steps=8)  # a tipped body needs a few steps to land


class CabinetExpert(Expert):
    def _reset_script(self) -> None:
        task = self.task = self.env.assembly
        fm, rng = self.failure_mode, self.rng
        self.faulty_part = str(rng.choice(["left", "right", "top"])) if fm in ("missed_grasp", "dropped_grasp", "misalignment") else None
        self.stop_at = (
            str(rng.choice(["left_carry", "left_insert", "right_carry", "flip_tip", "top_carry", "screw_turn"]))
            if fm == "early_stop" else None
        )
        skip = str(rng.choice(["push", "right_door", "screw"])) if fm == "skip_phase" else None
        self.noise_step = int(rng.integers(40, 700)) if fm == "noise_burst" else None
        self.drop_step = int(rng.integers(2, 12)) if fm == "dropped_grasp" else None
        # Along the hand's x (the direction the fingers do not close in): past the door's edge / the plate's end.
        self.grasp_miss = {part: 0.0 for part in (*DOORS, "top")}
        self.place_offset = {part: 0.0 for part in (*DOORS, "top")}
        if fm == "missed_grasp":
            reach = rng.uniform(0.085, 0.095) if self.faulty_part == "top" else rng.uniform(0.06, 0.07)
            self.grasp_miss[self.faulty_part] = float(rng.choice([-1, 1]) * reach)
        if fm == "misalignment":
            self.place_offset[self.faulty_part] = float(rng.choice([-1, 1]) * rng.uniform(0.015, 0.025))
        self.place_direction = rng.uniform(-np.pi, np.pi)
        self.rounds = {"lying": 0, "upright": 0, "flip": 0}

        lying_xy, upright_xy = CORNER_LYING[:2], CORNER_UPRIGHT[:2]
        self.add(
            self._push("py", (0.0, -1.0), lying_xy, "px_above"),
            self._push("px", (1.0, 0.0), lying_xy, self._after_lying_pushes),
        )
        for door in DOORS:
            name = self.door_name(door)
            rail = task.rails[name]
            carried = {"point": lambda d=door: self.door_lead(d), "held": lambda n=name: task.held(n),
                       "target_xy": lambda d=door: self._entrance_target(d), "heading": self.track_heading}
            after = "right_above" if door == "left" and skip != "right_door" else "flip_above"
            self.add(
                Grasp(self, door, point=lambda d=door: self._door_grasp_point(d), held=carried["held"], lift_z=Z_SAFE,
                      then=f"{door}_carry", z_safe=Z_SAFE, max_tries=MAX_TRIES, heading=lambda d=door: self._door_heading(d)),
                Carry(self, door, **carried, travel_z=Z_SAFE, lower_z=lambda: self.entrance_world()[2] + 0.01,
                      then=f"{door}_insert", lower_step=0.015, lower_tol=0.003),
                ThreadInsert(self, door, **carried, floor_z=lambda: self.entrance_world()[2], engaged=lambda r=rail: r.engaged,
                             then=f"{door}_door_slide", give_up=f"{door}_door_let_go", retry=f"{door}_lower",
                             max_tries=MAX_TRIES, max_press=0.004),
                SlideHome(self, f"{door}_door", door=door, then=after),
            )
        self.add(
            Tip(self, "flip", then=self._after_flip, tilt=self._tilt),
            self._push("ux", (1.0, 0.0), upright_xy, self._after_upright_pushes, palm=True),
            self._push("uy", (0.0, -1.0), upright_xy, self._after_upright_pushes),
        )
        thread = task.thread
        top = {"point": task.top_peg_end, "held": lambda: task.held("cabinet_top"), "target_xy": self._hole_target,
               "heading": self._top_insert_heading}
        after_insert = "top_release" if skip == "screw" else "screw_open"
        self.add(
            Grasp(self, "top", point=self._top_grasp_point, held=top["held"], lift_z=Z_SAFE, then="top_carry",
                  z_safe=Z_SAFE, max_tries=MAX_TRIES, heading=self._top_grasp_heading),
            Carry(self, "top", **top, travel_z=Z_SAFE, lower_z=lambda: self._hole_world()[2] + 0.01, then="top_insert"),
            ThreadInsert(self, "top", **top, floor_z=lambda: self._hole_world()[2] - thread.floor_depth,
                         engaged=lambda: thread.engaged, then=after_insert, give_up="top_release", retry="top_lower",
                         max_tries=MAX_TRIES, max_press=0.004),
            Screw(self, "screw", threads=[thread], then="top_release", yaw_start=SCREW_YAW_START,
                  yaw_end=SCREW_YAW_END, max_turns=MAX_SCREW_TURNS, regrasp_yaw=self._regrasp_yaw, regrasp_lift=REGRASP_LIFT,
                  seated=self._top_screwed_home),
            Release(self, "top", retreat_z=Z_SAFE),
        )
        self.go("left_above" if skip == "push" else "py_above")

    def _push(self, name: str, direction, goal_xy, then: Next, palm: bool = False) -> Push:
        lead = PALM_LEAD if palm else 0.0
        return Push(self, name, part_xy=self._body_xy, reach=lambda: self._reach(direction) + lead, direction=direction,
                    heading=float(np.arctan2(direction[1], direction[0])), goal_xy=goal_xy, settled=self._squared,
                    then=then, z_safe=Z_PUSH_SAFE, tilt=0.0 if palm else PUSH_TILT, standoff=0.01)

    # ----- privileged state ------------------------------------------------------------------------
    @staticmethod
    def door_name(door: str) -> str:
        return f"cabinet_door_{door}"

    def body_pos(self) -> np.ndarray:
        return self.env.data.xpos[self.task.body_body].copy()

    def _body_xy(self) -> np.ndarray:
        return self.body_pos()[:2]

    def _reach(self, direction) -> float:
        """From the body's centre to the face a push along `direction` meets: its main box while it lies
        (the pads fit between the rail lips), its outline (lips and doors) once upright."""
        rot, back = self.task.body_rot(), -np.asarray(direction, float)
        if self.task.body_upright():
            return _support(rot, back, OUTLINE_CENTRE, OUTLINE_HALF)
        return _support(rot, back, np.zeros(3), BODY_HALF)

    def _body_yaw(self) -> float:
        """Heading of the body's footprint: its top face's normal while it lies, its left side's upright."""
        rot = self.task.body_rot()
        axis = rot[:, 1] if self.task.body_upright() else rot[:, 2]
        return float(np.arctan2(axis[1], axis[0]))

    def _squared(self) -> bool:
        return abs(wrap_angle(self._body_yaw(), np.pi / 2)) < 0.03

    def _tilt(self) -> float:
        """How far the body has turned from lying towards upright (rad)."""
        return float(np.arcsin(np.clip(self.task.body_rot()[2, 2], -1.0, 1.0)))

    def entrance_world(self) -> np.ndarray:
        return self.body_pos() + self.task.body_rot() @ ENTRANCE

    def track_heading(self) -> float:
        """Hand heading with the fingers closing across the track (along the body's x)."""
        x = self.task.body_rot()[:, 0]
        return wrap_angle(float(np.arctan2(-x[0], x[1])), np.pi)

    def _door_rot(self, door: str) -> np.ndarray:
        return self.env.data.xmat[self.task.door_bodies[self.door_name(door)]].reshape(3, 3)

    def door_lead(self, door: str) -> np.ndarray:
        return self.env.data.xpos[self.task.door_bodies[self.door_name(door)]] + DOOR_HALF[1] * self._door_rot(door)[:, 1]

    def door_trailing(self, door: str) -> np.ndarray:
        return self.env.data.xpos[self.task.door_bodies[self.door_name(door)]] - DOOR_HALF[1] * self._door_rot(door)[:, 1]

    def _door_heading(self, door: str) -> float:
        """Fingers closing across the door's thickness (its x axis), the heading nearest the hand's."""
        x = self._door_rot(door)[:, 0]
        return wrap_angle(float(np.arctan2(-x[0], x[1])), np.pi)

    def _hand_x(self, heading: float) -> np.ndarray:
        return np.array([np.cos(heading), np.sin(heading), 0.0])

    def _door_grasp_point(self, door: str) -> np.ndarray:
        p = self.door_trailing(door) - [0.0, 0.0, DOOR_GRASP_BELOW_TOP]
        return p + self.grasp_miss[door] * self._hand_x(self._door_heading(door))

    def _entrance_target(self, door: str) -> np.ndarray:
        # A misalignment fault shifts the door along the track's height (the body's z, horizontal here).
        return (self.entrance_world() + self.place_offset[door] * self.task.body_rot()[:, 2])[:2]

    def _top_rot(self) -> np.ndarray:
        return self.env.data.xmat[self.task.top_body].reshape(3, 3)

    def _top_grasp_heading(self) -> float:
        """Fingers closing across the plate's width (its x axis)."""
        x = self._top_rot()[:, 0]
        return wrap_angle(float(np.arctan2(-x[0], x[1])), np.pi)

    def _top_grasp_point(self) -> np.ndarray:
        p = self.env.data.xpos[self.task.top_body] + [0.0, 0.0, TOP_HALF[2] - TOP_GRASP_BELOW]
        return p + self.grasp_miss["top"] * self._hand_x(self._top_grasp_heading())

    def _top_insert_heading(self) -> float:
        """Hand heading that turns the plate parallel to the body (modulo 180 deg), nearest the current
        one: after one full turn of the thread the top ends where it engaged."""
        hand = yaw_of(self.env.tcp_target[1])
        if not self.task.held("cabinet_top"):  # dropped: nothing to align any more
            return hand
        plate = float(np.arctan2(self._top_rot()[1, 0], self._top_rot()[0, 0]))
        body = float(np.arctan2(self.task.body_rot()[1, 0], self.task.body_rot()[0, 0]))
        return hand + wrap_angle(body - plate, np.pi)

    def _regrasp_yaw(self) -> float:
        """The largest heading within the screwing range at which the fingers fit the plate's flats."""
        flats = self._top_grasp_heading()
        return SCREW_YAW_START - (SCREW_YAW_START - flats) % np.pi

    def _top_screwed_home(self) -> bool:
        """Screwed until lined up with the body (the env counts it assembled 20 degrees earlier) once the
        hand has caught up with its target (the servo lags it by up to a turning step). Not by the
        thread's descent: pressed by the hand, the helix yields by up to a millimetre (45 degrees)."""
        task = self.task
        hand = yaw_of(quat_mul(self.env.arm.ee_pose()[1], quat_conj(NEUTRAL_QUAT)))
        lag = wrap_angle(yaw_of(self.env.tcp_target[1]) - hand)  # negative while turning clockwise
        rel = task.body_rot().T @ self._top_rot()
        heading = wrap_angle(float(np.arctan2(rel[1, 0], rel[0, 0])), np.pi)
        # Screwing turns the top clockwise, its heading falling towards 0. The hand goes on to its target
        # and to this step's (one more turning step) while the fingers open.
        return bool(task.top_assembled() and heading + lag - SCREW_YAW_STEP < 0.05)

    def _hole_world(self) -> np.ndarray:
        return self.body_pos() + self.task.body_rot() @ np.array([0.0, 0.0, BODY_HALF[2]])

    def _hole_target(self) -> np.ndarray:
        unit = np.array([np.cos(self.place_direction), np.sin(self.place_direction)])
        return self._hole_world()[:2] + abs(self.place_offset["top"]) * unit

    # ----- the expert's own checks ------------------------------------------------------------------
    def _seated(self, corner: np.ndarray) -> tuple[bool, np.ndarray]:
        error = self._body_xy() - corner[:2]
        ok = error[0] > -SEAT_TOLERANCE and error[1] < SEAT_TOLERANCE and abs(wrap_angle(self._body_yaw(), np.pi / 2)) < 0.05
        return ok, error

    def _after_pushes(self, key: str, corner: np.ndarray, first: str, then: str) -> str:
        ok, error = self._seated(corner)
        self.rounds[key] += 1
        if self.recover and not ok and self.rounds[key] < MAX_TRIES:
            return f"{first}x_above" if error[0] <= -SEAT_TOLERANCE else f"{first}y_above"
        return then

    def _after_lying_pushes(self) -> str:
        return self._after_pushes("lying", CORNER_LYING, "p", "left_above")

    def _after_upright_pushes(self) -> str:
        return self._after_pushes("upright", CORNER_UPRIGHT, "u", "top_above")

    def _after_flip(self) -> str:
        self.rounds["flip"] += 1
        if self.recover and not self.task.body_upright() and self.rounds["flip"] < MAX_TRIES:
            return "flip_above"
        return "ux_above"
