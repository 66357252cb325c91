"""Shared machinery of the scripted experts: skills, waypoint tracking and failure-mode bookkeeping.

Skills (one per phase type; each a few stages, state names "<skill name>_<stage>"):
  - `Push(name, part_xy, reach, direction, heading, goal_xy, then)`: above -> down -> push -> retreat;
    pushes a part through its centre along `direction` until it reaches `goal_xy` (fixture corner).
  - `Grasp(name, point, held, lift_z, then)`: above -> down -> close -> lift, top-down at `point`;
    retried (without a failure mode) while `held()` is false after the lift.
    Grasp, Carry and ThreadInsert take a hand `heading` (default 0: fingers close along world y).
  - `Carry(name, point, held, target_xy, lower_z, then)`: carry -> lower; brings `point` on the held
    part over `target_xy` (at the current or a given travel height), then lowers it to `lower_z`.
  - `ThreadInsert(name, point, held, target_xy, floor_z, engaged, then, give_up, retry)`: insert;
    presses the part onto the hole's floor until its `ScrewThread` engages, retrying from `retry`.
  - `Screw(name, threads, then)`: open -> rotate_back -> close -> turn, repeated: re-grasps and turns
    clockwise along the planned helix until a thread is seated.
  - `Release(name, retreat_z, then)`: release -> retreat; opens the hand where it is and goes up.
A skill's `then` (and `give_up`) is the next state: a name, or a callable returning one (or None: stay),
where the expert decides (e.g. re-check the push and retry). A new task's expert subclasses `Expert`,
draws its failure-mode parameters in `_reset_script()`, registers its skills with `self.add(...)` in
phase order, wiring each skill's `then` to the next one's first state, and starts with `self.go(...)`.
Pieces several scripts share: `add_corner_pushes` (a round part into the fixture corner, re-checked),
`draw_fault_offsets` (where a missed grasp or a misaligned placement lands) and `grasp_point_below`.
The special state "stopped" holds the hand still (early_stop, a skipped phase at the end).
A `Perturbation` (off by default) pushes the hand at random during a skill's coarse stages
(`perturbable_stages`), which the closed-loop script then corrects.

An expert is a closed-loop finite-state machine over the env's privileged state (part poses, the
controller's TCP target). Each stage returns a TCP goal (position, heading about world z, gripper);
`Expert.track` turns it into an action relative to the controller's current target, so goals are
reached without overshoot. Failure modes perturb the script the way real demonstrations fail; the
episode's success label always comes from the env.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sim_envs.env import MAX_ROTATION, POSITION_SCALE
from sim_envs.robot import quat_conj, quat_mul, quat_to_rotvec, rotvec_to_quat, yaw_quat
from sim_envs.tasks.base import ScrewThread, wrap_angle, yaw_of

FAILURE_MODES = ("noise_burst", "missed_grasp", "dropped_grasp", "misalignment", "early_stop", "skip_phase")

OPEN, CLOSE = -1.0, 1.0
Z_PUSH = 0.013  # TCP height while pushing: fingertips 4 mm above the table
PAD_HALF = 0.012  # finger pad half thickness in the pushing direction
FINGERTIP_BELOW_TCP = 0.009  # the pads' lower ends, below the TCP along the fingers
# Pushes of a round part into the fixture corner, in order: (direction, hand heading with the pads facing
# it). Against the back wall, along it against the right wall, then diagonally into the corner: the -y
# push lets the part drift off the back wall, the diagonal push seats it against both.
CORNER_PUSHES = {
    "px": (np.array([1.0, 0.0]), 0.0),
    "py": (np.array([0.0, -1.0]), np.pi / 2),
    "pc": (np.array([1.0, -1.0]) / np.sqrt(2), -np.pi / 4),
}
CORNER_TOLERANCE = 0.004  # the expert's own check of a corner push, tighter than the tasks' 1 cm

Next = str | Callable[[], str | None] | None


@dataclass
class Goal:
    pos: np.ndarray
    yaw: float
    gripper: float
    max_step: float = 0.02  # m per control step
    tilt: float = 0.0  # rad the fingers lean from vertical towards the hand's +x (its heading direction)


def _orientation(goal: Goal) -> np.ndarray:
    """The goal's TCP orientation relative to the neutral pose: heading about z, then the tilt."""
    return quat_mul(yaw_quat(goal.yaw), np.array([np.cos(goal.tilt / 2), 0.0, -np.sin(goal.tilt / 2), 0.0]))


def _level(rel: np.ndarray) -> bool:
    return abs(rel[1]) < 1e-9 and abs(rel[2]) < 1e-9


@dataclass(frozen=True)
class Perturbation:
    """Random pushes of the demonstrator's hand during coarse motions, corrected by the script afterwards.

    A plain scripted expert never leaves its own path, so a learner trained on it has never seen the way
    back from a state a few millimetres or a degree off it (the DART argument). With `probability` per
    step of a skill's `perturbable_stages`, the position action gets N(0, position_std) per axis
    (1.0 = 2 cm) and the rotation a random rotation vector with N(0, rotation_std) rad per axis; contact-
    critical stages (insertion, screwing, release, grasp closure) are never perturbed. The recorded
    action is the perturbed one: what the robot executed.
    """

    probability: float = 0.3
    position_std: float = 0.3
    rotation_std: float = 0.05

    def __post_init__(self):
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"perturbation probability must be in [0, 1], got {self.probability}")
        if self.position_std < 0 or self.rotation_std < 0:
            raise ValueError(f"perturbation stds must be >= 0, got {self.position_std}, {self.rotation_std}")

    def apply(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if rng.random() >= self.probability:
            return action
        out = action.copy()
        out[:3] = np.clip(out[:3] + rng.normal(0.0, self.position_std, 3), -1.0, 1.0)
        out[3:7] = quat_mul(rotvec_to_quat(rng.normal(0.0, self.rotation_std, 3)), out[3:7] / np.linalg.norm(out[3:7]))
        return out


class Expert:
    """Base class: subclasses implement `_reset_script()`, which registers skills and calls `go`."""

    def __init__(self, env, failure_mode: str | None = None, seed: int | None = None,
                 perturbation: Perturbation | None = None):
        if failure_mode is not None and failure_mode not in FAILURE_MODES:
            raise ValueError(f"Unknown failure_mode {failure_mode!r}; valid: None or one of {FAILURE_MODES}")
        self.env = env.unwrapped
        self.failure_mode = failure_mode
        self.rng = np.random.default_rng(seed)
        # A stream of its own: perturbing leaves the failure-mode draws (and so the script) unchanged.
        self.perturbation = perturbation
        self._perturbation_rng = np.random.default_rng(None if seed is None else [seed, 1])
        self.steps = 0

    def reset(self) -> None:
        self.steps = 0
        self._noise_left = 0
        self.recover = self.failure_mode is None  # re-check and retry; a faulty demonstrator carries on
        self.stop_at: str | None = None  # early_stop: the state in which the demonstrator stops
        self.noise_step: int | None = None  # noise_burst: the step it starts
        self.drop_step: int | None = None  # dropped_grasp: carry steps before the hand opens
        self.faulty_part: str | None = None  # the part a grasp/alignment fault hits
        self.dropped = False
        self.grip_offset: dict[str, np.ndarray] = {}
        self.last_gripper = CLOSE
        self._states: dict[str, tuple[Skill, str]] = {}
        self._reset_script()

    def add(self, *skills: Skill) -> None:
        for skill in skills:
            for stage in skill.stages:
                state = f"{skill.name}_{stage}"
                if state in self._states or state == "stopped":
                    raise ValueError(f"expert state {state!r} registered twice")
                self._states[state] = (skill, stage)

    def go(self, state: str | None) -> None:
        """Enter `state` (None: stay); an early_stop fault turns its chosen state into "stopped"."""
        if state is None:
            return
        if state != "stopped" and state not in self._states:
            raise KeyError(f"unknown expert state {state!r}; known: {sorted(self._states)}")
        self.state, self.t = state, 0
        if self.stop_at is not None and state == self.stop_at:
            self.state = "stopped"

    def act(self, obs=None) -> np.ndarray:
        self.steps += 1
        goal = self._goal()
        action = self.track(goal)
        if self._noise_left > 0:
            self._noise_left -= 1
            action = np.clip(action + self.rng.normal(0.0, 0.8, 8), -1.0, 1.0)
        elif self.perturbation is not None and self.in_perturbable_stage():
            action = self.perturbation.apply(action, self._perturbation_rng)
        return action.astype(np.float32)

    def in_perturbable_stage(self) -> bool:
        if self.state == "stopped":
            return False
        skill, stage = self._states[self.state]
        return stage in skill.perturbable_stages

    def _goal(self) -> Goal:
        if self.noise_step is not None and self.steps == self.noise_step:
            self.start_noise_burst()
        self.t += 1
        if self.t == 1:  # the controller target as this state began: what `hold_still` holds
            target, rel = self.env.tcp_target
            self.entry = (target, yaw_of(rel))
        if self.state == "stopped":
            goal = self.hold_still(self.last_gripper)
        else:
            skill, stage = self._states[self.state]
            goal = getattr(skill, stage)()
        self.last_gripper = goal.gripper
        return goal

    def start_noise_burst(self, low: int = 15, high: int = 35) -> None:
        self._noise_left = int(self.rng.integers(low, high))

    def track(self, goal: Goal) -> np.ndarray:
        target_pos, target_rel = self.env.tcp_target
        step = goal.pos - target_pos
        dist = np.linalg.norm(step)
        if dist > goal.max_step:
            step *= goal.max_step / dist
        action = np.empty(8)
        action[:3] = np.clip(step / POSITION_SCALE, -1.0, 1.0)
        if goal.tilt == 0.0 and _level(target_rel):  # a turn about z only: the common case
            dyaw = np.clip(wrap_angle(goal.yaw - yaw_of(target_rel)), -MAX_ROTATION, MAX_ROTATION)
            action[3:7] = [np.cos(dyaw / 2), 0.0, 0.0, np.sin(dyaw / 2)]
        else:
            rotvec = quat_to_rotvec(quat_mul(_orientation(goal), quat_conj(target_rel)))
            angle = np.linalg.norm(rotvec)
            action[3:7] = rotvec_to_quat(rotvec * min(1.0, MAX_ROTATION / max(angle, 1e-12)))
        action[7] = goal.gripper
        return action

    # ----- helpers for skills ----------------------------------------------------------------------
    def tcp_pos(self) -> np.ndarray:
        return self.env.arm.ee_pose()[0]

    def target_reached(self, goal: Goal, tol: float = 0.004, yaw_tol: float = 0.05) -> bool:
        target_pos, target_rel = self.env.tcp_target
        tcp = self.tcp_pos()
        if goal.tilt == 0.0 and _level(target_rel):
            turned = abs(wrap_angle(goal.yaw - yaw_of(target_rel))) < yaw_tol
        else:
            turned = np.linalg.norm(quat_to_rotvec(quat_mul(_orientation(goal), quat_conj(target_rel)))) < yaw_tol
        return bool(np.linalg.norm(goal.pos - target_pos) < 1e-4 and np.linalg.norm(goal.pos - tcp) < tol and turned)

    def hold_still(self, gripper: float) -> Goal:
        """Hold the controller's target as it was when this state began."""
        return Goal(self.entry[0], self.entry[1], gripper)

    def carried_goal(self, part: str, point: np.ndarray, held: bool, goal_xy, goal_z: float) -> np.ndarray:
        """TCP position that brings `point` (on the carried `part`, world frame) to (goal_xy, goal_z).

        The TCP-to-part offset is re-measured every step while the part is held; once it is not (a
        dropped part) the last offset is kept, so the hand goes on as if it still carried it.
        """
        if held or part not in self.grip_offset:
            self.grip_offset[part] = self.tcp_pos() - point
        return np.array([goal_xy[0], goal_xy[1], goal_z]) + self.grip_offset[part]

    def carry_gripper(self, part: str) -> float:
        """Closed, except that a dropped_grasp fault opens the hand on its part and keeps it open."""
        if self.drop_step is None or part != self.faulty_part:
            return CLOSE
        self.dropped = self.dropped or self.t >= self.drop_step
        return OPEN if self.dropped else CLOSE

    def part_pos(self, body: int) -> np.ndarray:
        return self.env.data.xpos[body].copy()

    def part_axis(self, body: int) -> np.ndarray:
        """The body's local z axis, world frame."""
        return self.env.data.xmat[body].reshape(3, 3)[:, 2].copy()

    # ----- pieces of the task scripts ----------------------------------------------------------------
    def draw_fault_offsets(self, missed_grasp: tuple[float, float], misalignment: dict[str, tuple[float, float]]) -> None:
        """Set `grasp_offset` and `place_offset` (xy, per part of `misalignment`) for the fault on `faulty_part`.

        missed_grasp: the grasp lands a uniform `missed_grasp` distance beside the part along world x
        (the fingers close along world y at heading 0, so they close beside it); misalignment: the
        part is placed a uniform `misalignment[part]` distance off its target, in a random direction.
        Zero for every other part and failure mode (the direction is drawn in any case).
        """
        rng = self.rng
        direction = rng.uniform(-np.pi, np.pi)
        self.grasp_offset = {part: np.zeros(2) for part in misalignment}
        self.place_offset = {part: np.zeros(2) for part in misalignment}
        if self.failure_mode == "missed_grasp":
            self.grasp_offset[self.faulty_part] = np.array([rng.choice([-1, 1]) * rng.uniform(*missed_grasp), 0.0])
        if self.failure_mode == "misalignment":
            reach = rng.uniform(*misalignment[self.faulty_part])
            self.place_offset[self.faulty_part] = reach * np.array([np.cos(direction), np.sin(direction)])

    def grasp_point_below(self, part: str, top: np.ndarray, below: float) -> np.ndarray:
        """The TCP goal `below` under the part's `top` point, shifted by the part's grasp offset."""
        off = self.grasp_offset[part]
        return np.array([top[0] + off[0], top[1] + off[1], top[2] - below])

    def add_corner_pushes(self, part_xy: Callable[[], np.ndarray], radius: float, goal_xy: np.ndarray,
                          then: str, z_safe: float, max_rounds: int) -> None:
        """Register the CORNER_PUSHES of a round part of `radius` (states px_*, py_*, pc_*), each aimed
        through its centre. After the last one the expert goes to `then`; without a failure mode it
        first pushes all three again (up to `max_rounds` rounds in all) while the part is more than
        CORNER_TOLERANCE from `goal_xy`."""
        self.push_rounds = 0

        def after_pushes() -> str:
            self.push_rounds += 1
            error = np.linalg.norm(part_xy() - goal_xy)
            retry = self.recover and error > CORNER_TOLERANCE and self.push_rounds < max_rounds
            return "px_above" if retry else then

        order = list(CORNER_PUSHES)
        for push, nxt in zip(order, [*(f"{p}_above" for p in order[1:]), after_pushes]):
            u, heading = CORNER_PUSHES[push]
            self.add(Push(self, push, part_xy=part_xy, reach=lambda: radius, direction=u, heading=heading,
                          goal_xy=goal_xy, then=nxt, z_safe=z_safe, standoff=0.03))

    def _reset_script(self) -> None:
        raise NotImplementedError


def _resolve(then: Next) -> str | None:
    return then() if callable(then) else then


Heading = float | Callable[[], float]


def _heading(heading: Heading) -> float:
    return float(heading()) if callable(heading) else float(heading)


class Skill:
    """A phase type of an expert's script: `stages` are methods returning the stage's Goal."""

    stages: ClassVar[tuple[str, ...]]
    perturbable_stages: ClassVar[tuple[str, ...]] = ()  # coarse motions a `Perturbation` may push

    def __init__(self, expert: Expert, name: str):
        self.ex, self.name = expert, name

    def go(self, stage: str) -> None:
        self.ex.go(f"{self.name}_{stage}")


class Push(Skill):
    """Push a part through its centre along `direction` (world xy unit vector) to `goal_xy`.

    The contact point is re-aimed every step: `reach()` is the distance from the part's centre to its
    face opposite the push (it may depend on the part's heading), `settled()` an extra condition for
    the push to be done (e.g. a square part squared against the wall). Parts taller than the fingers
    (about 5 cm: the hand itself would hit them first) are pushed with the hand tilted by `tilt` so the
    fingertips lead; the hand's +x must then point along the push (heading = the push's direction).
    """

    stages = ("above", "down", "push", "retreat")
    perturbable_stages = stages

    def __init__(self, expert, name, *, part_xy: Callable[[], np.ndarray], reach: Callable[[], float],
                 direction, heading: float, goal_xy, then: Next, z_safe: float, standoff: float = 0.02,
                 settled: Callable[[], bool] = lambda: True, timeout: int = 80, tilt: float = 0.0):
        super().__init__(expert, name)
        self.part_xy, self.reach, self.settled = part_xy, reach, settled
        self.u, self.heading, self.goal_xy = np.asarray(direction, float), heading, np.asarray(goal_xy, float)
        self.then, self.z_safe, self.standoff, self.timeout = then, z_safe, standoff, timeout
        self.tilt = tilt
        # How far the pads lead the TCP along the push, and the TCP height that keeps their lowest
        # corner 4 mm above the table (Z_PUSH and PAD_HALF for an upright hand).
        c, s = np.cos(tilt), np.sin(tilt)
        self.pad_lead = PAD_HALF * c + FINGERTIP_BELOW_TCP * s
        self.z_push = Z_PUSH + PAD_HALF * s + FINGERTIP_BELOW_TCP * (c - 1.0)

    def _start(self, z: float) -> np.ndarray:
        return np.array([*(self.part_xy() - self.u * (self.reach() + self.pad_lead + self.standoff)), z])

    def above(self) -> Goal:
        g = Goal(self._start(self.z_safe), self.heading, CLOSE, 0.025, self.tilt)
        if self.ex.target_reached(g, tol=0.01):
            self.go("down")
        return g

    def down(self) -> Goal:
        g = Goal(self._start(self.z_push), self.heading, CLOSE, 0.025, self.tilt)
        if self.ex.target_reached(g, tol=0.005):
            self.go("push")
        return g

    def push(self) -> Goal:
        xy = self.part_xy()
        remaining = float((self.goal_xy - xy) @ self.u)
        press = 0.01 if remaining > 0.01 else 0.004
        g = Goal(np.array([*(xy - self.u * (self.reach() + self.pad_lead - press)), self.z_push]), self.heading,
                 CLOSE, 0.01, self.tilt)
        if (remaining < 0.003 and self.settled() and self.ex.t > 3) or self.ex.t > self.timeout:
            self.go("retreat")
        return g

    def retreat(self) -> Goal:
        # Back off 3 cm at pushing height first, then rise: rising while the pads still press the part
        # against a wall drags it up by friction and drops it back out of the corner.
        if self.ex.t == 1:
            self.back_xy, self.backed_off = self.ex.tcp_pos()[:2] - 0.03 * self.u, False
        if not self.backed_off:
            g = Goal(np.array([*self.back_xy, self.z_push]), self.heading, CLOSE, 0.025, self.tilt)
            self.backed_off = self.ex.target_reached(g, tol=0.01)
            return g
        g = Goal(np.array([*self.back_xy, self.z_safe]), self.heading, CLOSE, 0.025)
        if self.ex.target_reached(g, tol=0.02):
            self.ex.go(_resolve(self.then))
        return g


class Grasp(Skill):
    """Top-down grasp at hand `heading` (0: the fingers close along world y; a number or a callable):
    reach above `point()` (TCP goal), descend, close, lift to `lift_z`; retried up to `max_tries` times
    (without a failure mode) if not `held()`."""

    stages = ("above", "down", "close", "lift")
    perturbable_stages = ("above", "down", "lift")

    def __init__(self, expert, name, *, point: Callable[[], np.ndarray], held: Callable[[], bool],
                 lift_z: float, then: Next, z_safe: float, max_tries: int, heading: Heading = 0.0):
        super().__init__(expert, name)
        self.point, self.held, self.lift_z, self.then, self.heading = point, held, lift_z, then, heading
        self.z_safe, self.max_tries, self.tries = z_safe, max_tries, 0

    def above(self) -> Goal:
        p = self.point()
        g = Goal(np.array([p[0], p[1], max(p[2] + 0.07, self.z_safe)]), _heading(self.heading), OPEN, 0.025)
        if self.ex.target_reached(g, tol=0.01):
            self.go("down")
        return g

    def down(self) -> Goal:
        g = Goal(self.point(), _heading(self.heading), OPEN, 0.015)
        if self.ex.target_reached(g, tol=0.004):
            self.go("close")
        return g

    def close(self) -> Goal:
        g = self.ex.hold_still(CLOSE)
        if self.ex.t >= 5:
            self.go("lift")
        return g

    def lift(self) -> Goal:
        target, _ = self.ex.env.tcp_target
        g = Goal(np.array([target[0], target[1], self.lift_z]), _heading(self.heading), CLOSE, 0.02)
        if self.ex.target_reached(g, tol=0.01):
            self.tries += 1
            if self.ex.recover and not self.held() and self.tries < self.max_tries:
                self.go("above")
            else:
                self.ex.go(_resolve(self.then))
        return g


class Carry(Skill):
    """Carry the held part so its `point()` comes over `target_xy()`, then lower it to `lower_z()`.

    The carry keeps the TCP at `travel_z` (None: the height it starts at) and turns the hand to
    `heading`; the lowering ends when the goal is reached within `lower_tol` or after `lower_timeout` steps.
    """

    stages = ("carry", "lower")
    perturbable_stages = ("carry",)

    def __init__(self, expert, name, *, point: Callable[[], np.ndarray], held: Callable[[], bool],
                 target_xy: Callable[[], np.ndarray], lower_z: Callable[[], float], then: Next,
                 travel_z: float | None = None, lower_step: float = 0.015, lower_tol: float = 0.004,
                 lower_timeout: int = 40, heading: Heading = 0.0):
        super().__init__(expert, name)
        self.heading = heading
        self.point, self.held, self.target_xy, self.lower_z, self.then = point, held, target_xy, lower_z, then
        self.travel_z, self.lower_step, self.lower_tol, self.lower_timeout = travel_z, lower_step, lower_tol, lower_timeout

    def carry(self) -> Goal:
        ex = self.ex
        z = ex.env.tcp_target[0][2] if self.travel_z is None else self.travel_z
        p = ex.carried_goal(self.name, self.point(), self.held(), self.target_xy(), 0.0)
        g = Goal(np.array([p[0], p[1], z]), _heading(self.heading), ex.carry_gripper(self.name), 0.02)
        if ex.target_reached(g, tol=0.006) or ex.t > 60:
            self.go("lower")
        return g

    def lower(self) -> Goal:
        ex = self.ex
        goal = ex.carried_goal(self.name, self.point(), self.held(), self.target_xy(), self.lower_z())
        g = Goal(goal, _heading(self.heading), ex.carry_gripper(self.name), self.lower_step)
        if ex.target_reached(g, tol=self.lower_tol) or ex.t > self.lower_timeout:
            ex.go(_resolve(self.then))
        return g


class ThreadInsert(Skill):
    """Press the held part's bottom `point()` onto the hole floor at (`target_xy()`, `floor_z()`) until
    `engaged()`; after 40 steps without engagement retry from state `retry` (up to `max_tries`), then
    `give_up`. The goal never runs more than `max_press` below the TCP (None: no limit). Also suits any
    mechanism that engages when a part is pressed into place (e.g. a rail's entrance)."""

    stages = ("insert",)

    def __init__(self, expert, name, *, point: Callable[[], np.ndarray], held: Callable[[], bool],
                 target_xy: Callable[[], np.ndarray], floor_z: Callable[[], float], engaged: Callable[[], bool],
                 then: Next, give_up: Next, retry: str, max_tries: int, max_press: float | None = None,
                 heading: Heading = 0.0):
        super().__init__(expert, name)
        self.heading = heading
        self.point, self.held, self.target_xy, self.floor_z, self.engaged = point, held, target_xy, floor_z, engaged
        self.then, self.give_up, self.retry, self.max_tries, self.max_press = then, give_up, retry, max_tries, max_press
        self.tries = 0

    def insert(self) -> Goal:
        ex = self.ex
        goal = ex.carried_goal(self.name, self.point(), self.held(), self.target_xy(), self.floor_z() - 0.002)
        if self.max_press is not None:  # press gently: never command far below the TCP
            goal[2] = max(goal[2], ex.tcp_pos()[2] - self.max_press)
        g = Goal(goal, _heading(self.heading), ex.carry_gripper(self.name), 0.003)
        if self.engaged():
            ex.go(_resolve(self.then))
        elif ex.t > 40:
            self.tries += 1
            ex.go(self.retry if ex.recover and self.tries < self.max_tries else _resolve(self.give_up))
        return g


class Screw(Skill):
    """Screw the inserted part in: open, turn the hand back to `yaw_start`, regrasp, turn clockwise to
    `yaw_end` while descending along the planned helix (pitch / 2pi per radian, from the regrasp
    height: the part's own height lags), repeated until one of `threads` is seated or `max_turns`.

    For parts that are not round: `regrasp_yaw()` (instead of `yaw_start`) gives the heading to regrasp
    at (e.g. the largest heading below `yaw_start` at which the fingers fit the part's flats), and the
    open hand rises by `regrasp_lift` while it turns back, so the fingers clear the part's corners. The
    hand turns back monotonically, so a range wider than 180 degrees is fine. `seated()` (default: a
    thread's descent within 0.3 mm of its travel) says when the part is in; a part that must also end at
    a given heading may check its pose instead (the helix yields a little under the hand's press)."""

    stages = ("open", "rotate_back", "close", "turn")

    def __init__(self, expert, name, *, threads: Sequence[ScrewThread], then: Next, yaw_start: float = 2.2,
                 yaw_end: float = -0.6, yaw_step: float = 0.25, max_turns: int = 5,
                 regrasp_yaw: Callable[[], float] | None = None, regrasp_lift: float = 0.0,
                 seated: Callable[[], bool] | None = None):
        # The default heading range of one turn keeps joint 7 within its limits.
        super().__init__(expert, name)
        self.regrasp_yaw, self.regrasp_lift = regrasp_yaw, regrasp_lift
        self.seated = seated or self._descended
        self.threads, self.then, self.max_turns = threads, then, max_turns
        self.yaw_start, self.yaw_end, self.yaw_step = yaw_start, yaw_end, yaw_step
        self.turns = 0

    def _descended(self) -> bool:
        return any(t.engaged and t.descent > t.travel - 3e-4 for t in self.threads)

    def open(self) -> Goal:
        if self.ex.t == 1:
            # Regrasping after a lift, come back to where the hand is, not to its target: that lies below
            # (the part lags the planned helix), and pressing the part down would squeeze the helix.
            self.anchor = self.ex.tcp_pos() if self.regrasp_lift else self.ex.entry[0]
        g = self.ex.hold_still(OPEN)
        if self.ex.t >= 4:
            self.go("rotate_back")
        return g

    def rotate_back(self) -> Goal:
        if self.ex.t == 1:
            self.regrasp_at = self.yaw_start if self.regrasp_yaw is None else self.regrasp_yaw()
        yaw_now = yaw_of(self.ex.env.tcp_target[1])
        # Step towards the regrasp heading without wrapping: the short way round may be the wrong way.
        yaw = min(yaw_now + MAX_ROTATION, self.regrasp_at) if yaw_now < self.regrasp_at else self.regrasp_at
        if self.regrasp_lift and self.ex.tcp_pos()[2] < self.anchor[2] + 0.9 * self.regrasp_lift:
            yaw = yaw_now  # rise clear of the part first: turning while touching it would unscrew it
        g = Goal(self.anchor + [0.0, 0.0, self.regrasp_lift], yaw, OPEN)
        done = Goal(g.pos, self.regrasp_at, OPEN)
        if self.ex.target_reached(done, tol=0.01, yaw_tol=0.03) or self.ex.t > 30:
            self.go("close")
        return g

    def close(self) -> Goal:
        if self.ex.t == 1:
            self.closing_from = 1
        if self.regrasp_lift and self.ex.tcp_pos()[2] > self.anchor[2] + 0.003 and self.ex.t < 20:
            self.closing_from = self.ex.t + 1  # lower the open hand back around the part first
            return Goal(self.anchor, self.regrasp_at, OPEN)
        g = Goal(self.anchor, self.regrasp_at, CLOSE)
        if self.ex.t >= self.closing_from + 4:
            target, rel = self.ex.env.tcp_target
            self.turn_start = (target, yaw_of(rel))
            self.go("turn")
        return g

    def turn(self) -> Goal:
        start_pos, start_yaw = self.turn_start
        yaw_now = yaw_of(self.ex.env.tcp_target[1])
        yaw_goal = max(yaw_now - self.yaw_step, self.yaw_end)
        z = start_pos[2] - self.threads[0].pitch / (2 * np.pi) * (start_yaw - yaw_goal)
        g = Goal(np.array([start_pos[0], start_pos[1], z]), yaw_goal, CLOSE)
        if self.seated():
            self.ex.go(_resolve(self.then))
        elif yaw_now <= self.yaw_end + 0.02:
            self.turns += 1
            if self.turns < self.max_turns:
                self.go("open")
            else:
                self.ex.go(_resolve(self.then))
        return g


class Release(Skill):
    """Open the hand where it is for `open_steps`, then retreat straight up to `retreat_z`; once there,
    go to `then` (evaluated once; None stays in the retreat)."""

    stages = ("release", "retreat")

    def __init__(self, expert, name, *, retreat_z: float, then: Next = None, open_steps: int = 4):
        super().__init__(expert, name)
        self.retreat_z, self.then, self.open_steps = retreat_z, then, open_steps

    def release(self) -> Goal:
        if self.ex.t == 1:
            self.anchor = self.ex.entry
        g = self.ex.hold_still(OPEN)
        if self.ex.t >= self.open_steps:
            self.go("retreat")
        return g

    def retreat(self) -> Goal:
        (x, y, _), yaw = self.anchor
        g = Goal(np.array([x, y, self.retreat_z]), yaw, OPEN, 0.02)
        if self.ex.t == 1:
            self.arrived = False
        if not self.arrived and self.ex.target_reached(g, tol=0.01):
            self.arrived = True
            self.ex.go(_resolve(self.then))
        return g
