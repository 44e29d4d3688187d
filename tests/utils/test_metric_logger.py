"""MetricLogger: one JSON line per record, kept across a close (a training call that ends and is continued)."""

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
