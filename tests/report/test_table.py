import csv
import io
import math
from pathlib import Path

import pytest
from matplotlib.container import BarContainer

from yoloz.metrics import keys
from yoloz.report import collect_runs, plots
from yoloz.report.collect import METRIC_KEYS, VALUE_KEYS
from yoloz.report.plots import plot_curve
from yoloz.report.table import (
    HEADLINE_COLUMNS,
    HEADLINE_SUBSET_COLUMNS,
    IN_RUN_MARK,
    IN_RUN_NOTE,
    NUMERIC_COLUMNS,
    RESULTS_COLUMNS,
    aggregate,
    as_mapping,
    curve_markdown,
    headline_markdown,
    kept_counterpart,
    layout_markdown,
    layout_pairs,
    miss_removed,
    pair_error,
    report_markdown,
    results_csv,
    standard_error,
    summary_csv,
    verdict,
    welch_error,
    welch_t,
)

EXPECTED_COLUMNS = [
    "variant", "scale", "img_size", "epochs", "seed", "map50", "map50_small", "map50_medium",
    "map50_large", "map50_small_input", "map50_subset", "map", "latency_inference_ms", "params",
    "gflops", "latency_total_in_run_ms", "latency_source", "fingerprint", "commit", "run",
]  # fmt: skip


@pytest.fixture()
def noisy(tmp_path: Path, write_run, model_cfg) -> list:
    """N: a 3-seed baseline (σ 0.02) and three variants; S: one baseline seed; M: none."""
    root = tmp_path / "runs"
    for seed, (m, s) in enumerate([(0.50, 0.40), (0.52, 0.42), (0.54, 0.44)]):
        write_run(root / f"yolov5-seed{seed}", model_cfg("n"), m, s, 30.0 + seed, seed=seed)
    write_run(root / "fpn-seed0", model_cfg("n", neck="fpn"), 0.60, 0.42, 28.0, small_input=0.5)
    write_run(root / "bifpn-seed0", model_cfg("n", neck="bifpn"), 0.46, 0.30, 35.0)
    write_run(root / "lr2-seed0", model_cfg("n"), 0.53, 0.43, 30.0, lr0=0.02)
    write_run(root / "s-base", model_cfg("s"), 0.70, 0.60, 50.0)
    write_run(root / "s-fpn", model_cfg("s", neck="fpn"), 0.90, 0.60, 50.0)
    write_run(root / "m-fpn", model_cfg("m", neck="fpn"), 0.90, 0.60, 80.0)
    return collect_runs([root])


def test_aggregate_means_and_seed_std(noisy):
    rows = aggregate(noisy)
    assert [(r.scale, r.variant) for r in rows] == [
        ("n", "yolov5"), ("n", "bifpn"), ("n", "fpn"), ("n", "lr×2"),
        ("s", "yolov5"), ("s", "fpn"), ("m", "fpn"),
    ]  # fmt: skip
    assert {r.img_size for r in rows} == {256}
    base = as_mapping(rows)[("yolov5", "n", 256)]
    assert base.n == 3
    assert [r.values["seed"] for r in base.runs] == [0, 1, 2]
    assert base.mean["map50"] == pytest.approx(0.51)
    assert base.std["map50"] == pytest.approx(0.02)
    assert base.mean["latency_inference_ms"] == pytest.approx(31.0)
    assert base.mean["latency_total_in_run_ms"] == pytest.approx(36.0)
    assert math.isnan(as_mapping(rows)[("fpn", "n", 256)].std["map50"])  # one run: no std
    assert math.isnan(base.mean["map50_small_input"])  # no run has it


def test_verdicts_follow_welchs_t(noisy):
    rows = as_mapping(aggregate(noisy))
    base = rows[("yolov5", "n", 256)]
    # a single-run variant takes the baseline's σ: se = 0.02 * sqrt(1/3 + 1)
    error = 0.02 * math.sqrt(4 / 3)
    fpn, bifpn, lr = (rows[(v, "n", 256)] for v in ("fpn", "bifpn", "lr×2"))
    assert standard_error(fpn, base, "map50") == pytest.approx(error)
    assert welch_t(fpn, base, "map50") == pytest.approx(0.08 / error)
    assert welch_t(base, base, "map50") != welch_t(base, base, "map50")  # NaN for itself
    assert verdict(fpn, base, "map50") == "better"
    assert verdict(bifpn, base, "map50") == "worse"
    assert verdict(lr, base, "map50") == "within noise"
    assert verdict(fpn, base, "map50_small") == "within noise"
    assert verdict(rows[("fpn", "s", 256)], rows[("yolov5", "s", 256)], "map50") == "n/a (1 seed)"
    assert verdict(fpn, None, "map50") == "n/a (no baseline)"


def test_welch_t_uses_each_sides_own_seed_std(tmp_path, write_run, model_cfg):
    root = tmp_path / "runs"
    for seed, m in enumerate([0.50, 0.52, 0.54]):
        write_run(root / f"base-{seed}", model_cfg("n"), m, m, 30.0, seed=seed)
    for seed, m in enumerate([0.58, 0.72]):
        write_run(root / f"fpn-{seed}", model_cfg("n", neck="fpn"), m, m, 30.0, seed=seed)
    rows = as_mapping(aggregate(collect_runs([root])))
    base, fpn = rows[("yolov5", "n", 256)], rows[("fpn", "n", 256)]
    error = math.sqrt(0.02**2 / 3 + (0.14 / math.sqrt(2)) ** 2 / 2)
    assert standard_error(fpn, base, "map50") == pytest.approx(error)
    assert welch_t(fpn, base, "map50") == pytest.approx(0.13 / error)  # 1.8
    # 0.13 is more than 2 baseline σ (0.04), but the variant's own seeds spread by 0.1
    assert verdict(fpn, base, "map50") == "within noise"


def test_report_markdown_per_setting(noisy):
    text = report_markdown(aggregate(noisy))
    assert text.startswith("# Study report: 9 runs\n")
    first, second, third = "## Scale N, 256 px", "## Scale S, 256 px", "## Scale M, 256 px"
    assert text.index(first) < text.index(second) < text.index(third)
    assert "36 epochs, seeds 0, 1, 2." in text
    header = (
        "| variant | n | subset mAP@0.5 | subset small mAP@0.5 | mAP@0.5 | small mAP@0.5 | "
        "small mAP@0.5 (input px) | inference ms | params M | GFLOPs | Δ mAP@0.5 (Welch t) | "
        "mAP@0.5 vs noise | "
        "Δ small mAP@0.5 (Welch t) | small mAP@0.5 vs noise |"
    )
    assert text.count(header) == 3
    assert (
        "| yolov5 | 3 | 0.5200 ± 0.0200 | 0.4200 ± 0.0200 | 0.5100 ± 0.0200 | 0.4100 ± 0.0200 | "
        "- | 31.0 ± 1.0 † | "
        "1.77 | 0.66 | baseline (σ 0.0200) | baseline | baseline (σ 0.0200) | baseline |"
    ) in text
    assert (
        "| fpn | 1 | 0.6000 | 0.4200 | 0.5900 | 0.4100 | 0.5000 | 28.0 † | 1.77 | 0.66 | "
        "+0.0800 (t +3.5) | better | +0.0000 (t +0.0) | within noise |"
    ) in text
    assert "| bifpn | 1 | 0.4600 | 0.3000 | 0.4500 | 0.2900 |" in text
    assert "-0.0600 (t -2.6) | worse | -0.1200 (t -5.2) | worse |" in text
    assert "| lr×2 | 1 | 0.5300 | 0.4300 | 0.5200 | 0.4200 |" in text
    assert "(t +0.4) | within noise |" in text
    assert (
        "| fpn | 1 | 0.9000 | 0.6000 | 0.8900 | 0.5900 | - | 50.0 † | 1.77 | 0.66 | +0.2000 | "
        in text
    )
    assert "+0.2000 | n/a (1 seed) | +0.0000 | n/a (1 seed) |" in text
    assert "| - | n/a (no baseline) | - | n/a (no baseline) |" in text
    assert text.endswith(IN_RUN_NOTE + "\n")  # no run here has a re-timed latency.json


def test_retimed_latency_carries_no_mark(tmp_path, write_run, model_cfg):
    path = write_run(tmp_path / "runs" / "a", model_cfg("n"), 0.5, 0.4, 30.0)
    (path.parent / "latency.json").write_text('{"inference_ms": 12.5}')
    runs = collect_runs([tmp_path / "runs"])
    assert runs[0].latency_source == "retimed"
    text = report_markdown(aggregate(runs))
    assert "| 12.5 | 1.77 |" in text and IN_RUN_MARK not in text


def test_results_csv_columns_and_cells(noisy):
    records = list(csv.reader(io.StringIO(results_csv(noisy))))
    assert records[0] == EXPECTED_COLUMNS == list(RESULTS_COLUMNS)
    by_run = {r[-1]: dict(zip(records[0], r, strict=True)) for r in records[1:]}
    assert [r[-1] for r in records[1:]][:3] == ["yolov5-seed0", "yolov5-seed1", "yolov5-seed2"]
    fpn = by_run["fpn-seed0"]
    assert fpn["variant"] == "fpn" and fpn["scale"] == "n"
    assert fpn["img_size"] == "256" and fpn["epochs"] == "36" and fpn["seed"] == "0"
    assert fpn["map50"] == "0.59" and fpn["map50_subset"] == "0.6"
    assert fpn["map50_small_input"] == "0.5"
    assert by_run["bifpn-seed0"]["map50_small_input"] == ""  # not in older results files
    assert fpn["map50_large"] == ""  # COCO's -1
    assert fpn["latency_inference_ms"] == "28" and fpn["latency_total_in_run_ms"] == "33"
    assert fpn["params"] == "1769329" and fpn["gflops"] == "0.66"
    assert by_run["lr2-seed0"]["variant"] == "lr×2"
    # no provenance in these files: the fingerprint is computed from the stored config, so
    # the seeds of one variant share it and another variant's differs
    seeds = {by_run[f"yolov5-seed{s}"]["fingerprint"] for s in range(3)}
    assert len(seeds) == 1 and seeds != {""} and fpn["fingerprint"] not in seeds
    assert fpn["commit"] == ""
    assert fpn["latency_source"] == "in-run"


def test_summary_csv(noisy):
    records = list(csv.DictReader(io.StringIO(summary_csv(aggregate(noisy)))))
    assert len(records) == 7
    base = records[0]
    assert (base["variant"], base["scale"], base["img_size"], base["n"]) == (
        "yolov5",
        "n",
        "256",
        "3",
    )
    assert float(base["map50_mean"]) == pytest.approx(0.51)
    assert float(base["map50_std"]) == pytest.approx(0.02)
    assert base["seed_mean"] == "1" and base["latency_inference_ms_std"] == "1"
    assert base["map50_small_input_mean"] == "" and records[1]["map50_std"] == ""
    assert list(base)[:6] == ["variant", "scale", "img_size", "n", "img_size_mean", "img_size_std"]
    assert list(base)[-3:] == [
        "latency_total_in_run_ms_mean",
        "latency_total_in_run_ms_std",
        "latency_source",
    ]
    assert base["latency_source"] == "in-run"  # timed inside each run's test, labelled so


def _yoloz_n(model_cfg) -> dict:
    return model_cfg(
        "n", name="yoloz_n", backbone="densenet", neck="fpn", levels=(2, 3, 4), anchor_mode="auto"
    )


def test_headline_compares_the_recipe_with_the_baseline(tmp_path, write_run, model_cfg):
    root = tmp_path / "runs"
    for seed, (m, s) in enumerate([(0.50, 0.40), (0.52, 0.42), (0.54, 0.44)]):
        write_run(root / f"yolov5-{seed}", model_cfg("n"), m, s, 30.0 + seed, seed=seed)
    for seed, (m, s) in enumerate([(0.60, 0.55), (0.64, 0.59)]):
        write_run(root / f"yoloz-{seed}", _yoloz_n(model_cfg), m, s, 33.0, seed=seed)
    write_run(root / "fpn", model_cfg("n", neck="fpn"), 0.60, 0.42, 28.0)
    write_run(root / "s-base", model_cfg("s"), 0.70, 0.60, 50.0)  # S has no recipe run
    text = headline_markdown(aggregate(collect_runs([root])))
    lines = text.splitlines()
    assert lines[0] == "## Headline: yoloz against yolov5"
    # the paper's metric (the class subset) first, then all classes
    assert lines[4].startswith(
        "| setting | model | runs | subset mAP@0.5 | subset small | mAP@0.5 | small | medium | "
    )
    body = lines[6:]
    assert len(body) == 3  # N only: baseline, recipe, difference; fpn is not in the headline
    assert body[0].startswith("| N 256 | yolov5_n | 3 | 0.520 ± 0.020 | 0.420 ± 0.020 | 0.510 ± ")
    assert body[1].startswith("| N 256 | yoloz_n | 2 | 0.620 ± 0.028 | 0.570 ± 0.028 | 0.610 ± ")
    # medium mAP is the subset figure in these files; large has no objects: "-"
    assert body[2].startswith(
        "| N 256 | Δ yoloz − yolov5 |  | +0.100 (t +4.3) | +0.150 (t +6.5) | +0.100 (t +4.3) | "
        "+0.150 (t +6.5) | +0.100 (t +4.3) | - |"
    )
    assert "| +2.00 (× 1.065) | × 1.00 |  |" in body[2]
    rows = aggregate(collect_runs([root]))
    assert text in report_markdown(rows)
    assert curve_markdown(rows) == ""  # one image size: no curve


def test_the_curve_follows_the_gain_over_image_sizes(tmp_path, write_run, model_cfg):
    root = tmp_path / "runs"
    for size, base, ours in ((256, (0.50, 0.54), (0.60, 0.64)), (416, (0.70, 0.72), (0.74, 0.76))):
        for seed in (0, 1):
            m, z = base[seed], ours[seed]
            write_run(
                root / f"b{size}-{seed}", model_cfg("n"), m, m, 30.0, seed=seed, img_size=size
            )
            write_run(
                root / f"z{size}-{seed}", _yoloz_n(model_cfg), z, z, 33.0, seed=seed, img_size=size
            )
    rows = aggregate(collect_runs([root]))
    text = curve_markdown(rows)
    assert text.startswith("## yoloz − yolov5 against the training image size")
    # se = sqrt(s_b² / 2 + s_z² / 2); seeds 0.04 apart at 256 (s 0.0283), 0.02 at 416 (0.0141)
    assert "| N | 256 | 2 / 2 | +0.100 ± 0.028 (+3.5) |" in text
    assert "| N | 416 | 2 / 2 | +0.040 ± 0.014 (+2.8) |" in text
    # the paper's gain beside it, on its metric only (Table 2: .955 - .926, .925 - .869)
    assert "| the paper, S (its data and protocol) |  |  | +0.029 | +0.056 |  |  |" in text
    # the share of the baseline's miss removed: 0.10 / (1 - 0.52), 0.04 / (1 - 0.71)
    lines = text.splitlines()
    assert next(ln for ln in lines if ln.startswith("| N | 256 |")).endswith("| 21 % | 21 % |")
    assert next(ln for ln in lines if ln.startswith("| N | 416 |")).endswith("| 14 % | 14 % |")
    assert lines[-1].endswith("| 39 % | 43 % |")  # the paper: .029 / .074, .056 / .131
    assert text in report_markdown(rows)
    assert plot_curve(rows, tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"


def test_headline_is_left_out_without_both_models(noisy):
    rows = aggregate(noisy)
    assert headline_markdown(rows) == ""
    assert "## Headline" not in report_markdown(rows)


def test_the_report_columns_are_the_metrics_published_keys():
    published = {keys.MAP50, keys.MAP, keys.MAP50_SUBSET, keys.MAP50_SMALL_SUBSET}
    published |= {*keys.MAP50_BY_SIZE, *keys.MAP50_BY_SIZE_INPUT}
    assert set(METRIC_KEYS) == published
    assert set(NUMERIC_COLUMNS) <= set(VALUE_KEYS)
    assert [c for c in NUMERIC_COLUMNS if c in METRIC_KEYS] == [
        keys.MAP50,
        *keys.MAP50_BY_SIZE,
        keys.MAP50_SMALL_INPUT,
        keys.MAP50_SUBSET,
        keys.MAP,
    ]
    headline = [key for key, _, _ in HEADLINE_COLUMNS if key in METRIC_KEYS]
    assert headline == [keys.MAP50, *keys.MAP50_BY_SIZE, *keys.MAP50_BY_SIZE_INPUT, keys.MAP]
    assert [key for key, _, _ in HEADLINE_SUBSET_COLUMNS] == [
        keys.MAP50_SUBSET,
        keys.MAP50_SMALL_SUBSET,
    ]
    labels = [label for key, label, _ in HEADLINE_COLUMNS if key in keys.MAP50_BY_SIZE]
    assert labels == list(keys.SIZE_BINS)


def test_welch_error_weighs_each_side_by_its_own_count():
    assert welch_error(0.03, 3, 0.04, 2) == pytest.approx(math.sqrt(0.0009 / 3 + 0.0016 / 2))
    assert welch_error(0.0, 5, 0.0, 5) == 0.0


def test_single_seed_bars_are_hatched_and_carry_no_error_bar(noisy, tmp_path, monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, rect=None: figures.append(fig) or path)
    rows = [row for row in aggregate(noisy) if row.scale == "n"]  # 3-seed baseline, 1-run rest
    plots.plot_bars(rows, tmp_path / "bars.png")
    map_panel = figures[0].axes[0]
    seeded, single = [c for c in map_panel.containers if isinstance(c, BarContainer)]
    assert len(seeded) == 1 and seeded.errorbar is not None  # the baseline, ± its seed σ
    assert len(single) == 3 and single.errorbar is None  # fpn, bifpn, lr×2: no zero-width bar
    assert all(bar.get_hatch() == "//" for bar in single)
    assert all(not bar.get_hatch() for bar in seeded)


def test_a_one_seed_size_on_the_curve_is_an_open_point_without_error_bar(
    tmp_path, write_run, model_cfg, monkeypatch
):
    root = tmp_path / "runs"
    for seed, (m, z) in enumerate([(0.50, 0.60), (0.54, 0.64)]):
        write_run(root / f"b256-{seed}", model_cfg("n"), m, m, 30.0, seed=seed, img_size=256)
        write_run(root / f"z256-{seed}", _yoloz_n(model_cfg), z, z, 33.0, seed=seed, img_size=256)
    write_run(root / "b640-0", model_cfg("n"), 0.90, 0.90, 30.0, seed=0, img_size=640)
    write_run(root / "z640-0", _yoloz_n(model_cfg), 0.95, 0.95, 33.0, seed=0, img_size=640)
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, rect=None: figures.append(fig) or path)
    plot_curve(aggregate(collect_runs([root])), tmp_path / "curve.png")
    ax = figures[0].axes[0]
    line = next(line for line in ax.lines if len(line.get_xdata()) == 2)  # 256 -> 640
    assert list(line.get_ydata()) == pytest.approx([0.10, 0.05])
    (bars,) = [c for c in ax.containers if c.has_yerr]
    assert list(bars.lines[0].get_xdata()) == [256]  # only the seeded size has an error bar
    (open_point,) = [line for line in ax.lines if line.get_markerfacecolor() == "white"]
    assert list(open_point.get_xdata()) == [640]
    assert "one seed a side" in open_point.get_label()


def test_miss_removed_is_the_share_of_the_baselines_gap_to_one():
    assert miss_removed(0.955, 0.926) == pytest.approx(0.029 / 0.074)
    assert miss_removed(0.90, 0.90) == 0.0
    assert math.isnan(miss_removed(0.9, 1.0)) and math.isnan(miss_removed(math.nan, 0.5))


def test_kept_counterpart_swaps_the_dropped_p5_for_the_kept_one():
    assert kept_counterpart("xs_excl", "n") == "xs_excl_keepP5"
    assert kept_counterpart("bifpn+xs_excl+5a", "n") == "bifpn+xs_excl_keepP5+5a"
    # the recipe is read as its preset's components (DenseNet + FPN + P2-P4 at N)
    assert kept_counterpart("yoloz", "n") == "densenet+fpn+xs_excl_keepP5"
    assert kept_counterpart("yoloz+lr×2", "n") == "densenet+fpn+xs_excl_keepP5+lr×2"
    for variant in ("yolov5", "xs_incl", "xs_excl_keepP5", "fpn"):
        assert kept_counterpart(variant, "n") is None


def test_the_layout_table_sets_p5_dropped_against_kept(tmp_path, write_run, model_cfg):
    root = tmp_path / "runs"
    write_run(root / "base", model_cfg("n"), 0.50, 0.40, 30.0)
    for seed, m in enumerate([0.70, 0.74]):  # dropped: mean 0.72, s 0.0283
        write_run(root / f"drop-{seed}", model_cfg("n", levels=(2, 3, 4)), m, m, 20.0, seed=seed)
    for seed, m in enumerate([0.60, 0.62, 0.64]):  # kept: mean 0.62, s 0.02
        cfg = model_cfg("n", levels=(2, 3, 4), unused_levels="keep")
        write_run(root / f"keep-{seed}", cfg, m, m, 25.0, seed=seed)
    write_run(root / "yoloz", _yoloz_n(model_cfg), 0.66, 0.66, 20.0)
    keep = model_cfg(
        "n", backbone="densenet", neck="fpn", levels=(2, 3, 4), anchor_mode="auto",
        unused_levels="keep",
    )  # fmt: skip
    write_run(root / "yoloz-keep", keep, 0.65, 0.65, 22.0)
    write_run(root / "incl", model_cfg("n", levels=(2, 3, 4, 5)), 0.80, 0.80, 30.0)
    rows = aggregate(collect_runs([root]))
    pairs = [(a.variant, b.variant) for a, b in layout_pairs(rows)]
    assert pairs == [("xs_excl", "xs_excl_keepP5"), ("yoloz", "densenet+fpn+xs_excl_keepP5")]
    (drop, kept), (ours, ours_kept) = layout_pairs(rows)
    error = math.sqrt(0.02**2 * 2 / 2 + 0.02**2 / 3)
    assert pair_error(drop, kept, "map50_subset") == pytest.approx(error)
    assert math.isnan(pair_error(ours, ours_kept, "map50_subset"))  # one run a side
    text = layout_markdown(rows)
    assert text.startswith("## The exclusive layout: P5 dropped against P5 kept")
    lines = text.splitlines()
    assert lines[-2].startswith(
        f"| N 256 | xs_excl | xs_excl_keepP5 | 2 / 3 | +0.100 ± {error:.3f} (+{0.1 / error:.1f}) |"
    )
    assert "| dropped better |" in lines[-2]
    assert lines[-1].startswith(
        "| N 256 | yoloz | densenet+fpn+xs_excl_keepP5 | 1 / 1 | +0.010 | +0.010 | "
        "n/a (1 seed a side) |"
    )
    assert text in report_markdown(rows)
    assert layout_markdown(aggregate(collect_runs([root / "base"]))) == ""
