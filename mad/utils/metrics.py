"""Metric logging: one JSON line per record in ``metrics.jsonl`` and the same scalars in TensorBoard."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch


class MetricLogger:
    """``log(step, {name: value})`` appends ``{"step": step, name: value, ...}`` to ``run_dir/metrics.jsonl``
    (flushed per record, so a killed run keeps everything logged so far) and writes TensorBoard scalars.
    ``close()`` ends a training call; a later ``log`` opens the files again and appends (training continued).
    A logger that is not ``enabled`` (the ranks other than 0 of a distributed run) only returns the records."""

    def __init__(self, run_dir: str | Path, tensorboard: bool = True, enabled: bool = True):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / "metrics.jsonl"
        self.tensorboard = tensorboard
        self.enabled = enabled
        self._file = None
        self._writer = None
        self._open()

    def _open(self) -> None:
        if not self.enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a")
        if self.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.run_dir / "tensorboard"))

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


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """All records of a ``metrics.jsonl`` file (a truncated last line from a killed run is skipped)."""
    records = []
    for line in Path(path).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records
