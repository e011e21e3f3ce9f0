"""experiments.probe: its pieces against hand-made cases, and the command on the tiny run."""

import json

import numpy as np
import pytest

from experiments import crop_task, probe


def test_point_histogram_counts_shares_in_three_views():
    points = np.array([[1.0, 2.0, 0.0], [1.1, 2.0, 1.0], [1.0, 2.2, 1.9], [0.9, 1.8, 0.5]])
    histogram = probe.point_histogram(points)
    bins_xy = int(round(2 * probe.HISTOGRAM_HALF_WIDTH / probe.HISTOGRAM_BIN))
    bins_z = int(round(probe.HISTOGRAM_HEIGHT / probe.HISTOGRAM_BIN))
    assert histogram.shape == (2 * bins_xy * bins_z + bins_xy ** 2,)
    # each view holds every point once
    views = np.split(histogram, [bins_xy * bins_z, 2 * bins_xy * bins_z])
    np.testing.assert_allclose([v.sum() for v in views], 1.0, rtol=1e-6)


def test_pooled_features_average_the_rows_inside_the_grown_box():
    box = np.array([0.0, 0.0, 1.0, 0.6, 0.4, 1.8, np.pi / 2])     # long axis along y
    centres = np.array([[0.0, 0.25, 1.0], [0.15, 0.0, 0.2], [0.0, 0.45, 1.0], [3.0, 3.0, 1.0]])
    features = np.array([[1.0], [3.0], [5.0], [7.0]])
    cell = np.array([0.1, 0.1, 0.1])
    # rows 0 and 1 lie inside; row 2 lies 0.15 m past the end, outside the 0.05 m margin
    np.testing.assert_allclose(probe.pooled_features(features, centres, box, cell), [2.0])
    np.testing.assert_allclose(probe.pooled_features(features, centres, box, 4 * cell), [3.0])
    far = np.array([[2.0, 0.0, 1.0], [5.0, 0.0, 1.0]])
    np.testing.assert_allclose(probe.pooled_features(np.array([[4.0], [6.0]]), far, box, cell),
                               [4.0])


def test_row_centres_of_3d_and_bev_rows():
    point_range, voxel_size = (-10.0, -5.0, 0.0, 10.0, 5.0, 3.0), (0.1, 0.1, 0.1)
    centres = probe.row_centres(np.array([[0, 2, 3, 4]]), 4, point_range, voxel_size)
    np.testing.assert_allclose(centres, [[-10 + 16.5 * 0.1, -5 + 12.5 * 0.1, 8.5 * 0.1]])
    bev = probe.row_centres(np.array([[1, 3, 4]]), 8, point_range, voxel_size)
    np.testing.assert_allclose(bev[0, :2], [-10 + 32.5 * 0.1, -5 + 24.5 * 0.1])
    assert np.isnan(bev[0, 2])


def test_heading_probe_reads_a_heading_that_is_in_the_features_and_not_one_that_is_not():
    rng = np.random.default_rng(0)
    heading = rng.uniform(-np.pi, np.pi, 600)
    noise = rng.normal(size=(600, 6))
    informative = np.column_stack([np.cos(heading), np.sin(heading), noise])
    fitted = probe.fit_heading_probe(informative[:400], heading[:400], steps=800)
    shares = probe.heading_shares(fitted(informative[400:]), heading[400:])
    assert shares["front right"] > 0.95 and shares["within 30 deg"] > 0.8
    blind = probe.fit_heading_probe(noise[:400], heading[:400], steps=800)
    shares = probe.heading_shares(blind(noise[400:]), heading[400:])
    assert 0.3 < shares["front right"] < 0.7 and shares["within 30 deg"] < 0.3
    # Only the axis in the features: the heading probe is lost, the axis probe is not.
    axis_only = np.column_stack([np.cos(2 * heading), np.sin(2 * heading), noise])
    fitted = probe.fit_heading_probe(axis_only[:400], heading[:400], steps=800, turns=2)
    assert probe.axis_share(fitted(axis_only[400:]), heading[400:]) > 0.8
    blind_axis = probe.fit_heading_probe(noise[:400], heading[:400], steps=800, turns=2)
    assert probe.axis_share(blind_axis(noise[400:]), heading[400:]) < 0.5


@pytest.mark.slow
def test_probe_command_on_the_tiny_run(trained_run, capsys):
    out = trained_run.parent / "probe.json"
    result = probe.main(["--workdir", str(trained_run), "--train-frames", "2", "--val-frames", "2",
                         "--steps", "20", "--out", str(out)])
    names = [row["tensor"] for row in result["rows"]]
    assert names == ["points histogram", *probe.STRIDES]
    assert json.loads(out.read_text()) == result
    for row in result["rows"]:
        # within 30 degrees implies the front is right; the axis is fitted on its own
        assert 0 <= row["within 30 deg"] <= row["front right"] <= 1
        assert 0 <= row["axis within 30 deg"] <= 1
    assert "| neck " in capsys.readouterr().out


def test_crops_hold_each_human_in_its_box_frame():
    from voxelkp_jax.data.frame import FrameRecord

    box = np.array([3.0, -1.0, 0.9, 0.6, 0.5, 1.8, np.pi / 2])
    ahead = np.array([[3.0, -0.5, 1.0, 0.2, 0.0], [30.0, 0.0, 1.0, 0.0, 0.0]] + [[3.0, -1.0, 1.0,
                                                                                   0.0, 0.0]] * 4)
    frame = FrameRecord.create("f", ahead, boxes=box[None])
    (crop,) = crop_task.human_crops([frame], 1)
    assert len(crop) == 5                       # the far point is left out
    np.testing.assert_allclose(crop[0, :3], [0.5, 0.0, 1.0], atol=1e-6)   # 0.5 m ahead, z kept
    rng = np.random.default_rng(0)
    point_range = np.array([-2.0, -2.0, 0.0, 2.0, 2.0, 3.0])
    points, mask, target = crop_task.crop_batch([crop], np.zeros(8, int), "front_back", rng,
                                                point_range)
    assert mask.sum(axis=1).tolist() == [5] * 8
    # the point ahead lies at +x for label 0 and at -x for label 1 (a half turn)
    np.testing.assert_allclose(points[:, 0, 0], np.where(target > 0.5, -0.5, 0.5), atol=1e-6)


@pytest.mark.slow
def test_crop_task_runs_and_scores(trained_run):
    result = crop_task.main(["--config", str(trained_run / "config.json"), "--task", "heading",
                             "--steps", "2", "--crops", "2", "--every", "1",
                             "--train-frames", "2"])
    assert [row["step"] for row in result["rows"]] == [1, 2]
    assert "| n/a" not in crop_task.format_table(result)
    for row in result["rows"]:
        assert np.isfinite(row["loss"]) and 0 <= row["within 30 deg"] <= row["front right"] <= 1
