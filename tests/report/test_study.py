import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from yoloz.report import ReportError, build_report
from yoloz.report.table import as_mapping, ratio

PNG = b"\x89PNG\r\n\x1a\n"
OUTPUTS = [
    "ablation.csv",
    "ablation.md",
    "ablation_bars.png",
    "ablation_family.png",
    "ablation_ratios.png",
    "ablation_tradeoff.png",
    "report.md",
    "results.csv",
    "summary.csv",
]


def test_report_averages_seeds_and_ratios_to_baseline(multirun, tmp_path):
    out = tmp_path / "report"
    report = build_report([multirun], out)
    rows = as_mapping(report.rows)
    assert set(rows) == {
        ("yolov5", "s", 256),
        ("resnet50", "s", 256),
        ("xs_excl", "s", 256),
        ("deep", "s", 256),
        ("yolov5", "m", 256),
        ("fpn+5a+wide", "m", 256),
    }
    assert report.use_subset
    base = rows[("yolov5", "s", 256)]
    assert base.n == 2
    assert base.mean["map50_subset"] == pytest.approx(0.91)
    assert base.mean["map50_small_subset"] == pytest.approx(0.82)
    assert base.std["latency_inference_ms"] == pytest.approx(math.sqrt(50.0))
    xs = rows[("xs_excl", "s", 256)]
    assert ratio(xs, base, "map50_small_subset") == pytest.approx(0.924 / 0.82)
    assert ratio(xs, base, "latency_inference_ms") == pytest.approx(126.0 / 105.0)
    assert ratio(rows[("fpn+5a+wide", "m", 256)], rows[("yolov5", "m", 256)], "map50_subset") == (
        pytest.approx(0.88 / 0.80)
    )
    # Order: by scale, the baseline first.
    assert [(r.scale, r.variant) for r in report.rows][:2] == [("s", "yolov5"), ("s", "deep")]
    assert (report.rows[-2].variant, report.rows[-2].scale) == ("yolov5", "m")

    assert sorted(p.name for p in out.iterdir()) == OUTPUTS == sorted(p.name for p in report.files)
    for name in OUTPUTS:
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:8] == PNG
    with (out / "ablation.csv").open() as handle:
        records = list(csv.DictReader(handle))
    assert len(records) == 6
    record = next(r for r in records if r["variant"] == "xs_excl")
    assert float(record["map50_small_ratio"]) == pytest.approx(0.924 / 0.82)
    assert float(record["latency_total_in_run_ms"]) == 131.0
    assert record["folders"] == "2026-01-01/10-00-00/3"
    assert record["map50_std"] == ""  # one run
    markdown = (out / "ablation.md").read_text()
    assert "class subset" in markdown and "batch-1 inference" in markdown
    assert "| inference ms | × base |" in markdown
    assert markdown.splitlines()[2].endswith("in YOLO-Z's recipe |")
    assert next(line for line in markdown.splitlines() if "| xs_excl |" in line).endswith("| yes |")
    assert record["in_recipe"] == "yes"
    assert "| S 256 | xs_excl | 1 | 0.9500 | 1.044 | 0.9240 | 1.127 | 126.0 † | 1.200 |" in markdown
    assert "| S 256 | yolov5 | 2 | 0.9100 ± 0.0141 | 1.000 |" in markdown
    assert record["latency_source"] == "in-run" and record["img_size"] == "256"


def test_mixed_subset_falls_back_to_all_classes(tmp_path, write_run, model_cfg):
    write_run(tmp_path / "a", model_cfg("s"), 0.90, 0.80, 100.0, subset=True)
    write_run(tmp_path / "b", model_cfg("s", neck="fpn"), 0.95, 0.85, 90.0, subset=False)
    report = build_report([tmp_path], tmp_path / "out")
    assert not report.use_subset
    text = (tmp_path / "out" / "ablation.md").read_text()
    assert "all classes" in text
    assert "| S 256 | yolov5 | 1 | 0.8900 | 1.000 | 0.7900 |" in text  # the all-class values
    assert f"| S 256 | fpn | 1 | 0.9400 | {0.94 / 0.89:.3f} | 0.8400 | {0.84 / 0.79:.3f} |" in text
    report = build_report([tmp_path / "a"], tmp_path / "out2", prefer_subset=False)
    assert not report.use_subset


def test_missing_baseline_gives_nan_ratio(tmp_path, write_run, model_cfg):
    write_run(tmp_path / "a", model_cfg("l", neck="bifpn"), 0.90, 0.80, 100.0)
    report = build_report([tmp_path], tmp_path / "out")
    assert [r.variant for r in report.rows] == ["bifpn"]
    assert "| L 256 | bifpn | 1 | 0.9000 | - |" in (tmp_path / "out" / "ablation.md").read_text()


def test_label_key_names_variants(tmp_path, write_run, model_cfg):
    write_run(tmp_path / "a", model_cfg("s"), 0.9, 0.8, 100.0, tags=["baseline"])
    write_run(tmp_path / "b", model_cfg("s", neck="fpn"), 0.9, 0.8, 100.0, tags=["mine", "x"])
    report = build_report([tmp_path], tmp_path / "out", label_key="tags")
    assert sorted(r.variant for r in report.rows) == ["baseline", "mine+x"]


def test_broken_results_are_fatal_or_skipped(tmp_path, write_run, model_cfg, capsys):
    write_run(tmp_path / "ok", model_cfg("s"), 0.9, 0.8, 100.0)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text("{not json")
    with pytest.raises(ReportError, match=r"bad/results.json: not valid JSON"):
        build_report([tmp_path], tmp_path / "out")
    report = build_report([tmp_path], tmp_path / "out", skip_broken=True)
    assert len(report.rows) == 1
    assert "warning: skipped " in capsys.readouterr().err


def test_no_results_and_missing_root(tmp_path):
    with pytest.raises(ReportError, match=f"^{tmp_path}: no usable results.json found$"):
        build_report([tmp_path], tmp_path / "out")
    with pytest.raises(ReportError, match="no such file or folder"):
        build_report([tmp_path / "nope"], tmp_path / "out")


def test_preset_family_names_unchanged_presets(tmp_path, write_run, model_cfg):
    from yoloz.models import model_config

    changed = {**model_config("yoloz_m"), "neck": {"name": "bifpn"}}
    write_run(tmp_path / "a", model_cfg("m"), 0.80, 0.70, 200.0)
    write_run(tmp_path / "b", model_config("yoloz_m"), 0.88, 0.84, 260.0)
    write_run(tmp_path / "c", changed, 0.86, 0.80, 280.0)
    write_run(tmp_path / "d", model_cfg("m", anchor_mode="auto"), 0.81, 0.72, 200.0)
    rows = as_mapping(build_report([tmp_path], tmp_path / "out").rows)
    assert set(rows) == {
        ("yolov5", "m", 256),
        ("yoloz", "m", 256),
        ("densenet+bifpn+xs_excl+5a", "m", 256),
        ("3a", "m", 256),
    }
    yoloz, base = rows[("yoloz", "m", 256)], rows[("yolov5", "m", 256)]
    assert ratio(yoloz, base, "map50_small_subset") == (pytest.approx(0.84 / 0.70))


def test_lr_variants_in_the_report(tmp_path, write_run, model_cfg):
    # The CPU study's protocol: lr0 0.002 for the baseline, x2 and x0.5 for the lr variants.
    for seed in (0, 1):
        write_run(
            tmp_path / f"study_yolov5-seed{seed}", model_cfg("n"), 0.3, 0.2, 30.0, lr0=0.002,
            seed=seed,
        )  # fmt: skip
    write_run(tmp_path / "study_lr02-seed0", model_cfg("n"), 0.3, 0.2, 30.0, lr0=0.004)
    write_run(tmp_path / "study_lr005-seed0", model_cfg("n"), 0.3, 0.2, 30.0, lr0=0.001)
    # deep at N is the baseline (N and S share depth 0.33): seed 0 repeats the baseline's seed 0
    write_run(tmp_path / "study_deep-seed0", model_cfg("n", depth=0.33), 0.3, 0.2, 30.0, lr0=0.002)
    write_run(tmp_path / "study_deep-seed2", model_cfg("n", depth=0.33), 0.3, 0.2, 30.0, lr0=0.002,
              seed=2)  # fmt: skip
    report = build_report([tmp_path], tmp_path / "out")
    assert [(r.variant, r.n) for r in report.rows] == [("yolov5", 3), ("lr×0.5", 1), ("lr×2", 1)]
    assert (  # the first folder by name is kept
        "study_yolov5-seed0 repeats study_deep-seed0 (the same training and seed 0; the same "
        "figures): counted once, as study_deep-seed0." in report.pooled
    )
    lines = (tmp_path / "out" / "results.csv").read_text().splitlines()
    assert [line.split(",")[-1] for line in lines[1:]] == [
        "study_deep-seed0",
        "study_yolov5-seed1",
        "study_deep-seed2",
        "study_lr005-seed0",
        "study_lr02-seed0",
    ]


def test_the_protocols_lr0_names_the_rates_against_it(tmp_path, write_run, model_cfg):
    # five runs at 0.002 and one at 0.004: the most common rate would be the reference
    for seed in range(5):
        write_run(tmp_path / f"a{seed}", model_cfg("n"), 0.3, 0.2, 30.0, lr0=0.002, seed=seed)
    write_run(tmp_path / "b0", model_cfg("n"), 0.4, 0.3, 30.0, lr0=0.004)
    write_run(tmp_path / "c0", model_cfg("n"), 0.4, 0.3, 30.0, lr0=0.008)
    guessed = build_report([tmp_path], tmp_path / "out")
    assert [(r.variant, r.n) for r in guessed.rows] == [("yolov5", 5), ("lr×2", 1), ("lr×4", 1)]
    given = build_report([tmp_path], tmp_path / "out2", lr0=0.004)
    assert [(r.variant, r.n) for r in given.rows] == [("yolov5", 1), ("lr×0.5", 5), ("lr×2", 1)]


def _run_cli(roots: list[Path], out: Path, hash_seed: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONHASHSEED": hash_seed}
    return subprocess.run(
        [sys.executable, "-m", "yoloz.cli.report", *map(str, roots), "--out", str(out)],
        capture_output=True,
        text=True,
        check=False,
        env=env,
    )


def test_report_is_byte_identical_between_runs(multirun, tmp_path, write_run, model_cfg):
    from yoloz.models import model_config

    write_run(multirun / "later" / "0", model_config("yoloz_s"), 0.96, 0.93, 140.0, seed=0)
    write_run(multirun / "later" / "1", model_config("yoloz_s"), 0.95, 0.92, 141.0, seed=1)
    out = tmp_path / "out"
    first = _run_cli([multirun], out, "1")
    assert first.returncode == 0, first.stderr
    before = {p.name: p.read_bytes() for p in sorted(out.iterdir())}
    second = _run_cli([multirun], out, "2")
    assert second.returncode == 0, second.stderr
    after = {p.name: p.read_bytes() for p in sorted(out.iterdir())}
    assert sorted(before) == OUTPUTS
    assert before == after
    assert first.stdout == second.stdout
    for name in OUTPUTS:
        if name.endswith(".png"):
            assert b"Software" not in before[name] and b"matplotlib" not in before[name]


def test_failed_sweep_jobs_are_listed_once(tmp_path, write_run, model_cfg):
    import json

    sweep = tmp_path / "sweep"
    write_run(sweep / "0", model_cfg("s"), 0.9, 0.8, 100.0)
    entry = {
        "job": 1,
        "overrides": ["model=yoloz_s", "hyp.lr0=10"],
        "status": 1,
        "error": "error: loss is NaN | stop",
        "job_dir": str(sweep / "1"),
    }
    rerun = {**entry, "job": 2, "job_dir": str(sweep / "0")}  # failed, then finished
    (sweep / "1").mkdir()
    (sweep / "failed.json").write_text(json.dumps([entry, rerun]))
    (sweep / "1" / "failed.json").write_text(json.dumps([entry]))
    (sweep / "2").mkdir()
    (sweep / "2" / "failed.json").write_text("{not json")  # never breaks the report
    report = build_report([sweep], tmp_path / "out")
    assert [e["job"] for e in report.failed] == [1]
    text = (tmp_path / "out" / "report.md").read_text()
    assert "## Failed jobs" in text
    assert "| 1 | model=yoloz_s hyp.lr0=10 | 1 | error: loss is NaN \\| stop |" in text
    assert (
        len(report.runs) == 1
        and "Failed jobs" not in build_report([sweep / "0"], tmp_path / "o2").markdown
    )


def test_latencies_measured_under_load_are_flagged(tmp_path, write_run, model_cfg, capsys):
    write_run(tmp_path / "quiet", model_cfg("s"), 0.90, 0.80, 100.0)
    loaded = write_run(tmp_path / "busy", model_cfg("s", neck="fpn"), 0.95, 0.85, 900.0)
    results = json.loads(loaded.read_text())
    results["latency"].update(under_load=True, host_other_share=0.6, threads=2)
    loaded.write_text(json.dumps(results))
    report = build_report([tmp_path], tmp_path / "out")
    assert [run.latency_under_load for run in sorted(report.runs, key=lambda r: r.name)] == [
        True,
        False,
    ]
    note = "Latency measured under load (other processes used the cores) in 1 of 2 runs"
    assert note in (tmp_path / "out" / "ablation.md").read_text() and "busy" in report.markdown
    assert note in capsys.readouterr().err
