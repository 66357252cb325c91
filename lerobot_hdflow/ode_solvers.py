"""Batched ODE solvers for rectified-flow sampling: dx/du = velocity_fn(x, u), u from t0 to t1.

All solvers are pure functions of ``velocity_fn(x, u)`` (``x`` a batched tensor, ``u`` a Python
float) and do no work beyond the evaluations and their linear combinations. The fixed-step solvers
never synchronise with the device; the adaptive Dormand-Prince solver synchronises once per step
(accept/reject needs the error norm on the host), not once per evaluation.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

VelocityFn = Callable[[Tensor, float], Tensor]

ODE_METHODS = ("dopri5", "euler", "midpoint", "rk4")
SAMPLE_PREDICTION_METHODS = ("euler", "midpoint")  # rk4's and dopri5's last stage evaluates at the end time
# The planners embed flow time u in [0, 1] like a diffusion timestep in [0, 1000] (one time embedding for both).
FLOW_TIME_SCALE = 1000.0


def rectified_flow_interpolation(source: Tensor, data: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """Straight path x_u = (1 - u) x_0 + u x_1 at per-sample times u (B,), and its velocity x_1 - x_0."""
    u = u.to(data.dtype).reshape(-1, *([1] * (data.dim() - 1)))
    return (1.0 - u) * source + u * data, data - source


def velocity_towards_sample(x_u: Tensor, sample: Tensor, u: float) -> Tensor:
    """The straight path's velocity at (x_u, u) when the network predicts the path's end x_1 ("sample").

    On the path x_u = (1 - u) x_0 + u x_1 the velocity x_1 - x_0 is (x_1 - x_u) / (1 - u): an Euler step of any
    size that ends at u = 1 lands on the prediction itself. At u = 1 the quotient is 0 / 0, so only solvers that
    never evaluate there (SAMPLE_PREDICTION_METHODS) can integrate it.
    """
    if u >= 1.0:
        raise ValueError(f"A sample prediction gives no velocity at u = {u} >= 1; integrate it with one of "
                         f"{SAMPLE_PREDICTION_METHODS}.")
    return (sample - x_u) / (1.0 - u)


def _check_steps(num_steps: int) -> None:
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}.")


def euler(velocity_fn: VelocityFn, x0: Tensor, num_steps: int = 20, t0: float = 0.0, t1: float = 1.0) -> Tensor:
    """Explicit Euler with ``num_steps`` equal steps (1 evaluation per step)."""
    _check_steps(num_steps)
    h = (t1 - t0) / num_steps
    x = x0
    for i in range(num_steps):
        x = x + h * velocity_fn(x, t0 + i * h)
    return x


def midpoint(velocity_fn: VelocityFn, x0: Tensor, num_steps: int = 20, t0: float = 0.0, t1: float = 1.0) -> Tensor:
    """Explicit midpoint (2nd order, 2 evaluations per step)."""
    _check_steps(num_steps)
    h = (t1 - t0) / num_steps
    x = x0
    for i in range(num_steps):
        u = t0 + i * h
        k1 = velocity_fn(x, u)
        x = x + h * velocity_fn(x + (0.5 * h) * k1, u + 0.5 * h)
    return x


def rk4(velocity_fn: VelocityFn, x0: Tensor, num_steps: int = 20, t0: float = 0.0, t1: float = 1.0) -> Tensor:
    """Classical 4th-order Runge-Kutta (4 evaluations per step)."""
    _check_steps(num_steps)
    h = (t1 - t0) / num_steps
    x = x0
    for i in range(num_steps):
        u = t0 + i * h
        k1 = velocity_fn(x, u)
        k2 = velocity_fn(x + (0.5 * h) * k1, u + 0.5 * h)
        k3 = velocity_fn(x + (0.5 * h) * k2, u + 0.5 * h)
        k4 = velocity_fn(x + h * k3, u + h)
        x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return x


# Dormand-Prince 5(4) tableau (Dormand & Prince 1980); the 7th stage is evaluated at the 5th-order
# solution, so it is the first stage of the next step (FSAL).
_DP_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_DP_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_DP_B5 = _DP_A[6] + (0.0,)
_DP_B4 = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)
_DP_E = tuple(b5 - b4 for b5, b4 in zip(_DP_B5, _DP_B4, strict=True))


def _combine(x: Tensor, h: float, coefs: tuple[float, ...], ks: list[Tensor]) -> Tensor:
    out = x
    for c, k in zip(coefs, ks, strict=False):
        if c != 0.0:
            out = out + (h * c) * k
    return out


def dormand_prince(
    velocity_fn: VelocityFn,
    x0: Tensor,
    num_steps: int = 20,
    t0: float = 0.0,
    t1: float = 1.0,
    rtol: float = 1e-3,
    atol: float = 1e-4,
    max_evals: int = 1000,
    safety: float = 0.9,
    min_factor: float = 0.2,
    max_factor: float = 10.0,
) -> Tensor:
    """Adaptive Dormand-Prince 5(4) with FSAL and standard step-size control.

    ``num_steps`` only sets the initial step, (t1 - t0) / num_steps (the paper's "Dormand-Prince,
    20 integration steps" read as an adaptive solver started at 20 steps' worth of step size).
    The error of each step is the RMS of ``err / (atol + rtol * max(|x|, |x_new|))`` per sample,
    maximised over the batch, so every sample meets the tolerance; one shared step size keeps the
    batch in one network call. Raises RuntimeError when more than ``max_evals`` evaluations would
    be needed (no silent truncation).
    """
    _check_steps(num_steps)
    if rtol <= 0 and atol <= 0:
        raise ValueError("dormand_prince needs rtol > 0 or atol > 0.")
    span = t1 - t0
    h = span / num_steps
    u = t0
    x = x0
    k1 = velocity_fn(x, u)
    evals = 1
    batch_dims = tuple(range(1, x0.dim()))
    while (u - t1) * (1 if span > 0 else -1) < -1e-12 * abs(span):
        if (u + h - t1) * (1 if span > 0 else -1) > 0:
            h = t1 - u  # land exactly on t1
        if evals + 6 > max_evals:
            raise RuntimeError(
                f"dormand_prince needs more than max_evals={max_evals} velocity evaluations "
                f"(reached u={u:.4f} of {t1}); raise max_evals or loosen rtol/atol."
            )
        ks = [k1]
        for stage in range(1, 7):
            ks.append(velocity_fn(_combine(x, h, _DP_A[stage], ks), u + _DP_C[stage] * h))
        evals += 6
        x_new = _combine(x, h, _DP_A[6], ks)  # 5th-order solution (b5 == last row of A)
        err = _combine(torch.zeros_like(x), h, _DP_E, ks)
        scale = atol + rtol * torch.maximum(x.abs(), x_new.abs())
        ratio = err / scale
        per_sample = ratio.square().mean(dim=batch_dims).sqrt() if batch_dims else ratio.abs()
        err_norm = float(per_sample.max())  # the one host sync per step
        if err_norm <= 1.0:
            u = u + h
            x = x_new
            k1 = ks[6]  # FSAL
            factor = max_factor if err_norm == 0.0 else min(max_factor, safety * err_norm ** -0.2)
        else:
            factor = max(min_factor, safety * err_norm ** -0.2)
        h = h * factor
    return x


def integrate(
    velocity_fn: VelocityFn,
    x0: Tensor,
    method: str = "dopri5",
    num_steps: int = 20,
    t0: float = 0.0,
    t1: float = 1.0,
    rtol: float = 1e-3,
    atol: float = 1e-4,
    max_evals: int = 1000,
) -> Tensor:
    """Integrate dx/du = velocity_fn(x, u) from t0 to t1 with the named method.

    ``num_steps`` is the step count of the fixed-step methods and the initial-step hint of dopri5;
    rtol/atol/max_evals apply to dopri5 only.
    """
    if method == "dopri5":
        return dormand_prince(velocity_fn, x0, num_steps, t0, t1, rtol=rtol, atol=atol, max_evals=max_evals)
    fixed = {"euler": euler, "midpoint": midpoint, "rk4": rk4}
    if method not in fixed:
        raise ValueError(f"Unknown ODE method {method!r}; choose one of {ODE_METHODS}.")
    return fixed[method](velocity_fn, x0, num_steps, t0, t1)
