"""A team's metric and test callbacks: one plugin module each, read by every consumer.

The plugin package ``tmlab`` is written into a temporary folder: ``tmlab.metrics`` (the
`plugin_sources`' metric) registers the metric ``boxes_per_image`` (with its key beside it),
``tmlab.callbacks`` a Lightning callback that writes a file when testing ends (used by
``_target_`` and by registered name). The metric's run through ``yoloz-test`` is part of the
plugin package's chain (``tests/test_plugins.py``); the console-script test here runs the
callbacks.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import pytest
import torch

from yoloz.callbacks import SizeBinnedMAPCallback, format_results_table
from yoloz.callbacks.map_callback import results_rows
from yoloz.callbacks.results import ResultsCallback, format_epoch_line, validated_metric_keys
from yoloz.errors import ConfigError
from yoloz.metrics.base import MetricError, metric_names
from yoloz.metrics.keys import METRIC_KEYS, MetricKey, metric_keys_from_plain
from yoloz.outputs import metrics_rows
from yoloz.plugins import import_plugin
from yoloz.registry import CALLBACKS, METRICS, RegistryError
from yoloz.report.collect import read_run
from yoloz.report.table import aggregate, results_csv, scale_table, summary_csv
from yoloz.tasks.build import instantiate_group

CALLBACK_MODULE = """
from pathlib import Path

import lightning as L

from yoloz.registry import CALLBACKS


@CALLBACKS.register("tm_marker")
class MarkTest(L.Callback):
    def __init__(self, path, text="tested"):
        self.path = Path(path)
        self.text = text

    def on_test_end(self, trainer, pl_module):
        self.path.write_text(f"{self.text} {trainer.num_test_batches[0]}")
"""


@pytest.fixture(scope="module")
def plugin_root(tmp_path_factory, plugin_sources, write_module) -> Path:
    """A folder holding the ``tmlab`` plugin package, also on this process's path."""
    root = tmp_path_factory.mktemp("tmlab_site")
    write_module(root, "tmlab.metrics", plugin_sources.metric)
    write_module(root, "tmlab.callbacks", CALLBACK_MODULE)
    sys.path.insert(0, str(root))
    import_plugin("tmlab.metrics")
    import_plugin("tmlab.callbacks")
    yield root
    sys.path.remove(str(root))


# --------------------------------------------------------------------------- the command


@pytest.mark.slow
def test_yoloz_test_runs_plugin_callbacks_from_the_command_line(
    trained_run, plugin_root, console, tmp_path
):
    marks = tmp_path / "target.txt", tmp_path / "named.txt"
    args = [
        f"ckpt={trained_run / 'best.ckpt'}",
        "plugins=[tmlab.callbacks]",
        "+callbacks.mark._target_=tmlab.callbacks.MarkTest",
        f"+callbacks.mark.path={marks[0]}",
        "+callbacks.named.name=tm_marker",
        f"+callbacks.named.path={marks[1]}",
        "+callbacks.named.text=named",
        f"hydra.run.dir={tmp_path / 'out'}",
        "latency.num_images=2",
        "latency.warmup=1",
        "workers=0",
        "plots=false",
    ]
    done = console("test", args, tmp_path, plugin_root)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    # one test batch (the run's two test images): each callback ran at the end of the test
    assert marks[0].read_text() == "tested 1" and marks[1].read_text() == "named 1"


def test_an_unknown_callback_name_lists_the_close_matches(plugin_root):
    with pytest.raises(RegistryError, match=r"unknown callback 'tm_markr'\. Did you mean 'tm_"):
        instantiate_group({"mine": {"name": "tm_markr", "path": "x"}}, CALLBACKS)
    with pytest.raises(ConfigError, match=r"cannot build 'mine' \(callback tm_marker, tmlab"):
        instantiate_group({"mine": {"name": "tm_marker", "colour": "red"}}, CALLBACKS)
    assert instantiate_group({"mine": {"name": "tm_marker", "path": "x"}}) == []  # no registry


# --------------------------------------------------------------------------- registry


def test_a_metric_name_registered_twice_names_both_owners(
    plugin_root, plugin_sources, write_module
):
    again = plugin_sources.metric.replace("BoxesPerImage", "Again")
    write_module(plugin_root, "tmlab.again", again)
    with pytest.raises(RegistryError) as caught:
        import_plugin("tmlab.again")
    assert str(caught.value) == (
        "metric 'boxes_per_image' is already registered by tmlab.metrics.BoxesPerImage; "
        "tmlab.again.Again registers it again"
    )
    assert METRICS.owner("boxes_per_image") == "tmlab.metrics"


def test_an_unknown_metric_name_lists_the_close_matches(plugin_root):
    with pytest.raises(RegistryError) as caught:
        SizeBinnedMAPCallback(metrics=["boxes_per_imag"])
    assert str(caught.value).startswith(
        "unknown metric 'boxes_per_imag'. Did you mean 'boxes_per_image'? Registered: "
    )
    with pytest.raises(MetricError, match="boxes_per_image listed more than once"):
        metric_names(["boxes_per_image", "boxes_per_image"])


def test_a_metric_must_compute_exactly_the_keys_it_publishes(
    plugin_root, write_module, tmp_path, quiet_trainer
):
    write_module(
        plugin_root,
        "tmlab.sloppy",
        """
        from yoloz.metrics.keys import MetricKey
        from yoloz.registry import METRICS


        @METRICS.register("tm_sloppy")
        class Sloppy:
            keys = (MetricKey("tm_sloppy", "always one"),)

            def __init__(self, num_classes, class_names):
                pass

            def reset(self):
                pass

            def update(self, preds, target):
                pass

            def compute(self):
                return {"tm_sloppy": 1.0, "tm_extra": 2.0}


        @METRICS.register("tm_silent")
        class Silent(Sloppy):
            keys = ()
        """,
    )
    import_plugin("tmlab.sloppy")
    with pytest.raises(MetricError, match=r"'tm_silent' \(tmlab.sloppy\) publishes no keys"):
        SizeBinnedMAPCallback(metrics=["tm_silent"])
    callback = SizeBinnedMAPCallback(metrics=["tm_sloppy"], both_frames=False)
    with pytest.raises(MetricError, match=r"computed unpublished keys \['tm_extra'\]"):
        quiet_trainer([callback], tmp_path).test(FixedDetections(), loader(), verbose=False)


# ------------------------------------------------------------------ the metric's readers


class FixedDetections(L.LightningModule):
    """Two classes; image ``i`` has one true box and ``i + 1`` predictions scoring 0.9 .. 0."""

    def __init__(self) -> None:
        super().__init__()
        self.save_hyperparameters({"num_classes": 2, "class_names": ["yellow", "blue"]})
        self.layer = torch.nn.Linear(1, 1)

    def _step(self, batch: list[int], batch_idx: int) -> dict:
        preds, target = [], []
        for i in batch:
            n = i + 1
            boxes = torch.tensor([[10.0, 10.0, 30.0, 40.0]]).repeat(n, 1)
            scores = torch.linspace(0.9, 0.0, n) if n > 1 else torch.tensor([0.9])
            preds.append({"boxes": boxes, "scores": scores, "labels": torch.zeros(n).long()})
            target.append({"boxes": boxes[:1], "labels": torch.zeros(1).long()})
        return {"preds": preds, "target": target}

    validation_step = _step
    test_step = _step


def loader(images: int = 4) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(list(range(images)), batch_size=2, collate_fn=list)


def expected_boxes_per_image(threshold: float, images: int = 4) -> float:
    """What the plugin computes on `FixedDetections`: scores >= ``threshold`` over the images."""
    counts = []
    for i in range(images):
        n = i + 1
        scores = torch.linspace(0.9, 0.0, n) if n > 1 else torch.tensor([0.9])
        counts.append(int((scores >= threshold).sum()))
    return sum(counts) / images


def test_a_metrics_keys_reach_the_table_the_csv_and_the_logged_metrics(
    plugin_root, plugin_sources, tmp_path, capsys, quiet_trainer
):
    threshold = plugin_sources.metric_threshold
    callback = SizeBinnedMAPCallback(metrics=["boxes_per_image"], both_frames=False)
    logged = quiet_trainer([callback], tmp_path).test(FixedDetections(), loader(), verbose=False)[0]
    expected = expected_boxes_per_image(threshold)
    assert expected != int(expected)  # not a count that a wrong divisor could give
    assert logged["test/boxes_per_image"] == pytest.approx(expected)
    results, details = callback.results["test"], callback.details["test"]
    table = format_results_table(results, details)
    assert table in capsys.readouterr().out
    header, first = (line.split() for line in table.splitlines()[1:3])
    assert header[-1] == "boxes/img" and first[0] == "all" and first[-1] == f"{expected:.4f}"
    rows = metrics_rows(results_rows(results, details))
    assert rows[0]["boxes_per_image"] == round(expected, 6)
    assert {row["boxes_per_image"] for row in rows[1:]} == {""}
    assert callback.plain_results("test")["boxes_per_image"] == pytest.approx(expected)
    assert callback.published_keys() == {
        "boxes_per_image": {
            "meaning": f"mean number of predictions scoring at least {threshold} per image",
            "header": "boxes/img",
            "digits": 4,
        }
    }
    plain_table = format_results_table(results, {**details, METRIC_KEYS: ()})
    assert "boxes/img" not in plain_table  # the column comes from the published keys alone


def test_validation_writes_the_metrics_column_into_results_csv(
    plugin_root, plugin_sources, tmp_path, quiet_trainer
):
    expected = expected_boxes_per_image(plugin_sources.metric_threshold)
    callback = SizeBinnedMAPCallback(metrics=["boxes_per_image"], both_frames=False)
    fit = quiet_trainer([callback], tmp_path)
    fit.validate(FixedDetections(), loader(), verbose=False)
    keys = validated_metric_keys(fit)
    assert [key.name for key in keys] == ["boxes_per_image"]
    fake = SimpleNamespace(
        callback_metrics=fit.callback_metrics, current_epoch=0, optimizers=[], callbacks=[callback]
    )
    row = ResultsCallback(tmp_path).epoch_row(fake)
    assert row["boxes_per_image"] == round(expected, 6)
    line = format_epoch_line(row, 10, keys)
    assert line.endswith(f", boxes/img {expected:.4f}")


def write_results(folder: Path, seed: int, figure: float, published: bool = True) -> Path:
    """A ``results.json`` with the built-in figures the report needs and the plugin's figure."""
    folder.mkdir(parents=True)
    key = MetricKey("boxes_per_image", "predictions per image", "boxes/img", 2)
    results = {
        "model_config": {"name": "yolov5_n"},
        "config": {"seed": seed, "img_size": 64, "model": {"name": "yolov5_n"}},
        "metrics": {"map50": 0.5, "map50_small": 0.4, "boxes_per_image": figure},
        METRIC_KEYS: {key.name: key.plain()} if published else {},
    }
    (folder / "results.json").write_text(json.dumps(results))
    return folder / "results.json"


def test_the_report_reads_a_metrics_figure_from_what_results_json_publishes(tmp_path):
    runs = [
        dataclasses.replace(
            read_run(write_results(tmp_path / f"s{s}", s, f)), variant="v", scale="n"
        )
        for s, f in ((0, 3.0), (1, 5.0))
    ]
    assert runs[0].metric_keys == metric_keys_from_plain(
        {
            "boxes_per_image": {
                "meaning": "predictions per image",
                "header": "boxes/img",
                "digits": 2,
            }
        }
    )
    per_run = results_csv(runs).splitlines()
    column = per_run[0].split(",").index("boxes_per_image")
    assert [line.split(",")[column] for line in per_run[1:]] == ["3", "5"]
    rows = aggregate(runs)
    assert rows[0].mean["boxes_per_image"] == 4.0
    summary = summary_csv(rows).splitlines()
    assert "boxes_per_image_mean" in summary[0].split(",")
    table = scale_table(rows).splitlines()
    assert "boxes/img" in table[0] and "4.00 ± 1.41" in table[2]
    bare = read_run(write_results(tmp_path / "bare", 2, 9.0, published=False))
    assert bare.metric_keys == () and "boxes_per_image" not in bare.values
