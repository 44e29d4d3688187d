"""Guidance by the privileged planner (``imitation``): the labels against the planner called directly, their place
in the replay, the pairs an update imitates, the behaviour-cloning step, the trainer's wiring and the config's
ranges."""

from __future__ import annotations

import copy

import pytest
import torch

from mad.algos.collect import Collector, normalise_action
from mad.algos.dreamer import ActorCritic, ActorCriticConfig, Guidance
from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer
from mad.algos.imitation import ImitationConfig, PlannerLabels, guidance
from mad.algos.replay import EXPERT_KEY
from mad.algos.world_model_trainer import build_replay, env_spaces
from mad.config import ConfigError, load_config
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import make_policy
from mad.models.rssm import State
from mad.models.world_model import WorldModel
from mad.planners.policies import PrivilegedPolicy
from mad.sim.scene import SceneConfig


def _env(n: int = 4, seed: int = 2, episode_time: float = 1.0) -> NavigationEnv:
    scene = SceneConfig(kind="cluttered", n_obstacles=12)
    return NavigationEnv(NavigationConfig(n_envs=n, seed=seed, scene=scene, episode_time=episode_time))


def _step_with(env: NavigationEnv, action: torch.Tensor) -> tuple[dict, torch.Tensor]:
    """One env step with ``action``; the observation and the next ``is_first``."""
    obs, _, terminated, truncated, _ = env.step(action)
    return obs, terminated | truncated


def test_labels_are_the_planner_actions_in_the_visited_states():
    """Two envs on the same seed, one labelled every step, one flown by the planner itself: while a wander policy
    flies the first, the planner's own actions in the second (the same states, the same episode starts) are the
    labels."""
    labelled, reference = _env(), _env()
    labels = PlannerLabels(labelled, ImitationConfig(weight=1.0, every=1))
    planner = PrivilegedPolicy(reference, ImitationConfig().planner)
    behaviour = make_policy("wander", labelled, seed=5)
    obs, obs_reference = labelled.reset(), reference.reset()
    is_first = torch.ones(labelled.n_envs, dtype=torch.bool)
    for _ in range(45):  # (episodes of 30 steps: a reset in between)
        label = labels({**obs, "is_first": is_first})
        expected = planner({**obs_reference, "is_first": is_first})
        torch.testing.assert_close(label, expected, rtol=0, atol=0)
        action = behaviour({**obs, "is_first": is_first})
        obs, is_first = _step_with(labelled, action)
        obs_reference, _ = _step_with(reference, action)


def test_labels_every_k_steps_are_nan_in_between_and_see_every_episode_start():
    env = _env(n=3)
    labels = PlannerLabels(env, ImitationConfig(weight=1.0, every=3))
    seen: list[torch.Tensor] = []
    planner = labels.planner

    def recording(obs):
        seen.append(obs["is_first"].clone())
        return planner(obs)

    labels.planner = recording
    obs = env.reset()
    flags = [torch.tensor([True, True, True]), torch.tensor([False, True, False]), torch.tensor([True, False, False])]
    flags += [torch.zeros(3, dtype=torch.bool)] * 3
    out = [labels({**obs, "is_first": f}) for f in flags]
    assert [bool(torch.isfinite(o).all()) for o in out] == [True, False, False, True, False, False]
    assert all(bool(torch.isnan(o).all()) for o in out[1:3] + out[4:])
    assert torch.equal(seen[0], flags[0])
    assert torch.equal(seen[1], flags[1] | flags[2])  # the starts between the calls are handed on


def test_the_replay_stores_the_teacher_action_beside_the_action_taken():
    """Entry t holds the behaviour's action and the teacher's, both taken in the state of entry t - 1 (oracle: a
    scripted teacher whose actions are recorded as they are asked for); NaN on every episode's first entry."""
    env = _env(n=2, episode_time=0.5)
    replay = build_replay(2 * 64, env, env_spaces(env.cfg), expert_actions=True)
    asked: list[torch.Tensor] = []
    straight = make_policy("straight", env)

    def teacher(obs):
        action = straight(obs) + 1.0  # (differs from the behaviour's)
        asked.append(normalise_action(env, action))
        return action

    collector = Collector(env, replay, make_policy("wander", env, seed=1), teacher)
    for _ in range(40):
        collector.step()
    stored = replay.sequences()
    is_first, label = stored["is_first"], stored[EXPERT_KEY]
    assert bool(torch.isnan(label[is_first]).all())
    assert bool(torch.isfinite(label[~is_first]).all())
    for env_id in range(2):  # the labels in order, skipping the episode starts, are the teacher's answers
        in_order = label[env_id][~is_first[env_id]]
        torch.testing.assert_close(in_order, torch.stack([a[env_id] for a in asked]))


def test_a_replay_without_the_field_refuses_labels_and_one_with_it_needs_them():
    env = _env(n=2)
    plain = Collector(
        env, build_replay(128, env, env_spaces(env.cfg)), make_policy("hover", env), make_policy("hover", env)
    )
    with pytest.raises(ValueError, match="has no field for the teacher"):
        plain.step()
    env = _env(n=2)
    labelled = Collector(
        env, build_replay(128, env, env_spaces(env.cfg), expert_actions=True), make_policy("hover", env)
    )
    with pytest.raises(ValueError, match="stores the teacher"):
        labelled.step()


def test_guidance_pairs_each_label_with_the_previous_posterior():
    batch, steps, deter = 2, 5, 3
    deter_values = torch.arange(batch * steps * deter, dtype=torch.float32).view(batch, steps, deter)
    stoch = torch.zeros(batch, steps, 1, 2)
    posterior = State(deter_values, stoch, stoch)
    label = torch.randn(batch, steps, 3)
    label[0, 2] = float("nan")  # no label asked for
    is_first = torch.zeros(batch, steps, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 3] = True  # an episode start: its label belongs to no state of the window
    label[1, 3] = float("nan")
    guide = guidance(posterior, {EXPERT_KEY: label, "is_first": is_first}, weight=2.0)
    expected = [(0, 1), (0, 3), (0, 4), (1, 1), (1, 2), (1, 4)]  # (row, entry of the label)
    torch.testing.assert_close(guide.action, torch.stack([label[r, t] for r, t in expected]))
    torch.testing.assert_close(guide.feature, torch.stack([posterior.feature[r, t - 1] for r, t in expected]))
    assert guide.weight == 2.0
    none = torch.full_like(label, float("nan"))
    assert guidance(posterior, {EXPERT_KEY: none, "is_first": is_first}, weight=2.0) is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_behaviour_cloning_steps_fit_the_teacher(seed):
    """Imitation alone drives the actor's mean onto a teacher that is a fixed function of the features (and its
    critic does not move)."""
    torch.manual_seed(seed)
    agent = ActorCritic(ActorCriticConfig(units=32, layers=1, actor_lr=3e-3), features=6, actions=3)
    feature = torch.randn(256, 6)
    teacher = torch.tanh(feature[:, :3] - 0.5 * feature[:, 3:])
    guide = Guidance(feature, teacher, weight=1.0)
    critic = copy.deepcopy(agent.critic.state_dict())
    before = float(agent.imitation_loss(guide).detach())
    for _ in range(300):
        agent.imitate(guide)
    assert float(agent.imitation_loss(guide).detach()) < 0.1 * before
    assert all(torch.equal(v, agent.critic.state_dict()[k]) for k, v in critic.items())


def test_guided_update_moves_the_actor_toward_the_teacher():
    """The same imagination update with and without a heavily weighted guide: the guided actor's mean ends nearer
    the teacher's actions."""
    cfg = load_config(DreamerTrainConfig, "mad-dreamer/tiny")
    env = _env(n=2)
    torch.manual_seed(0)
    model = WorldModel(cfg.model, env_spaces(env.cfg))
    agent = ActorCritic(cfg.agent, model.rssm.feature_size, 3)
    guided = copy.deepcopy(agent)
    start = model.rssm.initial(8, "cpu")
    feature = torch.randn(64, model.rssm.feature_size)
    guide = Guidance(feature, torch.full((64, 3), 0.7), weight=100.0)
    for _ in range(20):
        metrics = guided.update(model, start, guide)
        agent.update(model, start)
    assert "agent/imitation_loss" in metrics
    with torch.no_grad():
        assert float(guided.imitation_loss(guide)) < 0.5 * float(agent.imitation_loss(guide))


def test_the_trainer_imitates_alone_while_pretraining_then_beside_imagination(tmp_path):
    overrides = ["env_steps=320", "prefill=160", "replay_ratio=8", "eval_every=100000", "pretrain_updates=4",
                 "prefill_behaviour=wander", "imitation.weight=1", "imitation.every=2"]  # fmt: skip
    cfg = load_config(DreamerTrainConfig, "mad-dreamer/tiny", overrides)
    trainer = DreamerTrainer(cfg, tmp_path / "run")
    assert EXPERT_KEY in trainer.replay.data
    critic = copy.deepcopy(trainer.agent.critic.state_dict())
    actor = copy.deepcopy(trainer.agent.actor.state_dict())
    for _ in range(cfg.prefill // cfg.env.n_envs):
        trainer.collector.step()
        trainer.env_steps += cfg.env.n_envs
    pretraining = [trainer.update() for _ in range(cfg.pretrain_updates)]
    assert all("agent/imitation_loss" in m and "agent/critic_loss" not in m for m in pretraining)
    assert all(torch.equal(v, trainer.agent.critic.state_dict()[k]) for k, v in critic.items())
    assert any(not torch.equal(v, trainer.agent.actor.state_dict()[k]) for k, v in actor.items())
    after = trainer.update()
    assert "agent/imitation_loss" in after and "agent/critic_loss" in after
    plain = DreamerTrainer(load_config(DreamerTrainConfig, "mad-dreamer/tiny", overrides[:-2]), tmp_path / "plain")
    assert EXPERT_KEY not in plain.replay.data and plain.collector.teacher is None


@pytest.mark.parametrize(("override", "message"), [("imitation.weight=-1", "imitation.weight"),
                                                   ("imitation.every=0", "imitation.every"),
                                                   ("imitation.planner.horizon=0", "planner.horizon")])  # fmt: skip
def test_imitation_settings_out_of_range_are_refused_by_name(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(DreamerTrainConfig, "mad-dreamer/tiny", [override])


def test_a_warm_start_stops_labelling_and_imitating_at_until(tmp_path):
    steps = {"collected": 0}
    env = _env(n=2)
    labels = PlannerLabels(env, ImitationConfig(weight=1.0, until=100), lambda: steps["collected"])
    obs = {**env.reset(), "is_first": torch.ones(2, dtype=torch.bool)}
    assert bool(torch.isfinite(labels(obs)).all())
    steps["collected"] = 100
    assert bool(torch.isnan(labels(obs)).all())
    overrides = ["env_steps=320", "prefill=160", "replay_ratio=8", "eval_every=100000", "imitation.weight=1",
                 "imitation.until=240"]  # fmt: skip
    trainer = DreamerTrainer(load_config(DreamerTrainConfig, "mad-dreamer/tiny", overrides), tmp_path / "run")
    trainer.train(progress=False)
    replay = trainer.replay  # (not wrapped: each env's entries from slot 0 in collection order)
    collected_after = (320 - 240) // trainer.env.n_envs  # vector steps after until: each env's last entries
    for env_id, count in enumerate(replay.count.tolist()):
        stored = replay.data[EXPERT_KEY][env_id, :count]
        assert bool(torch.isfinite(stored[1:4]).all()) and bool(torch.isnan(stored[-collected_after:]).all())
    assert trainer.updates > 0 and "agent/imitation_loss" not in trainer.update()
