"""The config checks every dataclass config shares (mad/config.py), and what the ``paper`` presets keep."""

from __future__ import annotations

import pytest

from mad.algos.imitation import ImitationConfig
from mad.algos.registry import ALGORITHMS
from mad.config import ConfigError, check_bool, load_config
from mad.envs.curriculum import CurriculumConfig
from mad.envs.navigation import RewardConfig


@pytest.mark.parametrize("value", [True, False])
def test_check_bool_takes_bools(value):
    check_bool("agent.flag", value)
    check_bool("agent.flag", value, optional=True)


def test_check_bool_takes_none_only_where_optional():
    check_bool("validation.side_walls", None, optional=True)
    with pytest.raises(ConfigError, match=r"agent\.flag must be true or false, got None"):
        check_bool("agent.flag", None)


@pytest.mark.parametrize("value", ["false", "true", 0, 1, 1.0])
def test_check_bool_refuses_look_alikes_and_names_the_field(value):
    """``"false"`` is truthy and ``0`` / ``1`` compare equal to the bools: each is refused, naming the field and
    what it takes."""
    with pytest.raises(ConfigError, match=r"^grid\.flag must be true or false, got "):
        check_bool("grid.flag", value)
    with pytest.raises(ConfigError, match=r"^grid\.flag must be true, false or null, got "):
        check_bool("grid.flag", value, optional=True)


@pytest.mark.parametrize("algo", ["mad-dreamer", "dreamer", "ppo", "shac", "mad-ppo", "mad-shac"])
def test_paper_presets_keep_the_papers_reward_and_no_curriculum(algo):
    """The departures the ``cpu`` presets adopt or offer (exit, progress, arrival and proximity terms, the curriculum
    and its validation gate, imitation of the planner) are options: every ``paper`` preset trains on eq. (3)'s
    weights alone, on the configured task, without a teacher."""
    cfg = load_config(ALGORITHMS[algo].config, f"{algo}/paper", [])
    assert cfg.env.reward == RewardConfig(), cfg.env.reward
    assert RewardConfig().exit == RewardConfig().progress == RewardConfig().arrival == RewardConfig().proximity == 0
    assert cfg.env.curriculum == CurriculumConfig() and not cfg.env.curriculum.enabled
    assert not getattr(cfg, "imitation", ImitationConfig()).enabled  # (the Dreamers': no planner teaches them)
