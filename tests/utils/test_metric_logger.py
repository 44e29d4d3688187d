"""MetricLogger: one JSON line per record, kept across a close (a training call that ends and is continued) and
trimmed back to the checkpoint when a killed run resumes."""

from mad.utils.metrics import MetricLogger, read_metrics


def test_records_append_across_close(tmp_path):
    logger = MetricLogger(tmp_path, tensorboard=False)
    logger.log(1, {"a": 1.0})
    logger.close()
    logger.log(2, {"a": 2.0})  # a second train() on the same trainer appends to the same file
    logger.close()
    with (tmp_path / "metrics.jsonl").open("a") as f:
        f.write('{"step": 3, "a"')  # a killed run's torn last line
    assert read_metrics(tmp_path / "metrics.jsonl") == [{"step": 1, "a": 1.0}, {"step": 2, "a": 2.0}]


def _steps(path):
    return [record["step"] for record in read_metrics(path)]


def test_a_resumed_run_drops_the_records_logged_after_its_checkpoint(tmp_path):
    """A killed call logged steps 10-40 with its last checkpoint at 20; the resumed call (``keep_through=20``)
    starts from the checkpoint's records, so every step appears once, in order, in the file and in TensorBoard."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    killed = MetricLogger(tmp_path, tensorboard=True)
    for step in (10, 20, 30, 40):
        killed.log(step, {"a": float(step)})
    killed.close()
    with (tmp_path / "metrics.jsonl").open("a") as f:
        f.write('{"step": 50, "a"')  # torn by the kill
    resumed = MetricLogger(tmp_path, tensorboard=True, keep_through=20)
    assert _steps(tmp_path / "metrics.jsonl") == [10, 20]
    for step in (30, 40):
        resumed.log(step, {"a": -float(step)})
    resumed.close()
    assert read_metrics(tmp_path / "metrics.jsonl") == [
        {"step": 10, "a": 10.0}, {"step": 20, "a": 20.0}, {"step": 30, "a": -30.0}, {"step": 40, "a": -40.0}
    ]  # fmt: skip
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("a")] == [(10, 10.0), (20, 20.0), (30, -30.0), (40, -40.0)]


def test_a_new_run_starts_new_metrics_and_keep_none_keeps_all(tmp_path):
    old = MetricLogger(tmp_path, tensorboard=False)
    old.log(5, {"a": 1.0})
    old.close()
    MetricLogger(tmp_path, tensorboard=False).close()  # keep_through=None: untouched
    assert _steps(tmp_path / "metrics.jsonl") == [5]
    fresh = MetricLogger(tmp_path, tensorboard=False, keep_through=-1)  # a new run in a folder without checkpoint
    fresh.log(0, {"a": 2.0})
    fresh.close()
    assert read_metrics(tmp_path / "metrics.jsonl") == [{"step": 0, "a": 2.0}]
    MetricLogger(tmp_path / "empty", tensorboard=False, keep_through=3).close()  # nothing to trim
    assert _steps(tmp_path / "empty" / "metrics.jsonl") == []
