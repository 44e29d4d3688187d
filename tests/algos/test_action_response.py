"""The action-response probe: the simulated column against the closed form of eq. (1), the predicted column read
from the right dimensions of the sensory head."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch import nn

from mad.algos.action_response import AXES, action_response
from mad.algos.world_model_trainer import env_spaces
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.models.distributions import symlog
from mad.models.world_model import WorldModel, WorldModelConfig

TINY = WorldModelConfig(deter=16, groups=2, classes=2, units=16, layers=1, cnn_channels=4, embed=16, sensory_embed=8)
DRAG, LAG = 0.4, 2.6


def _env_cfg() -> NavigationConfig:
    cfg = NavigationConfig(n_envs=4, seed=3, grid_maps=False)
    cfg.scene.n_obstacles = 0
    dynamics = dataclasses.replace(cfg.dynamics, drag_range=(DRAG, DRAG), lag_range=(LAG, LAG))
    return dataclasses.replace(cfg, dynamics=dynamics)


def _lagged_step_response(change: float, time: float) -> float:
    """v(T) of v' = a - d v, a' = lambda (u - a) from rest after a command step ``change``."""
    d, lam = DRAG, LAG
    return change * ((1 - math.exp(-d * time)) / d - (math.exp(-lam * time) - math.exp(-d * time)) / (d - lam))


class _ConstantSensory(nn.Module):
    def __init__(self, values: torch.Tensor):
        super().__init__()
        self.values = values

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return symlog(self.values).expand(*feature.shape[:-1], -1)


def test_vertical_simulated_response_is_the_closed_form():
    cfg = _env_cfg()
    model = WorldModel(TINY, env_spaces(cfg))
    scores = action_response(model, cfg, horizon=12, amplitude=0.5, episodes=4)
    env = NavigationEnv(cfg)
    low, high = env.action_low[0, 2].item(), env.action_high[0, 2].item()
    hover = cfg.dynamics.gravity
    time = 12 * cfg.dynamics.dt
    for axis, sign in (("z+", 1.0), ("z-", -1.0)):
        hover_normalised = 2 * (hover - low) / (high - low) - 1
        command = low + (min(max(hover_normalised + sign * 0.5, -1.0), 1.0) + 1) * 0.5 * (high - low)
        expected = _lagged_step_response(command - hover, time)
        assert scores[axis]["simulated"] == pytest.approx(expected, rel=0.02), (axis, scores[axis])
    assert [scores[a]["simulated"] > 0 for a in AXES] == [True, False, True, False, True, False]


@pytest.mark.parametrize("task_agnostic", [False, True])
def test_predicted_velocity_is_read_from_the_velocity_dims(task_agnostic):
    cfg = _env_cfg()
    model = WorldModel(dataclasses.replace(TINY, task_agnostic=task_agnostic), env_spaces(cfg))
    decoded = torch.tensor([0.1, 0.2, 0.3, 1.5, -0.5, 0.25, 0.0, 0.0, 1.0])[model.sensory_dims]
    model.sensory_head = _ConstantSensory(decoded)
    scores = action_response(model, cfg, horizon=4, episodes=2)
    for number, axis in enumerate(AXES):
        assert scores[axis]["predicted"] == pytest.approx((1.5, -0.5, 0.25)[number // 2], rel=1e-5)
        assert scores[axis]["gain"] == pytest.approx(scores[axis]["predicted"] / scores[axis]["simulated"])


def test_needs_a_sensory_decoder():
    cfg = _env_cfg()
    with pytest.raises(ValueError, match="sensory_decoder"):
        action_response(WorldModel(dataclasses.replace(TINY, sensory_decoder="off"), env_spaces(cfg)), cfg)
