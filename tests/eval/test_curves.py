"""Learning curves: the trailing mean against its definition; a curve keeps every record of its run."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from mad.eval.curves import run_curve, trailing_mean


@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=40), st.integers(1, 10))
def test_trailing_mean_matches_its_definition(values, window):
    values = np.asarray(values)
    expected = [values[max(0, i - window + 1) : i + 1].mean() for i in range(len(values))]
    np.testing.assert_allclose(trailing_mean(values, window), expected, rtol=1e-9, atol=1e-6)


def test_run_curve_starts_at_the_first_record(tmp_path):
    records = [{"step": 100 * i, "train_minutes": i, "episode/success": float(i % 2)} for i in range(1, 8)]
    records.insert(3, {"step": 350, "train_minutes": 3.5, "loss/total": 1.0})  # a record without the metric
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    xs, ys = run_curve(tmp_path, "episode/success", x="steps", smooth=3)
    assert xs.tolist() == [100, 200, 300, 400, 500, 600, 700]
    assert ys[0] == 1.0 and ys[1] == 0.5 and abs(ys[2] - 2 / 3) < 1e-12
