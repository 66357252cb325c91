"""Record scripted-expert episodes, successful and failed, as a LeRobotDataset v3.

    python -m sim_envs.record --task one_leg --randomness low --obs-type state \
        --successes 100 --failures 50 --root data/one_leg_low --repo-id local/one_leg_low --seed 0

Every episode is labelled by the env's own ``info["is_success"]`` at its last step, never by what was
attempted: attempts use the plain expert or the expert with a failure mode (from ``FAILURE_MODES``),
and an attempted failure that succeeds is kept as a success (and vice versa) until both quotas are
filled. The label is stored per frame as ``episode_success`` (bool, shape (1,), constant over the
episode) next to ``next.reward``, ``next.done`` and ``next.success``.

Determinism: attempt ``k`` has env and expert seeds derived from ``(--seed, k)``, and what each attempt
tries (expert or which failure mode) is drawn in the main process, block by block, from the quotas
still open. Workers only simulate; the main process writes episodes in attempt order. The same
``--seed`` therefore gives the same dataset for any ``--num-workers``.

The dataset is written to a hidden temporary directory next to ``--root`` and renamed into place after
``finalize()``, so an interrupted run never leaves a complete-looking dataset behind.
"""

import argparse
import json
import multiprocessing
import os
import shlex
import shutil
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from sim_envs.experts.base import Perturbation
from sim_envs.lerobot_env_config import (
    ACTION_NAMES,
    POSE_NAMES,
    STATE_NAMES,
    flat_observation,
    flat_observation_spaces,
    lerobot_key,
)

# Attempts are scheduled in blocks of at most this many; the block size must not depend on the number
# of workers, or the schedule (and so the data) would.
MAX_BLOCK = 16
EPISODE_SUCCESS = "episode_success"
RECORDING_INFO = "meta/sim_envs_recording.json"


def observation_version_mismatch(summary: dict) -> str | None:
    """Why a recording (its RECORDING_INFO summary) does not match this env's observations, or None if it does."""
    from sim_envs.env import OBSERVATION_VERSION

    recorded = int(summary.get("observation_version", 1))  # recordings made before the field existed: 1
    if recorded == OBSERVATION_VERSION:
        return None
    return (f"it was recorded with observation version {recorded} and the env now reports version "
            f"{OBSERVATION_VERSION} (sim_envs.env.OBSERVATION_VERSION says what changed)")


def recording_mismatch(summary: dict, wanted: dict) -> str | None:
    """Which of the `wanted` RECORDING_INFO fields (e.g. seed, settings) a recording's summary differs in, as
    "name: recorded X, asked Y" (a dict field by its differing keys, "settings.max_episode_steps: ..."); None if
    it has them all."""
    different = []
    for name, value in wanted.items():
        recorded = summary.get(name)
        if isinstance(value, dict) and isinstance(recorded, dict):
            different += [f"{name}.{key}: recorded {recorded.get(key)!r}, asked {value.get(key)!r}"
                          for key in sorted(value.keys() | recorded.keys()) if recorded.get(key) != value.get(key)]
        elif recorded != value:
            different.append(f"{name}: recorded {recorded!r}, asked {value!r}")
    return "; ".join(different) or None


@dataclass(frozen=True)
class EnvSettings:
    task: str
    randomness: str
    obs_type: str
    image_size: int = 224
    use_depth: bool = False
    max_episode_steps: int | None = None

    def make(self):
        from sim_envs.env import FrankaAssemblyEnv

        return FrankaAssemblyEnv(
            task=self.task,
            randomness=self.randomness,
            obs_type=self.obs_type,
            render_mode="rgb_array",
            image_size=self.image_size,
            use_depth=self.use_depth,
            max_episode_steps=self.max_episode_steps,
        )


@dataclass(frozen=True)
class Attempt:
    index: int  # global attempt number: the writing order
    env_seed: int
    expert_seed: int
    failure_mode: str | None  # None: the plain expert


@dataclass
class Rollout:
    """One expert episode of ``length`` steps.

    ``phases[t]`` is the number of phases completed when observation ``t`` was taken (``t = 0 .. length``,
    the last one after the final action). Only when recorded: ``frames`` (LeRobot key -> (length, ...)
    array, one row per action, as written to the dataset) and ``final_observation`` (LeRobot key ->
    array, the observation after the last action, which a dataset does not store).
    """

    success: bool
    length: int
    phases_completed: int
    num_phases: int
    physics_failure: bool
    phases: list[int]
    assembled_parts: object = None
    frames: dict[str, np.ndarray] | None = field(default=None, repr=False)
    final_observation: dict[str, np.ndarray] | None = field(default=None, repr=False)

    def outcome(self) -> dict:
        """The episode's result, JSON-ready (no frames)."""
        return {
            "success": self.success,
            "steps": self.length,
            "phases_completed": self.phases_completed,
            "num_phases": self.num_phases,
            "physics_failure": self.physics_failure,
            "assembled_parts": self.assembled_parts,
        }


def attempt_seeds(seed: int, index: int) -> tuple[int, int]:
    """(env seed, expert seed) of attempt ``index``; distinct base seeds give unrelated episodes."""
    env_seed, expert_seed = np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(2)
    return int(env_seed), int(expert_seed)


def _json_safe(value):
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _lerobot_observation(obs: dict) -> dict[str, np.ndarray]:
    # Copies: an env may reuse its image buffers from step to step.
    return {lerobot_key(k): np.array(v, copy=True) for k, v in flat_observation(obs).items()}


def rollout_expert(env, env_seed: int, failure_mode: str | None, expert_seed: int, record: bool,
                   perturbation: Perturbation | None = None) -> Rollout:
    """Run the scripted expert for one episode until the env terminates or truncates it."""
    from sim_envs.experts import make_expert

    obs, info = env.reset(seed=env_seed)
    expert = make_expert(env, failure_mode=failure_mode, seed=expert_seed, perturbation=perturbation)
    expert.reset()
    task = env.unwrapped.task_description
    columns: dict[str, list] = {}
    phases = [int(info["phases_completed"])]
    while True:
        action = np.asarray(expert.act(obs), dtype=np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        phases.append(int(info["phases_completed"]))
        if record:
            frame = _lerobot_observation(obs)
            frame["action"] = action
            frame["next.reward"] = np.array([reward], dtype=np.float32)
            frame["next.done"] = np.array([terminated or truncated])
            frame["next.success"] = np.array([bool(info["is_success"])])
            for key, value in frame.items():
                columns.setdefault(key, []).append(value)
        obs = next_obs
        if terminated or truncated:
            break
    success = bool(info["is_success"])
    frames = final_observation = None
    if record:
        frames = {key: np.stack(values) for key, values in columns.items()}
        frames[EPISODE_SUCCESS] = np.full((len(phases) - 1, 1), success)
        frames["task"] = task
        final_observation = _lerobot_observation(obs)
    return Rollout(
        success=success,
        length=len(phases) - 1,
        phases_completed=int(info["phases_completed"]),
        num_phases=int(info["num_phases"]),
        physics_failure=bool(info["physics_failure"]),
        phases=phases,
        assembled_parts=_json_safe(info.get("assembled_parts")),
        frames=frames,
        final_observation=final_observation,
    )


# --- worker processes: one env each, built once -------------------------------------------------
_worker_env = None


def _init_worker(settings: EnvSettings) -> None:
    global _worker_env
    _worker_env = settings.make()


def run_attempt(attempt: Attempt, record: bool = True, perturbation: Perturbation | None = None) -> tuple[Attempt, Rollout]:
    """Run one attempt in this process's env (see :func:`run_in_workers`)."""
    rollout = rollout_expert(_worker_env, attempt.env_seed, attempt.failure_mode, attempt.expert_seed, record,
                             perturbation)
    return attempt, rollout


def ordered_imap(pool, fn: Callable, items: Iterable, window: int) -> Iterator:
    """``pool.imap`` with at most ``window`` results in flight, so big pixel episodes cannot pile up."""
    items = iter(items)
    pending = deque()
    for item in items:
        pending.append(pool.apply_async(fn, (item,)))
        if len(pending) == window:
            break
    while pending:
        result = pending.popleft().get()
        item = next(items, None)
        if item is not None:
            pending.append(pool.apply_async(fn, (item,)))
        yield result


def run_in_workers(settings: EnvSettings, fn: Callable, num_workers: int):
    """``(map_fn, close_fn)``: ``map_fn(items)`` yields ``fn(item)`` in order, in-process or in a pool."""
    if num_workers <= 1:
        _init_worker(settings)
        return (lambda items: map(fn, items)), (lambda: _worker_env.close())
    # forkserver: workers start clean (no inherited GL context or torch threads), as in LeRobot's eval.
    # Preloading lets the server pay the import of the simulator (and LeRobot) once, not per worker. Not
    # this module itself: under ``python -m sim_envs.record`` each worker reruns it as its main module,
    # and runpy warns when that module is already imported.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["sim_envs.env", "sim_envs.experts"])
    pool = context.Pool(num_workers, _init_worker, (settings,))
    return (lambda items: ordered_imap(pool, fn, items, window=2 * num_workers)), pool.terminate


# --- scheduling --------------------------------------------------------------------------------
class AttemptScheduler:
    """Draws what each attempt tries from the quotas still open, one block at a time."""

    def __init__(self, seed: int, failure_modes: tuple[str, ...]):
        self.seed = seed
        self.failure_modes = failure_modes
        self.rng = np.random.default_rng(seed)
        self.next_index = 0

    def block(self, successes_needed: int, failures_needed: int) -> list[Attempt]:
        intents = np.array([False] * successes_needed + [True] * failures_needed)
        self.rng.shuffle(intents)
        attempts = []
        for wants_failure in intents[:MAX_BLOCK]:
            mode = str(self.rng.choice(self.failure_modes)) if wants_failure else None
            attempts.append(Attempt(self.next_index, *attempt_seeds(self.seed, self.next_index), mode))
            self.next_index += 1
        return attempts


# --- dataset ------------------------------------------------------------------------------------
def dataset_features(env) -> dict:
    """LeRobotDataset features for ``env``'s observations, the expert action and the episode labels."""
    part_names = env.unwrapped.assembly.part_names
    features = {}
    for key, space in flat_observation_spaces(env.observation_space).items():
        names = None
        if key == "agent_pos" and space.shape == (len(STATE_NAMES),):
            names = STATE_NAMES
        elif key == "environment_state" and part_names and space.shape == (len(POSE_NAMES) * len(part_names),):
            names = [f"{part}_{pose}" for part in part_names for pose in POSE_NAMES]
        if key.startswith("pixels/"):
            features[lerobot_key(key)] = {
                "dtype": "video",
                "shape": tuple(space.shape),
                "names": ["height", "width", "channels"],
            }
            if space.dtype != np.uint8:
                # Depth (float32 metres): LeRobot encodes it as a 12-bit depth video and decodes it
                # (by default) in millimetres, shape (1, H, W).
                features[lerobot_key(key)]["info"] = {"is_depth_map": True}
        else:
            features[lerobot_key(key)] = {"dtype": "float32", "shape": tuple(space.shape), "names": names}
    features["action"] = {"dtype": "float32", "shape": tuple(env.action_space.shape), "names": ACTION_NAMES}
    features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    features[EPISODE_SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def write_episode(dataset, frames: dict) -> None:
    keys = [key for key in frames if key != "task"]
    for t in range(len(frames["action"])):
        frame = {key: frames[key][t] for key in keys}
        frame["task"] = frames["task"]
        dataset.add_frame(frame)
    # Encode the cameras one after another: parallel encoding forks this multi-threaded process.
    dataset.save_episode(parallel_encoding=False)


def _check_target(root: Path, overwrite: bool) -> None:
    if root.exists() and not root.is_dir():
        raise FileExistsError(f"--root {root} exists and is not a directory.")
    if root.exists() and any(root.iterdir()) and not overwrite:
        raise FileExistsError(
            f"--root {root} already exists and is not empty; pass --overwrite to replace it "
            "(the old dataset is only removed once the new one is complete)."
        )


def _move_into_place(tmp_root: Path, root: Path) -> None:
    old = None
    if root.exists():
        old = root.with_name(f".{root.name}.old-{os.getpid()}")
        root.rename(old)
    tmp_root.rename(root)
    if old is not None:
        shutil.rmtree(old)


def record(
    settings: EnvSettings,
    successes: int,
    failures: int,
    root: Path,
    repo_id: str,
    seed: int = 0,
    num_workers: int = 1,
    overwrite: bool = False,
    max_attempts: int | None = None,
    progress: bool = True,
    command: str | None = None,
    perturbation: Perturbation | None = None,
) -> dict:
    """Record the dataset and return the recording summary (also saved as ``meta/sim_envs_recording.json``).

    ``perturbation``: the demonstrator's hand is pushed at random during coarse motions and corrects
    itself (see :class:`sim_envs.experts.base.Perturbation`); None records the plain script.
    """
    if successes < 0 or failures < 0 or successes + failures == 0:
        raise ValueError(f"Need --successes >= 0 and --failures >= 0, not both 0 (got {successes}, {failures}).")
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from sim_envs.env import OBSERVATION_VERSION
    from sim_envs.experts import FAILURE_MODES

    max_attempts = max_attempts if max_attempts is not None else max(100, 10 * (successes + failures))
    root = Path(root).resolve()
    _check_target(root, overwrite)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = root.with_name(f".{root.name}.partial-{os.getpid()}")

    probe = settings.make()
    try:
        features = dataset_features(probe)
        fps = probe.metadata["render_fps"]
    finally:
        probe.close()

    datasets.disable_progress_bars()  # one "Map" bar per saved episode would drown ours
    scheduler = AttemptScheduler(seed, FAILURE_MODES)
    map_fn, close_fn = run_in_workers(settings, partial(run_attempt, perturbation=perturbation), num_workers)
    kept = {True: 0, False: 0}
    quota = {True: successes, False: failures}
    episodes, discarded = [], []
    bar = tqdm(total=successes + failures, desc=f"Recording {settings.task}/{settings.randomness}",
               unit="ep", disable=not progress)
    try:
        dataset = LeRobotDataset.create(
            repo_id=repo_id, fps=fps, features=features, root=tmp_root, robot_type="franka_panda", use_videos=True
        )
        while kept[True] < successes or kept[False] < failures:
            if scheduler.next_index >= max_attempts:
                raise RuntimeError(
                    f"Gave up after {max_attempts} attempts with {kept[True]}/{successes} successes and "
                    f"{kept[False]}/{failures} failures: the expert rarely ends with the missing label here. "
                    "Check `python -m sim_envs.evaluate_expert`, or raise --max-attempts."
                )
            block = scheduler.block(successes - kept[True], failures - kept[False])
            for attempt, rollout in map_fn(block):
                entry = {"attempt_index": attempt.index, "env_seed": attempt.env_seed,
                         "expert_seed": attempt.expert_seed, "attempted_failure_mode": attempt.failure_mode,
                         **rollout.outcome()}
                if kept[rollout.success] >= quota[rollout.success]:
                    discarded.append(entry)
                else:
                    write_episode(dataset, rollout.frames)
                    episodes.append({"episode_index": len(episodes), **entry})
                    kept[rollout.success] += 1
                    bar.update()
                bar.set_postfix(successes=f"{kept[True]}/{successes}", failures=f"{kept[False]}/{failures}",
                                attempts=scheduler.next_index)
                if kept[True] >= successes and kept[False] >= failures:
                    break
        dataset.finalize()
        summary = {
            "command": command,
            "observation_version": OBSERVATION_VERSION,
            "settings": asdict(settings),
            "seed": seed,
            "perturbation": asdict(perturbation) if perturbation is not None else None,
            "repo_id": repo_id,
            "successes": successes,
            "failures": failures,
            "attempts": len(episodes) + len(discarded),
            "episodes": episodes,
            "discarded_attempts": discarded,
        }
        (tmp_root / RECORDING_INFO).write_text(json.dumps(summary, indent=2))
        _move_into_place(tmp_root, root)
    finally:
        bar.close()
        close_fn()
        shutil.rmtree(tmp_root, ignore_errors=True)
    return summary


def build_parser() -> argparse.ArgumentParser:
    from sim_envs.env import VALID_OBS_TYPES, VALID_RANDOMNESS, VALID_TASKS

    p = argparse.ArgumentParser(prog="python -m sim_envs.record", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=VALID_TASKS)
    p.add_argument("--randomness", required=True, choices=VALID_RANDOMNESS)
    p.add_argument("--obs-type", required=True, choices=VALID_OBS_TYPES)
    p.add_argument("--successes", type=int, required=True, help="number of successful episodes to keep")
    p.add_argument("--failures", type=int, required=True, help="number of failed episodes to keep")
    p.add_argument("--root", type=Path, required=True, help="dataset directory (LeRobotDataset root)")
    p.add_argument("--repo-id", required=True, help="dataset repo id, e.g. local/one_leg_low")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-workers", type=int, default=1, help="simulation processes (1: in-process)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    p.add_argument("--image-size", type=int, default=224, help="camera resolution for pixel observations")
    p.add_argument("--use-depth", action="store_true", help="also record depth cameras")
    p.add_argument("--max-episode-steps", type=int, default=None,
                   help="episode limit (default: the task's own limit)")
    p.add_argument("--max-attempts", type=int, default=None,
                   help="give up after this many attempts (default: max(100, 10 x episodes))")
    p.add_argument("--perturbation-probability", type=float, default=0.0,
                   help="chance per step of a coarse motion that the demonstrator's hand is pushed off its path "
                        "and corrects itself (0: the plain script); widens the states a learner sees")
    p.add_argument("--perturbation-position-std", type=float, default=Perturbation.position_std,
                   help="std of a push on the position action (1.0 = 2 cm)")
    p.add_argument("--perturbation-rotation-std", type=float, default=Perturbation.rotation_std,
                   help="std of a push's rotation, rad per axis")
    return p


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.num_workers < 1:
        parser.error(f"--num-workers must be >= 1, got {args.num_workers}")
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        parser.error(f"--max-episode-steps must be >= 1, got {args.max_episode_steps}")
    settings = EnvSettings(args.task, args.randomness, args.obs_type, args.image_size, args.use_depth,
                           args.max_episode_steps)
    try:
        perturbation = None
        if args.perturbation_probability != 0:  # a negative value reaches Perturbation's own error
            perturbation = Perturbation(args.perturbation_probability, args.perturbation_position_std,
                                        args.perturbation_rotation_std)
        summary = record(settings, args.successes, args.failures, args.root, args.repo_id, seed=args.seed,
                         num_workers=args.num_workers, overwrite=args.overwrite, max_attempts=args.max_attempts,
                         command=shlex.join(["python", "-m", "sim_envs.record", *(argv or sys.argv[1:])]),
                         perturbation=perturbation)
    except (FileExistsError, ValueError) as err:
        parser.error(str(err))
    except RuntimeError as err:  # quotas not filled within --max-attempts
        parser.exit(1, f"error: {err}\n")
    print(f"Wrote {len(summary['episodes'])} episodes ({args.successes} successful, {args.failures} failed) "
          f"from {summary['attempts']} attempts to {args.root.resolve()} (repo_id {args.repo_id}).")


if __name__ == "__main__":
    main()
