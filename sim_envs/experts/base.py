"""Shared machinery of the scripted experts: waypoint tracking and failure-mode bookkeeping.

An expert is a closed-loop finite-state machine over the env's privileged state (part poses, the
controller's TCP target). Each state returns a TCP goal (position, heading about world z, gripper);
`Expert.track` turns it into an action relative to the controller's current target, so goals are
reached without overshoot. Failure modes perturb the script the way real demonstrations fail; the
episode's success label always comes from the env.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_envs.env import MAX_ROTATION, POSITION_SCALE
from sim_envs.tasks.base import wrap_angle, yaw_of

FAILURE_MODES = ("noise_burst", "missed_grasp", "dropped_grasp", "misalignment", "early_stop", "skip_phase")

OPEN, CLOSE = -1.0, 1.0


@dataclass
class Goal:
    pos: np.ndarray
    yaw: float
    gripper: float
    max_step: float = 0.02  # m per control step


class Expert:
    """Base class: subclasses implement `_goal()` (their state machine) and `_reset_script()`."""

    def __init__(self, env, failure_mode: str | None = None, seed: int | None = None):
        if failure_mode is not None and failure_mode not in FAILURE_MODES:
            raise ValueError(f"Unknown failure_mode {failure_mode!r}; valid: None or one of {FAILURE_MODES}")
        self.env = env.unwrapped
        self.failure_mode = failure_mode
        self.rng = np.random.default_rng(seed)
        self.steps = 0

    def reset(self) -> None:
        self.steps = 0
        self._noise_left = 0
        self._reset_script()

    def act(self, obs=None) -> np.ndarray:
        self.steps += 1
        goal = self._goal()
        action = self.track(goal)
        if self._noise_left > 0:
            self._noise_left -= 1
            action = np.clip(action + self.rng.normal(0.0, 0.8, 8), -1.0, 1.0)
        return action.astype(np.float32)

    def start_noise_burst(self, low: int = 15, high: int = 35) -> None:
        self._noise_left = int(self.rng.integers(low, high))

    def track(self, goal: Goal) -> np.ndarray:
        target_pos, target_rel = self.env.tcp_target
        step = goal.pos - target_pos
        dist = np.linalg.norm(step)
        if dist > goal.max_step:
            step *= goal.max_step / dist
        dyaw = np.clip(wrap_angle(goal.yaw - yaw_of(target_rel)), -MAX_ROTATION, MAX_ROTATION)
        action = np.empty(8)
        action[:3] = np.clip(step / POSITION_SCALE, -1.0, 1.0)
        action[3:7] = [np.cos(dyaw / 2), 0.0, 0.0, np.sin(dyaw / 2)]
        action[7] = goal.gripper
        return action

    def tcp_pos(self) -> np.ndarray:
        return self.env.arm.ee_pose()[0]

    def target_reached(self, goal: Goal, tol: float = 0.004, yaw_tol: float = 0.05) -> bool:
        target_pos, target_rel = self.env.tcp_target
        tcp = self.tcp_pos()
        return bool(
            np.linalg.norm(goal.pos - target_pos) < 1e-4
            and np.linalg.norm(goal.pos - tcp) < tol
            and abs(wrap_angle(goal.yaw - yaw_of(target_rel))) < yaw_tol
        )

    def _reset_script(self) -> None:
        raise NotImplementedError

    def _goal(self) -> Goal:
        raise NotImplementedError
