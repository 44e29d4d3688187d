"""Acting on a world model's posterior: the policy form of MAD-Dreamer, DreamerV3, MAD-PPO and MAD-SHAC."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.distributions import Distribution

from mad.algos.collect import denormalise_action
from mad.config import check_choice
from mad.envs.navigation import NavigationEnv
from mad.models.world_model import WorldModel
from mad.sim import tensors

LATENTS = ("mode", "sample")  # how an evaluated policy takes the posterior's categorical latents


class LatentPolicy:
    """Carries the posterior state of ``model`` from step to step (resetting where ``obs["is_first"]``) and acts
    with ``act(features [n, F], obs) -> distribution over normalised actions``: obs -> action (m/s^2).
    ``deterministic`` (evaluation) takes the mean action, otherwise it is sampled (exploration). ``latent``: the
    posterior's latent ``mode`` (what an exported policy computes by default, :mod:`mad.deploy.export`) or a
    ``sample`` (what the actor was trained on); default: the mode when deterministic, else a sample."""

    def __init__(
        self,
        model: WorldModel,
        act: Callable[[Tensor, dict[str, Tensor]], Distribution],
        env: NavigationEnv,
        deterministic: bool = False,
        latent: str | None = None,
    ):
        latent = latent or ("mode" if deterministic else "sample")
        check_choice("latent", latent, LATENTS)
        self.model, self.act, self.env, self.deterministic = model, act, env, deterministic
        self.sample_latent = latent == "sample"
        self.state = model.rssm.initial(env.n_envs, env.device)
        self.action = torch.zeros(env.n_envs, env.action_dim, device=env.device)  # previous, normalised

    @torch.no_grad()
    def __call__(self, obs: dict[str, Tensor]) -> Tensor:
        embed = self.model.encode(obs["depth"], obs["proprioception"])
        self.state = self.model.rssm.posterior_step(self.state, self.action, embed, obs["is_first"], self.sample_latent)
        policy = self.act(self.state.feature, obs)
        action = policy.mean if self.deterministic else policy.sample()
        self.action = action.clamp(-1.0, 1.0)
        return denormalise_action(self.env, self.action)

    def state_dict(self) -> dict:
        """The posterior and the previous action: where a resumed run's acting goes on from."""
        return {"state": tensors.state(self.state), "action": self.action.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.state = tensors.from_state(self.state, state["state"])
        self.action = state["action"].clone()


class LatentActor(nn.Module):
    """One interface to the actors that read a world model's features [..., F]: the Dreamer actor reads only them,
    the MAD-PPO / MAD-SHAC actor also the target velocity of the proprioception [..., 9]
    (``reads_proprioception``). Used for acting (:meth:`forward`) and for export (:meth:`mean_action`)."""

    def __init__(self, actor: nn.Module, reads_proprioception: bool):
        super().__init__()
        self.actor, self.reads_proprioception = actor, reads_proprioception

    def _inputs(self, feature: Tensor, proprioception: Tensor):
        return {"features": feature, "proprioception": proprioception} if self.reads_proprioception else feature

    def forward(self, feature: Tensor, proprioception: Tensor) -> Distribution:
        return self.actor(self._inputs(feature, proprioception))

    def mean_action(self, feature: Tensor, proprioception: Tensor) -> Tensor:
        """Mean normalised action [..., A] (in [-1, 1])."""
        return self.actor.mean_action(self._inputs(feature, proprioception))

    def policy(
        self, model: WorldModel, env: NavigationEnv, deterministic: bool, latent: str | None = None
    ) -> LatentPolicy:
        return LatentPolicy(
            model, lambda feature, obs: self(feature, obs["proprioception"]), env, deterministic, latent
        )
