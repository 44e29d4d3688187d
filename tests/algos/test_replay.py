"""Sequence replay: episode boundaries, ring-buffer order, packing, windows, state round trip."""

from __future__ import annotations

import io

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mad.algos.replay import Replay

N_VOXELS = 20


def _replay(capacity=60, n_envs=3):
    return Replay(capacity, n_envs, (2, 3), 9, 3, N_VOXELS)


def _entry(n, step, first):
    """Entries whose fields encode (env, step) so that sampled windows can be checked for order."""
    env = torch.arange(n, dtype=torch.float32)
    return {
        "depth": (env * 1000 + step)[:, None, None].expand(n, 2, 3) / 1024,
        "proprioception": torch.stack([env, torch.full((n,), float(step))] + [torch.zeros(n)] * 7, -1),
        "action": torch.zeros(n, 3),
        "reward": torch.full((n,), float(step)),
        "continuation": torch.ones(n, dtype=torch.bool),
        "is_first": first,
        "occupancy": (torch.arange(N_VOXELS) < step % N_VOXELS).expand(n, N_VOXELS),
        "visibility": torch.ones(n, N_VOXELS, dtype=torch.bool),
    }


@given(st.integers(0, 10_000), st.integers(2, 12), st.integers(20, 90))
@settings(max_examples=25, deadline=None)
def test_windows_are_consecutive_and_flag_every_episode_start(seed, length, steps):
    g = torch.Generator().manual_seed(seed)
    replay = _replay(capacity=60, n_envs=3)
    first_steps = set()
    for step in range(steps):  # env-independent steps so that an entry's step identifies its position
        first = torch.rand(3, generator=g) < 0.1
        if step == 0:
            first[:] = True
        for env in first.nonzero()[:, 0].tolist():
            first_steps.add((env, step))
        replay.add(_entry(3, step, first))
    if length > replay.length:
        return
    batch = replay.sample(16, length, torch.Generator().manual_seed(seed))
    env = batch["proprioception"][..., 0].long()
    step = batch["proprioception"][..., 1].long()
    assert (env == env[:, :1]).all()  # one env per window
    assert ((step[:, 1:] - step[:, :-1]) == 1).all()  # consecutive entries, oldest first (ring order)
    assert (step >= steps - replay.length).all()  # only entries still in the ring
    assert batch["is_first"][:, 0].all()
    for b in range(16):
        for t in range(length):
            if (int(env[b, t]), int(step[b, t])) in first_steps:
                assert batch["is_first"][b, t]  # no window crosses an episode start without the reset flag
    assert torch.equal(batch["reward"], step.float())
    assert torch.equal(batch["occupancy"], torch.arange(N_VOXELS) < (step % N_VOXELS)[..., None])
    assert torch.allclose(batch["depth"][..., 0, 0], (env * 1000 + step).float() / 1024, atol=1e-2)


def test_sampling_some_keys_draws_the_same_windows():
    """``keys`` gathers a subset (plus ``is_first``) of exactly the windows a full sample draws with the same
    generator; an unknown key is refused by name."""
    replay = _replay()
    for step in range(40):
        replay.add(_entry(3, step, torch.full((3,), step == 0)))
    full = replay.sample(8, 5, torch.Generator().manual_seed(3), terminal_fraction=0.5)
    some = replay.sample(8, 5, torch.Generator().manual_seed(3), terminal_fraction=0.5, keys=("depth", "action"))
    assert some.keys() == {"depth", "action", "is_first"}
    assert all(torch.equal(some[key], full[key]) for key in some)
    with pytest.raises(KeyError, match="grids"):
        replay.sample(8, 5, keys=("grids",))


def test_partial_adds_and_windows_inside_episodes():
    replay = _replay(capacity=30, n_envs=3)
    replay.add(_entry(3, 0, torch.ones(3, dtype=torch.bool)))
    for step in range(1, 9):
        replay.add(_entry(3, step, torch.zeros(3, dtype=torch.bool)))
    replay.add(_entry(3, 9, torch.ones(3, dtype=torch.bool)), torch.tensor([False, True, False]))  # env 1 starts anew
    assert replay.count.tolist() == [9, 10, 9]
    windows = replay.windows(4, stride=2)
    inside = ~windows["is_first"][:, 1:].any(1)
    assert inside.all()
    assert replay.size == 28
    assert replay.bytes_per_entry == 2 * 3 * 2 + 9 * 4 + 3 * 4 + 4 + 1 + 1 + 2 * 3


def _filled(replay, steps, n=3):
    for step in range(steps):
        replay.add(_entry(n, step, torch.full((n,), step % 9 == 0)))
    return replay


def _same_draws(a, b, draws=3):
    for seed in range(draws):
        x = a.sample(4, 3, torch.Generator().manual_seed(seed), terminal_fraction=0.5)
        y = b.sample(4, 3, torch.Generator().manual_seed(seed), terminal_fraction=0.5)
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


@pytest.mark.parametrize("steps", [7, 20, 33])  # part-filled, exactly full, wrapped (20 entries per env)
def test_state_dict_round_trip(steps):
    replay = _filled(_replay(), steps)
    other = _replay()
    other.load_state_dict(replay.state_dict())
    assert torch.equal(other.position, replay.position) and other.size == replay.size
    _same_draws(replay, other)
    # and over a replay that held other entries before: nothing of them is left
    stale = _filled(_replay(), 40)
    stale.load_state_dict(replay.state_dict())
    _same_draws(replay, stale)


@given(st.integers(1, 19), st.integers(1, 30), st.booleans())
@settings(max_examples=30, deadline=None)
def test_rewind_takes_back_the_entries_written_since_the_cursor(before, since, partial):
    """A replay written past a checkpoint's cursor (a run killed between the two writes) rewinds to the replay as
    it was at the cursor: the same state and draws, and the same replay after the same later writes; once the
    entries written since had wrapped over older ones (20 entries per env here), it says it cannot."""
    replay, reference = _filled(_replay(), before), _filled(_replay(), before)
    cursor = replay.cursor()
    for step in range(since):  # (some adds for one env only, as the fixed-shape collector writes)
        where = torch.tensor([True, step % 2 == 0, True]) if partial else None
        replay.add(_entry(3, 100 + step, torch.zeros(3, dtype=torch.bool)), where)
    exact = replay.rewind(cursor)
    assert exact == (before + since <= 20)
    assert torch.equal(replay.count, reference.count) and torch.equal(replay.position, reference.position)
    if exact:
        state, expected = replay.state_dict(), reference.state_dict()
        assert state.keys() == expected.keys() and all(torch.equal(state[k], expected[k]) for k in state)
        for later in (replay, reference):
            _filled(later, 5)
        _same_draws(replay, reference)


def test_rewind_refuses_a_replay_behind_the_cursor():
    replay = _filled(_replay(), 8)
    ahead = _filled(_replay(), 12).cursor()
    assert not replay.rewind(ahead)
    assert replay.count.tolist() == [8, 8, 8]


def test_state_dict_holds_only_the_written_slots():
    replay = _filled(_replay(capacity=3 * 1000), 7)
    state = replay.state_dict()
    assert all(state[f"data.{key}"].shape[1] == 7 for key in replay.data)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    assert buffer.tell() < 7 * 3 * replay.bytes_per_entry + 10_000  # not the 1,000 slots per env allocated


def test_an_unwrapped_replay_loads_into_a_larger_one_and_draws_the_same_windows():
    replay = _filled(_replay(capacity=60), 15)
    larger = _replay(capacity=600)
    larger.load_state_dict(replay.state_dict())
    assert larger.size == replay.size == 45
    _same_draws(replay, larger)
    assert all(torch.equal(larger.sequences()[k], replay.sequences()[k]) for k in replay.data)


@pytest.mark.parametrize(
    ("source", "target", "message"),
    [
        (dict(capacity=60), dict(capacity=600), "has wrapped"),  # a wrapped history has no start to put at slot 0
        (dict(capacity=600), dict(capacity=60), "holds 30 entries per env"),  # more than fit
        (dict(capacity=60), dict(capacity=80, n_envs=4), "n_envs"),
    ],
)
def test_loading_a_replay_that_does_not_fit_is_refused(source, target, message):
    replay = _filled(_replay(**source), 30)
    with pytest.raises(ValueError, match=message):
        _replay(**target).load_state_dict(replay.state_dict())


def test_default_bytes_per_entry():
    assert Replay(100, 1, (18, 32), 9, 3, 4000).bytes_per_entry == 2206


def test_sequences_are_every_env_in_order_and_refuse_a_wrapped_replay():
    replay = _replay(capacity=30, n_envs=3)
    for step in range(6):
        replay.add(_entry(3, step, torch.full((3,), step == 0)))
    replay.add(_entry(3, 6, torch.zeros(3, dtype=torch.bool)), torch.tensor([False, False, True]))  # env 2 ahead
    sequences = replay.sequences()
    assert sequences["reward"].shape == (3, 6)  # cut to the shortest env
    assert torch.equal(sequences["reward"], torch.arange(6.0).expand(3, 6))
    assert torch.equal(sequences["proprioception"][:, :, 0], torch.arange(3.0)[:, None].expand(3, 6))
    for step in range(6, 12):
        replay.add(_entry(3, step, torch.zeros(3, dtype=torch.bool)))
    with pytest.raises(ValueError, match="wrapped"):
        replay.sequences()


@given(st.integers(0, 10_000), st.integers(2, 12), st.integers(20, 90), st.floats(0.1, 1.0))
@settings(max_examples=25, deadline=None)
def test_terminal_windows_end_at_stored_terminations(seed, length, steps, fraction):
    """The first ``round(fraction * batch)`` windows end at a termination still in the ring (brute-force list of
    the stored ones), or start at the env's oldest entry when it lies closer than ``length``; with none stored
    the batch is the uniform sample."""
    g = torch.Generator().manual_seed(seed)
    replay = _replay(capacity=60, n_envs=3)
    terminations = set()
    for step in range(steps):
        entry = _entry(3, step, torch.full((3,), step == 0))
        entry["continuation"] = torch.rand(3, generator=g) > 0.05
        for env in (~entry["continuation"]).nonzero()[:, 0].tolist():
            terminations.add((env, step))
        replay.add(entry)
    if length > replay.length:
        return
    stored = {(env, step) for env, step in terminations if step >= steps - replay.length}
    batch = replay.sample(64, length, torch.Generator().manual_seed(seed), terminal_fraction=fraction)
    env = batch["proprioception"][..., 0].long()
    step = batch["proprioception"][..., 1].long()
    assert ((step[:, 1:] - step[:, :-1]) == 1).all()
    oldest = max(0, steps - replay.length)
    for b in range(round(fraction * 64) if stored else 0):
        inside = [(int(env[b, t]), int(step[b, t])) for t in range(length)]
        assert inside[-1] in stored or (int(step[b, 0]) == oldest and set(inside) & stored)
    if not stored:
        assert torch.equal(batch["reward"], replay.sample(64, length, torch.Generator().manual_seed(seed))["reward"])


def test_terminal_fraction_zero_is_the_uniform_sample_and_all_terminations_get_drawn():
    replay = _replay(capacity=60, n_envs=3)
    for step in range(40):
        entry = _entry(3, step, torch.full((3,), step == 0))
        entry["continuation"][1] = step not in (12, 25, 33)  # the ring keeps steps 20-39: 12 is gone
        replay.add(entry)
    uniform = replay.sample(32, 5, torch.Generator().manual_seed(0))
    assert torch.equal(uniform["reward"], replay.sample(32, 5, torch.Generator().manual_seed(0), 0.0)["reward"])
    batch = replay.sample(200, 5, torch.Generator().manual_seed(1), terminal_fraction=1.0)
    last = {tuple(entry) for entry in batch["proprioception"][:, -1, :2].long().tolist()}
    assert last == {(1, 25), (1, 33)}


def test_extra_maps_are_stored_packed_and_returned_as_bool():
    replay = Replay(40, 2, (2, 3), 9, 3, N_VOXELS, extra_maps=("fusion",))
    g = torch.Generator().manual_seed(0)
    maps = []
    for _ in range(5):
        fusion = torch.rand(2, N_VOXELS, generator=g) < 0.3
        maps.append(fusion)
        entry = {key: torch.zeros(2, *shape) for key, shape in (("depth", (2, 3)), ("proprioception", (9,)))}
        for key in ("occupancy", "visibility"):
            entry[key] = torch.zeros(2, N_VOXELS, dtype=torch.bool)
        replay.add({**entry, "fusion": fusion})
    out = replay.sequences()
    assert out["fusion"].dtype == torch.bool and torch.equal(out["fusion"], torch.stack(maps, 1))
    assert replay.data["fusion"].dtype == torch.uint8
