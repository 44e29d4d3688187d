"""Grid-map figures of ``--grids`` rollouts: PNG and GIF are written and non-trivial; bad input fails clearly."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest
from PIL import Image

from mad.config import apply_overrides
from mad.envs.navigation import NavigationConfig
from mad.eval.plots import _CLASS_COLORS, _FREE, _SEEN, animate_grid, plot_grid
from mad.eval.rollout import collect_rollout, load_rollout, save_rollout

STEPS = 12


def small(*overrides: str) -> NavigationConfig:
    base = ["n_envs=2", "camera.height=6", "camera.width=8", "episode_time=0.2", "seed=2", "scene.n_obstacles=40"]
    return apply_overrides(NavigationConfig(), [*base, *overrides])


@pytest.fixture(scope="module")
def rollout(tmp_path_factory):
    """A saved grid rollout whose envs reset after steps 5 and 11 (0.2 s episodes)."""
    data = collect_rollout(small("grid_maps=true"), STEPS, "random")
    path = save_rollout(tmp_path_factory.mktemp("grids") / "run.npz", data)
    return load_rollout(path)


def rgb(color: str) -> np.ndarray:
    return np.array([int(color[i : i + 2], 16) for i in (1, 3, 5)]) / 255.0


def test_png(tmp_path, rollout):
    out = plot_grid(rollout, tmp_path / "figs" / "grid.png", env=1, step=8)
    assert out == tmp_path / "figs" / "grid.png" and out.stat().st_size > 50_000
    image = matplotlib.image.imread(out)[..., :3]
    assert image.shape[0] > 600 and image.shape[1] > 1200
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200
    # the projections show the exact class colours: visible free space and occupied, visible voxels
    for cls in (_FREE, _SEEN):
        assert (np.abs(image - rgb(_CLASS_COLORS[cls])).max(-1) < 2e-3).sum() > 100, cls


def test_png_default_step(tmp_path, rollout):
    assert plot_grid(rollout, tmp_path / "last.png").stat().st_size > 50_000  # env 0, last step of its episode 1


def test_gif(tmp_path, rollout):
    out = animate_grid(rollout, tmp_path / "anim" / "grid.gif", env=0, step=8)  # the second episode: steps 6 .. 11
    assert out.stat().st_size > 20_000 and out.stat().st_size < 5_000_000
    with Image.open(out) as gif:
        assert gif.n_frames == 7  # its first observation and 6 recorded steps
        assert gif.width > 800 and gif.height > 300
        gif.seek(0)
        first = np.asarray(gif.convert("RGB"), dtype=float)
        gif.seek(gif.n_frames - 1)
        last = np.asarray(gif.convert("RGB"), dtype=float)
    assert first.std() > 20 and np.abs(first - last).mean() > 0.5  # not blank, and the frames change


def test_gif_strides_to_max_frames(tmp_path, rollout):
    out = animate_grid(rollout, tmp_path / "short.gif", env=1, max_frames=3)  # episode 1: 6 steps + first obs
    with Image.open(out) as gif:
        assert gif.n_frames == 3


def test_errors(tmp_path, rollout):
    plain = collect_rollout(small(), 3, "hover")
    for draw in (plot_grid, animate_grid):
        with pytest.raises(ValueError, match="--grids"):
            draw(plain, tmp_path / "x.out")
        with pytest.raises(ValueError, match=r"env=2 is out of range; allowed \[0, 1\]"):
            draw(rollout, tmp_path / "x.out", env=2)
        with pytest.raises(ValueError, match=rf"step={STEPS} is out of range; allowed \[0, {STEPS - 1}\]"):
            draw(rollout, tmp_path / "x.out", step=STEPS)
        with pytest.raises(ValueError, match=r"step=-1 is out of range"):
            draw(rollout, tmp_path / "x.out", step=-1)
    with pytest.raises(ValueError, match="max_frames"):
        animate_grid(rollout, tmp_path / "x.gif", max_frames=1)
    assert not list(tmp_path.iterdir())
