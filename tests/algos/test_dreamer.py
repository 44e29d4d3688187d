"""Dreamer: lambda-returns and return normalisation against hand computation, the actor's bounds, the agent's
update, training, resume, NaN stop, and learning a trivial task."""

from __future__ import annotations

import copy
import dataclasses
import json

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mad.algos.checkpoints import load_agent, load_dreamer, load_world_model
from mad.algos.collect import hover_action
from mad.algos.dreamer import Actor, ActorCritic, ActorCriticConfig, ReturnNormaliser, lambda_returns
from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer
from mad.algos.run import CHECKPOINT
from mad.algos.validation import BEST
from mad.cli import main
from mad.config import ConfigError, load_config
from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import REWARD_TERMS
from mad.models.rssm import State
from mad.models.world_model import WorldModel, WorldModelConfig
from mad.utils.checkpoint import load_checkpoint

SHORT = ["env_steps=320", "eval_every=100000", "replay_ratio=4"]


def _config(algo="mad-dreamer", *overrides):
    return load_config(DreamerTrainConfig, f"{algo}/tiny", [*SHORT, *overrides])


def test_lambda_returns_by_hand():
    reward = torch.tensor([[1.0, 2.0]])
    continuation = torch.tensor([[1.0, 0.5]])
    value = torch.tensor([[0.5, 1.0, 3.0]])
    # R_1 = 2 + 0.9 * 0.5 * (0.2 * 3 + 0.8 * 3) = 3.35;  R_0 = 1 + 0.9 * (0.2 * 1 + 0.8 * 3.35) = 3.592
    returns = lambda_returns(reward, continuation, value, gamma=0.9, lam=0.8)
    assert torch.allclose(returns, torch.tensor([[3.592, 3.35]]))


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 6), st.floats(0.5, 1.0), st.integers(0, 10_000))
def test_lambda_returns_limits(horizon, gamma, seed):
    """lam = 0 is the one-step TD target; lam = 1 the discounted reward sum bootstrapped with the last value."""
    g = torch.Generator().manual_seed(seed)
    reward = torch.randn(3, horizon, generator=g)
    continuation = (torch.rand(3, horizon, generator=g) > 0.3).float()
    value = torch.randn(3, horizon + 1, generator=g)
    td = lambda_returns(reward, continuation, value, gamma, 0.0)
    assert torch.allclose(td, reward + gamma * continuation * value[:, 1:], atol=1e-5)
    monte_carlo = lambda_returns(reward, continuation, value, gamma, 1.0)
    for t in range(horizon):
        total, discount = torch.zeros(3), torch.ones(3)
        for k in range(t, horizon):
            total = total + discount * reward[:, k]
            discount = discount * gamma * continuation[:, k]
        assert torch.allclose(monte_carlo[:, t], total + discount * value[:, -1], atol=1e-4)


def test_return_normaliser_percentiles_ema_and_floor():
    normaliser = ReturnNormaliser(decay=0.99)
    returns = torch.linspace(0.0, 100.0, 101)  # percentiles 5 and 95 are exactly 5 and 95
    assert torch.isclose(normaliser.update(returns), torch.tensor(90.0))
    # second batch: percentiles 15 and 195 -> EMA 0.99 * (5, 95) + 0.01 * (15, 195)
    scale = normaliser.update(2 * returns + 5)
    assert torch.isclose(normaliser.low, torch.tensor(5.1)) and torch.isclose(normaliser.high, torch.tensor(96.0))
    assert torch.isclose(scale, torch.tensor(90.9))
    flat = ReturnNormaliser(decay=0.99)
    assert flat.update(torch.full((50,), 3.0)) == 1.0  # a range below 1 is floored at 1: no amplification


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.01, 100.0))
def test_actor_mean_and_std_stay_in_bounds(seed, scale):
    torch.manual_seed(seed)
    actor = Actor(8, 3, 16, 1, min_std=0.1, max_std=1.0, init_std=0.25)
    policy = actor(scale * torch.randn(64, 8))
    assert policy.mean.abs().max() <= 1.0
    std = policy.base_dist.scale
    assert std.min() >= 0.1 - 1e-6 and std.max() <= 1.0 + 1e-6


def test_untrained_actor_starts_at_initial_mean_and_std():
    actor = Actor(8, 3, 16, 1, min_std=0.1, max_std=1.0, init_std=0.25, initial_mean=[0.0, 0.0, -0.5])
    torch.nn.init.zeros_(actor.net[-1].weight)
    torch.nn.init.zeros_(actor.net[-1].bias[3:])
    policy = actor(torch.randn(5, 8))
    assert torch.allclose(policy.mean, torch.tensor([0.0, 0.0, -0.5]).expand(5, 3), atol=1e-6)
    assert torch.allclose(policy.base_dist.scale, torch.full((5, 3), 0.25), atol=1e-6)


class _PointModel:
    """A known world model for the actor-critic alone: the feature is a 3-D position, an action moves it by
    ``0.2 a`` and the reward of reaching ``x'`` is ``-|x'|``, so the best action points at the origin."""

    class rssm:
        @staticmethod
        def img_step(state: State, action: torch.Tensor, sample: bool = True) -> State:
            return State(state.deter + 0.2 * action, state.stoch, state.logits)

    @staticmethod
    def decode(feature: torch.Tensor, names) -> dict[str, torch.Tensor]:
        position = feature[..., :3]
        return {"reward": -position.norm(dim=-1), "continuation": torch.ones_like(position[..., 0])}


@pytest.mark.learning
@pytest.mark.parametrize("actor_gradient", ["reinforce", "dynamics"])
def test_actor_critic_solves_a_known_imagined_problem(actor_gradient, learning_seed, learning_record):
    """Either actor gradient (REINFORCE on normalised lambda-returns, or the returns backpropagated through the
    model) with the two-hot critic finds the analytic optimum of :class:`_PointModel`: after 200 updates the mean
    action points at the origin from random positions (the untrained actor's direction is unrelated to it) and
    the imagined return has improved. Sweep (seeds 0-7, both gradients): alignment -0.65..0.06 before, 0.95-0.99
    after (asserted > 0.9); |return| of the last 20 updates 0.26-0.35 of the first 20's (asserted < 0.5)."""
    torch.manual_seed(learning_seed)
    cfg = ActorCriticConfig(
        units=64, layers=1, starts=256, horizon=16, actor_lr=1e-3, critic_lr=1e-3, actor_gradient=actor_gradient
    )
    agent = ActorCritic(cfg, features=3, actions=3)
    empty = torch.zeros(256, 0, 1)
    probe = torch.rand(1000, 3) * 2 - 1

    def alignment() -> float:  # mean cosine between the mean action and the direction to the origin
        with torch.no_grad():
            action = agent.actor(probe).mean
        return torch.nn.functional.cosine_similarity(action, -probe, dim=-1).mean().item()

    before = alignment()
    returns = []
    for _ in range(200):
        metrics = agent.update(_PointModel(), State(torch.rand(256, 3) * 4 - 2, empty, empty))
        returns.append(metrics["agent/return"].item())
    after = alignment()
    learning_record(
        before=before, after=after, first_return=sum(returns[:20]) / 20, last_return=sum(returns[-20:]) / 20
    )
    assert before < 0.5  # the untrained actor does not already point at the origin
    assert after > 0.9
    assert sum(returns[-20:]) / 20 > 0.5 * sum(returns[:20]) / 20  # returns are negative: |R| at least halved


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_dynamics_gradient_trains_the_actor_alone(precision):
    """``actor_gradient=dynamics`` differentiates the returns through the world model without training it: after
    an update the model's parameters hold no gradient and are unchanged, while the actor has moved (the reward
    head's output layer is randomised: zero-initialised, it would pass no gradient back); under
    ``agent.precision=bfloat16`` too, with the imagined states in float32."""
    torch.manual_seed(0)
    model = WorldModel(
        WorldModelConfig(deter=16, groups=2, classes=4, units=16, layers=1, embed=8, sensory_embed=8, cnn_channels=2)
    )
    torch.nn.init.normal_(model.reward_head[-1].weight, std=0.1)
    before = copy.deepcopy(model.state_dict())
    cfg = ActorCriticConfig(units=16, layers=1, starts=8, horizon=4, actor_gradient="dynamics", precision=precision)
    agent = ActorCritic(cfg, model.rssm.feature_size, 3)
    actor_before = copy.deepcopy(agent.actor.state_dict())
    start = model.rssm.img_step(model.rssm.initial(8, "cpu"), torch.rand(8, 3) * 2 - 1)
    states, actions = agent.imagine(model, start)
    assert states.deter.dtype == actions.dtype == torch.float32
    metrics = agent.update(model, start)
    assert all(torch.isfinite(v) for v in metrics.values())
    assert all(p.grad is None for p in model.parameters())
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    assert any(not torch.equal(v, actor_before[k]) for k, v in agent.actor.state_dict().items())


class _SurvivalModel:
    """A known world model where only surviving pays: the feature is the last action, every step earns +1, and
    the flight goes on with probability ``sigmoid(4 a_x)``, so the best actions push x positive. The reward does
    not depend on the action: a gradient can only come through the continuation."""

    class rssm:
        @staticmethod
        def img_step(state: State, action: torch.Tensor, sample: bool = True) -> State:
            return State(action, state.stoch, state.logits)

    @staticmethod
    def decode(feature: torch.Tensor, names) -> dict[str, torch.Tensor]:
        return {"reward": torch.ones_like(feature[..., 0]), "continuation": torch.sigmoid(4.0 * feature[..., 0])}


def _toy_agent(**options) -> ActorCritic:
    """A small dynamics-gradient actor-critic on 3-d features and actions, no entropy bonus, with ``options``."""
    cfg = ActorCriticConfig(
        units=32,
        layers=1,
        starts=128,
        horizon=8,
        actor_lr=1e-3,
        critic_lr=1e-3,
        entropy=0.0,
        actor_gradient="dynamics",
        **options,
    )
    return ActorCritic(cfg, features=3, actions=3)


def _mean_x(agent: ActorCritic, probe: torch.Tensor) -> float:
    with torch.no_grad():
        return agent.actor.mean_action(probe)[:, 0].mean().item()


def test_continuation_gradient_is_what_teaches_survival():
    """On :class:`_SurvivalModel` the returns' only dependence on the actions is through the predicted
    continuation. Detached (the default), the first update gives the actor an exactly zero gradient (constant
    reward, zero-initialised critic output, no entropy bonus) and it does not move; with
    ``agent.continuation_gradient`` its gradient is non-zero and the step raises the mean x action."""
    empty = torch.zeros(128, 0, 1)
    probe = torch.rand(256, 3) * 2 - 1
    for continuation_gradient in (False, True):
        torch.manual_seed(0)
        agent = _toy_agent(continuation_gradient=continuation_gradient)
        before, mean_before = copy.deepcopy(agent.actor.state_dict()), _mean_x(agent, probe)
        metrics = agent.update(_SurvivalModel(), State(torch.rand(128, 3) * 2 - 1, empty, empty))
        moved = any(not torch.equal(v, before[k]) for k, v in agent.actor.state_dict().items())
        assert (metrics["agent/actor_grad_norm"].item() > 0) == continuation_gradient
        assert moved == continuation_gradient
        if continuation_gradient:
            assert _mean_x(agent, probe) > mean_before


@pytest.mark.learning
def test_continuation_gradient_learns_to_survive(learning_seed, learning_record):
    """With ``agent.continuation_gradient`` the actor learns :class:`_SurvivalModel`'s survival direction:
    after 300 updates the mean x action from random states exceeds 0.8 (untrained: near 0). Sweep (seeds 0-7):
    -0.17..0.20 before, 0.85-0.91 after."""
    torch.manual_seed(learning_seed)
    agent = _toy_agent(continuation_gradient=True)
    empty = torch.zeros(128, 0, 1)
    probe = torch.rand(256, 3) * 2 - 1
    before = _mean_x(agent, probe)
    for _ in range(300):
        agent.update(_SurvivalModel(), State(torch.rand(128, 3) * 2 - 1, empty, empty))
    after = _mean_x(agent, probe)
    learning_record(before=before, after=after)
    assert abs(before) < 0.3
    assert after > 0.8


class _StepModel(_PointModel):
    """:class:`_PointModel`'s dynamics with a reward that jumps: +1 for reaching ``x' > 0.5``, else 0 (the
    arrival bonus in one dimension). Its derivative is zero wherever it exists: no pathwise gradient."""

    @staticmethod
    def decode(feature: torch.Tensor, names) -> dict[str, torch.Tensor]:
        reward = (feature[..., 0] > 0.5).float()
        return {"reward": reward, "continuation": torch.ones_like(reward)}


def test_reinforce_mix_sees_a_reward_that_jumps():
    """On :class:`_StepModel` the pure dynamics gradient of the first update is exactly zero (step reward,
    zero-initialised critic output, no entropy bonus): the actor does not move. With ``agent.reinforce_mix`` the
    sampled actions that reach the bonus earn more than those that do not, and the actor moves."""
    empty = torch.zeros(128, 0, 1)
    for reinforce_mix in (0.0, 0.5):
        torch.manual_seed(0)
        agent = _toy_agent(reinforce_mix=reinforce_mix)
        before = copy.deepcopy(agent.actor.state_dict())
        metrics = agent.update(_StepModel(), State(torch.rand(128, 3) * 2 - 1, empty, empty))
        moved = any(not torch.equal(v, before[k]) for k, v in agent.actor.state_dict().items())
        assert (metrics["agent/actor_grad_norm"].item() > 0) == bool(reinforce_mix)
        assert moved == bool(reinforce_mix)


@pytest.mark.learning
def test_reinforce_mix_learns_a_reward_that_jumps(learning_seed, learning_record):
    """With ``agent.reinforce_mix=0.5`` the actor learns to reach :class:`_StepModel`'s bonus: after 300 updates
    the mean x action from random states exceeds 0.5 (untrained: near 0), and more imagined steps earn it. Sweep
    (seeds 0-7): mean x action -0.17..0.20 before, 0.90-0.94 after; imagined reward 0.21-0.38 in the first 20
    updates, 0.63-0.65 in the last 20."""
    torch.manual_seed(learning_seed)
    agent = _toy_agent(reinforce_mix=0.5)
    empty = torch.zeros(128, 0, 1)
    probe = torch.rand(256, 3) * 2 - 1
    before, rewards = _mean_x(agent, probe), []
    for _ in range(300):
        metrics = agent.update(_StepModel(), State(torch.rand(128, 3) * 2 - 1, empty, empty))
        rewards.append(metrics["agent/imagined_reward"].item())
    after = _mean_x(agent, probe)
    first, last = sum(rewards[:20]) / 20, sum(rewards[-20:]) / 20
    learning_record(before=before, after=after, first_reward=first, last_reward=last)
    assert abs(before) < 0.3
    assert after > 0.5
    assert last > first + 0.1


def test_mixing_options_need_the_dynamics_gradient():
    with pytest.raises(ConfigError, match=r"agent\.continuation_gradient=true needs"):
        ActorCriticConfig(continuation_gradient=True)
    with pytest.raises(ConfigError, match=r"agent\.continuation_gradient must be true or false"):
        ActorCriticConfig(actor_gradient="dynamics", continuation_gradient="yes")
    with pytest.raises(ConfigError, match=r"agent\.reinforce_mix=0\.5 needs"):
        ActorCriticConfig(reinforce_mix=0.5)
    with pytest.raises(ConfigError, match=r"agent\.reinforce_mix"):
        ActorCriticConfig(actor_gradient="dynamics", reinforce_mix=1.5)


@pytest.mark.learning
def test_actor_critic_learns_the_trivial_task_on_the_true_dynamics(trivial_task, learning_seed, learning_record):
    """The agent's learning step (:meth:`ActorCritic.learn`) on trajectories of the simulator itself in place of
    the world model, the actor reading the true 9-d proprioception: 600 updates of 128 x 16 steps take the
    untrained hovering actor (4.4 m from the target at the time-out) to within a third of that, with no more than
    2 of 16 held-out episodes crashing. Arrival within 0.5 m is not asserted: some seeds settle ~1 m short, where the
    paper's reward is nearly flat. Sweep (seeds 0-7): final distance 0.49-1.06 m (asserted < 1.33 m; six seeds
    arrived in 16 of 16 episodes, seed 2 in 11, seed 1 in none), reward per step 0.318 -> 0.454-0.550 (asserted
    > 0.418), no crash. Jerk weight 0 and
    gamma 0.95: with the paper's jerk term the REINFORCE gradient shrinks the standard deviation to its floor within
    ~100 updates and the task is not solved in 1,000 (docs/agents.md). With 32 trajectories per
    update it learns for one seed in three, and an actor learning rate of 1e-3 reaches 16 of 16 and loses it again."""
    from mad.algos.collect import denormalise_action
    from mad.envs.navigation import NavigationEnv

    overrides = [*trivial_task.overrides, "env.reward.jerk=0", "env.render_depth=false", "env.grid_maps=false"]
    env_cfg = load_config(
        DreamerTrainConfig, "dreamer/tiny", [*overrides, f"env.seed={learning_seed}", "env.n_envs=128"]
    ).env
    env = NavigationEnv(env_cfg)
    torch.manual_seed(learning_seed)
    cfg = ActorCriticConfig(units=64, layers=1, horizon=16, gamma=0.95, actor_lr=3e-4, critic_lr=1e-3)
    agent = ActorCritic(cfg, features=9, actions=3, initial_mean=hover_action(env))

    def score() -> dict:
        def policy(eval_env):
            return lambda obs: denormalise_action(eval_env, agent.actor.mean_action(obs["proprioception"]))

        return evaluate_policy(dataclasses.replace(env_cfg, seed=999), policy, episodes=16)

    before = score()
    current = env.reset()["proprioception"]
    for _ in range(600):
        # An episode that ends inside the window ends the trajectory there (continuation 0; a truncation adds
        # the bootstrap gamma v(final observation) to its reward): later steps get zero weight in the losses.
        features, actions, rewards, continuations = [current], [], [], []
        with torch.no_grad():
            for _ in range(cfg.horizon):
                action = agent.actor(current).sample()
                obs, reward, terminated, truncated, info = env.step(denormalise_action(env, action))
                final = info["final_observation"]["proprioception"]
                reward = reward + cfg.gamma * truncated * agent.critic.value(final)
                features.append(final)
                actions.append(action)
                rewards.append(reward)
                continuations.append((~(terminated | truncated)).float())
                current = obs["proprioception"]
        agent.learn(*(torch.stack(x, 1) for x in (features, actions, rewards, continuations)))
    after = score()
    learning_record(before=before, after=after)
    assert before["success_rate"] == 0.0
    assert after["final_distance"] < 0.3 * before["final_distance"], (before, after)
    assert after["reward_per_step"] > before["reward_per_step"] + 0.1, (before, after)
    assert after["collision_rate"] + after["out_of_arena_rate"] <= 0.125, after


DYNAMICS_RECIPE = [  # the trivial-task Dreamer recipe (docs/agents.md)
    "prefill=1000",
    "prefill_behaviour=wander",
    "pretrain_updates=300",
    "env.reward.jerk=0",
    "env.n_envs=8",
    "agent.actor_gradient=dynamics",
    "agent.gamma=0.95",
    "agent.starts=64",
    "agent.horizon=16",
    "agent.actor_lr=3e-4",
    "replay.terminal_fraction=0.25",
    "replay.capacity=20000",
    "batch_size=8",
    "sequence_length=16",
    "replay_ratio=16",
    "env_steps=12000",
    "eval_every=100000",
    "validation.every=500",
    "validation.episodes=16",
    "tensorboard=false",
]


@pytest.mark.parametrize(
    "algo, weights",
    [
        ("dreamer", ["model.sensory_scale=1000"]),
        ("mad-dreamer", ["model.grid_scale=0.01", "model.sensory_scale=1000"]),
    ],
    ids=["dreamer", "mad-dreamer"],
)
@pytest.mark.learning(minutes=5)
def test_dreamer_learns_to_fly_to_a_near_target(tmp_path, trivial_task, algo, weights, learning_seed, learning_record):
    """End to end in about four minutes on one core: collect, train the world model online, train the actor in
    imagination only (the dynamics gradient), act on the posterior. The untrained actor hovers 4.48 m from the
    target; after 1,675 updates (12,000 env steps; batches of 8 sequences of 16 steps, imagination from 64 starts)
    the agent that did best on validation flights (``best.pt``, every 500 env steps, scenes never trained on) flies
    toward it on the held-out scenes without crashing (asserted: final distance < 2.91 m, no more than 2 of 16
    crashes or exits). Sweep on an AVX2-only AMD CPU, seeds 0-7, final distance in m (arrivals of 16): MAD-Dreamer
    (the cpu preset's loss weights: maps x0.01, sensory x1000) 0.47 / 0.48 / 0.49 / 0.49 / 0.48 / 0.55 / 0.49 /
    0.53 (16 / 15 / 16 / 16 / 16 / 14 / 16 / 15), DreamerV3 0.80 / 0.68 / 0.54 / 0.49 / 0.52 / 0.49 / 0.49 / 1.16
    (6 / 13 / 14 / 16 / 14 / 16 / 16 / 12), no crash; 210-280 s each on a core (the recipe before, batches of 16 x
    16 from 128 starts at replay ratio 32: ~360 s, MAD-Dreamer 0.46-0.72
    m). Halving the sequences too (8 x 8, replay ratio 8) left MAD-Dreamer seeds 1 / 2 / 4 at 2.87 / 4.03 / 4.48 m;
    8,000 env steps on these batches left seed 3 at 5.55 m (14 of 16 crashes or exits) and seed 5 at 2.62 m (4).
    The last checkpoint instead of ``best.pt`` ended, in an older sweep, MAD-Dreamer seed 5 at 5.19 m and DreamerV3
    seed 5 at 2.52 m, circling: the policies swing around the target from one checkpoint to the next
    (docs/agents.md)."""
    overrides = [*trivial_task.overrides, *DYNAMICS_RECIPE, *weights, *trivial_task.seeded(learning_seed)]
    cfg = load_config(DreamerTrainConfig, f"{algo}/tiny", overrides)
    before, after = trivial_task.before_and_after(DreamerTrainer(cfg, tmp_path / "run"), checkpoint=BEST)
    learning_record(before=before, after=after)
    assert before["success_rate"] == 0.0 and before["final_distance"] > 4.0, before
    assert after["final_distance"] < 0.65 * before["final_distance"], (before, after)
    assert after["collision_rate"] + after["out_of_arena_rate"] <= 0.125, after


def test_task_agnostic_model_is_rejected():
    with pytest.raises(ConfigError, match="task_agnostic"):
        _config("mad-dreamer", "model.task_agnostic=true")


@pytest.mark.parametrize("algo", ["mad-dreamer", "dreamer"])
def test_train_checkpoint_and_eval(tmp_path, algo):
    """Both variants train end to end; the checkpoint loads as a world model and as an agent that flies."""
    trainer = DreamerTrainer(_config(algo), tmp_path / "run")
    trainer.train(progress=False)
    assert trainer.updates > 0 and trainer.env_steps >= 320
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    logged = set().union(*records)
    assert {"agent/actor_loss", "agent/critic_loss", "agent/entropy", "loss/total", "env_steps_per_s"} <= logged
    assert {f"reward/{name}" for name in REWARD_TERMS} <= logged
    model, _ = load_world_model(tmp_path / "run" / CHECKPOINT)
    assert (model.cfg.target == "grids") == (algo == "mad-dreamer")
    policy, cfg = load_agent(tmp_path / "run" / CHECKPOINT)
    scores = evaluate_policy(cfg.env, policy, episodes=3)
    rates = [scores[f"{k}_rate"] for k in ("success", "collision", "time_out", "out_of_arena")]
    assert abs(sum(rates) - 1.0) < 1e-6
    torch.rand(7)  # whatever the caller's RNG did, the sampled latents repeat: the same scores
    again = evaluate_policy(cfg.env, policy, episodes=3)
    assert {k: v for k, v in again.items() if v == v} == {k: v for k, v in scores.items() if v == v}


def test_resume_continues_counters_and_optimisers(tmp_path):
    run = tmp_path / "run"
    first = DreamerTrainer(_config(), run)
    first.train(progress=False)
    saved = load_checkpoint(run / CHECKPOINT)
    resumed = DreamerTrainer(_config("mad-dreamer", "env_steps=480"), run, resume=True)
    assert (resumed.env_steps, resumed.updates) == (first.env_steps, first.updates)
    for name in ("actor", "critic"):
        state = getattr(resumed.agent, f"{name}_optimizer").state_dict()["state"]
        expected = saved["agent_optimizer"][name]["state"]
        assert state.keys() == expected.keys()
        assert all(torch.equal(state[k]["exp_avg"], expected[k]["exp_avg"]) for k in state)
    for key, value in resumed.agent.state_dict().items():
        assert torch.equal(value, saved["agent"][key])
    resumed.train(progress=False)
    assert resumed.env_steps >= 480 and resumed.updates > first.updates


def test_slim_checkpoint_loads_the_same_agent_and_refuses_to_resume(tmp_path):
    """``mad slim --half`` keeps every weight (to float16 precision), drops the training state, and a run
    holding only the slim file refuses to resume with a clear message."""
    run = tmp_path / "run"
    DreamerTrainer(_config(), run).train(progress=False)
    slim_run = tmp_path / "slim"
    slim_run.mkdir()
    assert main(["slim", str(run / CHECKPOINT), "--out", str(slim_run / CHECKPOINT), "--half"]) == 0
    assert (slim_run / CHECKPOINT).stat().st_size < 0.5 * (run / CHECKPOINT).stat().st_size
    full_model, full_agent, _ = load_dreamer(run / CHECKPOINT)
    slim_model, slim_agent, _ = load_dreamer(slim_run / CHECKPOINT)
    for full, slim in ((full_model, slim_model), (full_agent, slim_agent)):
        for (name, a), (_, b) in zip(full.state_dict().items(), slim.state_dict().items(), strict=True):
            assert b.dtype == a.dtype, name  # float16 on disk, float32 once loaded
            assert torch.allclose(a.float(), b.float(), rtol=1e-3, atol=1e-4), name
    slim = load_checkpoint(slim_run / CHECKPOINT)
    assert not {"optimizer", "env_state", "collector_state", "pending_metrics"} & slim.keys()
    with pytest.raises(ValueError, match="slim"):
        DreamerTrainer(_config(), slim_run, resume=True)


def test_nan_agent_loss_stops_with_intact_checkpoint(tmp_path):
    run = tmp_path / "run"
    trainer = DreamerTrainer(_config(), run)
    trainer.train(progress=False)
    before = load_checkpoint(run / CHECKPOINT)
    with torch.no_grad():
        trainer.agent.critic.net[-1].weight.fill_(float("nan"))
    trainer.cfg.env_steps = trainer.env_steps + 200
    with pytest.raises(FloatingPointError, match="non-finite agent/"):
        trainer.train(progress=False)
    after = load_checkpoint(run / CHECKPOINT)
    assert after["updates"] == before["updates"]
    _, agent, _ = load_dreamer(run / CHECKPOINT)
    assert all(torch.isfinite(p).all() for p in agent.parameters())


def test_cli_train_then_eval(tmp_path, capsys):
    run = str(tmp_path / "run")
    assert main(["train", "--algo", "mad-dreamer", "--preset", "tiny", "--run-dir", run, *SHORT]) == 0
    capsys.readouterr()
    plot = tmp_path / "traj.png"
    code = main(["eval", f"{run}/{CHECKPOINT}", "--episodes", "2", "--scene", "forest", "--plot", str(plot)])
    assert code == 0 and plot.stat().st_size > 0
    strict = {"parse_constant": lambda name: pytest.fail(f"{name} is not JSON")}
    scores = json.loads(capsys.readouterr().out.strip().splitlines()[-1], **strict)
    assert scores["scene"] == "forest" and scores["episodes"] == 2
    if scores["success_rate"] == 0.0:  # no arrival: no completion time, written as null
        assert scores["completion_time"] is None


def test_untrained_actor_starts_at_hover(tmp_path):
    trainer = DreamerTrainer(_config(), tmp_path / "run")
    feature = torch.randn(256, trainer.model.rssm.feature_size)
    mean = trainer.agent.actor(feature).mean.mean(0)
    hover = torch.tensor(hover_action(trainer.env))
    assert (mean - hover).abs().max() < 0.25, (mean, hover)


def test_prefill_behaviour_collects_the_prefill_then_the_actor_takes_over(tmp_path):
    """With ``prefill_behaviour=random`` (DreamerV3's uniform fill) the first ``prefill`` env steps spread over the
    whole action box; after them the actor (hover plus small noise) collects."""
    cfg = _config("dreamer", "prefill_behaviour=random", "prefill=160", "env_steps=320")
    trainer = DreamerTrainer(cfg, tmp_path / "run")
    trainer.train(progress=False)
    actions = trainer.replay.sequences()["action"]  # [n_envs, T, 3] normalised, entry 0 of each env: zeros
    per_env = trainer.cfg.prefill // trainer.env.n_envs
    prefill, acting = actions[:, 1 : per_env + 1], actions[:, per_env + 2 :]
    assert prefill.reshape(-1, 3).std(0).min() > 0.45  # uniform on [-1, 1]: 0.58 per axis
    hover = torch.tensor(hover_action(trainer.env))
    acting = acting.reshape(-1, 3)
    assert (acting.mean(0) - hover).abs().max() < 0.15 and acting.std(0).max() < 0.35  # init_std 0.25


def test_pretrain_updates_train_the_model_alone_first(tmp_path):
    """``pretrain_updates``: that many world-model updates in one burst once the prefill is stored, the actor-critic
    untouched by them; the replay-ratio schedule follows on top."""
    cfg = _config("dreamer", "prefill=160", "pretrain_updates=5", "env_steps=160", "sequence_length=8")
    trainer = DreamerTrainer(cfg, tmp_path / "run")
    model, agent = copy.deepcopy(trainer.model.state_dict()), copy.deepcopy(trainer.agent.state_dict())
    trainer.train(progress=False)
    assert trainer.updates == 5
    assert all(torch.equal(v, agent[k]) for k, v in trainer.agent.state_dict().items())
    assert any(not torch.equal(v, model[k]) for k, v in trainer.model.state_dict().items())
    more = DreamerTrainer(dataclasses.replace(cfg, env_steps=320), tmp_path / "more")
    more.train(progress=False)
    entries = cfg.batch_size * cfg.sequence_length
    assert more.updates == 5 + int(cfg.replay_ratio * (320 - 160) // entries)
    assert any(not torch.equal(v, agent[k]) for k, v in more.agent.state_dict().items())


@pytest.mark.parametrize("starts", [5, 1000])
def test_batch_imagination_starts_are_distinct_posteriors_with_context(tmp_path, starts):
    """``agent.starts_from=batch``: the starts are distinct entries of the world-model batch's posteriors, each at
    least ``agent.context - 1`` entries into its episode (a row's first entry starting one), as many as asked
    for or all such entries when there are fewer."""
    trainer = DreamerTrainer(_config("mad-dreamer", "agent.starts_from=batch", f"agent.starts={starts}"), tmp_path)
    rows, length, context = 3, 10, trainer.cfg.agent.context
    is_first = torch.zeros(rows, length, dtype=torch.bool)
    is_first[1, 5] = True  # an episode start inside row 1
    code = torch.arange(rows * length, dtype=torch.float32).view(rows, length)  # entry (r, t) -> r * length + t
    latent = torch.zeros(rows, length, 2, 2)
    posterior = State(code[..., None].expand(rows, length, 4), latent, latent)
    start = trainer.imagination_starts(posterior, {"is_first": is_first})
    picked = start.deter[:, 0].long()
    row, step = picked // length, picked % length
    since = torch.where((row == 1) & (step >= 5), step - 5, step)  # entries since the episode start
    assert (since >= context - 1).all()
    assert picked.unique().numel() == picked.numel()
    eligible = rows * (length - context + 1) - (context - 1)  # row 1 loses the first context - 1 after its reset
    assert picked.numel() == min(starts, eligible)
    assert torch.equal(start.stoch, torch.zeros(picked.numel(), 2, 2))
