"""World model: shapes of every variant, the masked occupancy loss, KL balancing, gradients of detached heads."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from mad.config import ConfigError, load_config
from mad.models.distributions import categorical_kl
from mad.models.rssm import index
from mad.models.world_model import OPEN_LOOP_HEADS, Spaces, WorldModel, WorldModelConfig

TINY = WorldModelConfig(
    deter=16, groups=4, classes=4, units=16, layers=1, grid_units=16, cnn_channels=4, embed=16, sensory_embed=8
)
SPACES = Spaces(height=18, width=32, grid_shape=(4, 6, 5))  # 120 voxels


def _batch(b=2, t=5, seed=0, spaces=SPACES):
    g = torch.Generator().manual_seed(seed)
    return {
        "depth": 5 * torch.rand(b, t, spaces.height, spaces.width, generator=g),
        "proprioception": torch.randn(b, t, 9, generator=g),
        "action": 2 * torch.rand(b, t, 3, generator=g) - 1,
        "reward": torch.randn(b, t, generator=g),
        "continuation": torch.rand(b, t, generator=g) > 0.2,
        "is_first": torch.zeros(b, t, dtype=torch.bool),
        "occupancy": torch.rand(b, t, spaces.n_voxels, generator=g) < 0.2,
        "visibility": torch.rand(b, t, spaces.n_voxels, generator=g) < 0.5,
    }


VARIANTS = {
    "mad": {},
    "depth-target": {"target": "depth"},
    "no-sensory-encoder": {"sensory_encoder": False},
    "sensory-detached": {"sensory_decoder": "detached"},
    "sensory-off": {"sensory_decoder": "off"},
    "task-agnostic": {"task_agnostic": True},
    "depth-for-pictures": {"depth_decoder": "detached"},
    "conv-grid-head": {"grid_head": "conv"},
    "lifted-encoder": {"encoder": "lifted"},
}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_shapes_of_every_variant(variant):
    cfg = dataclasses.replace(TINY, **VARIANTS[variant])
    model = WorldModel(cfg, SPACES)
    batch = _batch()
    loss, metrics, posterior = model.loss(batch)
    assert loss.shape == () and torch.isfinite(loss)
    loss.backward()
    assert posterior.deter.shape == (2, 5, 16) and posterior.stoch.shape == (2, 5, 4, 4)
    out = model.decode(posterior.feature)
    grids = cfg.target == "grids"
    assert ("occupancy" in out) == grids and ("loss/occupancy" in metrics) == grids
    if grids:
        assert out["occupancy"].shape == out["visibility"].shape == (2, 5, 120)
    assert ("depth" in out) == (cfg.target == "depth" or cfg.depth_decoder == "detached")
    if "depth" in out:
        assert out["depth"].shape == (2, 5, 18, 32)
    sensory = 6 if cfg.task_agnostic else 9
    if cfg.sensory_decoder != "off":
        assert out["sensory"].shape == (2, 5, sensory)
    assert ("reward" in out) == (not cfg.task_agnostic)
    assert out["continuation"].shape == (2, 5)
    assert {"loss/dynamics", "loss/representation", "loss/continuation", "loss/total"} <= set(metrics)


def test_invalid_variants():
    with pytest.raises(ConfigError, match=r"model\.target"):
        WorldModelConfig(target="pixels")
    with pytest.raises(ConfigError, match="depth_decoder"):
        WorldModelConfig(target="depth", depth_decoder="detached")


def test_string_overrides_keep_their_text():
    """YAML 1.1 reads ``off`` as false; a string field takes the override as written, and a bad word still
    names the field and its choices."""
    cfg = load_config(WorldModelConfig, overrides=["depth_decoder=detached", "depth_decoder=off"])
    assert cfg.depth_decoder == "off"
    with pytest.raises(ConfigError, match=r"model\.depth_decoder.*'no'"):
        load_config(WorldModelConfig, overrides=["depth_decoder=no"])


def test_task_agnostic_model_ignores_target_velocity():
    model = WorldModel(dataclasses.replace(TINY, task_agnostic=True), SPACES)
    batch = _batch()
    other = {**batch, "proprioception": batch["proprioception"].clone()}
    other["proprioception"][..., 0:3] += 10.0  # the target-directed velocity
    torch.manual_seed(0)
    first, _, _ = model.loss(batch)
    torch.manual_seed(0)
    second, _, _ = model.loss(other)
    assert torch.equal(first, second)


class _FixedLogits(torch.nn.Module):
    """A stand-in grid head whose occupancy logits are its own parameter [B, T, V] (visibility logits zero)."""

    def __init__(self, logits):
        super().__init__()
        self.logits = torch.nn.Parameter(logits)

    def forward(self, feature):
        return torch.stack([self.logits, torch.zeros_like(self.logits)], -2)


def test_occupancy_loss_ignores_invisible_voxels():
    """Changing the occupancy logits (or targets) of voxels outside the VGM changes nothing; the gradient of the
    loss with respect to those logits is exactly zero."""
    model = WorldModel(TINY, SPACES)
    batch = _batch()
    invisible = ~batch["visibility"]
    logits = torch.randn(2, 5, 120, generator=torch.Generator().manual_seed(3))
    model.grid_head = _FixedLogits(logits.clone())

    def occupancy_term(batch, logits):
        model.grid_head.logits.data.copy_(logits)
        torch.manual_seed(1)
        return model.loss(batch)[1]["loss/occupancy"]

    base = occupancy_term(batch, logits)
    assert base > 0
    assert torch.equal(base, occupancy_term(batch, torch.where(invisible, 50 * torch.randn_like(logits), logits)))
    flipped = {**batch, "occupancy": torch.where(invisible, ~batch["occupancy"], batch["occupancy"])}
    assert torch.equal(base, occupancy_term(flipped, logits))
    assert not torch.equal(base, occupancy_term(batch, torch.where(invisible, logits, logits + 1.0)))
    model.grid_head.logits.data.copy_(logits)
    torch.manual_seed(1)
    model.loss(batch)[0].backward()
    grad = model.grid_head.logits.grad
    assert (grad[invisible] == 0).all() and (grad[~invisible] != 0).all()


def test_kl_balance_gradients():
    """The dynamics term trains only the prior, the representation term only the posterior (stop-gradients). One
    step, so that the prior does not depend on earlier posterior samples through the recurrence."""
    model = WorldModel(dataclasses.replace(TINY, free_bits=0.0), SPACES)
    batch = _batch(t=1)
    prior_head = list(model.rssm.prior_head.parameters())
    posterior_head = list(model.rssm.posterior_head.parameters())
    posterior, prior = model.observe(batch)
    post_probs, prior_probs = model.rssm.probs(posterior.logits), model.rssm.probs(prior.logits)
    dynamics = categorical_kl(post_probs.detach(), prior_probs).mean()
    grads = torch.autograd.grad(dynamics, posterior_head + prior_head, allow_unused=True, retain_graph=True)
    assert all(g is None or g.abs().sum() == 0 for g in grads[: len(posterior_head)])
    assert any(g is not None and g.abs().sum() > 0 for g in grads[len(posterior_head) :])
    representation = categorical_kl(post_probs, prior_probs.detach()).mean()
    grads = torch.autograd.grad(representation, posterior_head + prior_head, allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads[: len(posterior_head)])
    assert all(g is None or g.abs().sum() == 0 for g in grads[len(posterior_head) :])
    _, metrics, _ = model.loss(batch)
    assert torch.allclose(metrics["loss/dynamics"], metrics["kl"])  # free bits 0: the raw KL


def test_free_bits_remove_small_kl_gradients():
    """With a free-bits floor above every per-step KL the KL terms give no gradient at all."""
    model = WorldModel(dataclasses.replace(TINY, free_bits=1e3, recon_scale=0.0), SPACES)
    loss, metrics, _ = model.loss(_batch())
    assert torch.allclose(metrics["loss/dynamics"], torch.tensor(1e3))
    loss.backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.parameters())


def test_detached_sensory_decoder_does_not_train_the_representation():
    model = WorldModel(dataclasses.replace(TINY, sensory_decoder="detached"), SPACES)
    _, _, posterior = model.loss(_batch())
    out = model.sensory_head(posterior.feature.detach())
    grads = torch.autograd.grad(out.sum(), list(model.image_encoder.parameters()), allow_unused=True)
    assert all(g is None for g in grads)
    attached = WorldModel(TINY, SPACES)
    _, _, posterior = attached.loss(_batch())
    grads = torch.autograd.grad(
        attached.sensory_head(posterior.feature).sum(), list(attached.image_encoder.parameters()), allow_unused=True
    )
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_episode_start_resets_the_state():
    """is_first at step t: the posterior from t on does not depend on anything before t."""
    model = WorldModel(TINY, SPACES)
    batch = _batch(b=1, t=6)
    batch["is_first"][:, 3] = True
    changed = {k: v.clone() for k, v in batch.items()}
    changed["depth"][:, :3] = 0.5
    changed["proprioception"][:, :3] = 3.0
    changed["action"][:, :4] = 0.9  # includes the action into step 3, which the reset zeroes
    first, _ = model.observe(batch, sample=False)
    second, _ = model.observe(changed, sample=False)
    assert torch.allclose(first.deter[:, 3:], second.deter[:, 3:])
    assert not torch.allclose(first.deter[:, :3], second.deter[:, :3])


def test_occupancy_positive_weight_scales_only_occupied_voxels():
    batch = _batch()
    terms = {}
    for weight in (1.0, 3.0):
        for occupied in (True, False):
            model = WorldModel(dataclasses.replace(TINY, occupancy_positive_weight=weight), SPACES)
            model.grid_head = _FixedLogits(torch.zeros(2, 5, 120))
            filled = {**batch, "occupancy": torch.full_like(batch["occupancy"], occupied)}
            torch.manual_seed(0)
            terms[weight, occupied] = model.loss(filled)[1]["loss/occupancy"]
    assert torch.allclose(terms[3.0, True], 3 * terms[1.0, True])
    assert torch.allclose(terms[3.0, False], terms[1.0, False])


def test_termination_weight_scales_only_terminal_entries():
    """Same weights and samples at termination weights 1 and 4: the reward and continuation losses of the entries
    that end an episode grow 4x, the others' and the sensory loss stay; a negative weight is refused."""
    batch = _batch(b=3, t=6)
    per_entry = {}
    for weight in (1.0, 4.0):
        torch.manual_seed(0)
        model = WorldModel(dataclasses.replace(TINY, termination_weight=weight), SPACES)
        out = model.heads(model.loss(batch)[2].feature)
        per_entry[weight] = model._low_dimensional_losses(out, batch)
    terminal = ~batch["continuation"]
    assert terminal.any() and (~terminal).any()
    for name in ("reward", "continuation"):
        scaled, plain = per_entry[4.0][name].detach(), per_entry[1.0][name].detach()
        assert torch.allclose(scaled[terminal], 4 * plain[terminal])
        assert torch.equal(scaled[~terminal], plain[~terminal])
    assert torch.equal(per_entry[4.0]["sensory"], per_entry[1.0]["sensory"])
    with pytest.raises(ConfigError, match=r"model\.termination_weight"):
        WorldModelConfig(termination_weight=-1.0)


@pytest.mark.parametrize("weight", [1.0, 3.0, 10.0])
def test_termination_weight_moves_the_best_constant_prediction_as_class_weighting_does(weight):
    """On entries of which a share p ends the episode, the continuation loss's best constant termination
    probability is p w / (p w + 1 - p) (weighted BCE's minimiser): its gradient vanishes there and the loss is higher
    on either side."""
    model = WorldModel(dataclasses.replace(TINY, termination_weight=weight), SPACES)
    continuation = torch.ones(1000, dtype=torch.bool)
    continuation[:50] = False  # p = 0.05
    p = 0.05
    best = p * weight / (p * weight + 1 - p)
    best_logit = math.log((1 - best) / best)  # of continuing

    def mean_loss(logit: float) -> torch.Tensor:
        x = torch.tensor(logit, dtype=torch.float64, requires_grad=True)
        out = {"continuation": x.expand(1000)}
        loss = model._low_dimensional_losses(out, {"continuation": continuation})["continuation"].mean()
        loss.backward()
        return loss.detach(), x.grad

    at_best, gradient = mean_loss(best_logit)
    assert abs(gradient.item()) < 1e-9
    assert mean_loss(best_logit - 0.1)[0] > at_best and mean_loss(best_logit + 0.1)[0] > at_best


def test_occupancy_level_weights_scale_each_level_of_occupied_voxels():
    """With one level occupied at a time (all voxels visible), the occupancy term scales by that level's weight;
    free voxels are untouched; a weight list of the wrong length is refused naming the field."""
    batch = _batch()
    level = torch.arange(120) % 5  # the grid's C order over (4, 6, 5): the level is the fastest index
    weights = (1.0, 2.0, 0.5, 4.0, 3.0)
    for z, w in enumerate(weights):
        terms = []
        for level_weights in ((), weights):
            model = WorldModel(dataclasses.replace(TINY, occupancy_level_weights=level_weights), SPACES)
            model.grid_head = _FixedLogits(torch.zeros(2, 5, 120))
            occupied = (level == z).expand_as(batch["occupancy"])
            filled = {**batch, "occupancy": occupied, "visibility": torch.ones_like(batch["visibility"])}
            torch.manual_seed(0)
            terms.append(model.loss(filled)[1]["loss/occupancy"])
        free_part = math.log(2.0) * (120 - 24)  # logits 0: every voxel costs log 2, times its weight if occupied
        assert torch.allclose(terms[1] - free_part, w * (terms[0] - free_part), rtol=1e-5)
    with pytest.raises(ConfigError, match=r"model\.occupancy_level_weights"):
        WorldModel(dataclasses.replace(TINY, occupancy_level_weights=(1.0, 2.0)), SPACES)


def test_grid_scale_weights_only_the_map_terms():
    """The same weights and samples at grid weights 1 and 0.25: both map terms shrink 4x, the total by exactly what
    they lost, and no other term moves."""
    batch = _batch()
    metrics = {}
    for scale in (1.0, 0.25):
        torch.manual_seed(0)
        total, metrics[scale], _ = WorldModel(dataclasses.replace(TINY, grid_scale=scale), SPACES).loss(batch)
        metrics[scale]["total"] = total
    full, quarter = metrics[1.0], metrics[0.25]
    maps = ("loss/occupancy", "loss/visibility")
    for name in maps:
        assert torch.allclose(quarter[name], 0.25 * full[name]) and full[name] > 0
    for name in set(full) - {*maps, "total", "loss/total"}:
        assert torch.equal(quarter[name], full[name]), name
    lost = 0.75 * (full["loss/occupancy"] + full["loss/visibility"])
    assert torch.allclose(quarter["total"], full["total"] - lost, rtol=1e-5)


def test_conv_grid_head_lays_levels_out_like_the_grid():
    """With zero weights the conv head's logits are its output biases, one per (map, level) channel: voxel v
    (index ``(ix * Y + iy) * Z + iz``, the grid's layout) must get the bias of level ``v % Z`` of its map."""
    from mad.models.networks import ConvGridDecoder, _upsampling_plan

    assert _upsampling_plan((20, 20), 2) == ((5, 5), [(2, 2), (2, 2)])
    assert _upsampling_plan((4, 6), 2) == ((2, 3), [(1, 1), (2, 2)])
    shape = (4, 6, 5)
    head = ConvGridDecoder(7, shape, 2, 4, 2)
    last = head.ups[-1]
    torch.nn.init.zeros_(last.weight)
    bias = torch.arange(2 * shape[2], dtype=torch.float32)  # channel = map * Z + level
    last.bias.data.copy_(bias)
    logits = head(torch.randn(3, 7))
    assert logits.shape == (3, 2, 120)
    level = torch.arange(120) % shape[2]
    for m in range(2):
        assert torch.equal(logits[:, m], (m * shape[2] + level).float().expand(3, -1))


def test_posterior_step_is_the_posterior_of_obs_step():
    """Acting skips the prior head; the posterior (with resets where is_first) is the one training filters."""
    model = WorldModel(TINY, SPACES)
    batch = _batch(b=3, t=5)
    batch["is_first"][1, 2] = True
    state = model.rssm.initial(3, "cpu")
    acting = model.rssm.initial(3, "cpu")
    embed = model.encode(batch["depth"], batch["proprioception"])
    for t in range(5):
        args = (batch["action"][:, t], embed[:, t], batch["is_first"][:, t])
        state, _ = model.rssm.obs_step(state, *args, sample=False)
        acting = model.rssm.posterior_step(acting, *args, sample=False)
        assert torch.equal(state.deter, acting.deter) and torch.equal(state.stoch, acting.stoch)


def _open_loop_by_brute_force(model, posterior, batch, horizon, stride):
    """Nested loops over rows, starts and steps: the mean loss of every open-loop prediction that stays inside the
    window and its episode."""
    rows, steps = batch["is_first"].shape
    losses = []
    for b in range(rows):
        for start in range(0, steps - 1, stride):
            state = index(posterior, (slice(b, b + 1), start))
            for t in range(start + 1, min(start + horizon, steps - 1) + 1):
                if batch["is_first"][b, t]:
                    break
                state = model.rssm.img_step(state, batch["action"][b : b + 1, t], sample=False)
                target = {k: batch[k][b : b + 1, t] for k in ("proprioception", "reward", "continuation")}
                losses.append(
                    sum(model._low_dimensional_losses(model.heads(state.feature, OPEN_LOOP_HEADS), target).values())
                )
    return torch.cat(losses).mean()


@pytest.mark.parametrize("horizon, stride", [(1, 1), (3, 2), (16, 1), (4, 5)])
def test_open_loop_loss_matches_a_brute_force_rollout(horizon, stride):
    model = WorldModel(dataclasses.replace(TINY, open_loop_horizon=horizon, open_loop_stride=stride), SPACES)
    batch = _batch(b=3, t=9, seed=1)
    batch["is_first"][0, 4] = True
    batch["is_first"][2, 1] = True
    batch["is_first"][1, 0] = True
    posterior, _ = model.observe(batch, sample=False)
    expected = _open_loop_by_brute_force(model, posterior, batch, horizon, stride)
    assert torch.allclose(model.open_loop_loss(posterior, batch, sample=False), expected, rtol=1e-5)


def test_open_loop_term_adds_to_the_loss_with_its_weight():
    batch = _batch(b=2, t=6)
    totals = {}
    for weight in (0.0, 2.0):
        torch.manual_seed(0)  # the same weights and the same posterior samples
        total, metrics, _ = WorldModel(dataclasses.replace(TINY, open_loop_weight=weight), SPACES).loss(batch)
        totals[weight] = total, metrics
    (off, off_metrics), (on, on_metrics) = totals[0.0], totals[2.0]
    assert "loss/open_loop" not in off_metrics and on_metrics["loss/open_loop"] > 0
    assert torch.allclose(on, off + 2.0 * on_metrics["loss/open_loop"], rtol=1e-5)


def test_posterior_step_with_constant_noise_is_the_mode():
    model = WorldModel(TINY, SPACES)
    batch = _batch()
    embed = model.encode(batch["depth"][:, 0], batch["proprioception"][:, 0])
    state, action = model.rssm.initial(2, "cpu"), batch["action"][:, 0]
    first = torch.ones(2, dtype=torch.bool)
    mode = model.rssm.posterior_step(state, action, embed, first, sample=False)
    constant = model.rssm.posterior_step(state, action, embed, first, noise=torch.full((2, 4, 4), 0.5))
    assert torch.equal(mode.stoch, constant.stoch) and torch.equal(mode.deter, constant.deter)


def test_bfloat16_forward_passes_keep_the_loss_and_its_gradients():
    """``model.precision=bfloat16`` runs the forward passes under autocast, the loss terms in float32: the loss of
    the same weights and batch agrees to bfloat16 rounding, and every parameter still gets a finite gradient."""
    torch.manual_seed(0)
    model = WorldModel(dataclasses.replace(TINY, grid_head="conv"), SPACES)
    batch = _batch()
    torch.manual_seed(1)
    reference = model.loss(batch)[0]
    model.cfg = dataclasses.replace(model.cfg, precision="bfloat16")
    torch.manual_seed(1)
    loss, _, posterior = model.loss(batch)
    assert loss.dtype == posterior.deter.dtype == torch.float32
    assert torch.isclose(loss, reference, rtol=2e-2)
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    with pytest.raises(ConfigError, match=r"model\.precision"):
        WorldModelConfig(precision="float16")
