"""Stepping an environment with a policy and turning its transitions into replay entries.

Entry convention (see :mod:`mad.algos.replay`): an observation with the normalised action that led to it, the
reward of that transition, ``continuation = not terminated`` and ``is_first``. An episode that ends contributes
its final observation; the next episode's first observation follows as its own entry (``is_first``, zero action).
With a teacher (:mod:`mad.algos.imitation`) an entry also holds the teacher's action in the state where ``action``
was taken (``expert_action``, normalised like it; NaN at episode starts and where the teacher gave none).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from mad.algos.replay import EXPERT_KEY, Replay
from mad.algos.run import EpisodeStats
from mad.envs.navigation import NavigationEnv
from mad.sim.fusion import REFERENCE_MAPS

ENTRY_KEYS = ("depth", "proprioception", "occupancy", "visibility", *REFERENCE_MAPS)


def normalise_action(env: NavigationEnv, action: Tensor) -> Tensor:
    """Actions (m/s^2, local frame) -> [-1, 1] per axis over the env's action box (clipped)."""
    low, high = env.action_low, env.action_high
    return (2.0 * (action - low) / (high - low) - 1.0).clamp(-1.0, 1.0)


def hover_action(env: NavigationEnv) -> list[float]:
    """The normalised action that compensates gravity (zero horizontal thrust): the actors' initial mean."""
    gravity = torch.tensor([[0.0, 0.0, env.cfg.dynamics.gravity]], device=env.device)
    return normalise_action(env, gravity.expand(env.n_envs, 3))[0].tolist()


def denormalise_action(env: NavigationEnv, action: Tensor) -> Tensor:
    low, high = env.action_low, env.action_high
    return low + (action.clamp(-1.0, 1.0) + 1.0) * 0.5 * (high - low)


class ReplayWriter:
    """Appends an env's transitions to ``replay`` in the entry convention (module doc): :meth:`start` after a
    reset, :meth:`record` after every ``env.step``. ``is_first`` [n_envs] marks the envs whose current observation
    starts an episode (what a recurrent policy needs to reset its state)."""

    def __init__(self, env: NavigationEnv, replay: Replay):
        self.env, self.replay = env, replay
        self.labelled = EXPERT_KEY in replay.data  # (the replay stores a teacher's actions)
        self.is_first = torch.ones(env.n_envs, dtype=torch.bool, device=env.device)

    def start(self, obs: dict[str, Tensor]) -> None:
        self.is_first = torch.ones_like(self.is_first)
        self._add_first(obs)

    def _add_first(self, obs: dict[str, Tensor], where: Tensor | None = None) -> None:
        """The first entries of the episodes that start in the envs ``where`` marks (all if None)."""
        n, device = self.env.n_envs, self.env.device
        self.replay.add(
            {
                **_entry_observation(obs),
                "action": torch.zeros(n, 3, device=device),
                "reward": torch.zeros(n, device=device),
                "continuation": torch.ones(n, dtype=torch.bool, device=device),
                "is_first": torch.ones(n, dtype=torch.bool, device=device),
                **({EXPERT_KEY: torch.full((n, 3), float("nan"), device=device)} if self.labelled else {}),
            },
            where=where,
        )

    @torch.no_grad()
    def record(
        self,
        action: Tensor,
        obs: dict[str, Tensor],
        reward: Tensor,
        terminated: Tensor,
        info: dict,
        expert_action: Tensor | None = None,
    ) -> None:
        """One ``env.step(action)`` (m/s^2) that returned ``obs, reward, terminated, _, info``; ``expert_action``
        (m/s^2, NaN rows for none): the teacher's action in the state where ``action`` was taken, if the replay
        stores one."""
        env, n = self.env, self.env.n_envs
        if self.labelled != (expert_action is not None):
            raise ValueError(f"the replay {'stores' if self.labelled else 'has no field for'} the teacher's actions")
        labels = {EXPERT_KEY: normalise_action(env, expert_action)} if self.labelled else {}
        self.replay.add(
            {
                **_entry_observation(info["final_observation"]),
                "action": normalise_action(env, action.detach()),
                "reward": reward.detach(),
                "continuation": ~terminated,
                "is_first": torch.zeros(n, dtype=torch.bool, device=env.device),
                **labels,
            }
        )
        if "episode" in info:
            self.is_first = info["episode"]["done"].clone()
            self._add_first(obs, self.is_first)
        else:
            self.is_first = torch.zeros_like(self.is_first)


def _entry_observation(obs: dict[str, Tensor]) -> dict[str, Tensor]:
    return {key: obs[key].detach() for key in ENTRY_KEYS if key in obs}


class Collector:
    """Runs ``policy`` (obs -> action in m/s^2) in ``env`` and appends every transition to ``replay``.

    The policy sees the env's observation plus ``is_first`` [n_envs] bool (true where the observation starts an
    episode), so recurrent policies know where to reset their state. A ``teacher`` (same form; NaN rows where it
    gives no action) is asked in the same states and its actions are stored as labels (the replay must have the
    field: ``Replay(..., expert_actions=True)``). Finished episodes' records (success, collision, return, speeds)
    and the reward terms accumulate until read with :meth:`pop_stats`."""

    def __init__(
        self,
        env: NavigationEnv,
        replay: Replay,
        policy: Callable[[dict[str, Tensor]], Tensor],
        teacher: Callable[[dict[str, Tensor]], Tensor] | None = None,
    ):
        self.env, self.policy, self.teacher = env, policy, teacher
        self.writer = ReplayWriter(env, replay)
        self.obs = env.reset()
        self.writer.start(self.obs)
        self._episodes = EpisodeStats()

    @torch.no_grad()
    def step(self) -> None:
        """One vector step of the env (``n_envs`` env steps)."""
        seen = {**self.obs, "is_first": self.writer.is_first}
        action = self.policy(seen)
        expert_action = self.teacher(seen) if self.teacher is not None else None
        obs, reward, terminated, _truncated, info = self.env.step(action)
        self.writer.record(action, obs, reward, terminated, info, expert_action)
        self._episodes.add(info)
        self.obs = obs

    def state_dict(self) -> dict:
        """The episode starts, the statistics so far and the policy's own state (if it keeps one): with the env's
        and the replay's state, what a resumed run collects from (:meth:`load_state_dict`)."""
        return {
            "is_first": self.writer.is_first.clone(),
            "stats": self._episodes.state_dict(),
            "policy": _state(self.policy),
            "teacher": _state(self.teacher),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict`, the env restored first (its observation is the collector's)."""
        self.obs = self.env.obs
        self.writer.is_first = state["is_first"].clone()
        self._episodes.load_state_dict(state["stats"])
        if state["policy"] is not None:
            self.policy.load_state_dict(state["policy"])
        if state.get("teacher") is not None:  # (runs from before teachers have none)
            self.teacher.load_state_dict(state["teacher"])

    def pop_stats(self) -> dict[str, float]:
        """Means over the steps and the episodes finished since the last call (see :meth:`EpisodeStats.pop`)."""
        return self._episodes.pop()


def _state(policy) -> dict | None:
    """A policy's own state, if it keeps one."""
    state_dict = getattr(policy, "state_dict", None)
    return state_dict() if state_dict is not None else None
