"""The jitted predictor: host-side point preparation against NumPy brute force, one trace for any
number of frames, its `jax.export` file run in a process without the project, and the trainer's
validation predicting the same humans from the input pipeline's voxels."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import ml_collections
import numpy as np
import pytest

from voxelkp_jax import build, trained
from voxelkp_jax.data.batch import BatchConfig
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.data.transforms import filters
from voxelkp_jax.evaluation.predictor import DETECTION_KEYS, Predictor, dropped_counts
from voxelkp_jax.evaluation.validation import Validator
from voxelkp_jax.metrics import read_prediction, write_prediction
from voxelkp_jax.train.run_dir import load_config

ROOT = Path(__file__).resolve().parents[2]


def test_prepare_drops_and_counts_like_brute_force(trained_run):
    config = load_config(trained_run)
    box = (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0)
    batch_config = BatchConfig(point_range=box, voxel_size=(0.5, 0.5, 0.5), point_capacity=50)
    predictor = Predictor(batch_config, config.model, config.decode)
    rng = np.random.default_rng(3)
    points = rng.uniform(-2.4, 2.4, (200, 5)).astype(np.float32)
    points[:, 2] /= 2
    points[[4, 9, 17], rng.integers(0, 5, 3)] = [np.nan, np.inf, -np.inf]
    finite = np.all(np.isfinite(points), axis=1)
    xyz = np.where(finite[:, None], points[:, :3], 0)
    inside = finite & np.all((xyz >= box[:3]) & (xyz < box[3:]), axis=1)

    cloud = predictor.prepare(points)
    assert (cloud.points_given, cloud.points_nonfinite) == (200, 3)
    assert cloud.points_out_of_range == int(np.sum(finite & ~inside))
    assert inside.sum() > 50 and cloud.points_over_capacity == int(inside.sum()) - 50
    assert cloud.points.shape == (50, 5) and cloud.mask.all()
    kept = {tuple(row) for row in cloud.points}
    assert kept <= {tuple(row) for row in points[inside]} and len(kept) == 50

    few = predictor.prepare(points[inside][:7])
    assert few.mask.sum() == 7 and not few.points[7:].any()
    np.testing.assert_array_equal(few.points[:7], points[inside][:7])


def test_predicts_frames_with_one_trace(trained_run, tmp_path):
    run = trained.load(trained_run)
    val = Dataset(Path(run.config.input.data_dir) / "val")
    for frame in val:
        cloud = run.predictor.prepare(frame.points)
        output = run.predictor(run.variables, cloud.points, cloud.mask)
        counts = dropped_counts(cloud, output)
        assert counts["points_kept"] + counts["points_over_voxel_limit"] \
            + counts["points_in_dropped_voxels"] == cloud.mask.sum()
        prediction = run.predictor.to_prediction(output, frame.frame_id)
        assert 0 < len(prediction) == output["mask"].sum()
        np.testing.assert_array_equal(prediction.boxes, output["boxes"][output["mask"]])
        write_prediction(tmp_path / "p.json", prediction)
        assert len(read_prediction(tmp_path / "p.json")) == len(prediction)
    assert run.predictor.traces == 1


EXPORTED_RUNNER = textwrap.dedent("""
    import sys
    import jax
    import numpy as np
    folder = sys.argv[1]
    exported = jax.export.deserialize(bytearray(open(f"{folder}/model.bin", "rb").read()))
    inputs = np.load(f"{folder}/inputs.npz")
    output = exported.call(inputs["points"], inputs["mask"])
    np.savez(f"{folder}/output.npz", **{k: np.asarray(v) for k, v in output.items()})
    print(sorted(m for m in sys.modules if m.startswith(("voxelkp_jax", "experiments", "flax"))))
""")


def test_exported_file_runs_without_the_project(trained_run, tmp_path):
    from experiments import export

    record = export.main(["--workdir", str(trained_run), "--out", str(tmp_path / "model.bin")])
    assert json.loads((tmp_path / "model.bin.json").read_text()) == record
    run = trained.load(trained_run)
    frame = Dataset(Path(run.config.input.data_dir) / "val")[0]
    cloud = run.predictor.prepare(frame.points)
    points = cloud.points.copy()
    points[cloud.mask.sum()] = np.nan  # a masked NaN point: dropped and counted in the file too
    mask = cloud.mask.copy()
    mask[cloud.mask.sum()] = True
    np.savez(tmp_path / "inputs.npz", points=points, mask=mask)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
               JAX_COMPILATION_CACHE_DIR=os.environ.get("VOXELKP_JAX_CACHE",
                                                        str(ROOT / ".jax_cache")))
    done = subprocess.run([sys.executable, "-c", EXPORTED_RUNNER, str(tmp_path)], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "[]"  # neither the project nor Flax was imported
    expected = run.predictor(run.variables, points, mask)
    with np.load(tmp_path / "output.npz") as exported:
        assert sorted(exported.files) == sorted(expected) == record["output_keys"]
        assert exported["voxelize/points_nonfinite"] == 1
        assert exported["mask"].sum() > 0
        for key in expected:
            np.testing.assert_allclose(exported[key], expected[key], rtol=1e-5, atol=1e-5,
                                       err_msg=key)
    assert set(DETECTION_KEYS) <= set(record["output_keys"])


@pytest.mark.slow  # one more compile: the validator's network on the input pipeline's voxels
def test_validation_predicts_what_the_predictor_does(trained_run):
    run = trained.load(trained_run)
    config = ml_collections.ConfigDict(run.config.to_dict())
    config.train.batch_size, config.eval.frames = 1, 0
    val = Dataset(Path(config.input.data_dir) / "val")
    validator = Validator(config, build.head_grid(config), val, build.batcher(config))
    validated = validator.predictions(run.variables)
    assert sorted(validated) == sorted(val.frame_ids)
    for frame in val:
        cloud = run.predictor.prepare(filters.remove_points_in_unlabelled_boxes(frame).points)
        predicted = run.predictor.to_prediction(
            run.predictor(run.variables, cloud.points, cloud.mask), frame.frame_id)
        assert len(predicted) == len(validated[frame.frame_id]) > 0
        for key in ("boxes", "scores", "keypoints", "visibility_score"):
            np.testing.assert_allclose(getattr(predicted, key),
                                       getattr(validated[frame.frame_id], key), rtol=1e-4,
                                       atol=1e-4, err_msg=key)
