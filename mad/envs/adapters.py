"""Thin adapters exposing :class:`~mad.envs.navigation.NavigationEnv` to gymnasium and rsl_rl learners.

Both adapters are torch-native: they pass the env's batched tensors through unchanged (on the env's device) and
never copy to numpy, so throughput is the env's own.

* :class:`GymVectorEnv` is a ``gymnasium.vector.VectorEnv`` with ``AutoresetMode.SAME_STEP``. Its spaces are the
  usual numpy-backed ``Box`` / ``Dict`` spaces (they describe shapes, dtypes and bounds), but ``reset`` / ``step``
  take and return torch tensors. Gymnasium's vector wrappers that compute on numpy arrays (e.g.
  ``gymnasium.wrappers.vector.RecordEpisodeStatistics``, ``NormalizeObservation``) are therefore not supported (and
  gymnasium's ``VectorObservationWrapper`` refuses same-step autoreset envs anyway); the env reports episode
  statistics itself.
* :class:`RslRlVecEnv` is an ``rsl_rl.env.VecEnv`` for ``rsl_rl.runners.OnPolicyRunner`` (rsl-rl-lib 5.x, the
  optional ``rsl`` extra) with "policy" and "critic" observation groups and actions normalised to [-1, 1].
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from tensordict import TensorDict
from torch import Tensor

from mad.envs.navigation import NavigationEnv

try:
    from rsl_rl.env import VecEnv as _RslRlVecEnvBase
except ModuleNotFoundError:  # the optional ``rsl`` extra is not installed; RslRlVecEnv refuses to construct
    _RslRlVecEnvBase = object

Observation = dict[str, Tensor]


def _batched_episode_stats(episode: dict[str, Tensor]) -> dict[str, Tensor]:
    """The env's episode records over all rows, zero where no episode finished: gymnasium's batched-info layout."""
    done = episode["done"]
    return {key: torch.where(done, value, torch.zeros_like(value)) for key, value in episode.items() if key != "done"}


class GymVectorEnv(gymnasium.vector.VectorEnv[Observation, Tensor, Tensor]):
    """A :class:`NavigationEnv` as a gymnasium vector env (torch tensors in and out, same-step autoreset).

    Observations are dicts of ``[num_envs, ...]`` float32 tensors with the keys of ``env.observation_shapes``
    ("proprioception", "privileged" and, with the camera on, "depth" in [0, camera.max_range] m). Actions are
    ``[num_envs, 3]`` local-frame thrust accelerations (m/s^2), clipped by the env to ``single_action_space``;
    rewards are float32 and terminations / truncations bool ``[num_envs]`` tensors.

    Same-step autoreset (``metadata["autoreset_mode"] == AutoresetMode.SAME_STEP``): the observation returned by
    :meth:`step` for a finished sub-env is already the first one of its next episode. On steps where some sub-env
    finished, ``infos`` carries, in gymnasium's batched layout (a value per sub-env plus a ``"_key"`` bool mask of the
    sub-envs it is valid for):

    * ``"final_obs"`` / ``"_final_obs"``: the observation dict reached by the step, before the reset (rows outside the
      mask equal the returned observation);
    * ``"final_info"`` / ``"_final_info"``: ``{"episode": stats, "_episode": mask}`` with the env's episode
      statistics (``return``, ``length``, ``time``, ``success``, ``collision``, ``time_out``, ``out_of_arena``,
      ``path_length``, ``peak_speed``, ``mean_speed``, ``max_speed``), zero outside the mask.

    Every step also has ``infos["reward_terms"]``, the unweighted reward terms of the transition just taken (for a
    finished sub-env, its final transition).
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012 (gymnasium's own layout)

    def __init__(self, env: NavigationEnv) -> None:
        """Wrap ``env``; call :meth:`reset` before the first :meth:`step`.

        The action space is env 0's command bounds: they are the same for every env (set by ``DynamicsConfig``).
        """
        self.env = env
        self.num_envs = env.n_envs
        max_range = env.cfg.camera.max_range
        self.single_observation_space = spaces.Dict(
            {
                key: spaces.Box(0.0, max_range, shape, np.float32)
                if key == "depth"
                else spaces.Box(-np.inf, np.inf, shape, np.float32)
                for key, shape in env.observation_shapes.items()
            }
        )
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.single_action_space = spaces.Box(
            env.action_low[0].cpu().numpy(), env.action_high[0].cpu().numpy(), dtype=np.float32
        )
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        """Reset every sub-env (new scenes); ``seed`` reseeds the env's torch generator first. No options exist."""
        if options:
            raise ValueError(f"GymVectorEnv.reset takes no options, got {sorted(options)}")
        super().reset(seed=seed)
        if seed is not None:
            self.env.generator.manual_seed(seed)
        return self.env.reset(), {}

    def step(self, actions: Tensor) -> tuple[Observation, Tensor, Tensor, Tensor, dict[str, Any]]:
        """Step every sub-env with ``actions`` [num_envs, 3] (a torch tensor); see the class docstring for infos."""
        obs, reward, terminated, truncated, info = self.env.step(actions)
        infos: dict[str, Any] = {"reward_terms": info["reward_terms"]}
        if "episode" in info:
            done = terminated | truncated
            infos["final_obs"], infos["_final_obs"] = info["final_observation"], done
            episode = _batched_episode_stats(info["episode"])
            infos["final_info"], infos["_final_info"] = {"episode": episode, "_episode": done}, done
        return obs, reward, terminated, truncated, infos


class RslRlVecEnv(_RslRlVecEnvBase):
    """A :class:`NavigationEnv` as an ``rsl_rl.env.VecEnv`` (rsl-rl-lib 5.x) for ``OnPolicyRunner``.

    Observation groups (a :class:`~tensordict.TensorDict` with batch size ``[num_envs]``):

    * ``"policy"``: proprioception [n, 9], followed, if ``policy_depth``, by the depth image flattened and divided by
      ``camera.max_range`` (so in [0, 1]) [n, H * W];
    * ``"critic"``: the privileged state [n, env.privileged_dim].

    Map them in the runner config with ``obs_groups = {"actor": ["policy"], "critic": ["critic"]}``.

    Actions: rsl_rl's Gaussian actors emit unbounded actions, read here as normalised commands: ``a`` in [-1, 1] maps
    affinely to ``[env.action_low, env.action_high]`` (``-1`` -> low, ``+1`` -> high, per env), and the env clips
    whatever falls outside.

    ``step`` returns ``dones`` as a long tensor (1 where the episode ended, by termination or truncation) and
    ``extras["time_outs"]``, the bool truncations, on which PPO bootstraps. On steps where episodes finished,
    ``extras["log"]`` maps ``"/episode/<stat>"`` to float tensors over the finished episodes (``return``, ``length``
    in steps, ``success_rate``, ``collision_rate``, ``time_out_rate``, ``out_of_arena_rate``, ``path_length``,
    ``mean_speed``, ``peak_speed``); rsl_rl's logger concatenates them over an iteration and logs their means.
    """

    def __init__(self, env: NavigationEnv, policy_depth: bool | None = None) -> None:
        """Wrap ``env`` and reset it (rsl_rl reads observations before its first step).

        Args:
            env: the navigation env.
            policy_depth: append the normalised depth image to the "policy" group; ``None`` does so when the env
                renders depth. ``True`` with the camera off is an error.
        """
        if _RslRlVecEnvBase is object:
            raise ModuleNotFoundError("RslRlVecEnv needs rsl-rl-lib: pip install 'mad[rsl]'")
        if policy_depth is None:
            policy_depth = env.camera is not None
        if policy_depth and env.camera is None:
            raise ValueError("policy_depth=True needs a depth camera: set NavigationConfig.render_depth=True")
        self.env = env
        self.policy_depth = policy_depth
        self.num_envs = env.n_envs
        self.num_actions = env.action_dim
        self.max_episode_length = env.max_episode_steps
        self.device = env.device
        self.cfg = env.cfg
        self._obs = self._groups(env.reset())

    @property
    def episode_length_buf(self) -> Tensor:
        """The env's per-env step counter ``env.episode_step`` [n] (long); it drives the time limit.

        Assigning writes into that counter in place (``OnPolicyRunner.learn(init_at_random_ep_len=True)`` does so):
        the episodes under way then time out earlier, and their recorded ``length`` / ``time`` / ``mean_speed`` count
        from the assigned value rather than from the steps actually taken.
        """
        return self.env.episode_step

    @episode_length_buf.setter
    def episode_length_buf(self, value: Tensor) -> None:
        self.env.episode_step.copy_(value)

    def get_observations(self) -> TensorDict:
        """The current observation groups."""
        return self._obs

    def scale_actions(self, actions: Tensor) -> Tensor:
        """Map normalised actions [n, 3] (``-1`` -> ``action_low``, ``+1`` -> ``action_high``) to the env's m/s^2."""
        low, high = self.env.action_low, self.env.action_high
        return low + (actions.to(low.device) + 1.0) * (0.5 * (high - low))

    def step(self, actions: Tensor) -> tuple[TensorDict, Tensor, Tensor, dict[str, Any]]:
        """Step every env with normalised ``actions`` [n, 3]; see the class docstring for the outputs."""
        obs, reward, terminated, truncated, info = self.env.step(self.scale_actions(actions))
        self._obs = self._groups(obs)
        extras: dict[str, Any] = {"time_outs": truncated}
        if "episode" in info and info["episode"]["done"].any():
            done = info["episode"]["done"]
            episode = {key: value[done] for key, value in info["episode"].items()}
            extras["log"] = {
                "/episode/return": episode["return"],
                "/episode/length": episode["length"].float(),
                "/episode/success_rate": episode["success"].float(),
                "/episode/collision_rate": episode["collision"].float(),
                "/episode/time_out_rate": episode["time_out"].float(),
                "/episode/out_of_arena_rate": episode["out_of_arena"].float(),
                "/episode/path_length": episode["path_length"],
                "/episode/mean_speed": episode["mean_speed"],
                "/episode/peak_speed": episode["peak_speed"],
            }
        return self._obs, reward, (terminated | truncated).long(), extras

    def _groups(self, obs: Observation) -> TensorDict:
        policy = obs["proprioception"]
        if self.policy_depth:
            depth = obs["depth"].flatten(1) / self.env.cfg.camera.max_range
            policy = torch.cat([policy, depth], dim=-1)
        return TensorDict(
            {"policy": policy, "critic": obs["privileged"]}, batch_size=[self.num_envs], device=self.device
        )
