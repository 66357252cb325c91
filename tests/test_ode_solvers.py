"""ODE solvers against exact solutions and the solvers' own closed-form amplification factors."""

import math

import pytest
import torch

from lerobot_hdflow.ode_solvers import (
    dormand_prince,
    euler,
    integrate,
    midpoint,
    rectified_flow_interpolation,
    rk4,
    velocity_towards_sample,
)

FIXED = {"euler": euler, "midpoint": midpoint, "rk4": rk4}


class Counting:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, x, u):
        self.calls += 1
        return self.fn(x, u)


@pytest.mark.parametrize("method", ["euler", "midpoint", "rk4", "dopri5"])
def test_constant_field_is_exact(method):
    x0 = torch.randn(4, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    c = torch.tensor([0.5, -2.0], dtype=torch.float64)
    out = integrate(lambda x, u: c.expand_as(x), x0, method=method, num_steps=7)
    assert torch.allclose(out, x0 + c, atol=1e-12)


def _linear_field(a):
    return lambda x, u: a * x


@pytest.mark.parametrize(
    "method, growth",
    [
        ("euler", lambda z: 1 + z),
        ("midpoint", lambda z: 1 + z + z**2 / 2),
        ("rk4", lambda z: 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24),
    ],
)
def test_fixed_step_linear_field_matches_closed_form(method, growth):
    """dx/du = a x: n steps of size h multiply x by R(a h)^n, R the method's stability polynomial."""
    a = torch.tensor([[-1.5], [0.7], [2.0]], dtype=torch.float64)
    x0 = torch.ones(3, 4, dtype=torch.float64)
    n = 20
    out = FIXED[method](_linear_field(a), x0, num_steps=n)
    assert torch.allclose(out, growth(a / n) ** n * x0, rtol=1e-12)
    if method == "rk4":
        assert torch.allclose(out, torch.exp(a) * x0, rtol=3e-5)  # global error O(h^4)


def test_time_dependent_fields_within_quadrature_order_are_exact():
    """For dx/du = f(u) the solvers are quadrature rules: midpoint is exact up to degree 1 in u,
    RK4 (Simpson) up to degree 3."""
    x0 = torch.zeros(2, 1, dtype=torch.float64)
    assert torch.allclose(midpoint(lambda x, u: torch.full_like(x, 2 * u), x0, num_steps=5), x0 + 1.0)
    assert torch.allclose(rk4(lambda x, u: torch.full_like(x, 4 * u**3), x0, num_steps=5), x0 + 1.0)


def test_dopri5_linear_field_to_tolerance_and_fsal():
    a = torch.tensor([[-3.0], [0.5], [2.5]], dtype=torch.float64)
    x0 = torch.full((3, 5), 2.0, dtype=torch.float64)
    field = Counting(_linear_field(a))
    out = dormand_prince(field, x0, num_steps=20, rtol=1e-8, atol=1e-10)
    assert torch.allclose(out, torch.exp(a) * x0, rtol=3e-5)  # global error O(h^4)
    # FSAL: one initial evaluation, then 6 per attempted step.
    assert (field.calls - 1) % 6 == 0
    loose = Counting(_linear_field(a))
    dormand_prince(loose, x0, num_steps=20, rtol=1e-3, atol=1e-4)
    assert loose.calls < field.calls


def test_dopri5_grows_steps_on_easy_problem_and_integrates_backwards():
    field = Counting(lambda x, u: torch.ones_like(x))
    dormand_prince(field, torch.zeros(2, 2), num_steps=20)
    assert field.calls < 20 * 6  # far fewer than 20 fixed DP steps
    x1 = torch.ones(3, dtype=torch.float64)
    back = dormand_prince(_linear_field(1.0), x1, t0=1.0, t1=0.0, rtol=1e-9, atol=1e-12)
    assert torch.allclose(back, x1 * math.exp(-1.0), rtol=1e-7)


def test_dopri5_raises_when_out_of_evaluations():
    with pytest.raises(RuntimeError, match="max_evals"):
        dormand_prince(_linear_field(20.0), torch.ones(2, dtype=torch.float64), rtol=1e-10, atol=1e-12, max_evals=30)


def test_dopri5_batch_meets_tolerance_per_sample():
    a = torch.linspace(-2, 2, 8, dtype=torch.float64)[:, None]
    out = integrate(_linear_field(a), torch.ones(8, 3, dtype=torch.float64), "dopri5", rtol=1e-7, atol=1e-9)
    assert torch.allclose(out, torch.exp(a).expand(8, 3), rtol=1e-5)


def test_integrate_rejects_unknown_method_and_bad_steps():
    with pytest.raises(ValueError, match="Unknown ODE method"):
        integrate(lambda x, u: x, torch.ones(1), method="heun")
    with pytest.raises(ValueError, match="num_steps"):
        integrate(lambda x, u: x, torch.ones(1), method="euler", num_steps=0)


def test_rectified_flow_interpolation():
    src, data = torch.zeros(2, 3, 1), torch.ones(2, 3, 1)
    x_u, v = rectified_flow_interpolation(src, data, torch.tensor([0.25, 1.0]))
    assert torch.allclose(x_u[0], torch.full((3, 1), 0.25)) and torch.allclose(x_u[1], data[1])
    assert torch.equal(v, data - src)


def test_velocity_towards_sample_is_the_paths_velocity_and_lands_on_the_sample():
    g = torch.Generator().manual_seed(0)
    src, data = torch.randn(2, 3, 4, generator=g), torch.randn(2, 3, 4, generator=g)
    for u in (0.0, 0.3, 0.9):
        x_u, v = rectified_flow_interpolation(src, data, torch.full((2,), u))
        assert torch.allclose(velocity_towards_sample(x_u, data, u), v, atol=1e-5)
    # A fixed prediction: the solvers that never evaluate at u = 1 end on it (Euler exactly in any number of steps).
    for method, steps in (("euler", 1), ("euler", 4), ("midpoint", 3)):
        out = integrate(lambda x, u: velocity_towards_sample(x, data, u), src, method=method, num_steps=steps)
        assert torch.allclose(out, data, atol=1e-5), method
    for method in ("rk4", "dopri5"):
        with pytest.raises(ValueError, match="no velocity at u = 1"):
            integrate(lambda x, u: velocity_towards_sample(x, data, u), src, method=method, num_steps=2)
