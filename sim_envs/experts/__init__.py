"""Scripted experts: `make_expert(env, failure_mode=None, seed=None, perturbation=None)` for the env's task."""

from sim_envs.experts.base import FAILURE_MODES, Expert, Perturbation
from sim_envs.experts.cabinet import CabinetExpert
from sim_envs.experts.lamp import LampExpert
from sim_envs.experts.one_leg import OneLegExpert
from sim_envs.experts.round_table import RoundTableExpert

EXPERTS: dict[str, type[Expert]] = {
    "one_leg": OneLegExpert,
    "lamp": LampExpert,
    "round_table": RoundTableExpert,
    "cabinet": CabinetExpert,
}


def make_expert(env, failure_mode: str | None = None, seed: int | None = None,
                perturbation: Perturbation | None = None) -> Expert:
    """The scripted expert for `env`'s task (env may be wrapped). Call `reset()` after each env reset."""
    task = env.unwrapped.task
    if task not in EXPERTS:
        raise ValueError(f"No scripted expert for task {task!r}; experts exist for {tuple(EXPERTS)}")
    return EXPERTS[task](env, failure_mode=failure_mode, seed=seed, perturbation=perturbation)


__all__ = ["EXPERTS", "FAILURE_MODES", "Expert", "Perturbation", "make_expert"]
