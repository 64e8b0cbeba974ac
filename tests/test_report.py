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


def test_every_method_of_a_dozen_gets_a_colour_and_dash_of_its_own():
    names = ["RS-iForest", "InterSAD-T (paper loop)", "InterSAD-T"] + [f"method {i}" for i in range(9)]
    styles = report.method_styles(names)
    assert list(styles)[0] == "InterSAD-T" and set(styles) == set(names)  # the main method first
    pairs = [(s["color"], s["linestyle"]) for s in styles.values()]
    assert len(set(pairs)) == 12 == len(set(s["color"] for s in styles.values())) + 2  # tab10 has 10 colours
    widths = {name: s["linewidth"] for name, s in styles.items()}
    assert all(widths["InterSAD-T"] > w for name, w in widths.items() if name != "InterSAD-T")
    many = report.method_styles([f"m{i}" for i in range(100)]).values()  # colour, dash and marker never repeat
    assert len({(s["color"], s["linestyle"], s.get("marker")) for s in many}) == 100
    ordered = list(report.method_styles(["a", "b", "InterSAD-R", "c"]).values())
    assert [s["linestyle"] for s in ordered] == ["-", "--", ":", "-."]  # neighbours differ in dash and colour


def _section(rng, names, labels):
    return {n: {"labels": labels, "scores": rng.normal(size=labels.size) + labels * i / 4,
                "repeats": [{"roc_auc": 0.5}],
                "summary": {"roc_auc_mean": 0.5 + i / 40, "roc_auc_std": 0.02, "ap_mean": 0.1 + i / 40, "ap_std": 0.01}}
            for i, n in enumerate(names)}


def test_roc_and_summary_figures_of_twelve_methods_and_three_settings(tmp_path):
    rng, labels = np.random.default_rng(0), np.arange(60) < 6
    names = ["InterSAD-R", "InterSAD-R w/o SEN"] + [f"RR-{i}" for i in range(10)]
    sections = [({"fake_click_ratio": a}, _section(rng, names, labels)) for a in (0.01, 0.05, 0.1)]
    report.plot_roc(sections[0][1], tmp_path / "roc.png", "InterSAD-R on synthetic")
    report.plot_summary(sections, tmp_path / "summary.png", "InterSAD-R on synthetic")
    assert (tmp_path / "roc.png").stat().st_size > 1000 and (tmp_path / "summary.png").stat().st_size > 1000
    assert report.section_labels([t for t, _ in sections]) == (["0.01", "0.05", "0.1"], "fake_click_ratio")
    columns, rows = report.results_table(sections)
    assert columns[:2] == ["fake_click_ratio", "method"] and len(rows) == 36
    assert rows[0][:3] == ["0.01", "InterSAD-R", 0.5]


def test_metric_names_are_path_safe_and_rewind_cuts_what_was_logged(tmp_path):
    from intersad.tracking import make_logger, metric_name, metric_path, rewind

    assert metric_path("InterSAD-T (paper loop)", "seed0") == "intersad_t_paper_loop/seed0"
    assert metric_path("eval_defectthick_cheetah_obs_noise0.02", "InterSAD-T w/o SEN", "roc_auc_mean") == \
        "eval_defectthick_cheetah_obs_noise0_02/intersad_t_w_o_sen/roc_auc_mean"
    assert metric_path("RS-iForest", None, "", "x") == "rs_iforest/x" and metric_path("(", "a") == "_/a"
    assert metric_name("DDPG/seed0/time/elapsed") == "ddpg/seed0/time/elapsed"
    assert metric_name(metric_path("InterSAD-T w/o ERM", "seed1")) == metric_path("InterSAD-T w/o ERM", "seed1")
    logger = make_logger("csv", tmp_path, "t")
    for step in (1, 2, 3):  # a name built by hand lands where metric_path's does, and rewind finds it
        logger.log_scalar("InterSAD-T (paper loop)/seed0/loss", step / 10, step=step)
    path = next(tmp_path.rglob("scalars/intersad_t_paper_loop/seed0/loss.csv"))
    assert path.read_text().splitlines() == ["step,value", "1,0.1", "2,0.2", "3,0.3"]
    rewind(logger, metric_path("InterSAD-T (paper loop)", "seed0"), 1)
    assert path.read_text().splitlines() == ["step,value", "1,0.1"]


@pytest.mark.slow
def test_a_wandb_logger_gets_the_figures_and_table_offline(tmp_path):
    import os
    import subprocess
    import sys

    one = {"labels": np.arange(20) < 2, "scores": np.arange(20.0)[::-1], "repeats": [{"roc_auc": 1.0}]}
    report.plot_roc({"m": one}, tmp_path / "roc.png")
    code = (
        "from intersad.tracking import log_media, make_logger\n"
        f"logger = make_logger('wandb', {str(tmp_path)!r}, 'test')\n"
        f"assert log_media(logger, {{'roc': {str(tmp_path / 'roc.png')!r}}}, {{'results': (['method', 'roc_auc'], "
        "[['InterSAD-T', 0.9]])})\n"
        "logger.experiment.finish()\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB")}  # offline by make_logger's default
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    media = next((tmp_path / "wandb").glob("offline-run-*")) / "files" / "media"
    assert list(media.glob("images/roc_*.png")) and list(media.glob("table/results_*.table.json"))
    from intersad.tracking import log_media, make_logger

    assert log_media(make_logger("csv", tmp_path / "csv", "t"), {"roc": tmp_path / "roc.png"}) is False  # others: none
