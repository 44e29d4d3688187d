"""Does imagination move the way the simulator does? The world model's open-loop response to held commands.

From held-out episodes filtered by the posterior for ``settle`` hovering steps, a command offset of ``amplitude``
(normalised units) from hover along one local axis (x+, x-, y+, y-, z+, z-) is held for ``horizon`` steps, in the
simulator and in the model's prior. The score per axis is the local velocity along that axis at the end, simulated
and decoded from the prior, and their ratio (the *gain*; 1 when the model predicts the simulated velocity change, 0
when it ignores the command). Imagined actor-critic learning has nothing to optimise where the gain is near 0: a
30-minute ``cpu`` MAD-Dreamer model had gains of -0.11 to 0.24, the DreamerV3 one 0.08 for climbing
(docs/agents.md). Latents are sampled by default, as imagination does.
"""

from __future__ import annotations

import dataclasses

import torch

from mad.algos.collect import denormalise_action, hover_action
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.models.world_model import VELOCITY, WorldModel

AXES = ("x+", "x-", "y+", "y-", "z+", "z-")


def action_response(
    model: WorldModel,
    env_cfg: NavigationConfig,
    horizon: int = 16,
    amplitude: float = 0.5,
    settle: int = 4,
    episodes: int = 16,
    sample: bool = True,
) -> dict[str, dict[str, float]]:
    """``{axis: {"simulated": v, "predicted": v_hat, "gain": v_hat / v}}`` (local velocity along the axis, m/s,
    mean over ``episodes`` held-out episodes of ``env_cfg``'s seed) for each of :data:`AXES`."""
    if model.sensory_head is None:
        raise ValueError("the action response needs a sensory decoder (model.sensory_decoder must not be 'off')")
    velocity_dims = [model.sensory_dims.index(d) for d in range(VELOCITY.start, VELOCITY.stop)]
    env_cfg = dataclasses.replace(env_cfg, n_envs=episodes, differentiable=False, grid_maps=False)
    with torch.no_grad(), torch.random.fork_rng(devices=[]):  # leaves the caller's random stream alone
        return {
            axis: _response(model, env_cfg, axis, velocity_dims, horizon, amplitude, settle, sample) for axis in AXES
        }


def _response(
    model: WorldModel,
    env_cfg: NavigationConfig,
    axis: str,
    velocity_dims: list[int],
    horizon: int,
    amplitude: float,
    settle: int,
    sample: bool,
) -> dict[str, float]:
    """Simulated and predicted velocity after holding the ``axis`` command (one row of :func:`action_response`)."""
    number, episodes = AXES.index(axis), env_cfg.n_envs
    dim, sign = number // 2, 1.0 if axis.endswith("+") else -1.0
    env = NavigationEnv(env_cfg)
    obs = env.reset()
    hover = torch.tensor(hover_action(env), device=env.device).expand(episodes, 3)
    state = model.rssm.initial(episodes, env.device)
    previous = torch.zeros_like(hover)
    is_first = torch.ones(episodes, dtype=torch.bool, device=env.device)
    for step in range(settle + 1):
        embed = model.encode(obs["depth"], obs["proprioception"])
        state = model.rssm.posterior_step(state, previous, embed, is_first, sample=False)
        if step == settle:
            break
        obs, _, _, _, _ = env.step(denormalise_action(env, hover))
        previous, is_first = hover, torch.zeros_like(is_first)
    command = hover.clone()
    command[:, dim] = (command[:, dim] + sign * amplitude).clamp(-1.0, 1.0)
    for _ in range(horizon):
        state = model.rssm.img_step(state, command, sample)
        _, _, _, _, info = env.step(denormalise_action(env, command))
    simulated = info["final_observation"]["proprioception"][:, VELOCITY][:, dim].mean()
    predicted = model.decode(state.feature, ("sensory",))["sensory"][:, velocity_dims][:, dim].mean()
    return {
        "simulated": float(simulated),
        "predicted": float(predicted),
        "gain": float(predicted / simulated) if simulated.abs() > 1e-6 else float("nan"),
    }
