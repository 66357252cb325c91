"""The paper's plain behaviour-cloning baseline ("BC"), which LeRobot 0.6.1 does not have: ``--policy.type=bc_mlp``.

An MLP maps the current state observations to the action, trained by mean squared error on every recorded
frame. It is a reference point for the success tables (benchmarks/success_table.py), not a method we tune.
"""

from .configuration_bc_mlp import BCMLPConfig

__all__ = ["BCMLPConfig"]
