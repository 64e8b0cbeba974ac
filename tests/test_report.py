"""What a run leaves behind: readable plots, whatever the features look like."""

import numpy as np
import pytest

from intersad import report


def test_identical_features_are_counted_not_stacked():
    points, counts = report.points_with_counts(np.array([[0.0, 0.0], [1.0, 2.0], [0.0, 0.0], [0.0, 1e-12]]))
    assert points.tolist() == [[0.0, 0.0], [1.0, 2.0]] and counts.tolist() == [3, 1]


def test_long_titles_are_broken_into_lines_that_fit():
    title = "InterSAD-R on virtualtaobao: ROC-AUC / AP over 5 test fleets, fake_click_ratio=0.01\nsecond line"
    wrapped = report._wrapped(title)
    lines = wrapped.split("\n")
    assert len(lines) >= 3 and all(len(line) <= 58 for line in lines) and lines[-1] == "second line"
    assert wrapped.split() == title.split()  # every word kept, in order


@pytest.mark.parametrize("features", [np.zeros((40, 10)), np.random.default_rng(0).normal(size=(40, 10))])
def test_plots_are_written_for_identical_and_spread_features(tmp_path, features):
    labels = np.arange(40) < 4
    report.plot_embedding(features, labels, tmp_path / "pca.png", "clicks of the first test fleet")
    scores = features.sum(1) + labels
    results = {"m": {"labels": labels, "scores": scores, "repeats": [{"roc_auc": 1.0}]}}
    report.plot_roc(results, tmp_path / "roc.png", "a long heading " * 6)
    assert (tmp_path / "pca.png").stat().st_size > 1000 and (tmp_path / "roc.png").stat().st_size > 1000
