import csv
import json

from yoloz.callbacks import SizeBinnedMAPCallback, TestOutputsCallback


def test_the_outputs_find_the_trainers_map_callback(
    tmp_path, tiny_module_class, tiny_loader, quiet_trainer
):
    map_callback = SizeBinnedMAPCallback(print_table=False)
    outputs = TestOutputsCallback(tmp_path / "out")
    trainer = quiet_trainer([map_callback, outputs], tmp_path)
    trainer.test(tiny_module_class(), tiny_loader(6), verbose=False)
    assert outputs.map_callback is map_callback
    predictions = json.loads((tmp_path / "out" / "predictions.json").read_text())
    assert {p["image_id"] for p in predictions} <= set(range(6)) and predictions
    with (tmp_path / "out" / "metrics.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [r["class"] for r in rows] == ["all", "yellow", "blue"]


def test_without_a_map_callback_only_the_predictions_are_written(
    tmp_path, tiny_module_class, tiny_loader, quiet_trainer
):
    outputs = TestOutputsCallback(tmp_path / "out")
    quiet_trainer([outputs], tmp_path).test(tiny_module_class(), tiny_loader(4), verbose=False)
    assert outputs.map_callback is None
    assert (tmp_path / "out" / "predictions.json").is_file()
    assert not (tmp_path / "out" / "metrics.csv").exists()
