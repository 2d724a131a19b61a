import yaml

from yoloz.report import build_report, collect_runs
from yoloz.report.pooling import pool_runs, preferred_name

FITTED = [[[2.0, 2.75], [2.54, 3.67], [3.28, 4.71]], [[4.2, 6.0], [5.4, 7.7], [7.2, 10.3]]]
OTHER = [[[2.1, 2.75], [2.54, 3.67], [3.28, 4.71]], [[4.2, 6.0], [5.4, 7.7], [7.2, 10.3]]]


def _anchors(folder, anchors):
    (folder / "anchors.yaml").write_text(yaml.safe_dump({"anchors": anchors, "levels": [3, 4]}))


def test_a_variant_that_trained_the_baselines_anchors_is_pooled_into_it(
    tmp_path, write_run, model_cfg
):
    root = tmp_path / "runs"
    for seed in (0, 1):  # the baseline's auto-anchor check fired and fitted FITTED
        path = write_run(
            root / f"base-{seed}", model_cfg("n"), 0.5 + seed / 100, 0.4, 30.0, seed=seed
        )
        _anchors(path.parent, FITTED)
    same = write_run(root / "anchors3-0", model_cfg("n", anchor_mode="auto"), 0.5, 0.4, 30.0)
    _anchors(same.parent, FITTED)
    other = write_run(
        root / "anchors3-1", model_cfg("n", anchor_mode="auto"), 0.6, 0.5, 30.0, seed=1
    )
    _anchors(other.parent, OTHER)
    new_seed = write_run(
        root / "anchors3-2", model_cfg("n", anchor_mode="auto"), 0.53, 0.4, 30.0, seed=2
    )
    _anchors(new_seed.parent, FITTED)
    runs, notes = pool_runs(collect_runs([root]))
    names = {run.name: run.variant for run in runs}
    assert names == {  # anchors3-0 repeats base-0 (same training, seed 0): counted once
        "base-0": "yolov5",
        "base-1": "yolov5",
        "anchors3-1": "3a",
        "anchors3-2": "yolov5",
    }
    assert notes == [
        "`3a` at N (anchors3-0, anchors3-2) trained what `yolov5` at N trained (the same "
        "training fingerprint, with the anchors each run trained with): pooled into `yolov5`.",
        "anchors3-0 repeats base-0 (the same training and seed 0; the same figures): counted "
        "once, as base-0.",
    ]
    report = build_report([root], tmp_path / "out")
    assert [(row.variant, row.n) for row in report.rows] == [("yolov5", 3), ("3a", 1)]
    assert "## Pooled runs" in report.markdown and all(n in report.markdown for n in notes)


def test_a_repeat_under_the_pools_own_name_is_counted_once_too(tmp_path, write_run, model_cfg):
    root = tmp_path / "runs"
    write_run(root / "base-a", model_cfg("n"), 0.50, 0.4, 30.0, seed=0)
    write_run(root / "base-b", model_cfg("n"), 0.51, 0.4, 30.0, seed=0)  # not bit-reproducible
    write_run(root / "base-c", model_cfg("n"), 0.54, 0.4, 30.0, seed=1)
    runs, notes = pool_runs(collect_runs([root]))
    assert sorted(run.name for run in runs) == ["base-a", "base-c"]
    assert notes == [
        "base-b repeats base-a (the same training and seed 0; other figures: not "
        "bit-reproducible): counted once, as base-a."
    ]


def test_wide_at_n_is_yolov5_s(tmp_path, write_run, model_cfg):
    root = tmp_path / "runs"
    write_run(root / "wide", model_cfg("n", width=0.5), 0.7, 0.6, 50.0)
    write_run(root / "s", model_cfg("s"), 0.72, 0.6, 50.0, seed=1)
    write_run(root / "n", model_cfg("n"), 0.6, 0.5, 30.0)
    runs, notes = pool_runs(collect_runs([root]))
    assert sorted((run.name, run.variant, run.scale) for run in runs) == [
        ("n", "yolov5", "n"),
        ("s", "yolov5", "s"),
        ("wide", "yolov5", "s"),
    ]
    assert len(notes) == 1 and notes[0].startswith("`wide` at N (wide) trained what `yolov5` at S")


def test_runs_of_other_settings_or_image_sizes_are_never_pooled(tmp_path, write_run, model_cfg):
    root = tmp_path / "runs"
    write_run(root / "a", model_cfg("n"), 0.6, 0.5, 30.0)
    write_run(root / "b", model_cfg("n"), 0.7, 0.6, 30.0, img_size=416)
    write_run(root / "c", model_cfg("n"), 0.6, 0.5, 30.0, lr0=0.02)
    runs, notes = pool_runs(collect_runs([root]))
    assert notes == [] and len({run.pool_key for run in runs}) == 3
    assert build_report([root], tmp_path / "out", label_key="tags").pooled == []


def test_the_preferred_name_is_the_baseline_then_the_fewest_changes():
    assert preferred_name([("3a", "n"), ("yolov5", "n")]) == ("yolov5", "n")
    assert preferred_name([("wide", "n"), ("yolov5", "s")]) == ("yolov5", "s")
    assert preferred_name([("fpn+3a", "n"), ("fpn", "n")]) == ("fpn", "n")
