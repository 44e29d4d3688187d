"""Guidance of a Dreamer actor by the privileged planner (DAgger; not in the paper, off by default).

While the agent collects, the privileged planner (:mod:`mad.planners`, which reads the true obstacles) is asked
what it would do in each state the agent visits, every ``imitation.every`` vector steps; the replay stores that
label beside the action actually taken (``expert_action``, normalised; NaN where no label was asked for and at
episode starts). Every actor update then adds ``imitation.weight`` x the squared distance between the actor's
mean action on the batch's posteriors and those labels to its imagination objective, and the world-model-only
pretraining updates train the actor on it alone (a behaviour-cloning warm start); with ``imitation.until`` both
stop after that many env steps and imagination alone trains the actor on. The labels come from the states
the agent itself reaches, so the actor learns what to do where its own mistakes take it (DAgger, Ross et al.
2011), not only along the planner's flights. The deployed actor still reads only the world model's features.

Replay convention (:mod:`mad.algos.collect`): entry ``t`` holds the action taken in the state of entry ``t - 1``
and the planner's label for that same state, so the label of entry ``t`` belongs to the posterior of entry
``t - 1`` (which has not seen that action).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from mad.algos.dreamer import Guidance
from mad.algos.replay import EXPERT_KEY
from mad.config import check_range
from mad.envs.navigation import NavigationEnv
from mad.models.rssm import State
from mad.planners.policies import PrivilegedPolicy
from mad.planners.primitives import PlannerConfig


@dataclass
class ImitationConfig:
    weight: float = 0.0  # of the imitation loss in the actor's objective; 0: off (the paper)
    every: int = 1  # vector steps between the planner's labels (it costs ~3x an env step of the cluttered scene)
    until: int = 0  # env steps after which the actor no longer imitates (nor the planner labels); 0: never stops
    planner: PlannerConfig = field(default_factory=PlannerConfig)  # the labelling planner's settings

    def __post_init__(self) -> None:
        check_range("imitation.weight", self.weight, 0.0, 1e6)
        check_range("imitation.every", self.every, 1, 1e6)
        check_range("imitation.until", self.until, 0, 1e12)

    @property
    def enabled(self) -> bool:
        return self.weight > 0

    def active(self, env_steps: int) -> bool:
        """Whether the actor imitates after ``env_steps`` collected (a warm start stops at ``until``)."""
        return self.enabled and (self.until == 0 or env_steps < self.until)


class PlannerLabels:
    """``obs -> label [n_envs, A]``: the privileged planner's action (m/s^2, local frame) in the env's current
    state every ``every`` calls while ``cfg.active(env_steps())``, NaN otherwise. The planner sees every episode
    start, also those between its calls."""

    def __init__(self, env: NavigationEnv, cfg: ImitationConfig, env_steps: Callable[[], int] = lambda: 0):
        self.env, self.cfg, self.env_steps = env, cfg, env_steps
        self.planner = PrivilegedPolicy(env, cfg.planner)
        self.calls = 0
        self.pending_first = torch.zeros(env.n_envs, dtype=torch.bool, device=env.device)

    @torch.no_grad()
    def __call__(self, obs: dict[str, Tensor]) -> Tensor:
        self.pending_first |= obs["is_first"]
        due = self.calls % self.cfg.every == 0 and self.cfg.active(self.env_steps())
        self.calls += 1
        if not due:
            return torch.full((self.env.n_envs, self.env.action_dim), float("nan"), device=self.env.device)
        action = self.planner({**obs, "is_first": self.pending_first})
        self.pending_first.zero_()
        return action

    def state_dict(self) -> dict:
        return {"calls": self.calls, "pending_first": self.pending_first.clone(), "planner": self.planner.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.calls = int(state["calls"])
        self.pending_first.copy_(state["pending_first"])
        self.planner.load_state_dict(state["planner"])


def guidance(posterior: State, batch: dict[str, Tensor], weight: float) -> Guidance | None:
    """The labelled pairs of a world-model batch (``posterior`` [B, T], ``batch[EXPERT_KEY]`` [B, T, A]): the
    feature of entry ``t - 1`` with the label stored at entry ``t`` (module doc); None when the batch has none."""
    label = batch[EXPERT_KEY][:, 1:]  # [B, T - 1, A]
    labelled = torch.isfinite(label).all(-1) & ~batch["is_first"][:, 1:]
    if not bool(labelled.any()):
        return None
    feature = posterior.feature[:, :-1].detach()
    return Guidance(feature[labelled], label[labelled], weight)
