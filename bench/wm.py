"""World-model update throughput: sequence entries (B x T) per second of forward + backward + optimiser step.

    python bench/wm.py --preset cpu paper [--batch 16 --length 64] [--repeats 5] [--compile] [key=value ...]
    python bench/wm.py --agent mad-dreamer --preset cpu [key=value ...]

Prints one JSON line per preset: parameter counts, the grid head's kind and forward MFLOPs per entry (FLOP
counter; for accuracy-per-FLOP comparisons run with ``model.grid_head=dense`` or ``conv``), the median update time
and entries/s, the update's arithmetic (GFLOP of forward + backward, FLOP counter), and where the time goes
(encoders, the sequential RSSM filter, heads + loss, backward, optimiser step; each timed on its own, forward parts
under no_grad). ``--agent mad-dreamer|dreamer`` takes the model from that learner's preset instead of ``wm/`` and
also times and counts its imagination actor-critic update (``agent.starts`` rollouts of ``agent.horizon`` steps
from the batch's posteriors), the two parts of one Dreamer update. Inputs are random tensors of the right shapes
(throughput does not depend on their values). For scale: DiffAero's DreamerV3 at its default size takes about
9.7 s per iteration on this machine kind (one 1024 x 64 model update plus a 1024 x 16 imagination update).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

# isort: off
import mad  # noqa: F401  (before torch: sets the OpenMP spin count, see mad/__init__.py)
import torch

# isort: on
from torch.utils.flop_counter import FlopCounterMode

from mad.algos.dreamer import ActorCritic
from mad.algos.dreamer_trainer import DreamerTrainConfig, batch_starts
from mad.algos.world_model_trainer import WorldModelTrainConfig, env_spaces
from mad.config import load_config
from mad.models.rssm import State
from mad.models.world_model import Spaces, WorldModel


def random_batch(spaces: Spaces, batch: int, length: int, device) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    shape = (batch, length)
    out = {
        "depth": spaces.max_range * torch.rand(*shape, spaces.height, spaces.width, generator=g),
        "proprioception": torch.randn(*shape, spaces.sensory, generator=g),
        "action": 2 * torch.rand(*shape, spaces.actions, generator=g) - 1,
        "reward": torch.randn(*shape, generator=g),
        "continuation": torch.rand(*shape, generator=g) > 0.01,
        "is_first": torch.rand(*shape, generator=g) < 0.01,
        "occupancy": torch.rand(*shape, spaces.n_voxels, generator=g) < 0.05,
        "visibility": torch.rand(*shape, spaces.n_voxels, generator=g) < 0.3,
    }
    return {k: v.to(device) for k, v in out.items()}


def timed(call, repeats: int) -> float:
    call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def gflop(call) -> float:
    """Forward + backward GFLOP of one ``call`` (FLOP counter: matrix products and convolutions)."""
    with FlopCounterMode(display=False) as counter:
        call()
    return round(counter.get_total_flops() / 1e9, 3)


def agent_bench(
    cfg: DreamerTrainConfig, model: WorldModel, posterior: State, is_first: torch.Tensor, args: argparse.Namespace
) -> dict:
    """Time and count one imagination actor-critic update from ``agent.starts`` posteriors of the batch, picked
    as ``agent.starts_from=batch`` picks them."""
    agent = ActorCritic(cfg.agent, model.rssm.feature_size, model.spaces.actions).to(args.device)
    generator = torch.Generator().manual_seed(0)
    start = batch_starts(posterior.detach(), is_first, cfg.agent.context, cfg.agent.starts, generator)
    return {
        "starts": cfg.agent.starts,
        "horizon": cfg.agent.horizon,
        "actor_gradient": cfg.agent.actor_gradient,
        "update_s": round(timed(lambda: agent.update(model, start), args.repeats), 4),
        "update_gflop": gflop(lambda: agent.update(model, start)),
    }


def bench(preset: str, args: argparse.Namespace) -> dict:
    overrides = [f"env.device={args.device}", *args.overrides]
    if args.agent:
        cfg = load_config(DreamerTrainConfig, f"{args.agent}/{preset}", overrides)
    else:
        cfg = load_config(WorldModelTrainConfig, f"wm/{preset}", overrides)
    batch_size = args.batch or cfg.batch_size
    length = args.length or cfg.sequence_length
    spaces = env_spaces(cfg.env) if args.agent else Spaces()
    model = WorldModel(cfg.model, spaces).to(args.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.model.lr, eps=cfg.model.eps)
    batch = random_batch(spaces, batch_size, length, args.device)
    loss_fn = torch.compile(model.loss) if args.compile else model.loss

    def update():
        loss, _, _ = loss_fn(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.model.grad_clip)
        optimizer.step()

    total = timed(update, args.repeats)
    update_gflop = gflop(update)
    grid_head_mflops = 0.0
    if model.grid_head is not None:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model.grid_head(torch.zeros(1, model.rssm.feature_size, device=args.device))
        grid_head_mflops = counter.get_total_flops() / 1e6
    with torch.no_grad():
        embed = model.encode(batch["depth"], batch["proprioception"])
        encode_s = timed(lambda: model.encode(batch["depth"], batch["proprioception"]), args.repeats)
        observe_s = timed(lambda: model.rssm.observe(embed, batch["action"], batch["is_first"]), args.repeats)
        forward_s = timed(lambda: model.loss(batch), args.repeats)
    loss, _, _ = model.loss(batch)
    backward_s = timed(lambda: loss.backward(retain_graph=True), args.repeats)
    step_s = timed(optimizer.step, args.repeats)
    result = {
        "bench": "wm",
        "preset": f"{args.agent}/{preset}" if args.agent else preset,
        "device": args.device,
        "threads": torch.get_num_threads(),
        "compile": args.compile,
        "batch": batch_size,
        "length": length,
        "parameters": model.parameter_counts(),
        "grid_head": cfg.model.grid_head,
        "grid_head_mflops_per_entry": round(grid_head_mflops, 3),
        "update_s": round(total, 4),
        "update_gflop": update_gflop,
        "entries_per_s": round(batch_size * length / total, 1),
        "split_s": {
            "encoders": round(encode_s, 4),
            "rssm_filter": round(observe_s, 4),
            "heads_and_loss": round(forward_s - encode_s - observe_s, 4),
            "backward": round(backward_s, 4),
            "optimizer_step": round(step_s, 4),
        },
    }
    if args.agent:
        _, _, posterior = model.loss(batch)
        result["agent"] = agent_bench(cfg, model, posterior, batch["is_first"], args)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--batch", type=int, default=0, help="sequences per batch (default: the preset's)")
    parser.add_argument("--length", type=int, default=0, help="sequence length (default: the preset's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--compile", action="store_true", help="torch.compile the loss (forward) function")
    parser.add_argument(
        "--agent", choices=("mad-dreamer", "dreamer"), help="the model of this learner's preset, and its actor-critic"
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="key=value", help="config overrides, e.g. model.grid_head=dense"
    )
    args = parser.parse_args()
    for preset in args.preset:
        print(json.dumps(bench(preset, args)), flush=True)
