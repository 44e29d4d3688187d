"""Recurrent state-space model (DreamerV3): a layer-norm GRU sequence model with categorical latents.

State ``(h, z)``: deterministic ``h`` [..., deter] and stochastic one-hot ``z`` [..., groups, classes].

- sequence model ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})``,
- prior ``p(z_t | h_t)`` and posterior ``q(z_t | h_t, x_t)`` (``x_t`` the encoded observation), logits over
  ``groups x classes`` mixed with 1 % uniform and sampled straight-through.

An episode start (``is_first``) resets the state to zeros and the previous action to zeros before the step, so no
information crosses episode boundaries, in the replayed sequences as in the acting loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mad.models.distributions import categorical_from_noise, categorical_mode, categorical_sample, unimix_probs
from mad.models.networks import MLP


@dataclass
class State:
    """RSSM state: ``deter`` [..., D], ``stoch`` [..., G, C] (one-hot samples) and the ``logits`` they came from."""

    deter: Tensor
    stoch: Tensor
    logits: Tensor

    @property
    def feature(self) -> Tensor:
        """``concat(h, flatten(z))`` [..., D + G C]: the input of every head."""
        return torch.cat([self.deter, self.stoch.flatten(-2)], -1)

    def detach(self) -> State:
        return State(self.deter.detach(), self.stoch.detach(), self.logits.detach())

    def float(self) -> State:
        """The state in float32 (after a bfloat16 autocast region)."""
        return State(self.deter.float(), self.stoch.float(), self.logits.float())


class LayerNormGRUCell(nn.Module):
    """GRU cell with one fused linear layer and layer norm over the gates; update gate bias -1 (DreamerV3)."""

    def __init__(self, inputs: int, size: int):
        super().__init__()
        self.linear = nn.Linear(inputs + size, 3 * size, bias=False)
        self.norm = nn.LayerNorm(3 * size)

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        reset, candidate, update = self.norm(self.linear(torch.cat([x, h], -1))).chunk(3, -1)
        reset = torch.sigmoid(reset)
        candidate = torch.tanh(reset * candidate)
        update = torch.sigmoid(update - 1.0)
        return update * candidate + (1.0 - update) * h


class RSSM(nn.Module):
    def __init__(self, embed: int, actions: int, deter: int, groups: int, classes: int, units: int, unimix: float):
        super().__init__()
        self.deter, self.groups, self.classes, self.unimix = deter, groups, classes, unimix
        self.actions = actions
        self.stoch_features = groups * classes
        self.inputs = nn.Sequential(
            nn.Linear(self.stoch_features + actions, units, bias=False), nn.LayerNorm(units), nn.SiLU()
        )
        self.cell = LayerNormGRUCell(units, deter)
        self.prior_head = MLP(deter, self.stoch_features, units, 1)
        self.posterior_head = MLP(deter + embed, self.stoch_features, units, 1)

    @property
    def feature_size(self) -> int:
        return self.deter + self.stoch_features

    def initial(self, batch: int, device: torch.device | str) -> State:
        zeros = torch.zeros(batch, self.groups, self.classes, device=device)
        return State(torch.zeros(batch, self.deter, device=device), zeros, zeros)

    def _logits(self, head: nn.Module, x: Tensor) -> Tensor:
        return head(x).view(*x.shape[:-1], self.groups, self.classes)

    def _latent(self, logits: Tensor, sample: bool, noise: Tensor | None = None) -> Tensor:
        if noise is not None:
            return categorical_from_noise(logits, self.unimix, noise)
        return categorical_sample(logits, self.unimix) if sample else categorical_mode(logits)

    def _sequence(self, state: State, action: Tensor) -> Tensor:
        """The sequence model ``h_t = f(h, z, a)``: the next deterministic state [..., D]."""
        return self.cell(self.inputs(torch.cat([state.stoch.flatten(-2), action], -1)), state.deter)

    def img_step(self, state: State, action: Tensor, sample: bool = True) -> State:
        """Prior step: ``h_t = f(h, z, a)``, ``z_t ~ p(z | h_t)``."""
        deter = self._sequence(state, action)
        logits = self._logits(self.prior_head, deter)
        return State(deter, self._latent(logits, sample), logits)

    def obs_step(
        self, state: State, action: Tensor, embed: Tensor, is_first: Tensor, sample: bool = True
    ) -> tuple[State, State]:
        """(posterior, prior) of one step; ``is_first`` [B] bool resets the state and action before it."""
        state, action = self._reset(state, action, is_first)
        prior = self.img_step(state, action, sample)
        return self._posterior(prior.deter, embed, sample), prior

    def posterior_step(
        self, state: State, action: Tensor, embed: Tensor, is_first: Tensor, sample: bool = True, noise=None
    ) -> State:
        """The posterior of :meth:`obs_step` without computing the prior (acting, and exported policies);
        ``noise`` [B, G, C] uniform in (0, 1), if given, draws the latent by Gumbel-max instead
        (:func:`~mad.models.distributions.categorical_from_noise`)."""
        state, action = self._reset(state, action, is_first)
        return self._posterior(self._sequence(state, action), embed, sample, noise)

    def _reset(self, state: State, action: Tensor, is_first: Tensor) -> tuple[State, Tensor]:
        keep = (~is_first).to(action.dtype)[:, None]
        return State(state.deter * keep, state.stoch * keep[..., None], state.logits), action * keep

    def _posterior(self, deter: Tensor, embed: Tensor, sample: bool, noise: Tensor | None = None) -> State:
        logits = self._logits(self.posterior_head, torch.cat([deter, embed], -1))
        return State(deter, self._latent(logits, sample, noise), logits)

    def observe(
        self, embed: Tensor, action: Tensor, is_first: Tensor, state: State | None = None, sample: bool = True
    ) -> tuple[State, State]:
        """Filter a sequence: ``embed`` [B, T, E], previous actions ``action`` [B, T, A] (``a_{t-1}``), ``is_first``
        [B, T]; returns (posteriors, priors) stacked to [B, T, ...]."""
        batch, steps = embed.shape[:2]
        state = self.initial(batch, embed.device) if state is None else state
        posteriors, priors = [], []
        for t in range(steps):
            state, prior = self.obs_step(state, action[:, t], embed[:, t], is_first[:, t], sample)
            posteriors.append(state)
            priors.append(prior)
        return stack(posteriors), stack(priors)

    def imagine(self, state: State, actions: Tensor, sample: bool = True) -> State:
        """Open-loop prior rollout from ``state`` [B] with ``actions`` [B, K, A]: states [B, K]."""
        out = []
        for k in range(actions.shape[1]):
            state = self.img_step(state, actions[:, k], sample)
            out.append(state)
        return stack(out)

    def probs(self, logits: Tensor) -> Tensor:
        return unimix_probs(logits, self.unimix)


def stack(states: list[State], dim: int = 1) -> State:
    return State(*(torch.stack([getattr(s, name) for s in states], dim) for name in ("deter", "stoch", "logits")))


def index(state: State, item) -> State:
    """``state[item]`` on every field (e.g. ``[:, t]``)."""
    return State(state.deter[item], state.stoch[item], state.logits[item])
