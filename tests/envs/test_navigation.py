"""Navigation task: reward eq. (2)-(6) against hand computations, forest generator, seeding, episode logic,
input validation and the differentiable (SHAC) mode."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mad.config import ConfigError, load_config
from mad.envs.navigation import (
    REWARD_TERMS,
    NavigationConfig,
    NavigationEnv,
    RewardConfig,
    navigation_reward,
    outside_arena,
    target_velocity,
)
from mad.sim import tensors
from mad.sim.camera import CameraConfig
from mad.sim.dynamics import QuadState
from mad.sim.geometry import Boxes, Cylinders, Spheres
from mad.sim.scene import Scene, SceneConfig, forest_cells, generate_scene

F64 = torch.float64
CPU = torch.device("cpu")
# Paper eq. (3) weights (as set in RewardConfig's defaults).
PAPER_WEIGHTS = {
    "collision": 5.0,
    "velocity": 0.06,
    "position": 0.5,
    "height": 0.2,
    "approach": 0.6,
    "avoid": 0.3,
    "jerk": 0.005,
}
SURVIVAL = 0.3


# ------------------------------------------------------------------------------------------ hand-made scene
def sphere_scene(centers, radii, target, n):
    """n envs sharing spheres ``centers`` / ``radii``, ground at z = 0, the given target (float64)."""
    k = len(centers)
    spheres = Spheres(
        torch.tensor(centers, dtype=F64).reshape(1, k, 3).expand(n, k, 3).clone(),
        torch.tensor(radii, dtype=F64).expand(n, k).clone(),
        torch.ones(n, k, dtype=torch.bool),
    )
    boxes = Boxes(
        torch.zeros(n, 0, 3, dtype=F64),
        torch.zeros(n, 0, 3, dtype=F64),
        torch.zeros(n, 0, 3, 3, dtype=F64),
        torch.zeros(n, 0, dtype=torch.bool),
    )
    cylinders = Cylinders(
        torch.zeros(n, 0, 2, dtype=F64),
        torch.zeros(n, 0, dtype=F64),
        torch.zeros(n, 0, 2, dtype=F64),
        torch.zeros(n, 0, dtype=torch.bool),
    )
    return Scene(
        spheres,
        boxes,
        cylinders,
        torch.zeros(n, dtype=F64),
        torch.zeros(n, 3, dtype=F64),
        torch.tensor(target, dtype=F64).expand(n, 3).clone(),
        torch.full((n, 3), -50.0, dtype=F64),
        torch.full((n, 3), 50.0, dtype=F64),
    )


def _vec(*x):
    return list(map(float, x))


def _sub(a, b):
    return [x - y for x, y in zip(a, b, strict=True)]


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b, strict=True))


def _norm(a):
    return math.sqrt(_dot(a, a))


def reference_terms(p, v, prev, cmd, collided, target, vmax, spheres):
    """Eq. (2)-(6) written out in plain Python for one env."""
    offset = _sub(target, p)
    scale = max(_norm(offset) / vmax, 1.0)
    v_tar = [x / scale for x in offset]
    err = _norm(_sub(v_tar, v))
    smooth_l1 = 0.5 * err**2 if err < 1.0 else err - 0.5
    best = (0.0, 0.0)
    for center, radius in spheres:
        to_center = _sub(center, p)
        dist_c = _norm(to_center)
        p_rel = [x / dist_c * (dist_c - radius) for x in to_center]  # nearest surface point minus position
        d = _norm(p_rel)
        if _dot(p_rel, v) > 0:
            unit = [x / d for x in p_rel]
            v_app = [_dot(v, unit) * x for x in unit]
            v_avoid = _sub(v, v_app)
            r_app = -_norm(v_app) * math.exp(-d)
            r_avoid = _norm(v_avoid) * math.exp(-d)
        else:
            r_app = r_avoid = 0.0
        if r_app < best[0]:
            best = (r_app, r_avoid)
    return {
        "survival": SURVIVAL,
        "collision": -1.0 if collided else 0.0,
        "velocity": -smooth_l1,
        "position": math.exp(-_norm(_sub(p, target))),
        "height": math.exp(-abs(p[2] - target[2])),
        "jerk": -sum(x * x for x in _sub(cmd, prev)),
        "approach": best[0],
        "avoid": best[1],
        "exit": 0.0,  # every case lies inside the +-50 m arena
        "progress": _dot(v, _sub(target, p)) / _norm(_sub(target, p)),
        "arrival": 0.0,  # the env decides arrival (test_arrival_pays_its_weight_on_the_step_that_reaches_the_target)
    }


SPHERES = [([3.0, 0.0, 1.0], 0.5), ([0.0, 3.0, 1.0], 0.5)]
TARGET = _vec(10, 1, 2)
CASES = [
    # position, velocity, previous thrust, command, collided, v_max
    (_vec(0, 0, 1), _vec(2, 0, 0), _vec(0, 0, 9.81), _vec(1, -2, 11), False, 3.0),  # head-on to sphere 0
    (_vec(0, 0, 1), _vec(-1, -0.5, 0), _vec(0, 0, 9.81), _vec(0, 0, 9.81), False, 4.0),  # moving away from both
    (_vec(2, 1, 1.5), _vec(1, -1, 0.2), _vec(3, 1, 8), _vec(-2, 4, 12), True, 5.0),  # oblique, collided
    (_vec(9.7, 0.8, 1.9), _vec(0.1, 0.1, 0), _vec(0, 0, 9.81), _vec(0.5, 0, 9), False, 3.0),  # near target
    (_vec(0.5, 0.5, 1), _vec(2, 1.5, 0), _vec(0, 0, 9.81), _vec(0, 0, 9.81), False, 6.0),  # approaches both
]
INSIDE = torch.zeros(len(CASES), dtype=torch.bool)  # every case lies inside the +-50 m arena


def _batch():
    n = len(CASES)
    cols = list(zip(*CASES, strict=True))
    p, v, prev, cmd = (torch.tensor(c, dtype=F64) for c in cols[:4])
    collided = torch.tensor(cols[4])
    vmax = torch.tensor(cols[5], dtype=F64)
    state = QuadState(p, v, prev.clone(), torch.tensor([[1.0, 0.0]], dtype=F64).expand(n, 2))
    return state, prev, cmd, collided, vmax, sphere_scene([c for c, _ in SPHERES], [r for _, r in SPHERES], TARGET, n)


def test_reward_terms_match_hand_computation():
    state, prev, cmd, collided, vmax, scene = _batch()
    total, terms = navigation_reward(state, prev, cmd, collided, INSIDE, INSIDE, scene, vmax, RewardConfig())
    assert set(terms) == set(REWARD_TERMS)
    for i, case in enumerate(CASES):
        expected = reference_terms(*case[:5], TARGET, case[5], SPHERES)
        for name, value in expected.items():
            assert terms[name][i].item() == pytest.approx(value, rel=1e-6, abs=1e-6), (i, name)  # safe_norm: +-1e-6
        weighted = SURVIVAL + sum(PAPER_WEIGHTS[name] * expected[name] for name in PAPER_WEIGHTS)
        assert total[i].item() == pytest.approx(weighted, rel=1e-6, abs=1e-6), i


def test_reward_hand_numbers_head_on():
    # Case 0 by hand: p_rel = (2.5, 0, 0), v = (2, 0, 0) all along p_rel: r_app = -2 e^-2.5, r_avoid = 0;
    # v_tar = 3 * (10, 1, 1) / |(10, 1, 1)|; sphere 1 is perpendicular to v (v . p_rel = 0): not approached.
    state, prev, cmd, collided, vmax, scene = _batch()
    _, terms = navigation_reward(state, prev, cmd, collided, INSIDE, INSIDE, scene, vmax, RewardConfig())
    assert terms["approach"][0].item() == pytest.approx(-2 * math.exp(-2.5))
    assert terms["avoid"][0].item() == pytest.approx(0.0, abs=1e-6)
    v_tar = [3 * x / math.sqrt(102) for x in (10, 1, 1)]
    err = math.dist(v_tar, (2, 0, 0))
    assert terms["velocity"][0].item() == pytest.approx(-(err - 0.5) if err >= 1 else -0.5 * err**2)
    assert terms["position"][0].item() == pytest.approx(math.exp(-math.sqrt(102)))
    assert terms["height"][0].item() == pytest.approx(math.exp(-1.0))
    assert terms["jerk"][0].item() == pytest.approx(-(1 + 4 + 1.19**2))
    assert terms["survival"][0].item() == pytest.approx(0.3)
    # moving away: no approach / avoid reward
    assert terms["approach"][1].item() == 0.0 and terms["avoid"][1].item() == 0.0
    assert terms["collision"].tolist() == [0.0, 0.0, -1.0, 0.0, 0.0]
    # case 4 approaches both spheres: the most dangerous one (lowest r_app) is used
    assert terms["approach"][4].item() < 0 and terms["avoid"][4].item() > 0


def test_reward_weights_are_applied():
    state, prev, cmd, collided, vmax, scene = _batch()
    weights = RewardConfig(
        survival=0.7, collision=2.0, velocity=0.3, position=1.5, height=0.1, approach=2.0, avoid=0.9, jerk=0.01
    )
    total, terms = navigation_reward(state, prev, cmd, collided, INSIDE, INSIDE, scene, vmax, weights)
    expected = 0.7 + sum(getattr(weights, k) * terms[k] for k in PAPER_WEIGHTS)
    torch.testing.assert_close(total, expected)
    assert (terms["survival"] == 0.7).all()


def test_exit_term_marks_leaving_the_arena_without_a_collision():
    n = 4
    scene = sphere_scene([], [], TARGET, n)
    scene.arena_low[:] = torch.tensor([-5.0, -3.0, 0.0], dtype=F64)
    scene.arena_high[:] = torch.tensor([20.0, 3.0, 8.0], dtype=F64)
    # inside; beyond the side; beyond the ceiling; below the ground (a collision, not an exit)
    position = torch.tensor([[0.0, 2.9, 1.0], [0.0, -3.1, 1.0], [5.0, 0.0, 8.2], [0.0, 0.0, -0.1]], dtype=F64)
    state = QuadState(
        position, torch.zeros(n, 3, dtype=F64), torch.zeros(n, 3, dtype=F64), torch.tensor([[1.0, 0.0]]).expand(n, 2)
    )
    collided = torch.tensor([False, False, False, True])
    vmax = torch.full((n,), 3.0, dtype=F64)
    outside = outside_arena(position, scene)
    assert outside.tolist() == [False, True, True, True]
    paper, terms = navigation_reward(
        state, state.thrust, state.thrust, collided, outside, torch.zeros_like(collided), scene, vmax, RewardConfig()
    )
    assert terms["exit"].tolist() == [0.0, -1.0, -1.0, 0.0]
    punished, _ = navigation_reward(
        state,
        state.thrust,
        state.thrust,
        collided,
        outside,
        torch.zeros_like(collided),
        scene,
        vmax,
        RewardConfig(exit=5.0),
    )
    torch.testing.assert_close(paper - punished, torch.tensor([0.0, 5.0, 5.0, 0.0], dtype=F64))


def test_an_exit_terminates_with_its_penalty():
    cfg = NavigationConfig(n_envs=2, render_depth=False, seed=4, reward=RewardConfig(exit=5.0))
    env = NavigationEnv(cfg)
    env.reset()
    env.state.position[0, 1] = env.scene.arena_high[0, 1] + 0.05  # just past the side, in the air
    _, reward, terminated, truncated, info = env.step(_hover(env))
    assert terminated.tolist() == [True, False] and not truncated.any()
    assert info["reward_terms"]["exit"].tolist() == [-1.0, 0.0]
    assert info["episode"]["out_of_arena"].tolist() == [True, False]
    weights = cfg.reward
    for i in range(2):
        total = sum(
            (1.0 if name == "survival" else getattr(weights, name)) * info["reward_terms"][name][i]
            for name in REWARD_TERMS
        )
        assert reward[i].item() == pytest.approx(total.item(), abs=1e-5)


def test_reward_without_obstacles_has_no_approach_terms():
    n = 3
    scene = sphere_scene([], [], TARGET, n)
    state = QuadState(
        torch.rand(n, 3, dtype=F64),
        torch.rand(n, 3, dtype=F64),
        torch.zeros(n, 3, dtype=F64),
        torch.tensor([[1.0, 0.0]], dtype=F64).expand(n, 2),
    )
    _, terms = navigation_reward(
        state,
        state.thrust,
        state.thrust,
        torch.zeros(n, dtype=torch.bool),
        torch.zeros(n, dtype=torch.bool),
        torch.zeros(n, dtype=torch.bool),
        scene,
        torch.full((n,), 3.0, dtype=F64),
        RewardConfig(),
    )
    assert (terms["approach"] == 0).all() and (terms["avoid"] == 0).all()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_target_velocity_eq2(seed):
    g = torch.Generator().manual_seed(seed)
    n = 32
    position = torch.randn(n, 3, generator=g, dtype=F64) * 5
    target = torch.randn(n, 3, generator=g, dtype=F64) * 5
    max_speed = 0.1 + 8 * torch.rand(n, generator=g, dtype=F64)
    v = target_velocity(position, target, max_speed)
    offset = target - position
    dist = offset.norm(dim=-1)
    far = dist >= max_speed
    # capped at v_max, pointing at the target
    torch.testing.assert_close(v.norm(dim=-1)[far], max_speed[far])
    cos = (v * offset).sum(-1) / (v.norm(dim=-1) * dist)
    torch.testing.assert_close(cos, torch.ones(n, dtype=F64))
    # within v_max of the target it is the offset itself
    torch.testing.assert_close(v[~far], offset[~far])
    assert (v.norm(dim=-1) <= max_speed + 1e-9).all()


@pytest.mark.parametrize("kind", ["cluttered", "forest"])
@pytest.mark.parametrize("margin", [0.0, 3.0])
def test_side_margin_sets_the_free_arena_beside_the_obstacles(kind, margin):
    """The arena reaches ``side_margin`` past the obstacle area on either side (0: as wide as the area, so the way
    to the target leads through the obstacles); the obstacles themselves do not depend on it."""
    cfg = SceneConfig(kind=kind, side_margin=margin)
    scene = generate_scene(cfg, 3, torch.Generator().manual_seed(5), CPU)
    other = generate_scene(dataclasses.replace(cfg, side_margin=7.0), 3, torch.Generator().manual_seed(5), CPU)
    _, ny, side = forest_cells(cfg)
    half_width = cfg.width / 2 if kind == "cluttered" else ny * side / 2
    torch.testing.assert_close(scene.arena_high[:, 1], torch.full((3,), half_width + margin))
    torch.testing.assert_close(scene.arena_low[:, 1], torch.full((3,), -half_width - margin))
    torch.testing.assert_close(other.arena_high[:, 1] - scene.arena_high[:, 1], torch.full((3,), 7.0 - margin))
    for family, same in zip(scene.families, other.families, strict=True):
        assert torch.equal(family.mask, same.mask)
    assert torch.equal(scene.target, other.target)
    with pytest.raises(ConfigError, match=r"scene\.side_margin"):
        SceneConfig(side_margin=-1.0)


@pytest.mark.parametrize("kind", ["cluttered", "forest"])
def test_side_walls_fill_the_arena_edges_and_survive_thinning(kind):
    """``side_walls``: two always-present boxes fill the outer 0.2 m of the arena's lateral extent over its length
    and height (solid at the edge, 0.1 m away 0.3 m in); the obstacles are those of the scene without walls, and a
    curriculum's thinning (fraction 0) removes every obstacle but never a wall, nor the corridor's structure."""
    cfg = SceneConfig(kind=kind, side_margin=0.0, side_walls=True)
    scene = generate_scene(cfg, 3, torch.Generator().manual_seed(5), CPU)
    plain = generate_scene(dataclasses.replace(cfg, side_walls=False), 3, torch.Generator().manual_seed(5), CPU)
    assert scene.boxes.count == plain.boxes.count + 2 and scene.boxes.mask[:, -2:].all()
    assert torch.equal(scene.boxes.mask[:, :-2], plain.boxes.mask)
    low, high = scene.arena_low, scene.arena_high
    box = scene.boxes
    walls = Boxes(box.center[:, -2:], box.half_extent[:, -2:], box.rotation[:, -2:], box.mask[:, -2:])
    for x in (0.3, 0.5, 0.9):  # along the whole arena, ground to ceiling
        along = low[:, 0] + x * (high[:, 0] - low[:, 0])
        for z in (0.05, 0.5 * high[0, 2], high[0, 2] - 0.05):
            edge = torch.stack([along, high[:, 1] - 0.05, torch.full_like(along, z)], -1)
            inside = torch.stack([along, low[:, 1] + 0.3, torch.full_like(along, z)], -1)
            assert (walls.sdf(edge[:, None]).amin(-1) < 0).all()
            torch.testing.assert_close(walls.sdf(inside[:, None]).amin(-1)[:, 0], torch.full((3,), 0.1))
    thinned = generate_scene(cfg, 3, torch.Generator().manual_seed(5), CPU, obstacle_fraction=0.0)
    assert thinned.boxes.mask.sum().item() == 3 * 2
    assert not thinned.spheres.mask.any() and not thinned.cylinders.mask.any()
    corridor = generate_scene(SceneConfig(kind="corridor"), 3, torch.Generator().manual_seed(5), CPU, 0.0)
    assert corridor.boxes.mask.sum().item() == 3 * 3 and corridor.boxes.mask[:, -3:].all()
    with pytest.raises(ConfigError, match=r"scene\.side_walls"):
        SceneConfig(kind="corridor", side_walls=True)
    with pytest.raises(ConfigError, match=r"obstacle_fraction"):
        generate_scene(cfg, 1, torch.Generator(), CPU, obstacle_fraction=1.5)


@pytest.mark.parametrize("probability", [0.0, 0.3, 0.8])
def test_side_walls_probability_walls_a_share_of_the_scenes(probability):
    """``side_walls_probability``: each scene has both walls or neither, walled in a share of the scenes within
    binomial bounds (4.5 sigma of 400), with the obstacles of the always-walled scene; probability 1 draws nothing
    (the generator ends where the default's does); an evaluation's fixed condition resets it to 1."""
    n = 400
    cfg = SceneConfig(side_margin=0.0, side_walls=True, side_walls_probability=probability)
    generator, always_generator = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    scene = generate_scene(cfg, n, generator, CPU)
    always = generate_scene(dataclasses.replace(cfg, side_walls_probability=1.0), n, always_generator, CPU)
    walls = scene.boxes.mask[:, -2:]
    assert torch.equal(walls[:, 0], walls[:, 1])
    share = walls[:, 0].float().mean().item()
    assert abs(share - probability) <= 4.5 * math.sqrt(probability * (1 - probability) / n) + 1e-9
    assert torch.equal(scene.boxes.mask[:, :-2], always.boxes.mask[:, :-2])
    assert torch.equal(scene.boxes.center, always.boxes.center) and always.boxes.mask[:, -2:].all()
    default_generator = torch.Generator().manual_seed(3)
    generate_scene(SceneConfig(side_margin=0.0, side_walls=True), n, default_generator, CPU)
    assert torch.equal(always_generator.get_state(), default_generator.get_state())
    assert cfg.with_side_walls(True).side_walls_probability == 1.0 and not cfg.with_side_walls(False).side_walls
    with pytest.raises(ConfigError, match=r"scene\.side_walls_probability"):
        SceneConfig(side_walls=True, side_walls_probability=1.5)


def test_side_walls_turn_a_sideways_drift_into_a_collision():
    """Flying sideways out of a margin-free cluttered arena ends out of the arena without walls and in a collision
    with them, on the same seeded episode."""
    ends = {}
    for walls in (False, True):
        scene = SceneConfig(n_obstacles=0, side_margin=0.0, side_walls=walls)
        env = NavigationEnv(NavigationConfig(n_envs=1, render_depth=False, seed=2, scene=scene))
        env.reset()
        env.state.position[0, 1] = env.scene.arena_high[0, 1] - 0.35
        env.state.velocity[0] = torch.tensor([0.0, 4.0, 0.0])
        for _ in range(30):
            _, _, terminated, _, info = env.step(_hover(env))
            if terminated.any():
                ends[walls] = {k: bool(info["episode"][k][0]) for k in ("collision", "out_of_arena")}
                break
    assert ends == {False: {"collision": False, "out_of_arena": True}, True: {"collision": True, "out_of_arena": False}}


# --------------------------------------------------------------------------------------------------- forest
@pytest.mark.parametrize("sparsity", [10.0, 20.0, 30.0])
def test_forest_density_and_cells(sparsity):
    cfg = SceneConfig(kind="forest", sparsity=sparsity)
    n = 4
    scene = generate_scene(cfg, n, torch.Generator().manual_seed(int(sparsity)), CPU)
    nx, ny, side = forest_cells(cfg)
    assert side == pytest.approx(math.sqrt(sparsity))
    trees = scene.cylinders
    area = nx * side * ny * side
    counts = trees.mask.sum(-1)
    for count in counts.tolist():
        assert count / area == pytest.approx(1.0 / sparsity)
    assert scene.spheres.mask.sum() == 0 and scene.boxes.mask.sum() == 0
    lo, hi = cfg.tree_radius
    assert (trees.radius >= lo).all() and (trees.radius <= hi).all()
    x, y, r = trees.center[..., 0], trees.center[..., 1], trees.radius
    # each tree lies inside its own cell (cells tile x in [0, nx side], y in [-ny side / 2, ny side / 2])
    cx = torch.floor(x / side)
    cy = torch.floor(y / side + ny / 2)
    assert ((cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)).all()
    assert (x - r >= cx * side).all() and (x + r <= (cx + 1) * side).all()
    assert (y - r >= (cy - ny / 2) * side).all() and (y + r <= (cy + 1 - ny / 2) * side).all()
    cell_ids = (cx * ny + cy).long()
    for env in range(n):
        assert sorted(cell_ids[env].tolist()) == list(range(nx * ny))  # one tree per cell
        gap = torch.cdist(trees.center[env], trees.center[env]) - (r[env][:, None] + r[env][None, :])
        gap.fill_diagonal_(math.inf)
        assert gap.min() > 0  # trees never overlap
    # the jitter inside the cells is random, not one shared offset
    fraction = x / side - cx
    assert fraction.std() > 0.05
    assert not torch.allclose(fraction[0], fraction[1])
    # start before and target after the forest
    assert (scene.start[:, 0] < 0).all() and (scene.target[:, 0] > nx * side).all()


# ----------------------------------------------------------------------------------------------- seeding
def _rollout(seed, steps=40):
    cfg = NavigationConfig(n_envs=6, seed=seed, episode_time=1.0, camera=CameraConfig(height=9, width=16))
    env = NavigationEnv(cfg)
    obs = env.reset()
    g = torch.Generator().manual_seed(1234)
    records = [obs]
    resets = 0
    for _ in range(steps):
        action = torch.rand(cfg.n_envs, 3, generator=g) * torch.tensor([16.0, 16.0, 10.0]) + torch.tensor(
            [-8.0, -8.0, 5.0]
        )
        obs, reward, terminated, truncated, _ = env.step(action)
        records.append({**obs, "reward": reward, "terminated": terminated, "truncated": truncated})
        resets += int((terminated | truncated).sum())
    return records, resets


def test_same_seed_reproduces_rollout_bit_for_bit():
    first, resets = _rollout(seed=7)
    second, _ = _rollout(seed=7)
    assert resets >= 6  # the 1 s time limit (30 steps) reset every env at least once
    for a, b in zip(first, second, strict=True):
        assert a.keys() == b.keys()
        assert "depth" in a
        for key in a:
            assert torch.equal(a[key], b[key]), key


def test_different_seed_differs():
    first, _ = _rollout(seed=7, steps=3)
    other, _ = _rollout(seed=8, steps=3)
    assert not torch.equal(first[0]["privileged"], other[0]["privileged"])
    assert not torch.equal(first[-1]["reward"], other[-1]["reward"])


# ------------------------------------------------------------------------------------------------ bad input
def test_bad_config_values():
    with pytest.raises(ConfigError, match=r"scene\.kind"):
        SceneConfig(kind="jungle")
    with pytest.raises(ConfigError, match=r"scene\.sparsity"):
        SceneConfig(sparsity=-5.0)
    with pytest.raises(ConfigError, match=r"scene\.sparsity"):
        SceneConfig(kind="forest", sparsity=-5.0)
    with pytest.raises(ConfigError, match=r"scene\.kind"):
        load_config(NavigationConfig, overrides=["scene.kind=jungle"])
    with pytest.raises(ConfigError, match=r"scene\.sparsity"):
        load_config(NavigationConfig, overrides=["scene.sparsity=-1"])
    with pytest.raises(ConfigError, match=r"episode_time must be a number, got 'soon'"):
        load_config(NavigationConfig, overrides=["episode_time=soon"])
    with pytest.raises(ConfigError, match=r"episode_time must be a finite number"):
        load_config(NavigationConfig, overrides=["episode_time=nan"])


def test_exponent_overrides_are_numbers():
    """YAML 1.1 reads ``3e1`` (no dot) as a string; float fields still take it as a number."""
    assert load_config(NavigationConfig, overrides=["episode_time=3e1"]).episode_time == 30.0


def test_bad_actions():
    env = NavigationEnv(NavigationConfig(n_envs=4, render_depth=False))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros(4, 3))
    env.reset()
    for shape in [(4, 2), (3, 3), (4, 3, 1), (12,)]:
        with pytest.raises(ValueError, match=r"\(4, 3\)"):
            env.step(torch.zeros(shape))
    bad = torch.zeros(4, 3)
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    bad[2, 1] = float("inf")
    with pytest.raises(ValueError, match="inf"):
        env.step(bad)
    with pytest.raises(TypeError):
        env.step([[0.0, 0.0, 9.81]] * 4)


# -------------------------------------------------------------------------------------------- episode logic
def _hover(env):
    action = torch.zeros(env.n_envs, 3)
    action[:, 2] = env.cfg.dynamics.gravity
    return action


def test_collision_terminates():
    env = NavigationEnv(NavigationConfig(n_envs=4, render_depth=False, seed=1))
    env.reset()
    env.state.position[0, 2] = 0.1  # within the 0.2 m drone radius of the ground
    _, reward, terminated, truncated, info = env.step(_hover(env))
    assert terminated.tolist() == [True, False, False, False]
    assert not truncated.any()
    assert info["collision"][0] and info["reward_terms"]["collision"][0] == -1.0
    episode = info["episode"]
    assert episode["done"].tolist() == [True, False, False, False]  # the record's rows that count
    assert episode["collision"].tolist() == [True, False, False, False] and not episode["success"].any()
    assert reward[0] < reward[1] - 4.0  # the -5 collision penalty


def test_timeout_truncates():
    env = NavigationEnv(NavigationConfig(n_envs=4, render_depth=False, seed=2, episode_time=0.2))
    env.reset()
    assert env.max_episode_steps == 6
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(_hover(env))
        assert not terminated.any() and not truncated.any() and "episode" not in info
    _, _, terminated, truncated, info = env.step(_hover(env))
    assert truncated.all() and not terminated.any()
    assert info["episode"]["time_out"].all()
    assert info["episode"]["length"].tolist() == [6] * 4
    assert (env.episode_step == 0).all()


@pytest.mark.parametrize("sync_free", [False, True])
def test_success_truncates_and_final_observation(sync_free):
    """The reset of the env whose episode ended, in both steps: the culled one (resets of the finished envs) and
    the sync-free one (a new episode drawn for every env, kept where one ended)."""
    camera = CameraConfig(height=9, width=16)
    env = NavigationEnv(NavigationConfig(n_envs=4, render_depth=True, seed=3, camera=camera, sync_free=sync_free))
    obs0 = env.reset()
    env.scene.target[1] = env.state.position[1] + torch.tensor([0.1, 0.0, 0.0])
    scene_before = tensors.clone(env.scene)
    obs, _, terminated, truncated, info = env.step(_hover(env))
    assert truncated.tolist() == [False, True, False, False] and not terminated.any()
    episode = info["episode"]
    assert episode["done"].tolist() == [False, True, False, False]
    assert episode["success"].tolist() == [False, True, False, False] and not episode["time_out"].any()
    assert torch.equal(env.scene.start[[0, 2, 3]], scene_before.start[[0, 2, 3]])  # the others fly on
    assert torch.equal(env.scene.spheres.center[[0, 2, 3]], scene_before.spheres.center[[0, 2, 3]])
    assert env.episode_step.tolist() == [1, 0, 1, 1]
    assert info["reward_terms"]["position"][1].item() == pytest.approx(math.exp(-0.1), rel=1e-4)
    final = info["final_observation"]
    for key in ("proprioception", "privileged"):
        assert not torch.equal(final[key][1], obs[key][1]), key
        assert torch.equal(final[key][[0, 2, 3]], obs[key][[0, 2, 3]]), key
    # pre-reset: the target 0.1 m ahead; post-reset: a fresh episode at rest at the new start
    assert final["privileged"][1, :3].norm().item() == pytest.approx(0.1, abs=1e-4)  # local-frame target offset
    assert torch.equal(obs["proprioception"][1, 3:6], torch.zeros(3))
    torch.testing.assert_close(env.state.position[1], env.scene.start[1])
    assert obs["privileged"][1, :3].norm() > 5.0  # the new target is across the scene
    assert not torch.equal(obs["privileged"][1], obs0["privileged"][1])  # a new scene, not the old start
    assert obs["depth"].shape == (4, 9, 16) and final["depth"].shape == (4, 9, 16)


def test_hold_rule_flies_on_past_arrival_and_scores_the_end():
    """DiffAero's rule: arriving does not end the flight; a success is being at the target at the time limit."""
    env = NavigationEnv(NavigationConfig(n_envs=3, render_depth=False, seed=3, episode_time=0.2, success_rule="hold"))
    env.reset()
    env.scene.target[:2] = env.state.position[:2] + torch.tensor([0.1, 0.0, 0.0])  # envs 0, 1 start at the target
    _, _, terminated, truncated, info = env.step(_hover(env))
    assert not terminated.any() and not truncated.any() and "episode" not in info
    for _ in range(3):
        env.step(_hover(env))
    env.scene.target[1] = env.state.position[1] + torch.tensor([3.0, 0.0, 0.0])  # env 1 is away at the end
    env.step(_hover(env))
    _, _, terminated, truncated, info = env.step(_hover(env))
    assert truncated.all() and not terminated.any()
    episode = info["episode"]
    assert episode["success"].tolist() == [True, False, False]
    assert episode["time_out"].tolist() == [False, True, True]
    dt = env.dt
    arrival = episode["arrival_time"]
    assert arrival[:2].tolist() == pytest.approx([dt, dt]) and math.isnan(arrival[2].item())
    assert episode["time"].tolist() == pytest.approx([6 * dt] * 3)
    # hovering barely moves: env 0 ends ~0.1 m from its target, env 1 ~3 m (its target moved one step before)
    assert episode["final_distance"][:2].tolist() == pytest.approx([0.1, 3.0], abs=0.05)


@pytest.mark.parametrize("rule", ["arrival", "hold"])
def test_arrival_pays_its_weight_on_the_step_that_reaches_the_target(rule):
    """The arrival term is 1 exactly on steps that end within the success radius, under both rules, and the total
    differs from the unweighted run by the weight there and nowhere else."""
    totals, terms = [], []
    for weight in (0.0, 7.0):
        cfg = NavigationConfig(
            n_envs=3, render_depth=False, seed=3, success_rule=rule, reward=RewardConfig(arrival=weight)
        )
        env = NavigationEnv(cfg)
        env.reset()
        offsets = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.45, 0.0], [0.8, 0.0, 0.0]])  # inside, inside, outside
        env.scene.target[:] = env.state.position + offsets
        _, reward, _, _, info = env.step(_hover(env))
        totals.append(reward)
        terms.append(info["reward_terms"]["arrival"])
        assert info["success"].tolist() == [True, True, False] if rule == "arrival" else not info["success"].any()
    assert terms[0].tolist() == terms[1].tolist() == [1.0, 1.0, 0.0]
    torch.testing.assert_close(totals[1] - totals[0], torch.tensor([7.0, 7.0, 0.0]))


def test_cli_lists_the_same_success_rules():
    from mad import cli
    from mad.envs.navigation import SUCCESS_RULES

    assert cli.SUCCESS_RULES == SUCCESS_RULES


def test_arrival_rule_records_the_arrival_time():
    env = NavigationEnv(NavigationConfig(n_envs=2, render_depth=False, seed=3))
    env.reset()
    env.step(_hover(env))
    env.scene.target[0] = env.state.position[0] + torch.tensor([0.1, 0.0, 0.0])
    _, _, _, truncated, info = env.step(_hover(env))
    assert truncated.tolist() == [True, False]
    assert float(info["episode"]["arrival_time"][0]) == pytest.approx(2 * env.dt)
    assert float(info["episode"]["time"][0]) == pytest.approx(2 * env.dt)


def test_leaving_arena_terminates():
    env = NavigationEnv(NavigationConfig(n_envs=2, render_depth=False, seed=4))
    env.reset()
    env.state.position[0, 2] = env.scene.arena_high[0, 2] + 0.5
    _, _, terminated, truncated, info = env.step(_hover(env))
    assert terminated.tolist() == [True, False] and not truncated.any()
    assert info["episode"]["out_of_arena"].tolist() == [True, False]


# --------------------------------------------------------------------------------------- differentiable mode
def _diff_env(seed=0, **kwargs):
    env = NavigationEnv(NavigationConfig(n_envs=4, seed=seed, differentiable=True, render_depth=False, **kwargs))
    env.reset()
    return env


def _actions(n_steps=5, n_envs=4):
    g = torch.Generator().manual_seed(99)
    return [
        torch.rand(n_envs, 3, generator=g) * torch.tensor([8.0, 8.0, 8.0]) + torch.tensor([-4.0, -4.0, 6.0])
        for _ in range(n_steps)
    ]


def _return(env, actions, env_index=None):
    total = 0.0
    for action in actions:
        _, reward, _, _, _ = env.step(action)
        total = total + (reward.sum() if env_index is None else reward[env_index])
    return total


def test_differentiable_gradients_reach_actions():
    env = _diff_env()
    actions = [a.requires_grad_(True) for a in _actions()]
    total = _return(env, actions)
    total.backward()
    for a in actions:
        assert a.grad is not None and torch.isfinite(a.grad).all()
        assert a.grad.abs().sum() > 0


def test_differentiable_gradient_matches_finite_differences():
    base = _actions()
    actions = [a.clone().requires_grad_(True) for a in base]
    _return(_diff_env(), actions, env_index=0).backward()
    grads = torch.stack([a.grad[0] for a in actions])  # [steps, 3]
    assert torch.isfinite(grads).all()
    eps = 0.05
    with torch.no_grad():
        for step, comp in [(0, 0), (0, 2), (2, 1), (4, 2)]:
            values = []
            for sign in (1.0, -1.0):
                perturbed = [a.clone() for a in base]
                perturbed[step][0, comp] += sign * eps
                values.append(float(_return(_diff_env(), perturbed, env_index=0)))
            fd = (values[0] - values[1]) / (2 * eps)
            analytic = grads[step, comp].item()
            assert analytic == pytest.approx(fd, rel=1e-2, abs=1e-4), (step, comp, analytic, fd)


def test_differentiable_rollout_through_auto_reset():
    # Episodes of 3 steps: the 5-step rollout crosses a reset of every env, and backward must still work.
    env = _diff_env(episode_time=3 / 30)
    actions = [a.requires_grad_(True) for a in _actions()]
    total = 0.0
    for i, action in enumerate(actions):
        _, reward, terminated, truncated, _ = env.step(action)
        total = total + reward.sum()
        if i == 2:
            assert truncated.all() and not terminated.any()
    total.backward()
    for a in actions:
        assert a.grad is not None and torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_detach_cuts_the_graph():
    env = _diff_env()
    first, second = (a.requires_grad_(True) for a in _actions(2))
    env.step(first)
    env.detach()
    _, reward, _, _, _ = env.step(second)
    reward.sum().backward()
    assert first.grad is None and second.grad is not None


def test_non_differentiable_mode_has_no_graph():
    env = NavigationEnv(NavigationConfig(n_envs=2, render_depth=False))
    env.reset()
    action = torch.zeros(2, 3, requires_grad=True)
    obs, reward, _, _, _ = env.step(action + torch.tensor([0.0, 0.0, 9.81]))
    assert not reward.requires_grad and not obs["proprioception"].requires_grad


def test_progress_term_sums_to_the_distance_covered_toward_the_target():
    """Flying at constant velocity past the target's side: the progress rate times dt, summed, equals the drop in
    the distance to the target (a potential-based shaping), and it is weighted into the total only when asked."""
    scene = sphere_scene([], [], TARGET, 1)
    target = torch.tensor([TARGET], dtype=F64)
    dt, total = 0.001, 0.0
    p, v = torch.tensor([[0.0, -3.0, 1.0]], dtype=F64), torch.tensor([[4.0, 1.0, 0.5]], dtype=F64)
    start = (target - p).norm()
    hover = torch.tensor([[0.0, 0.0, 9.81]], dtype=F64)
    no = torch.zeros(1, dtype=torch.bool)
    for _ in range(1000):
        p = p + v * dt
        state = QuadState(p, v, hover, torch.tensor([[1.0, 0.0]], dtype=F64))
        _, terms = navigation_reward(
            state, hover, hover, no, no, no, scene, torch.tensor([5.0], dtype=F64), RewardConfig()
        )
        total += terms["progress"].item() * dt
    assert total == pytest.approx((start - (target - p).norm()).item(), rel=1e-3)
    weighted, _ = navigation_reward(state, hover, hover, no, no, no, scene, torch.tensor([5.0], dtype=F64),
                                    RewardConfig(progress=0.5))  # fmt: skip
    plain, _ = navigation_reward(state, hover, hover, no, no, no, scene, torch.tensor([5.0], dtype=F64), RewardConfig())
    assert (weighted - plain).item() == pytest.approx(0.5 * terms["progress"].item())


@pytest.mark.parametrize(
    ("offset", "velocity", "expected"),
    [
        ((10.0, 0.0, 0.0), (9.0, 0.0, 0.0), 3.0),  # far: capped at v_max = 3
        ((10.0, 0.0, 0.0), (2.0, 1.0, 0.0), 2.0),  # slower than v_max: unchanged
        ((1.0, 0.0, 0.0), (4.0, 0.0, 0.0), 1.0),  # 1 m away: |v_tar| = 1 m/s
        ((0.0, 6.0, 8.0), (-3.0, 0.0, 0.0), 0.0),  # sideways: no progress, nothing to cap
        ((5.0, 0.0, 0.0), (-4.0, 0.0, 0.0), -4.0),  # flying away: the full negative rate
    ],
)
def test_capped_progress_pays_at_most_the_target_speed(offset, velocity, expected):
    scene = sphere_scene([], [], (0.0, 0.0, 1.0), 1)
    p = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64) - torch.tensor([offset], dtype=F64)
    hover = torch.tensor([[0.0, 0.0, 9.81]], dtype=F64)
    state = QuadState(p, torch.tensor([velocity], dtype=F64), hover, torch.tensor([[1.0, 0.0]], dtype=F64))
    no = torch.zeros(1, dtype=torch.bool)
    v_max = torch.tensor([3.0], dtype=F64)
    _, capped = navigation_reward(state, hover, hover, no, no, no, scene, v_max, RewardConfig(progress_capped=True))
    _, plain = navigation_reward(state, hover, hover, no, no, no, scene, v_max, RewardConfig())
    assert capped["progress"].item() == pytest.approx(expected, abs=1e-9)
    assert plain["progress"].item() == pytest.approx(
        float(torch.tensor(offset) @ torch.tensor(velocity)) / float(torch.tensor(offset).norm())
    )


@pytest.mark.parametrize(
    ("x", "expected"),
    [
        (3.0, 0.0),  # 2 m from the sphere's surface: outside the 1.5 m band, free
        (1.0 + 1.5, 0.0),  # exactly at the band's edge
        (1.0 + 0.75, -0.5),  # half way in
        (1.0 + 0.3, -0.8),  # 0.3 m from the surface
        (1.0, -1.0),  # on the surface
    ],
)
def test_proximity_term_ramps_with_the_clearance_to_the_nearest_surface(x, expected):
    """A unit sphere at the origin, a 1.5 m band: the term is -(1 - clearance / 1.5) inside the band, 0 outside;
    the nearest of two obstacles counts, the ground does not (1 m below the drone), and it enters the total with
    its weight only."""
    scene = sphere_scene([(0.0, 0.0, 2.0), (20.0, 0.0, 2.0)], [1.0, 1.0], TARGET, 1)
    hover = torch.tensor([[0.0, 0.0, 9.81]], dtype=F64)
    p = torch.tensor([[x, 0.0, 2.0]], dtype=F64)
    state = QuadState(p, torch.zeros(1, 3, dtype=F64), hover, torch.tensor([[1.0, 0.0]], dtype=F64))
    no = torch.zeros(1, dtype=torch.bool)
    v_max = torch.tensor([3.0], dtype=F64)
    band = RewardConfig(proximity_distance=1.5)
    plain, terms = navigation_reward(state, hover, hover, no, no, no, scene, v_max, band)
    weighted, _ = navigation_reward(
        state, hover, hover, no, no, no, scene, v_max, dataclasses.replace(band, proximity=2.0)
    )
    assert terms["proximity"].item() == pytest.approx(expected, abs=1e-9)
    assert (weighted - plain).item() == pytest.approx(2.0 * expected, abs=1e-9)
    _, free = navigation_reward(state, hover, hover, no, no, no, sphere_scene([], [], TARGET, 1), v_max, band)
    assert free["proximity"].item() == 0.0  # no obstacle: infinite clearance


def test_proximity_distance_out_of_range_names_the_field():
    with pytest.raises(ConfigError, match=r"reward.proximity_distance"):
        RewardConfig(proximity_distance=0.0)


@pytest.mark.skipif(torch.cuda.is_available(), reason="the error is for machines without CUDA")
def test_asking_for_cuda_without_a_gpu_names_the_field():
    with pytest.raises(ConfigError, match=r"env.device='cuda': no CUDA device is available"):
        NavigationEnv(NavigationConfig(n_envs=2, device="cuda"))
