"""Sequence replay of environment transitions on the training device, one ring buffer per environment.

An entry is one observation with what led to it (Dreamer convention): ``depth`` (float16, m), ``proprioception``
[9], ``action`` (the previous action, normalised; zero at an episode start), ``reward`` (of the transition into
this observation), ``continuation`` (0 after a termination), ``is_first`` and the bit-packed ``occupancy`` /
``visibility`` maps (:func:`mad.sim.gridmap.pack`, 500 bytes each; evaluation sets may add more maps, e.g. the
references of :mod:`mad.sim.fusion`; runs guided by a teacher add its normalised ``expert_action``, see
:mod:`mad.algos.imitation`). When an episode ends the final observation is
stored, then the first observation of the next one (``is_first``), so both sides of every boundary are kept.

:meth:`Replay.sample` draws ``batch`` windows of ``length`` consecutive entries of one env, uniformly over all
valid windows; a window may cross an episode start, which then carries ``is_first`` and resets the model state
there. The window's first entry is flagged ``is_first`` as well: the model starts from its initial state.
Optionally a fraction of the windows instead end at a termination (a collision or an exit), drawn uniformly over
the stored ones: they are ~1 % of the entries, too rare in uniform batches for the reward and continuation
heads to learn that a crash costs and ends the flight, and an actor trained on a model that has not learnt it
flies into the ground.

Memory: :attr:`Replay.bytes_per_entry` (2,206 bytes for 18x32 depth, 9-d sensors, 3-d actions and two 4,000-voxel
maps: 1,152 depth + 1,000 maps + 54 vectors and flags).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import torch
from torch import Tensor

from mad.config import check_range
from mad.sim.gridmap import pack, unpack

EXPERT_KEY = "expert_action"  # a teacher's action in the state where "action" was taken (mad.algos.imitation)


@dataclass
class ReplayConfig:
    capacity: int = 100_000  # entries, all envs together (oldest overwritten first)
    terminal_fraction: float = 0.0  # share of each training batch's windows that end at a stored termination

    def __post_init__(self) -> None:
        check_range("replay.capacity", self.capacity, 1, 1 << 34)
        check_range("replay.terminal_fraction", self.terminal_fraction, 0.0, 1.0)


class Replay:
    def __init__(
        self,
        capacity: int,
        n_envs: int,
        image: tuple[int, int],
        sensory: int,
        actions: int,
        n_voxels: int,
        device: torch.device | str = "cpu",
        extra_maps: tuple[str, ...] = (),
        expert_actions: bool = False,
    ):
        self.n_envs, self.n_voxels = n_envs, n_voxels
        self.map_keys = ("occupancy", "visibility", *extra_maps)  # bool [V] maps, stored bit-packed
        self.length = capacity // n_envs  # entries per env
        if self.length < 2:
            raise ValueError(f"replay.capacity={capacity} leaves fewer than 2 entries per env for {n_envs} envs")
        self.device = torch.device(device)
        n, L = n_envs, self.length
        packed = -(-n_voxels // 8)
        kw = {"device": self.device}
        self.data: dict[str, Tensor] = {
            "depth": torch.zeros(n, L, *image, dtype=torch.float16, **kw),
            "proprioception": torch.zeros(n, L, sensory, **kw),
            "action": torch.zeros(n, L, actions, **kw),
            "reward": torch.zeros(n, L, **kw),
            "continuation": torch.zeros(n, L, dtype=torch.bool, **kw),
            "is_first": torch.zeros(n, L, dtype=torch.bool, **kw),
            **{key: torch.zeros(n, L, packed, dtype=torch.uint8, **kw) for key in self.map_keys},
        }
        if expert_actions:
            self.data[EXPERT_KEY] = torch.zeros(n, L, actions, **kw)
        self.position = torch.zeros(n, dtype=torch.long, **kw)  # next write slot per env
        self.count = torch.zeros(n, dtype=torch.long, **kw)  # entries written per env (not capped)

    @property
    def bytes_per_entry(self) -> int:
        return sum(t[0, 0].numel() * t.element_size() for t in self.data.values())

    @property
    def size(self) -> int:
        return int(self.count.clamp(max=self.length).sum())

    def add(self, entry: dict[str, Tensor], where: Tensor | None = None) -> None:
        """Append one entry per env (entries [n_envs, ...]; maps as bool [n, V], depth in metres), or, with
        ``where`` [n_envs] bool, to the envs it marks only: fixed shapes (the other envs' next slots are rewritten
        with what they hold)."""
        envs = torch.arange(self.n_envs, device=self.device)
        slot = self.position
        for key, value in entry.items():
            if key in self.map_keys:
                value = pack(value)
            value = value.to(self.data[key].dtype)
            if where is not None:
                value = torch.where(where.view(-1, *[1] * (value.dim() - 1)), value, self.data[key][envs, slot])
            self.data[key][envs, slot] = value
        step = 1 if where is None else where.long()
        self.position.copy_((slot + step) % self.length)
        self.count += step

    def sample(
        self,
        batch: int,
        length: int,
        generator: torch.Generator | None = None,
        terminal_fraction: float = 0.0,
        keys: Collection[str] | None = None,
    ) -> dict[str, Tensor]:
        """``batch`` windows of ``length`` consecutive entries [batch, length, ...] (maps unpacked to bool); the
        first ``round(terminal_fraction * batch)`` of them end at a stored termination while there is one (the
        window starts at the env's oldest entry if the termination is closer to it than ``length``). ``keys``:
        gather only these (e.g. no maps for a model that only filters the observations); the draw is the same.
        The draw runs on the host (``generator``: a CPU generator, whatever the replay's device)."""
        filled = self.count.clamp(max=self.length)
        starts = (filled - length + 1).clamp_min(0).cpu()  # valid window starts per env (drawn on the host)
        if length > self.length or int(starts.sum()) == 0:
            raise ValueError(f"replay holds no window of {length} entries yet (per env: at most {self.length})")
        pick = torch.multinomial(starts.double(), batch, replacement=True, generator=generator)
        offset = (torch.rand(batch, generator=generator) * starts[pick]).long()
        pick, offset = self._upload(pick), self._upload(offset)
        n_terminal = round(terminal_fraction * batch)
        if n_terminal:
            env, age = self._terminations()
            fits = starts[env] > 0  # age < filled, so a window ending there fits once the env holds a window
            env, age = env[fits], age[fits]
            if env.numel():
                chosen = self._upload(torch.randint(env.numel(), (n_terminal,), generator=generator))
                pick[:n_terminal] = env[chosen]
                offset[:n_terminal] = (age[chosen] - length + 1).clamp_min(0)
        out = self._gather(pick, offset, length, keys)
        out["is_first"][:, 0] = True  # the model starts each window from its initial state
        return out

    def _upload(self, indices: Tensor) -> Tensor:
        """Host-drawn indices on the replay's device (from pinned memory, without blocking, on a GPU)."""
        if self.device.type != "cuda":
            return indices.to(self.device)
        return indices.pin_memory().to(self.device, non_blocking=True)

    def _terminations(self) -> tuple[Tensor, Tensor]:
        """Every stored termination as (env, position in that env's history counted from its oldest entry)."""
        filled = self.count.clamp(max=self.length)
        oldest = (self.position - filled) % self.length
        age = (torch.arange(self.length, device=self.device) - oldest[:, None]) % self.length  # [n_envs, L]
        env, slot = torch.nonzero(~self.data["continuation"] & (age < filled[:, None]), as_tuple=True)
        return env, age[env, slot]

    def windows(self, length: int, stride: int | None = None) -> dict[str, Tensor]:
        """Every window of ``length`` entries that starts at a multiple of ``stride`` (default ``length``) of each
        env's stored history and lies inside one episode: a deterministic evaluation batch [count, length, ...]."""
        stride = length if stride is None else stride
        filled = self.count.clamp(max=self.length)
        picks, offsets = [], []
        for env in range(self.n_envs):
            for offset in range(0, int(filled[env]) - length + 1, stride):
                picks.append(env)
                offsets.append(offset)
        if not picks:
            raise ValueError(f"replay holds no window of {length} entries")
        out = self._gather(torch.tensor(picks, device=self.device), torch.tensor(offsets, device=self.device), length)
        inside = ~out["is_first"][:, 1:].any(1)
        if not inside.any():
            raise ValueError(f"no window of {length} entries lies inside one episode")
        return {key: value[inside] for key, value in out.items()}

    def sequences(self) -> dict[str, Tensor]:
        """Every env's stored entries in order, cut to the shortest env's count: [n_envs, L, ...]. For held-out
        sets that are filtered from their start; the replay must not have wrapped (the oldest entry would start
        mid-episode)."""
        if bool((self.count > self.length).any()):
            raise ValueError(f"the replay has wrapped (over {self.length} entries per env): oldest entries are lost")
        length = int(self.count.min())
        if length == 0:
            raise ValueError("the replay is empty")
        envs = torch.arange(self.n_envs, device=self.device)
        return self._gather(envs, torch.zeros_like(envs), length)

    def _gather(
        self, pick: Tensor, offset: Tensor, length: int, keys: Collection[str] | None = None
    ) -> dict[str, Tensor]:
        filled = self.count.clamp(max=self.length)
        oldest = (self.position[pick] - filled[pick]) % self.length
        index = ((oldest + offset)[:, None] + torch.arange(length, device=self.device)) % self.length  # [B, L]
        wanted = self.data.keys() if keys is None else {"is_first", *keys}
        unknown = set(wanted) - self.data.keys()
        if unknown:
            raise KeyError(f"replay keys {sorted(unknown)} not stored; stored: {sorted(self.data)}")
        out = {key: self.data[key][pick[:, None], index] for key in wanted}
        batch = pick.numel()
        for key in set(self.map_keys) & out.keys():
            out[key] = unpack(out[key].flatten(0, 1), self.n_voxels).view(batch, length, self.n_voxels)
        if "depth" in out:
            out["depth"] = out["depth"].float()
        return out

    def cursor(self) -> Tensor:
        """Where writing stands: the entries written per env [n_envs] (the next slots follow from them). A
        checkpoint keeps it so that a replay saved after that checkpoint can be :meth:`rewind`-ed to it."""
        return self.count.clone()

    def rewind(self, cursor: Tensor) -> bool:
        """Forget the entries written since ``cursor`` (:meth:`cursor` of this replay, earlier): a run killed
        between writing its replay and its checkpoint resumes from a replay ahead of the checkpoint. True when that
        restores the replay as it was at ``cursor`` (or nothing was written since); False when it cannot: entries
        written since overwrote older ones (the replay is rewound anyway, holding those newer entries in their
        slots), or the replay is behind ``cursor`` (left as it is)."""
        count = cursor.to(self.device)
        if count.shape != self.count.shape or bool((self.count < count).any()):
            return False
        if torch.equal(count, self.count):
            return True
        overwritten = bool(((self.count > self.length) & (self.count > count)).any())
        if not overwritten:  # the slots written since were empty before: empty them again
            unwritten = torch.arange(self.length, device=self.device) >= count[:, None]  # [n_envs, L]
            for value in self.data.values():
                value[unwritten] = 0
        self.count.copy_(count)
        self.position.copy_(count % self.length)
        return not overwritten

    def state_dict(self) -> dict[str, Tensor]:
        """The slots written so far (fields [n_envs, filled, ...]: a replay saved early in a run is only as large as
        what it holds) and the entries written per env (the write positions follow from them)."""
        filled = int(self.count.clamp(max=self.length).max())
        data = {key: value if filled == self.length else value[:, :filled].clone() for key, value in self.data.items()}
        return {**{f"data.{k}": v for k, v in data.items()}, "count": self.count}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Refill from :meth:`state_dict`: into a replay of the same capacity, or of a larger one while the saved
        replay had not wrapped (its entries are then each env's history from the start)."""
        count = state["count"]
        if count.shape != self.count.shape:
            raise ValueError(f"the saved replay has {count.numel()} envs, this one {self.n_envs} (env.n_envs changed?)")
        saved = state["data.depth"].shape[1]
        wrapped = bool((count > saved).any())
        if saved > self.length or (wrapped and saved != self.length):
            raise ValueError(
                f"the saved replay holds {saved} entries per env{' and has wrapped' if wrapped else ''}; this one "
                f"holds {self.length} (replay.capacity changed?)"
            )
        for key, value in self.data.items():
            stored = state[f"data.{key}"]
            if stored.shape[2:] != value.shape[2:]:
                raise ValueError(
                    f"replay field {key} has entries of shape {tuple(stored.shape[2:])}, expected "
                    f"{tuple(value.shape[2:])} (the camera, grid or observation changed?)"
                )
            value[:, :saved].copy_(stored)
            value[:, saved:].zero_()
        self.count.copy_(count)
        self.position.copy_(count % self.length)
