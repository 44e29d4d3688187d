"""ONNX export and the onnxruntime runtime: closed-loop parity with the PyTorch agent, the runtime's observation
function and attitude setpoint against the simulator's own frames, clear refusals of bad inputs, and ``mad fly``
through the CLI."""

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
from mad.deploy.runtime import DeployedPolicy, Odometry, PolicyInputError, attitude_setpoint
from mad.envs.navigation import NavigationEnv, proprioception
from mad.sim.dynamics import QuadState
from mad.sim.frames import body_rotation, matrix_to_quaternion, quaternion_to_matrix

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
    export_policy(checkpoint, root / "policy", int8=True)
    return checkpoint, root / "policy"


def _quaternion(thrust, heading):
    return matrix_to_quaternion(body_rotation(thrust, heading))


def _env(checkpoint, n_envs: int, **changes) -> NavigationEnv:
    _, _, cfg = load_latent_agent(checkpoint)
    return NavigationEnv(dataclasses.replace(cfg.env, n_envs=n_envs, seed=7, grid_maps=False, **changes))


@pytest.mark.parametrize(("batch", "latent"), [(1, "mode"), (4, "mode"), (4, "sample")])
def test_onnx_policy_matches_pytorch_over_a_closed_loop(exported, batch, latent):
    """100 steps, each side feeding back its own recurrent state and action: commands within 1e-5 m/s^2, on the
    latent mode (noise 0.5) or on samples (the runtime's seeded uniforms, drawn here in the same order)."""
    checkpoint, directory = exported
    model, actor, _ = load_latent_agent(checkpoint)
    env = _env(checkpoint, batch)
    step = PolicyStep(model, actor, env.action_low[0], env.action_high[0]).eval()
    runtime = DeployedPolicy(directory, batch=batch, latent=latent, seed=3)
    quantised = DeployedPolicy(directory, batch=batch, precision="int8", latent=latent, seed=3)
    generator = np.random.default_rng(3)
    rssm = model.rssm
    deter, stoch = torch.zeros(batch, rssm.deter), torch.zeros(batch, rssm.groups * rssm.classes)
    action, is_first = torch.zeros(batch, 3), torch.ones(batch, dtype=torch.bool)
    obs, worst, int8_worst, ends = env.reset(), 0.0, 0.0, 0
    for _ in range(100):
        odometry = odometry_of(env)
        target, speed = env.scene.target.numpy(), env.max_speed.numpy()
        runtime.reset(starting=is_first.numpy())
        quantised.reset(starting=is_first.numpy())
        setpoint = runtime.act(obs["depth"].numpy(), odometry, target, speed)
        int8 = quantised.act(obs["depth"].numpy(), odometry, target, speed)
        int8_worst = max(int8_worst, float(np.abs(int8.acceleration - setpoint.acceleration).max()))
        shape = (batch, rssm.groups * rssm.classes)
        noise = generator.random(shape, dtype=np.float32) if latent == "sample" else np.full(shape, 0.5, np.float32)
        with torch.no_grad():
            command, action, deter, stoch = step(
                obs["depth"], obs["proprioception"], deter, stoch, action, is_first, torch.from_numpy(noise)
            )
        worst = max(worst, float((torch.from_numpy(setpoint.acceleration) - command).abs().max()))
        obs, _, terminated, truncated, _ = env.step(command)
        is_first = terminated | truncated
        ends += int(is_first.sum())
    assert worst <= 1e-5, worst
    assert float(command.abs().max()) > 0.0
    assert int8_worst < 1.0, int8_worst  # int8 weights: within 1 m/s^2 of the float graph (range 40 m/s^2)
    print(f"batch {batch}: float32 max |diff| {worst:.2e} m/s^2, int8 {int8_worst:.3f} m/s^2, {ends} episode ends")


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
    odometry = Odometry(position.numpy(), velocity.numpy(), _quaternion(thrust, heading).numpy())
    sensory = runtime.observe(odometry, target.numpy(), speed.numpy())
    np.testing.assert_allclose(sensory, expected.numpy(), atol=1e-5)


def test_setpoint_points_body_z_along_the_command():
    """The attitude setpoint's body z is the world-frame command's direction (command given in the heading frame
    of the current attitude), its body x lies in the vertical plane of the heading turned toward the velocity (the
    simulator's frame: the quaternion equals the sim's ``body_rotation``), and the thrust is hover * |a| / g."""
    g = torch.Generator().manual_seed(1)
    angle = torch.rand(32, generator=g) * 2 * math.pi
    heading = torch.stack([angle.cos(), angle.sin()], -1)
    thrust = torch.randn(32, 3, generator=g) * 3
    thrust[:, 2] = 2.0 + 15 * torch.rand(32, generator=g)
    attitude = _quaternion(thrust, heading)
    command = torch.randn(32, 3, generator=g) * 4
    command[:, 2] = 1.0 + 20 * torch.rand(32, generator=g)
    velocity = torch.randn(32, 3, generator=g) * 3
    quaternion, normalised = attitude_setpoint(command.numpy(), velocity.numpy(), attitude.numpy(), 0.4, 9.81, 0.1)
    c, s = angle.cos(), angle.sin()
    world = torch.stack(
        [c * command[:, 0] - s * command[:, 1], s * command[:, 0] + c * command[:, 1], command[:, 2]], -1
    )
    turned = heading + 0.1 * velocity[:, :2]
    turned = turned / turned.norm(dim=-1, keepdim=True)
    np.testing.assert_allclose(quaternion, _quaternion(world, turned).numpy(), atol=1e-5)
    body = quaternion_to_matrix(torch.from_numpy(quaternion))
    np.testing.assert_allclose(body[:, :, 2].numpy(), (world / world.norm(dim=-1, keepdim=True)).numpy(), atol=1e-5)
    expected = np.clip(0.4 * world.norm(dim=-1).numpy() / 9.81, 0.0, 1.0)
    np.testing.assert_allclose(normalised, expected, rtol=1e-5)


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
    with pytest.raises(PolicyInputError, match="latent='median' must be one of mode, sample"):
        DeployedPolicy(directory, latent="median")
    with pytest.raises(PolicyInputError, match="precision='float16' is not in this export"):
        DeployedPolicy(directory, precision="float16")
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
    (tampered / FILES["float32"]).write_bytes((tampered / FILES["float32"]).read_bytes() + b"\0")
    with pytest.raises(PolicyInputError, match="does not match its SHA-256"):
        DeployedPolicy(tampered)
    (tampered / FILES["float32"]).unlink()
    with pytest.raises(FileNotFoundError, match=r"policy\.onnx is missing"):
        DeployedPolicy(tampered)


def test_manifest_describes_the_interface(exported):
    _, directory = exported
    manifest = json.loads((directory / MANIFEST).read_text())
    assert manifest["opset"] >= 18 and manifest["source"]["kind"] == "dreamer"
    assert manifest["files"] == {"float32": "policy.onnx", "int8": "policy_int8.onnx"}
    assert manifest["policy"]["inputs"]["depth"]["shape"] == ["B", 18, 32]
    assert manifest["grid"]["shape"] == [20, 20, 10] and manifest["grid"]["voxel_size"] == 0.4
    assert manifest["action"] == {
        "low": [-20.0, -20.0, 0.0],
        "high": [20.0, 20.0, 40.0],
        "units": "m/s^2",
        "frame": "local",
    }


@pytest.mark.heavy
def test_export_and_fly_from_the_command_line(exported, tmp_path, capsys):
    """``mad export`` of a MAD-PPO agent, then ``mad fly`` and ``mad eval`` of it on the same scenes agree (an
    untrained agent hovers until the time-out in both)."""
    from mad.cli import main

    checkpoint = _train("mad-ppo", tmp_path / "run", ["env_steps=256"])
    assert main(["export", str(checkpoint), "--out", str(tmp_path / "policy")]) == 0
    capsys.readouterr()
    args = ["--episodes", "4", "--scene", "forest", "--sparsity", "20", "--max-speed", "5", "--side-margin", "0"]
    args += ["--success-rule", "hold"]
    assert main(["fly", str(tmp_path / "policy"), *args]) == 0
    flown = json.loads(capsys.readouterr().out)
    assert main(["eval", str(checkpoint), *args]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert flown["episodes"] == 4 and flown["policy"] == str(tmp_path / "policy")
    assert flown["side_margin"] == evaluated["side_margin"] == 0.0
    assert flown["success_rule"] == evaluated["success_rule"] == "hold"
    for key in ("success_rate", "collision_rate", "time_out_rate", "out_of_arena_rate"):
        assert flown[key] == evaluated[key], key


def test_an_agent_on_the_lifted_encoder_exports(tmp_path):
    """``model.encoder=lifted``: the export traces the torch lift (a scatter-add into the grid), and the graph
    flies like the PyTorch step, which lifts with the numba kernel."""
    checkpoint = _train("mad-dreamer", tmp_path / "run", ["env_steps=240", "prefill=200", "model.encoder=lifted"])
    export_policy(checkpoint, tmp_path / "policy")
    model, actor, _ = load_latent_agent(checkpoint)
    assert model.cfg.encoder == "lifted"
    env = _env(checkpoint, 3)
    step = PolicyStep(model, actor, env.action_low[0], env.action_high[0]).eval()
    runtime = DeployedPolicy(tmp_path / "policy", batch=3)
    rssm = model.rssm
    deter, stoch = torch.zeros(3, rssm.deter), torch.zeros(3, rssm.groups * rssm.classes)
    action, is_first = torch.zeros(3, 3), torch.ones(3, dtype=torch.bool)
    noise = torch.full((3, rssm.groups * rssm.classes), 0.5)
    obs, worst = env.reset(), 0.0
    for _ in range(30):
        runtime.reset(starting=is_first.numpy())
        setpoint = runtime.act(obs["depth"].numpy(), odometry_of(env), env.scene.target.numpy(), env.max_speed.numpy())
        with torch.no_grad():
            command, action, deter, stoch = step(
                obs["depth"], obs["proprioception"], deter, stoch, action, is_first, noise
            )
        worst = max(worst, float((torch.from_numpy(setpoint.acceleration) - command).abs().max()))
        obs, _, terminated, truncated, _ = env.step(command)
        is_first = terminated | truncated
    assert worst <= 1e-4, worst
