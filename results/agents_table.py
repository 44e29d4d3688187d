"""The README's navigation table (Markdown) from the run folders in ``results/``.

    python results/agents_table.py        # prints the table of README.md (section "Where the agents stand")

Each listed folder holds ``run.json`` (algo, training minutes, env steps, updates, command, commit) and the
``mad eval`` JSON of both held-out scenes: ``eval_cluttered.json`` / ``eval_forest.json``, or for agents on a world
model ``eval_<scene>_mode.json`` (acting on the latent mode, ``mad eval``'s default) beside
``eval_<scene>_sample.json`` (on sampled latents, as the actor was trained). Cells: success / collision / out of
arena / time out, in %; a second cell after ";" where sampled-latent evaluations exist.
"""

from __future__ import annotations

import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROWS = [  # folder, note shown beside it (the README's order)
    ("ppo-cpu-curriculum-s0", "curriculum, progress 0.1; `pretrained/ppo-cpu.pt`"),
    ("ppo-cpu-curriculum-s1", "the same, seed 1"),
    (
        "mad-ppo-cpu-frozen-curriculum-s0",
        "the same recipe on the frozen `pretrained/mad-wm-cpu.pt`; `pretrained/mad-ppo-cpu.pt`; latent mode; sampled",
    ),
    ("mad-ppo-cpu-frozen-curriculum-s1", "the same, seed 1; latent mode; sampled"),
    ("ppo-cpu-30min-floor", "seed 0"),
    ("ppo-cpu-30min-floor-seed1", ""),
    ("shac-cpu-30min-margin0", ""),
    ("mad-ppo-cpu-30min-floor", ""),
    ("mad-shac-cpu-30min-margin0", ""),
    ("dreamer-cpu-60min", "one core"),
    ("mad-dreamer-cpu-60min", "one core; the preset before: grid weight 1, sensory x3000"),
    ("mad-dreamer-cpu-60min-balanced-s0", "one core; grid weight 0.01, sensory x1000"),
    ("mad-dreamer-cpu-60min-balanced-s1", "the same, seed 1, on the other core"),
    ("mad-dreamer-cpu-105min-balanced-s0", "seed 0 resumed for 45 more minutes"),
    ("mad-dreamer-cpu-60min-exit5-s0", "the preset then with `env.reward.exit=5`, one core"),
    ("dreamer-cpu-60min-exit5-s0", "the same on depth, on the other core"),
    (
        "mad-dreamer-cpu-30min-open-then-30min-cluttered-exit5-s0",
        "30 minutes with no obstacles, then 30 with them; `exit=5`",
    ),
    (
        "mad-dreamer-cpu-curriculum-s0",
        "the faster preset, curriculum, progress 0.1, `exit=5`, from `mad-wm-cpu-target.pt`; its 59-minute "
        "checkpoint (about 28 of the minutes paused); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-walls-curriculum-s0",
        "the same with visible side walls in training (evaluated without them); its 60-minute checkpoint, "
        "shipped until the 120-minute run below; latent mode; sampled",
    ),
    (
        "dreamer-cpu-walls-curriculum-s0",
        "that recipe from scratch (no `init_from`) on depth, DreamerV3; latent mode; sampled",
    ),
    ("dreamer-cpu-walls-curriculum-s1", "the same, seed 1; latent mode; sampled"),
    ("mad-dreamer-cpu-walls-scratch-s0", "that recipe from scratch, MAD-Dreamer; latent mode; sampled"),
    ("mad-dreamer-cpu-walls-scratch-s1", "the same, seed 1; latent mode; sampled"),
    (
        "mad-dreamer-cpu-walls-curriculum50-s1",
        "the walls recipe from `mad-wm-cpu-target.pt`, curriculum raised at >= 50 % (PPO's), seed 1, on a shared "
        "core; latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-walls-curriculum50-n64-s1",
        "the same with 64 envs (4x the parallel episodes, the same env steps per update); its 60-minute "
        "checkpoint; latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-walls-curriculum50-n64-s1-120min",
        "that run resumed to 120 minutes, `pretrained/mad-dreamer-cpu.pt` until 9150c10 (its float16 copy: 31 / 25 %, "
        "66 / 66 %); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-walls-curriculum50-n64-s0", "the 64-env recipe, seed 0, 60 minutes; latent mode; sampled"),
    (
        "mad-dreamer-cpu-walls-capped-n64-s0",
        "the 64-env recipe with the progress reward capped at the target speed: the `cpu` preset's default run, "
        "60 minutes; latent mode; sampled",
    ),
    ("mad-dreamer-cpu-walls-capped-n64-s1", "the same, seed 1; latent mode; sampled"),
    ("mad-dreamer-cpu-walls-capped-n64-s0-120min", "seed 0 resumed to 120 minutes: collapsed; latent mode; sampled"),
    (
        "mad-dreamer-cpu-walls-capped-n64-s1-validation",
        "seed 1 with validation flights, stopped after its collapse; `best.pt` (150 k env steps, 1,307 updates); "
        "latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-hold-s0",
        "the capped-progress recipe trained under `env.success_rule=hold`, stopped at 37 minutes; latent mode; sampled",
    ),
    ("mad-dreamer-cpu-hold-s1", "the same, seed 1; latent mode; sampled"),
    (
        "mad-dreamer-cpu-small-batch-s0",
        "48 imagination starts, 16-sequence batches, validation flights: the `cpu` preset's default run since, "
        "60 minutes; `best.pt` (274 k env steps, 3,100 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-small-batch-s1",
        "the same, seed 1; `best.pt` (250 k env steps, 2,850 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-arrival-s0",
        "that recipe with `env.reward.arrival=10`, stopped at 41 minutes; `best.pt` (275 k env steps, selected "
        "between walls); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-arrival-s1", "the same, seed 1; `best.pt` (275 k env steps); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival-gamma99-s0",
        "the arrival bonus, `agent.gamma=0.99` and validation without walls: the `cpu` preset's default run since, "
        "60 minutes; `best.pt` (250 k env steps, 2,854 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-arrival-gamma99-s1",
        "the same, seed 1; `best.pt` (225 k env steps, 2,593 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-default-s1",
        "the default run of seed 1 rerun a day later on a fresh machine: the same `best.pt`; latent mode; sampled",
    ),
    ("mad-dreamer-cpu-default-s2", "the default run, seed 2; `best.pt` (300 k env steps); latent mode; sampled"),
    (
        "mad-dreamer-cpu-contgrad-s0",
        "the default with `agent.continuation_gradient=true` (returns differentiated through the predicted "
        "continuation); `best.pt` (200 k env steps, 2,300 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-contgrad-s1",
        "the same, seed 1; `best.pt` (375 k env steps, 4,150 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-replay1m-s0",
        "the default with `replay.capacity=1000000` (the whole run kept, not the last 200 k entries); `best.pt` "
        "(250 k env steps, 2,850 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-replay1m-s2",
        "the same, seed 2; `best.pt` (400 k env steps, 4,400 updates); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-replay1m-s1",
        "the same, seed 1 (a slower day: 1.37 updates/s); `best.pt` (325 k env steps, 3,600 updates): the `cpu` "
        "preset's default run since; latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-replay1m-s0-120min",
        "seed 0 of the whole-run replay resumed to the 1 M env-step budget: the final checkpoint (`best.pt` stayed the "
        "first hour's); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-replay1m-s1-120min", "the same, seed 1, to 120 minutes; latent mode; sampled"),
    (
        "mad-dreamer-cpu-val64-s0",
        "the default with `validation.episodes=64` (trains exactly as seed 0 above; only the pick differs); `best.pt` "
        "(275 k env steps); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-val64-s2", "the same, seed 2; `best.pt` (225 k env steps); latent mode; sampled"),
    (
        "mad-dreamer-cpu-replay1m-rmix30-s0",
        "the whole-run replay with `agent.reinforce_mix=0.3`, seed 0; `best.pt` (375 k env steps, 4,150 updates); "
        "latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-raise80-s0",
        "the default with `env.curriculum.raise_above=0.8`, stopped at 225 k env steps (the curriculum never left "
        "difficulty 0); `best.pt` (175 k); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-raise80-s1", "the same, seed 1; `best.pt` (150 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-lrdecay-s0",
        "the default with every learning rate decayed to a tenth over 200-400 k env steps (`lr_decay.*`; 80 minutes, "
        "the first ~50 beside a CI run); `best.pt` (325 k); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-lrdecay-s1", "the same, seed 1; `best.pt` (325 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-lrdecay-s2",
        "the same, seed 2, to 400 k env steps alone; `best.pt` (200 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-nowalls-s0",
        "the default without the training walls (`env.scene.side_walls=false`), to 500 k env steps; `best.pt` "
        "(200 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-walls50-s0",
        "the default with walls in half the scenes (`env.scene.side_walls_probability=0.5`), to 500 k env steps; "
        "`best.pt` (500 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-horizon8-s0",
        "the default with `agent.horizon=8`, stopped at 206 k env steps (no validation arrival); `best.pt` (200 k); "
        "latent mode",
    ),
    ("mad-dreamer-cpu-horizon8-s1", "the same, seed 1; `best.pt` (200 k); latent mode"),
    (
        "mad-dreamer-cpu-valboth-s0",
        "the default with validation in both scenes ranked pooled (`validation.scenes=[cluttered,forest]`; trains as "
        "`replay1m-s0`), to 500 k env steps; `best.pt` (250 k: the twin's, bit for bit); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-valboth-s2",
        "the same, seed 2 (trains as `replay1m-s2`); `best.pt` (250 k; the twin's 400 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-valboth-s1",
        "the same, seed 1 (trains as `replay1m-s1`); `best.pt` (275 k; the twin's 325 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-collision20-s0",
        "the default with four times the collision penalty (`env.reward.collision=20`), to 400 k env steps; `best.pt` "
        "(325 k); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-collision20-s2", "the same, seed 2; `best.pt` (150 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-termweight4-s0",
        "the default with the world model's crash entries weighted x4 (`model.termination_weight=4`), to 400 k env "
        "steps; `best.pt` (175 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-liftedwm-s0",
        "the default from the lifted-encoder world model with the target velocity (`model.encoder=lifted`, "
        "`init_from=` its 2,635-update `mad train-wm` run), stopped at 187 k env steps (imagination never climbed); "
        "`best.pt` (150 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-openloop-s0",
        "the default with the open-loop term (`model.open_loop_weight=1 model.open_loop_stride=16`), stopped at "
        "255 k env steps; `best.pt` (150 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-minstd10-s0",
        "the default with the actor's std floor at 0.1 (`agent.min_std=0.1 agent.init_std=0.15`), to 400 k env "
        "steps; `best.pt` (400 k); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-minstd10-s2", "the same, seed 2; `best.pt` (400 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival30-s0",
        "the default with the arrival bonus at 30 (`env.reward.arrival=30`), to 400 k env steps; `best.pt` (375 k), "
        "`pretrained/mad-dreamer-cpu.pt` (its float16 copy: 47 / 42 %, 91 / 91 %); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-arrival30-s1", "the same, seed 1; `best.pt` (325 k); latent mode; sampled"),
    ("mad-dreamer-cpu-arrival30-s2", "the same, seed 2; `best.pt` (250 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival30-minstd10-s0",
        "the bonus with the std floor 0.1 (`agent.min_std=0.1`), seed 0; `best.pt` (325 k); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-arrival30-minstd10-s2", "the same, seed 2; `best.pt` (450 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival30-proximity-s0",
        "the bonus with the clearance penalty (`env.reward.proximity=1`), seed 0; `best.pt` (225 k); latent mode; "
        "sampled",
    ),
    ("mad-dreamer-cpu-arrival30-proximity-s1", "the same, seed 1; `best.pt` (400 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival30-gate10-s0",
        "the bonus with the curriculum gated on validation (`env.curriculum.best_headroom=0.1`), to 700 k env steps, "
        "seed 0; `best.pt` (625 k); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-arrival30-gate10-s1", "the same, seed 1; `best.pt` (700 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival30-survival15-s0",
        "the bonus with half the survival bonus (`env.reward.survival=0.15`), seed 0; `best.pt` (400 k); latent "
        "mode; sampled",
    ),
    ("mad-dreamer-cpu-arrival30-survival15-s1", "the same, seed 1; `best.pt` (275 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival30-imitation1-s0",
        "the bonus with imitation of the privileged planner (`imitation.weight=1 imitation.every=2`), seed 0; "
        "`best.pt` (175 k); latent mode; sampled",
    ),
    ("mad-dreamer-cpu-arrival30-imitation10-s0", "the same at weight 10; `best.pt` (175 k); latent mode; sampled"),
    (
        "mad-dreamer-cpu-arrival30-imitation100-s0",
        "the same at weight 100, stopped at 197 k env steps; `best.pt` (75 k); latent mode; sampled",
    ),
    (
        "mad-dreamer-cpu-arrival30-warmstart10-s0",
        "the same at weight 10 as a warm start (`imitation.until=100000`), seed 0; `best.pt` (250 k); latent mode; "
        "sampled",
    ),
    ("mad-dreamer-cpu-arrival30-warmstart10-s1", "the same, seed 1; `best.pt` (175 k); latent mode; sampled"),
]
OUTCOMES = ("success_rate", "collision_rate", "out_of_arena_rate", "time_out_rate")


def _cell(path: Path) -> str:
    scores = json.loads(path.read_text())
    return " / ".join(f"{100 * scores[key]:.0f}" for key in OUTCOMES)


def _scene(folder: Path, scene: str) -> str:
    """The scene's cell: the plain or latent-mode evaluation, then the sampled-latent one if there is one."""
    plain, mode, sample = (folder / f"eval_{scene}{suffix}.json" for suffix in ("", "_mode", "_sample"))
    cells = [_cell(path) for path in (plain, mode, sample) if path.is_file()]
    if not cells:
        raise FileNotFoundError(f"{folder}: no evaluation of the {scene} scene")
    return "; ".join(cells)


def row(name: str, note: str) -> str:
    folder = HERE / name
    run = json.loads((folder / "run.json").read_text())
    label = f"`{name}`" + (f" ({note})" if note else "")
    cells = [f"`{run['algo']}`", label, f"{run['minutes']:.1f}", f"{run['env_steps']:,}", f"{run['updates']:,}"]
    cells += [_scene(folder, "cluttered"), _scene(folder, "forest")]
    return "| " + " | ".join(cells) + " |"


def table() -> str:
    header = "| `--algo` | run (`results/`) | minutes | env steps | updates | cluttered | forest 20 m^2, 5 m/s |"
    return "\n".join([header, "|---|---|---|---|---|---|---|", *(row(name, note) for name, note in ROWS)])


if __name__ == "__main__":
    print(table())
