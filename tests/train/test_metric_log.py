"""metrics.jsonl and TensorBoard events (voxelkp_jax.train.metric_log)."""

import math
import struct

from tensorboardX.proto import event_pb2

from voxelkp_jax.train.metric_log import MetricLog, read_metrics


def _event_scalars(workdir):
    """{(tag, step): value} from the TensorBoard event files, read with tensorboardX's own
    protobufs (no TensorFlow): records are length, length CRC, event, event CRC."""
    scalars = {}
    for path in sorted((workdir / "tensorboard").glob("events.*")):
        data = path.read_bytes()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset:offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
            offset += 12 + length + 4
            for value in event.summary.value:
                scalars[(value.tag, event.step)] = value.simple_value
    return scalars


def test_records_go_to_jsonl_and_tensorboard(tmp_path):
    with MetricLog(tmp_path) as log:
        log.write(1, "train", {"loss": 2.5, "lr": 1e-3})
        log.write(2, "train", {"loss": float("nan"), "lr": 2e-3})
        log.write(2, "val", {"OKS/ALL AP": 0.25})
    assert read_metrics(tmp_path) == [
        {"step": 1, "split": "train", "loss": 2.5, "lr": 1e-3},
        {"step": 2, "split": "train", "loss": None, "lr": 2e-3},
        {"step": 2, "split": "val", "OKS/ALL AP": 0.25}]
    scalars = _event_scalars(tmp_path)
    assert math.isclose(scalars[("train/loss", 1)], 2.5)
    assert math.isclose(scalars[("val/OKS/ALL_AP", 2)], 0.25)
    assert ("train/loss", 2) not in scalars


def test_resuming_drops_the_records_after_the_checkpoint(tmp_path):
    with MetricLog(tmp_path) as log:
        for step in (1, 2, 3):
            log.write(step, "train", {"loss": float(step)})
    with (tmp_path / "metrics.jsonl").open("a") as f:
        f.write('{"step": 4, "spl')  # a kill mid-line
    with MetricLog(tmp_path, resume_step=2) as log:
        log.write(3, "train", {"loss": 30.0})
    assert [(r["step"], r["loss"]) for r in read_metrics(tmp_path)] == [(1, 1.0), (2, 2.0),
                                                                       (3, 30.0)]
