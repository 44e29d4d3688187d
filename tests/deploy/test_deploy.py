"""ONNX export and the onnxruntime runtime: closed-loop parity with the PyTorch agent, the interface graphs against
the simulator's own observation and attitude, clear refusals of bad inputs, and ``mad fly`` through the CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
import torch

from mad.algos.checkpoints import load_latent_agent
from mad.algos.registry import ALGORITHMS
from mad.algos.run import CHECKPOINT
from mad.config import load_config, to_dict
from mad.deploy.export import FILES, MANIFEST, PolicyStep, export_policy
from mad.deploy.fly import odometry_of
from mad.deploy.interface import quaternion_of
from mad.deploy.runtime import DeployedPolicy, Odometry, PolicyInputError
from mad.envs.navigation import NavigationEnv, proprioception
from mad.sim.dynamics import QuadState
from mad.sim.frames import quaternion_to_matrix

pytest.importorskip("onnxruntime")


def _train(algo: str, directory, overrides: list[str]):
    algorithm = ALGORITHMS[algo]
    trainer = algorithm.trainer(load_config(algorithm.config, f"{algo}/tiny", overrides), directory)
    trainer.train(progress=False)
    return directory / CHECKPOINT


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny MAD-Dreamer with a few hundred updates (so its state and actions vary), exported."""
    root = tmp_path_factory.mktemp("export")
    checkpoint = _train("mad-dreamer", root / "run", ["env_steps=400", "prefill=200"])
    export_policy(checkpoint, root / "policy")
    return checkpoint, root / "policy"


def _env(checkpoint, n_envs: int, **changes) -> NavigationEnv:
    _, _, cfg = load_latent_agent(checkpoint)
    return NavigationEnv(dataclasses.replace(cfg.env, n_envs=n_envs, seed=7, grid_maps=False, **changes))


@pytest.mark.parametrize("batch", [1, 4])
def test_onnx_policy_matches_pytorch_over_a_closed_loop(exported, batch):
    """100 steps, each side feeding back its own recurrent state and action: commands within 1e-5 m/s^2."""
    checkpoint, directory = exported
    model, actor, _ = load_latent_agent(checkpoint)
    env = _env(checkpoint, batch)
    step = PolicyStep(model, actor, env.action_low[0], env.action_high[0]).eval()
    runtime = DeployedPolicy(directory, batch=batch)
    rssm = model.rssm
    deter, stoch = torch.zeros(batch, rssm.deter), torch.zeros(batch, rssm.groups * rssm.classes)
    action, is_first = torch.zeros(batch, 3), torch.ones(batch, dtype=torch.bool)
    obs, worst, ends = env.reset(), 0.0, 0
    for _ in range(100):
        odometry = odometry_of(env)
        target, speed = env.scene.target.numpy(), env.max_speed.numpy()
        runtime.reset(starting=is_first.numpy())
        setpoint = runtime.act(obs["depth"].numpy(), odometry, target, speed)
        with torch.no_grad():
            command, action, deter, stoch = step(obs["depth"], obs["proprioception"], deter, stoch, action, is_first)
        worst = max(worst, float((torch.from_numpy(setpoint.acceleration) - command).abs().max()))
        obs, _, terminated, truncated, _ = env.step(command)
        is_first = terminated | truncated
        ends += int(is_first.sum())
    assert worst <= 1e-5, worst
    assert float(command.abs().max()) > 0.0


def test_observation_graph_is_the_simulators_proprioception(exported):
    """Odometry (position, velocity, the attitude quaternion of the state) -> the env's 9-d vector, for random
    states, headings and (upward) thrusts."""
    _, directory = exported
    runtime = DeployedPolicy(directory, batch=64)
    g = torch.Generator().manual_seed(0)
    position, velocity, target = (torch.randn(64, 3, generator=g) * 4 for _ in range(3))
    thrust = torch.randn(64, 3, generator=g) * 5
    thrust[:, 2] = 0.5 + 20 * torch.rand(64, generator=g)  # in flight the thrust never points down (u_z >= 0)
    angle = torch.rand(64, generator=g) * 2 * math.pi
    heading = torch.stack([angle.cos(), angle.sin()], -1)
    speed = 1.0 + 5 * torch.rand(64, generator=g)
    state = QuadState(position, velocity, thrust, heading)
    expected = proprioception(state, target, speed)
    odometry = Odometry(position.numpy(), velocity.numpy(), quaternion_of(thrust, heading).numpy())
    sensory = runtime.observe(odometry, target.numpy(), speed.numpy())
    np.testing.assert_allclose(sensory, expected.numpy(), atol=1e-5)


def test_setpoint_points_body_z_along_the_command(exported):
    """The attitude setpoint's body z is the world-frame command's direction (command given in the heading frame
    of the current attitude); the thrust is hover_thrust * |a| / g; hovering keeps the heading."""
    _, directory = exported
    runtime = DeployedPolicy(directory, batch=3, hover_thrust=0.4)
    angle = torch.tensor([0.0, 1.0, -2.5])
    heading = torch.stack([angle.cos(), angle.sin()], -1)
    attitude = quaternion_of(torch.tensor([[0.0, 0.0, 9.81]] * 3), heading).numpy()
    command = np.array([[0.0, 0.0, 9.81], [3.0, 0.0, 9.81], [0.0, -4.0, 12.0]], np.float32)
    velocity = np.zeros((3, 3), np.float32)
    feed = {"command": command, "velocity": velocity, "attitude": attitude, "hover_thrust": np.full(3, 0.4, np.float32)}
    quaternion, thrust = runtime.sessions["setpoint"].run(None, feed)
    body = quaternion_to_matrix(torch.from_numpy(quaternion))
    c, s = angle.cos(), angle.sin()
    world = torch.stack(
        [
            c * torch.from_numpy(command[:, 0]) - s * torch.from_numpy(command[:, 1]),
            s * torch.from_numpy(command[:, 0]) + c * torch.from_numpy(command[:, 1]),
            torch.from_numpy(command[:, 2]),
        ],
        -1,
    )
    np.testing.assert_allclose(body[:, :, 2].numpy(), (world / world.norm(dim=-1, keepdim=True)).numpy(), atol=1e-5)
    np.testing.assert_allclose(thrust, 0.4 * np.linalg.norm(command, axis=-1) / 9.81, rtol=1e-5)
    np.testing.assert_allclose(quaternion[0], attitude[0], atol=1e-6)  # hover: the same attitude


def test_runtime_refuses_bad_inputs_with_clear_messages(exported, tmp_path):
    checkpoint, directory = exported
    env = _env(checkpoint, 2)
    obs = env.reset()
    runtime = DeployedPolicy(directory, batch=2)
    depth, odometry = obs["depth"].numpy(), odometry_of(env)
    target, speed = env.scene.target.numpy(), 3.0
    assert runtime.act(depth, odometry, target, speed).acceleration.shape == (2, 3)
    with pytest.raises(PolicyInputError, match=r"depth must have shape \(2, 18, 32\)"):
        runtime.act(depth[:, :-1], odometry, target, speed)
    with pytest.raises(PolicyInputError, match="depth must be finite"):
        runtime.act(np.where(depth > 1, np.nan, depth), odometry, target, speed)
    with pytest.raises(PolicyInputError, match="depth must be >= 0"):
        runtime.act(depth - 10.0, odometry, target, speed)
    with pytest.raises(PolicyInputError, match=r"odometry\.attitude must be unit quaternions"):
        runtime.act(depth, dataclasses.replace(odometry, attitude=2 * odometry.attitude), target, speed)
    with pytest.raises(PolicyInputError, match="target must hold real numbers"):
        runtime.act(depth, odometry, np.array([["a", "b", "c"]] * 2), speed)
    with pytest.raises(PolicyInputError, match="max_speed must be positive"):
        runtime.act(depth, odometry, target, -1.0)
    with pytest.raises(PolicyInputError, match=r"hover_thrust=1.5 must lie in \(0, 1\]"):
        DeployedPolicy(directory, hover_thrust=1.5)
    with pytest.raises(FileNotFoundError, match=r"policy\.json is missing"):
        DeployedPolicy(tmp_path / "nowhere")
    camera = {**to_dict(env.cfg.camera), "width": 64}
    with pytest.raises(PolicyInputError, match="built for another camera: width: model 32"):
        DeployedPolicy(directory, camera=camera)
    grid = {"voxel_size": 0.2}
    with pytest.raises(PolicyInputError, match="built for another grid: voxel_size"):
        DeployedPolicy(directory, grid=grid)
    tampered = tmp_path / "tampered"
    shutil.copytree(directory, tampered)
    (tampered / FILES["policy"]).write_bytes((tampered / FILES["policy"]).read_bytes() + b"\0")
    with pytest.raises(PolicyInputError, match="does not match its SHA-256"):
        DeployedPolicy(tampered)
    (tampered / FILES["policy"]).unlink()
    with pytest.raises(FileNotFoundError, match=r"policy\.onnx is missing"):
        DeployedPolicy(tampered)


def test_manifest_describes_the_interface(exported):
    _, directory = exported
    manifest = json.loads((directory / MANIFEST).read_text())
    assert manifest["opset"] >= 18 and manifest["source"]["kind"] == "dreamer"
    assert manifest["policy"]["inputs"]["depth"]["shape"] == ["B", 18, 32]
    assert manifest["grid"]["shape"] == [20, 20, 10] and manifest["grid"]["voxel_size"] == 0.4
    assert manifest["action"] == {
        "low": [-20.0, -20.0, 0.0],
        "high": [20.0, 20.0, 40.0],
        "units": "m/s^2",
        "frame": "local",
    }


def test_export_and_fly_from_the_command_line(exported, tmp_path, capsys):
    """``mad export`` of a MAD-PPO agent, then ``mad fly`` and ``mad eval`` of it on the same scenes agree (an
    untrained agent hovers until the time-out in both)."""
    from mad.cli import main

    checkpoint = _train("mad-ppo", tmp_path / "run", ["env_steps=256"])
    assert main(["export", str(checkpoint), "--out", str(tmp_path / "policy")]) == 0
    capsys.readouterr()
    args = ["--episodes", "4", "--scene", "forest", "--sparsity", "20", "--max-speed", "5"]
    assert main(["fly", str(tmp_path / "policy"), *args]) == 0
    flown = json.loads(capsys.readouterr().out)
    assert main(["eval", str(checkpoint), *args]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert flown["episodes"] == 4 and flown["policy"] == str(tmp_path / "policy")
    for key in ("success_rate", "collision_rate", "time_out_rate", "out_of_arena_rate"):
        assert flown[key] == evaluated[key], key
