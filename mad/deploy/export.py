"""``mad export CHECKPOINT --out DIR [--int8]``: an agent that acts on a world model's posterior (MAD-Dreamer,
DreamerV3, MAD-PPO, MAD-SHAC) as one ONNX policy.

DIR holds

- ``policy.onnx``: (depth, sensory, deter, stoch, previous_action, is_first, latent_noise) -> (command, action,
  next_deter, next_stoch): image and sensory encoders, the RSSM posterior step and the actor's mean; the posterior
  latent is drawn by Gumbel-max from ``latent_noise`` (uniform in (0, 1)): a constant (the runtime's default, 0.5)
  gives the latent *mode*, so a deterministic policy, seeded uniforms a sample (the behaviour the actor was
  trained on);
- ``policy_int8.onnx`` with ``--int8``: the same graph with int8 weights (onnxruntime dynamic quantisation), for
  an onboard CPU where the float graph is memory-bound;
- ``policy.json``: every input and output (shape, dtype, units, frame), the action box, the camera model and grid
  definition the model was built for, the recurrent state sizes, the flight-controller interface (observation
  function and attitude setpoint, implemented by :mod:`mad.deploy.runtime`), and the SHA-256 of each graph.

Exported with torch's maintained (dynamo) exporter at opset 18, a dynamic batch dimension, weights inside the file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import Tensor, nn

from mad.algos.checkpoints import CONFIGS, load_latent_agent
from mad.algos.latent_policy import LatentActor
from mad.config import to_dict
from mad.deploy.runtime import SCHEMA
from mad.envs.navigation import PROPRIOCEPTION_DIM, NavigationConfig
from mad.models.rssm import State
from mad.models.world_model import WorldModel
from mad.sim.dynamics import action_box
from mad.sim.gridmap import GridConfig
from mad.utils.io import atomic_write

OPSET = 18
FILES = {"float32": "policy.onnx", "int8": "policy_int8.onnx"}  # precision -> graph
MANIFEST = "policy.json"
SENSORY_LAYOUT = ["v_tar_x", "v_tar_y", "v_tar_z", "v_x", "v_y", "v_z", "z_body_x", "z_body_y", "z_body_z"]


class PolicyStep(nn.Module):
    """One control step of a latent agent: the posterior latent drawn with ``latent_noise`` [B, G C] (a constant:
    the mode), the actor's mean. ``is_first`` [B] resets the recurrent state and previous action (an episode
    start)."""

    def __init__(self, model: WorldModel, actor: LatentActor, action_low: Tensor, action_high: Tensor):
        super().__init__()
        self.model, self.actor = model, actor
        self.register_buffer("action_low", action_low.float())  # [3] m/s^2
        self.register_buffer("action_high", action_high.float())

    def forward(
        self,
        depth: Tensor,
        sensory: Tensor,
        deter: Tensor,
        stoch: Tensor,
        previous_action: Tensor,
        is_first: Tensor,
        latent_noise: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        rssm = self.model.rssm
        latent = stoch.unflatten(-1, (rssm.groups, rssm.classes))
        state = State(deter, latent, latent)  # the logits of the previous step are not used by the next one
        embed = self.model.encode(depth, sensory)
        noise = latent_noise.unflatten(-1, (rssm.groups, rssm.classes))
        posterior = rssm.posterior_step(state, previous_action, embed, is_first, noise=noise)
        action = self.actor.mean_action(posterior.feature, sensory).clamp(-1.0, 1.0)
        command = self.action_low + (action + 1.0) * 0.5 * (self.action_high - self.action_low)
        return command, action, posterior.deter, posterior.stoch.flatten(-2)


def grid_definition(grid: GridConfig) -> dict:
    """The grid's geometry (what a model's map heads are built for), without the kernel backend choice."""
    return {key: value for key, value in to_dict(grid).items() if key != "backend"}


def _spec(shape: list, units: str, description: str, dtype: str = "float32") -> dict:
    return {"shape": shape, "dtype": dtype, "units": units, "description": description}


def manifest(model: WorldModel, env: NavigationConfig, source: dict) -> dict:
    """The ``policy.json`` description of an export (hashes are added by :func:`export_policy`)."""
    rssm, spaces, dynamics = model.rssm, model.spaces, env.dynamics
    stoch = rssm.groups * rssm.classes
    low, high = action_box(dynamics)
    local = "local frame: world rotated about z by the heading (the horizontal direction of body x), z up"
    return {
        "schema": SCHEMA,
        "opset": OPSET,
        "source": {**source, "target": model.cfg.target},
        "files": {"float32": FILES["float32"]},
        "policy": {
            "inputs": {
                "depth": _spec(["B", spaces.height, spaces.width], "m", "z-depth image, no return = max_range"),
                "sensory": _spec(["B", PROPRIOCEPTION_DIM], "m/s, 1", f"{SENSORY_LAYOUT} in the {local}"),
                "deter": _spec(["B", rssm.deter], "-", "recurrent state h; zeros at an episode start"),
                "stoch": _spec(["B", stoch], "-", f"one-hot latent z ({rssm.groups} x {rssm.classes}), flattened"),
                "previous_action": _spec(["B", 3], "-", "last normalised action output (zeros at a start)"),
                "is_first": _spec(["B"], "-", "true at an episode start: resets state and action", "bool"),
                "latent_noise": _spec(
                    ["B", stoch],
                    "-",
                    "uniform (0, 1) noise of the posterior latent (Gumbel-max): constant (0.5) = the latent mode, "
                    "independent uniforms = a sample",
                ),
            },
            "outputs": {
                "command": _spec(["B", 3], "m/s^2", f"thrust-acceleration command in the {local}"),
                "action": _spec(["B", 3], "-", "the command normalised to [-1, 1] over the action box"),
                "next_deter": _spec(["B", rssm.deter], "-", "next recurrent state h (feed back as deter)"),
                "next_stoch": _spec(["B", stoch], "-", "next latent z (feed back as stoch)"),
            },
        },
        "interface": {
            "observation": "sensory = [v_tar, v, R e_z] in the local frame; v_tar = (target - p) / max(1, "
            "|target - p| / v_max); R = the attitude's rotation; local frame = world turned about z by the heading, "
            "the horizontal direction of R e_x (mad.deploy.runtime.odometry_observation)",
            "setpoint": "attitude with body z along the world-frame command and body x in the vertical plane of the "
            "heading turned toward the velocity, normalise(h + heading_gain v_xy); thrust = hover_thrust |a| / g "
            "clipped to [0, 1] (mad.deploy.runtime.attitude_setpoint)",
        },
        "action": {"low": low, "high": high, "units": "m/s^2", "frame": "local"},
        "state": {"deter": rssm.deter, "groups": rssm.groups, "classes": rssm.classes},
        "camera": to_dict(env.camera),
        "grid": {**grid_definition(env.grid), "shape": list(env.grid.shape)},
        "dynamics": {"dt": dynamics.dt, "gravity": dynamics.gravity, "heading_gain": dynamics.heading_gain},
        "env": to_dict(env),  # the training env (``mad fly`` rebuilds its scenes from it)
    }


@contextmanager
def _quiet_exporter():
    """The exporter's and quantiser's notes (skipped torchvision ops, deprecations, axis renames, pre-processing
    hints) are not the user's concern."""
    logging.disable(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logging.disable(logging.NOTSET)


def _export(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str]) -> None:
    batch = torch.export.Dim("batch", min=1, max=4096)
    dynamic = {name: {0: batch} for name in inputs}
    with _quiet_exporter():
        program = torch.onnx.export(
            module.eval(),
            args,
            dynamo=True,
            opset_version=OPSET,
            input_names=inputs,
            output_names=outputs,
            dynamic_shapes=dynamic,
            external_data=False,
            verbose=False,
        )
    atomic_write(path, lambda f: f.write(program.model_proto.SerializeToString()))


def export_policy(checkpoint: str | Path, out_dir: str | Path, int8: bool = False) -> Path:
    """Write ``policy.onnx`` (and ``policy_int8.onnx`` if ``int8``) and ``policy.json`` (module doc) to ``out_dir``
    for the agent of ``checkpoint``; returns the manifest's path."""
    model, actor, cfg = load_latent_agent(checkpoint)
    kind = next(name for name, config in CONFIGS.items() if type(cfg) is config)
    return export_agent(model, actor, cfg.env, out_dir, {"checkpoint": str(checkpoint), "kind": kind}, int8)


def export_agent(
    model: WorldModel, actor: LatentActor, env: NavigationConfig, out_dir: str | Path, source: dict, int8: bool = False
) -> Path:
    """:func:`export_policy` for a world model and actor in memory, built for envs of ``env``; ``source`` goes to
    the manifest (where the weights came from)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rssm, spaces = model.rssm, model.spaces
    info = manifest(model, env, source)
    low, high = torch.tensor(info["action"]["low"]), torch.tensor(info["action"]["high"])
    step = PolicyStep(model, actor, low, high).requires_grad_(False)
    batch = 2  # a batch of one would be specialised away by the tracer
    example = (
        torch.full((batch, spaces.height, spaces.width), spaces.max_range),
        torch.zeros(batch, PROPRIOCEPTION_DIM),
        torch.zeros(batch, rssm.deter),
        torch.zeros(batch, rssm.groups * rssm.classes),
        torch.zeros(batch, 3),
        torch.ones(batch, dtype=torch.bool),
        torch.full((batch, rssm.groups * rssm.classes), 0.5),
    )
    graph = out / FILES["float32"]
    with torch.no_grad():
        _export(step, example, graph, list(info["policy"]["inputs"]), list(info["policy"]["outputs"]))
    if int8:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        with _quiet_exporter():
            quantize_dynamic(graph, out / FILES["int8"], weight_type=QuantType.QInt8)
        info["files"]["int8"] = FILES["int8"]
    info["sha256"] = {precision: file_digest(out / file) for precision, file in info["files"].items()}
    path = out / MANIFEST
    atomic_write(path, lambda f: f.write((json.dumps(info, indent=2) + "\n").encode()))
    return path


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()
