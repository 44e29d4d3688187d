"""Metric logging: one JSON line per record in ``metrics.jsonl`` and the same scalars in TensorBoard."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import torch


class MetricLogger:
    """``log(step, {name: value})`` appends ``{"step": step, name: value, ...}`` to ``run_dir/metrics.jsonl``
    (flushed per record, so a killed run keeps everything logged so far) and writes TensorBoard scalars.
    ``close()`` ends a training call; a later ``log`` opens the files again and appends (training continued).
    A logger that is not ``enabled`` (the ranks other than 0 of a distributed run) only returns the records.

    ``keep_through`` is the env step a run starts from: the records an earlier call logged after it are dropped
    when the logger opens, from ``metrics.jsonl`` and TensorBoard (``purge_step``). A run resumed from its
    checkpoint passes the checkpoint's step (a killed call's records past its last checkpoint would otherwise
    repeat those steps); a new run passes -1 (a new file). ``None`` keeps everything."""

    def __init__(
        self, run_dir: str | Path, tensorboard: bool = True, enabled: bool = True, keep_through: int | None = None
    ):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / "metrics.jsonl"
        self.tensorboard = tensorboard
        self.enabled = enabled
        self._file = None
        self._writer = None
        self._purge_step = None
        if enabled and keep_through is not None:
            _keep_records_through(self.path, keep_through)
            self._purge_step = keep_through + 1
        self._open()

    def _open(self) -> None:
        if not self.enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a")
        if self.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.run_dir / "tensorboard"), purge_step=self._purge_step)
            self._purge_step = None  # (a reopened writer continues this call's events)

    def log(self, step: int, metrics: dict[str, float | torch.Tensor]) -> dict[str, float]:
        if self._file is None:
            self._open()
        record = {name: _scalar(value) for name, value in metrics.items()}
        if not self.enabled:
            return record
        self._file.write(json.dumps({"step": int(step), **record}) + "\n")
        self._file.flush()
        if self._writer is not None:
            for name, value in record.items():
                if math.isfinite(value):
                    self._writer.add_scalar(name, value, int(step))
        return record

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._writer is not None:
            self._writer.close()
        self._file = self._writer = None


def _scalar(value: float | torch.Tensor) -> float:
    return float(value.detach().float().mean()) if isinstance(value, torch.Tensor) else float(value)


def _keep_records_through(path: Path, step: int) -> None:
    """Rewrite ``path`` (atomically) with only its records logged at or before ``step``; torn lines go too."""
    if not path.is_file():
        return
    kept = [record for record in read_metrics(path) if record.get("step", 0) <= step]
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text("".join(json.dumps(record) + "\n" for record in kept))
    os.replace(temporary, path)


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """All records of a ``metrics.jsonl`` file (a truncated last line from a killed run is skipped)."""
    records = []
    for line in Path(path).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records
