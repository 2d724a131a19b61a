import csv
import json
import math

import pytest


@pytest.fixture(scope="module")
def study(load_tool):
    return load_tool("convergence_study")


def write_run(runs, name, curve, test=None, commit="abc"):
    """A finished run folder: per-epoch validation yellow/blue AP50 and a results.json."""
    run = runs / name
    run.mkdir(parents=True)
    keys = ["epoch", "step", "val/ap50_yellow", "val/ap50_blue", "train/loss"]
    with (run / "metrics.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, keys)
        writer.writeheader()
        for epoch, value in enumerate(curve):
            writer.writerow({"epoch": epoch, "step": epoch, "train/loss": 1.0})  # a train row
            writer.writerow(
                {"epoch": epoch, "step": epoch, "val/ap50_yellow": value, "val/ap50_blue": value}
            )
    metrics = {key: test if test is not None else curve[-1] for key in ("map50_subset",)}
    metrics |= {"map50_small_subset": 0.5, "map50": 0.6, "map": 0.3}
    provenance = {"code": {"commit": commit, "dirty": False}}
    (run / "results.json").write_text(json.dumps({"metrics": metrics, "provenance": provenance}))
    return run


def grid_runs(study, runs, scores):
    for (arm, lr0), best in scores.items():
        write_run(runs, study.Job(arm, 50, lr0, 0).name, [0.1, best, best - 0.01])


def test_choices_read_validation_keys_only(study, tmp_path):
    run = write_run(tmp_path, "r", [0.2, 0.5, 0.4])
    assert study.validation_curve(run) == [0.2, 0.5, 0.4]
    assert study.selection_metric(run) == 0.5
    for key in ("test/map50", "map50_subset"):
        with pytest.raises(ValueError, match="validation keys only"):
            study.validation_curve(run, [key])


def test_each_arm_takes_its_best_lr0_ties_to_the_lower_and_a_winning_edge_widens(study, tmp_path):
    assert [j.name for j in study.plan(tmp_path)][:2] == [
        "conv_yolov5-e50-lr0.004-seed0",
        "conv_yoloz-e50-lr0.004-seed0",
    ]
    grid_runs(study, tmp_path, {("yolov5", 0.002): 0.5, ("yolov5", 0.004): 0.6})
    grid_runs(study, tmp_path, {("yolov5", 0.008): 0.6})  # a tie: the lower lr0
    grid_runs(study, tmp_path, {("yoloz", 0.002): 0.5, ("yoloz", 0.004): 0.6})
    grid_runs(study, tmp_path, {("yoloz", 0.008): 0.7})  # the edge wins: 0.016 is run
    assert study.chosen_lr0("yolov5", tmp_path) == 0.004
    assert study.chosen_lr0("yoloz", tmp_path) is None
    assert study.lr_candidates("yoloz", tmp_path) == [0.002, 0.004, 0.008, 0.016]
    todo = [j.name for j in study.plan(tmp_path) if study.finished(j, tmp_path) is None]
    assert todo == ["conv_yoloz-e50-lr0.016-seed0"]
    grid_runs(study, tmp_path, {("yoloz", 0.016): 0.65})
    assert study.chosen_lr0("yoloz", tmp_path) == 0.008
    todo = [j.name for j in study.plan(tmp_path) if study.finished(j, tmp_path) is None]
    assert todo[:6] == [
        f"conv_{a}-e20-lr{lr}-seed{s}"
        for s in (0, 1, 2)
        for a, lr in (("yolov5", "0.004"), ("yoloz", "0.008"))
    ]
    assert "conv_yoloz-e50-lr0.008-seed0" not in todo  # stage A's run is seed 0 of stage B
    assert todo[-7:-4] == [f"conv_xs_exclusive-e125-lr0.004-seed{s}" for s in (0, 1, 2)]
    assert todo[-4:] == [  # stage G last: 4,000 images, 125 epochs' steps in 25 epochs
        f"conv_{a}-e25-lr{lr}-i4000-seed{s}"
        for s in (0, 1)
        for a, lr in (("yolov5", "0.004"), ("yoloz", "0.008"))
    ]


def test_the_budget_grows_while_the_validation_gain_changes_by_more_than_its_error(study, tmp_path):
    lrs = {"yolov5": 0.004, "yoloz": 0.004}
    for budget, gain in ((50, 0.10), (125, 0.02)):
        for seed, noise in enumerate((-0.005, 0.0, 0.005)):
            base = 0.6 + noise
            write_run(tmp_path, study.Job("yolov5", budget, 0.004, seed).name, [base])
            write_run(tmp_path, study.Job("yoloz", budget, 0.004, seed).name, [base + gain])
    assert study.budgets(lrs, tmp_path) == [20, 50, 125, 312]
    write_run(tmp_path, study.Job("yolov5", 312, 0.004, 0).name, [0.6])
    assert study.budgets(lrs, tmp_path) == [20, 50, 125, 312]  # 312 incomplete: no more


def test_the_budget_stays_when_the_gain_is_within_its_error(study, tmp_path):
    lrs = {"yolov5": 0.004, "yoloz": 0.004}
    for budget, gain in ((50, 0.03), (125, 0.02)):
        for seed, noise in enumerate((-0.02, 0.0, 0.02)):
            write_run(tmp_path, study.Job("yolov5", budget, 0.004, seed).name, [0.6 + noise])
            write_run(tmp_path, study.Job("yoloz", budget, 0.004, seed).name, [0.6 + gain - noise])
    assert study.budgets(lrs, tmp_path) == [20, 50, 125]


def test_welch_gives_scipys_t_and_p_and_the_satterthwaite_df(study):
    from scipy import stats

    a, b = [0.60, 0.62, 0.61, 0.65], [0.70, 0.69, 0.75]
    found = study.welch(a, b)
    reference = stats.ttest_ind(b, a, equal_var=False)
    assert found.t == pytest.approx(reference.statistic, rel=1e-12)
    assert found.p == pytest.approx(reference.pvalue, rel=1e-9)
    va, vb = stats.tvar(a) / 4, stats.tvar(b) / 3
    assert found.df == pytest.approx((va + vb) ** 2 / (va**2 / 3 + vb**2 / 2), rel=1e-12)
    assert found.verdict == "settled"
    assert study.welch([0.6, 0.61], [0.7, 0.72]).verdict == "not settled"  # two seeds a side
    assert study.welch([0.6], [0.7]) is None


def test_plateau_gain_is_the_last_fifth_against_the_rest(study, tmp_path):
    run = write_run(tmp_path, "r", [0.1 * k for k in range(10)])
    assert study.plateau_gain(run) == pytest.approx(0.9 - 0.7)
    flat = write_run(tmp_path, "flat", [0.5, 0.8, 0.8, 0.8, 0.8])
    assert study.plateau_gain(flat) == 0.0


def test_the_report_lists_stage_a_and_the_runs_commit(study, tmp_path):
    grid_runs(study, tmp_path / "runs", {("yolov5", 0.004): 0.6})
    (tmp_path / "PROTOCOL.md").write_text("protocol\n")
    report = study.write_report(tmp_path / "runs", tmp_path).read_text()
    assert "| yolov5 | 0.004 | 0.600 | 2 |  |" in report
    assert "| yoloz | 0.004 | (to run) | | |" in report
    assert "Waits for stage A" in report
    assert "| conv_yolov5-e50-lr0.004-seed0 | abc | **no** | not recorded |" in report
    assert not math.isnan(study.welch([1, 2, 3], [2, 3, 5]).p)


def test_a_failing_job_is_started_once_and_the_driver_returns_1(study, tmp_path, monkeypatch):
    import subprocess
    import sys

    started = []

    def start_failing(job, work, code):
        started.append(job.name)
        return subprocess.Popen([sys.executable, "-c", "raise SystemExit(1)"])

    monkeypatch.setattr(study, "start_job", start_failing)
    monkeypatch.setattr(study.time, "sleep", lambda seconds: None)
    report = tmp_path / "report"
    only_first = {study.plan(report)[0]}
    code = study.run_jobs(
        lambda job: job in only_first, tmp_path / "work", tmp_path, 2, None, report
    )
    assert code == 1
    assert started == [job.name for job in only_first]


def test_a_job_gets_the_key_names_of_the_checkout_it_runs_from(study, tmp_path):
    job = study.plan(tmp_path / "report")[0]
    for layout, expected in (
        ("latency_images: 100\nlatency_warmup: 10\n", ["latency_images=50", "latency_warmup=5"]),
        (
            "latency:\n  num_images: 100\n  warmup: 10\n",
            ["latency.num_images=50", "latency.warmup=5"],
        ),
    ):
        code = tmp_path / str(len(layout))
        (code / "conf").mkdir(parents=True)
        (code / "conf" / "train.yaml").write_text(layout)
        command = study.job_command(job, tmp_path / "work", code)
        assert [a for a in command if a.startswith("latency")] == expected
        assert len(command) == len(job.overrides()) + 3  # -m, the module, hydra.run.dir


def test_runs_stand_under_appended_amendments_only(study):
    body = "# Protocol\n\nrules\n"
    original = body + "\n## Amendments\n\nNone yet.\n"
    amended = body + "\n## Amendments\n\n**1**: stage F exact.\n"
    twice = amended + "\n**2**: stage G exact.\n"
    assert study.same_protocol(original, original)
    assert study.same_protocol(original, amended)
    assert study.same_protocol(amended, twice)
    assert not study.same_protocol(twice, amended)  # an amendment taken back
    assert not study.same_protocol(amended, body + "\n## Amendments\n\n**1**: edited.\n")
    assert not study.same_protocol("# Protocol\n\nother rules\n" + amended[len(body) :], amended)
    assert not study.same_protocol(None, amended)


def test_other_models_are_compared_with_each_arm_of_the_pair(study, tmp_path):
    runs = tmp_path / "runs"
    pair = {
        arm: [write_run(runs, f"{arm}{s}", [0.5], test=base + 0.01 * s) for s in range(3)]
        for arm, base in (("yolov5", 0.70), ("yoloz", 0.80))
    }
    for seed, value in enumerate((0.85, 0.87)):
        write_run(runs, f"ultra_yolo26n-p2-e125-seed{seed}", [0.0], test=value)
    write_run(runs, "ultra_yolo26n-p2-e20-seed0", [0.0], test=0.1)
    others = study.stage_f_runs(runs, 125)
    assert list(others) == ["yolo26n-p2"] and len(others["yolo26n-p2"]) == 2
    lines = study.beside_the_pair_lines(
        others, {"budget": 125, "runs": pair}, {"map50_subset": "m"}
    )
    (line,) = lines
    versus_yolov5 = study.welch([0.70, 0.71, 0.72], [0.85, 0.87])
    versus_yoloz = study.welch([0.80, 0.81, 0.82], [0.85, 0.87])
    assert line.startswith("| 125 | yolo26n-p2 | test m | 0.860 ± 0.014 | +0.150 ± ")
    assert f"| {versus_yolov5.t:.2f} | {versus_yolov5.df:.1f} |" in line
    assert f"+{versus_yoloz.diff:.3f} ± {versus_yoloz.se:.3f}" in line
    assert line.count("not settled") == 2  # two seeds: not settled, whatever the t


def test_latency_lines_name_the_machine(study, tmp_path):
    record = {
        "setup": {"img_size": 256, "threads": 1, "runs": 60},
        "host": {
            "cpu_model": "Some CPU",
            "cpu_count": 2,
            "cpu_capability": "AVX2",
            "host_other_share": 0.512,
        },
        "rows": [
            {"model": "yolov5_n", "baseline": "yolov5_n", "ratio": 1.0},
            {"model": "ultralytics yolo26n-p2", "baseline": "yolov5_n", "ratio": 1.914},
        ],
    }
    (tmp_path / "a.json").write_text(json.dumps(record))
    assert study.latency_lines(tmp_path) == [
        "- `a.json`: ultralytics yolo26n-p2 x1.91 yolov5_n (batch 1, 256 px, 1 thread(s), "
        "60 rounds; Some CPU, 2 cores, AVX2, other processes using 51% of the cores)"
    ]


def test_each_start_of_a_job_records_its_cpu_and_pins_the_avx2_kernels(
    study, load_tool, tmp_path, monkeypatch
):
    import subprocess

    launched = []
    monkeypatch.setattr(subprocess, "Popen", lambda *args, **kwargs: launched.append(kwargs))
    job = study.Job("yolov5", 20, 0.016, 0)
    code = tmp_path / "code"
    (code / "conf").mkdir(parents=True)
    (code / "conf" / "train.yaml").write_text("latency: {}\n")
    (code / "yoloz").mkdir()
    study.start_job(job, tmp_path, code)
    study.start_job(job, tmp_path, code)  # resumed
    assert [kwargs["env"]["ATEN_CPU_CAPABILITY"] for kwargs in launched] == ["avx2", "avx2"]
    assert {kwargs["env"]["ONEDNN_MAX_CPU_ISA"] for kwargs in launched} == {"AVX2"}
    starts = json.loads((tmp_path / job.name / "host.json").read_text())
    assert (
        len(starts) == 2
        and starts[0]["cpu_model"] == load_tool("study_host").host_record()["cpu_model"]
    )
    keys = {"cpu_model", "cpu_count", "avx512f", "torch_cpu_capability", "job_kernels", "started"}
    assert set(starts[0]) == keys and starts[0]["job_kernels"] == study.KERNELS
    here = study.host_cell(tmp_path / job.name)
    assert here.endswith(", AVX2 kernels") and " then " not in here
    starts[1] |= {"cpu_model": "Other CPU", "avx512f": True, "job_kernels": {}}
    (tmp_path / job.name / "host.json").write_text(json.dumps(starts))
    assert study.host_cell(tmp_path / job.name) == here + " then Other CPU, AVX-512"


def test_the_report_states_the_extension_rule_on_the_two_longest_budgets(study, monkeypatch):
    gains = {50: (0.087, 0.008), 125: (0.079, 0.004), 312: None}
    monkeypatch.setattr(study, "gain_and_se", lambda budget, lrs, runs: gains[budget])
    rows = [{"budget": b, "lrs": {}} for b in (20, 50, 125)]
    (line,) = study.extension_lines(rows)
    assert line.endswith("= -0.0080 against sqrt(se² + se²) = 0.0089: no longer budget.")
    gains[125] = (0.060, 0.004)
    assert study.extension_lines(rows)[0].endswith(": a longer budget follows.")
    rows.append({"budget": 312, "lrs": {}})
    assert study.extension_lines(rows) == ["Extension rule: waits for the seeds of 312 epochs."]


def test_stage_g_trains_stage_bs_longest_step_count_on_4000_images(study):
    from yoloz.data.synthetic import split_assignment

    assert split_assignment(4000, 0).count("train") == 2600  # 65 % of the images
    assert (study.steps_per_epoch(800), study.steps_per_epoch(4000)) == (33, 163)  # batch 16
    assert study.data_size_epochs(125) == 25  # 4,125 steps: 25.3 epochs of 163
    assert study.data_size_epochs(312) == round(312 * 33 / 163) == 63
    job = study.data_size_jobs(125, {"yolov5": 0.016, "yoloz": 0.032})[1]
    assert job.name == "conv_yoloz-e25-lr0.032-i4000-seed0"
    overrides = job.overrides()
    assert "data.synthetic.num_images=4000" in overrides
    assert not any(o == "data.synthetic.num_images=800" for o in overrides)
    assert "trainer.max_epochs=25" in overrides and "hyp.lr0=0.032" in overrides
    stage_b = study.Job("yoloz", 125, 0.032, 0)
    assert stage_b.name == "conv_yoloz-e125-lr0.032-seed0"  # stage B's names are unchanged
    assert "data.synthetic.num_images=800" in stage_b.overrides()


def test_stage_g_reports_the_gain_on_each_data_size_and_their_difference(study, tmp_path):
    runs = tmp_path / "runs"
    lrs = {"yolov5": 0.016, "yoloz": 0.032}
    longest = {"budget": 125, "lrs": lrs, "runs": {}}
    assert study.stage_g_lines([longest], runs) == ["The pair on 4,000 images, 25 epochs: to run."]
    small = {"yolov5": (0.70, 0.72, 0.74), "yoloz": (0.80, 0.83, 0.83)}
    longest["runs"] = {
        arm: [write_run(runs, f"{arm}{s}", [0.5], test=v) for s, v in enumerate(values)]
        for arm, values in small.items()
    }
    large = {"yolov5": (0.85, 0.87), "yoloz": (0.90, 0.91)}
    for arm, values in large.items():
        for seed, value in enumerate(values):
            job = study.Job(arm, 25, lrs[arm], seed, 4000)
            write_run(runs, job.name, [0.5, 0.6, 0.6, 0.6, 0.6], test=value)
    lines = study.stage_g_lines([longest], runs)
    gain_800 = study.welch(small["yolov5"], small["yoloz"])
    gain_4000 = study.welch(large["yolov5"], large["yoloz"])
    row_800 = next(line for line in lines if line.startswith("| 800 images, 125 epochs | 4,125 |"))
    assert f"| {gain_800.diff:+.3f} ± {gain_800.se:.3f} |" in row_800
    row_4000 = next(line for line in lines if line.startswith("| 4,000 images, 25 epochs |"))
    assert "| 4,075 | test yellow+blue mAP@0.5 | 0.860 ± 0.014 | 0.905 ± 0.007 |" in row_4000
    assert row_4000.endswith("not settled | +0.32 |")  # two seeds; 0.045 / (1 - 0.86)
    diff = gain_4000.diff - gain_800.diff
    se = math.hypot(gain_4000.se, gain_800.se)
    assert f"(test yellow+blue mAP@0.5): {diff:+.3f} ± {se:.3f} (not settled" in "\n".join(lines)
    assert "| 25 (4,000 images) | yoloz | 0.032 | 2 | +0.000 | plateaued |" in lines


def test_stage_f_names_exactly_what_each_run_trained_and_how_it_was_tested(study, tmp_path):
    run = write_run(tmp_path, "ultra_yolo26n-p2-e20-seed0", [0.0], test=0.5)
    record = json.loads((run / "results.json").read_text())
    record["provenance"]["command"] = "YOLO('yolo26n-p2.yaml').train(epochs=20, seed=0)"
    record["evaluation"] = {"conf": 0.001, "max_det": 300, "weights": "weights/best.pt"}
    (run / "results.json").write_text(json.dumps(record))
    write_run(tmp_path, "conv_yolov5-e20-lr0.016-seed0", [0.5])  # not stage F
    heading, blank, line = study.stage_f_command_lines(tmp_path)
    assert line == (
        "- `ultra_yolo26n-p2-e20-seed0`: `YOLO('yolo26n-p2.yaml').train(epochs=20, seed=0)`; "
        "tested: `weights/best.pt` predicts at conf 0.001, at most 300 boxes, scored by "
        "`yoloz.metrics.SizeBinnedMAP`"
    )
