"""Point-mass dynamics: RK4 against the closed-form solution, convergence, gradients, command clipping."""

from __future__ import annotations

import itertools
import math

import torch

from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim import dynamics
from mad.sim.dynamics import DynamicsConfig, DynamicsParams, QuadState

F64 = torch.float64


def _random_problem(n: int, seed: int, lag=(1.5, 5.0), drag=(0.1, 1.0)):
    g = torch.Generator().manual_seed(seed)

    def uniform(low, high, *shape):
        return low + (high - low) * torch.rand(*shape, generator=g, dtype=F64)

    params = DynamicsParams(
        drag=uniform(*drag, n),
        lag=uniform(*lag, n),
        acc_low=torch.tensor([-20.0, -20.0, 0.0], dtype=F64).expand(n, 3).clone(),
        acc_high=torch.tensor([20.0, 20.0, 40.0], dtype=F64).expand(n, 3).clone(),
    )
    heading = torch.nn.functional.normalize(torch.randn(n, 2, generator=g, dtype=F64), dim=-1)
    state = QuadState(uniform(-5, 5, n, 3), uniform(-3, 3, n, 3), uniform(-10, 15, n, 3), heading)
    command = uniform(-15, 25, n, 3)
    return state, command, params


def closed_form(state: QuadState, u: torch.Tensor, params: DynamicsParams, gravity: float, t: float):
    """Exact solution of p'=v, v'=a+g-dv, a'=lambda(u-a) for a constant u (d != lambda, d != 0)."""
    d = params.drag[:, None]
    lam = params.lag[:, None]
    g = torch.tensor([0.0, 0.0, -gravity], dtype=u.dtype)
    p0, v0, a0 = state.position, state.velocity, state.thrust
    forcing = (u + g) / d  # steady-state velocity
    k = (a0 - u) / (d - lam)  # coefficient of e^{-lambda t} in v
    c = v0 - forcing - k  # coefficient of e^{-d t} in v
    e_d, e_l = torch.exp(-d * t), torch.exp(-lam * t)
    a = u + (a0 - u) * e_l
    v = forcing + c * e_d + k * e_l
    p = p0 + forcing * t + c * (1 - e_d) / d + k * (1 - e_l) / lam
    return p, v, a


def _rollout(state, command, params, cfg, steps):
    for _ in range(steps):
        state = dynamics.step(state, command, params, cfg)
    return state


def test_closed_form_solution_satisfies_ode():
    # Sanity of the reference itself: its derivatives (by central differences) obey eq. (1).
    state, u, params = _random_problem(8, seed=1)
    h = 1e-5
    t = 0.37
    p1, v1, a1 = closed_form(state, u, params, 9.81, t - h)
    p2, v2, a2 = closed_form(state, u, params, 9.81, t + h)
    _, v, a = closed_form(state, u, params, 9.81, t)
    g = torch.tensor([0.0, 0.0, -9.81], dtype=F64)
    torch.testing.assert_close((p2 - p1) / (2 * h), v, atol=1e-6, rtol=0)
    torch.testing.assert_close((v2 - v1) / (2 * h), a + g - params.drag[:, None] * v, atol=1e-6, rtol=0)
    torch.testing.assert_close((a2 - a1) / (2 * h), params.lag[:, None] * (u - a), atol=1e-6, rtol=0)
    p0, v0, a0 = closed_form(state, u, params, 9.81, 0.0)
    torch.testing.assert_close(p0, state.position)
    torch.testing.assert_close(v0, state.velocity)
    torch.testing.assert_close(a0, state.thrust)


def test_rk4_matches_closed_form():
    for seed in range(3):
        state, u, params = _random_problem(16, seed=seed)
        cfg = DynamicsConfig(dt=1.0 / 30.0, substeps=1)
        end = _rollout(state, u, params, cfg, 30)
        p, v, a = closed_form(state, u, params, cfg.gravity, 30 * cfg.dt)
        torch.testing.assert_close(end.position, p, atol=1e-4, rtol=0)
        torch.testing.assert_close(end.velocity, v, atol=1e-4, rtol=0)
        torch.testing.assert_close(end.thrust, a, atol=1e-4, rtol=0)


def test_rk4_float32_close_to_closed_form():
    state, u, params = _random_problem(16, seed=7)
    cfg = DynamicsConfig()
    f32 = QuadState(*(x.float() for x in (state.position, state.velocity, state.thrust, state.heading)))
    p32 = DynamicsParams(*(x.float() for x in (params.drag, params.lag, params.acc_low, params.acc_high)))
    end = _rollout(f32, u.float(), p32, cfg, 30)
    p, v, _ = closed_form(state, u, params, cfg.gravity, 1.0)
    torch.testing.assert_close(end.position.double(), p, atol=1e-3, rtol=0)
    torch.testing.assert_close(end.velocity.double(), v, atol=1e-3, rtol=0)


def test_more_substeps_converge_to_closed_form():
    # Stiff-ish lag and a long period so the RK4 truncation error is far above round-off.
    state, u, params = _random_problem(16, seed=3, lag=(8.0, 12.0))
    steps, dt = 5, 0.2
    exact = closed_form(state, u, params, 9.81, steps * dt)
    errors = []
    for substeps in (1, 2, 4, 8):
        end = _rollout(state, u, params, DynamicsConfig(dt=dt, substeps=substeps), steps)
        err = max(
            (end.position - exact[0]).abs().max().item(),
            (end.velocity - exact[1]).abs().max().item(),
            (end.thrust - exact[2]).abs().max().item(),
        )
        errors.append(err)
    assert errors[0] > 1e-4, errors  # the test is meaningful
    for coarse, fine in itertools.pairwise(errors):
        assert fine < coarse / 8, errors  # fourth order: ~16x per halving of h


def test_hover_is_an_equilibrium():
    n = 4
    state, _, params = _random_problem(n, seed=4)
    hover = torch.tensor([[0, 0, 9.81]], dtype=F64).repeat(n, 1)
    state = QuadState(state.position, torch.zeros(n, 3, dtype=F64), hover, state.heading)
    end = _rollout(state, state.thrust.clone(), params, DynamicsConfig(), 30)
    torch.testing.assert_close(end.position, state.position, atol=1e-12, rtol=0)
    torch.testing.assert_close(end.velocity, state.velocity, atol=1e-12, rtol=0)
    torch.testing.assert_close(end.heading, state.heading, atol=1e-12, rtol=0)


def test_heading_turns_toward_velocity():
    n = 3
    state, _, params = _random_problem(n, seed=5)
    cfg = DynamicsConfig()
    end = dynamics.step(state, state.thrust, params, cfg)
    expected = state.heading + cfg.heading_gain * end.velocity[:, :2]
    expected = expected / expected.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(end.heading, expected)
    torch.testing.assert_close(end.heading.norm(dim=-1), torch.ones(n, dtype=F64))


def test_rollout_gradient_matches_finite_differences():
    n, steps = 2, 6
    state, _, params = _random_problem(n, seed=11)
    cfg = DynamicsConfig()
    g = torch.Generator().manual_seed(12)
    commands = torch.randn(steps, n, 3, generator=g, dtype=F64) * 5 + torch.tensor([0, 0, 10.0], dtype=F64)
    weights = torch.randn(n, 3, generator=g, dtype=F64)

    def loss(cmds: torch.Tensor) -> torch.Tensor:
        s = state
        for i in range(steps):
            s = dynamics.step(s, cmds[i], params, cfg)
        # nonlinear in the final position, plus the heading (which depends on the velocity)
        return (weights * s.position).sum() + (s.position**2).sum() * 0.1 + s.heading[:, 0].sum()

    cmds = commands.clone().requires_grad_(True)
    loss(cmds).backward()
    grad = cmds.grad
    fd = torch.zeros_like(commands)
    eps = 1e-6
    for idx in range(commands.numel()):
        plus, minus = commands.clone(), commands.clone()
        plus.view(-1)[idx] += eps
        minus.view(-1)[idx] -= eps
        fd.view(-1)[idx] = (loss(plus) - loss(minus)) / (2 * eps)
    assert grad.abs().max() > 1e-4
    torch.testing.assert_close(grad, fd, atol=1e-7, rtol=1e-6)


def test_clip_command_clamps_to_limits():
    n = 32
    g = torch.Generator().manual_seed(0)
    params = DynamicsParams.sample(DynamicsConfig(), n, g, torch.device("cpu"))
    params.acc_high[:, 0] = torch.linspace(1.0, 20.0, n)  # per-env limits differ
    action = (torch.rand(n, 3, generator=g) * 2 - 1) * 80
    clipped = dynamics.clip_command(action, params)
    expected = torch.maximum(torch.minimum(action, params.acc_high), params.acc_low)
    assert torch.equal(clipped, expected)
    assert (clipped <= params.acc_high).all() and (clipped >= params.acc_low).all()
    inside = (action <= params.acc_high) & (action >= params.acc_low)
    assert torch.equal(clipped[inside], action[inside])
    assert (clipped[:, 2] >= 0).all()  # thrust never points down
    huge = torch.tensor([[1e30, -1e30, -1e30]]).expand(n, 3)
    out = dynamics.clip_command(huge, params)
    assert torch.equal(out, torch.stack([params.acc_high[:, 0], params.acc_low[:, 1], params.acc_low[:, 2]], -1))


def test_extreme_actions_never_produce_nan():
    env = NavigationEnv(NavigationConfig(n_envs=8, render_depth=False, seed=5))
    env.reset()
    patterns = torch.tensor(
        [
            [1e9, 1e9, 1e9],
            [-1e9, -1e9, -1e9],
            [1e9, -1e9, 0.0],
            [-1e9, 1e9, 1e9],
            [0.0, 0.0, -1e9],
            [1e9, 0.0, 1e9],
            [-1e9, -1e9, 1e9],
            [0.0, 1e9, -1e9],
        ]
    )
    for i in range(12):
        action = patterns.roll(i, 0) * (1 if i % 2 else -1)
        obs, reward, _, _, info = env.step(action)
        state = env.state
        for value in (*obs.values(), reward, state.position, state.velocity, state.thrust, state.heading):
            assert torch.isfinite(value).all()
        for value in info["reward_terms"].values():
            assert torch.isfinite(value).all()
        # the command is clipped: the thrust stays within the actuator box
        assert env.state.thrust.norm(dim=-1).max() <= math.sqrt(2 * 20.0**2 + 40.0**2) + 1e-3
