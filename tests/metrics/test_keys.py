import subprocess
import sys

import pytest
import torch

from yoloz.metrics import SizeBinnedMAP
from yoloz.metrics import keys as K
from yoloz.metrics.size_binned_map import DEFAULT_AREA_EDGES, DEFAULT_BIN_NAMES


def _computed(subset: bool = True) -> dict:
    metric = SizeBinnedMAP(num_classes=2, class_subset=[1] if subset else None)
    box = torch.tensor([[0.0, 0, 10, 10]])
    metric.update(
        [{"boxes": box, "scores": torch.tensor([0.9]), "labels": torch.tensor([1])}],
        [{"boxes": box, "labels": torch.tensor([1])}],
    )
    return metric.compute()


def test_the_size_bins_are_cocos():
    assert K.SIZE_EDGES == (32, 96)
    assert K.AREA_EDGES == DEFAULT_AREA_EDGES == (32**2, 96**2)
    assert K.SIZE_BINS == DEFAULT_BIN_NAMES == ("small", "medium", "large")
    assert K.size_bins_text() == "small < 32² <= medium < 96² <= large"
    assert K.size_bins_text(square="^2") == "small < 32^2 <= medium < 96^2 <= large"
    with pytest.raises(ValueError, match="bin names"):
        K.size_bins_text((32,), ("small", "medium", "large"))


def test_result_keys_read_figure_size_subset_frame():
    assert K.result_key(K.MAP50) == "map50"
    assert K.result_key(K.MAP50, K.SMALL) == K.MAP50_SMALL == "map50_small"
    assert K.result_key(K.MAP50, subset=True) == K.MAP50_SUBSET == "map50_subset"
    assert K.MAP50_SMALL_SUBSET == "map50_small_subset"
    assert K.MAP50_BY_SIZE == ("map50_small", "map50_medium", "map50_large")
    assert K.MAP50_BY_SIZE_INPUT == ("map50_small_input", "map50_medium_input", "map50_large_input")
    assert K.result_key(K.MAP, K.MEDIUM, subset=True, frame=K.INPUT_FRAME) == (
        "map_medium_subset_input"
    )
    assert K.result_key(K.MAP50_SMALL, frame=K.INPUT_FRAME) == K.MAP50_SMALL_INPUT
    assert K.result_key(K.MAP50, subset=True) == K.MAP50 + K.SUBSET_SUFFIX


def test_the_metric_computes_exactly_the_published_keys():
    results = _computed()
    per_size = [K.result_key(f, size) for f in (K.MAP, K.MAP50, K.MAR) for size in K.SIZE_BINS]
    per_max_det = [K.result_key(K.MAR, str(max_det)) for max_det in (1, 10, 100)]
    summary = [K.MAP, K.MAP50, K.MAP75, *per_size, *per_max_det, K.AP50_PER_CLASS, K.AP_PER_CLASS]
    expected = {*summary, *K.BEST_F1_KEYS}
    expected |= {key + K.SUBSET_SUFFIX for key in expected}
    assert set(results) == expected
    assert set(_computed(subset=False)) == {k for k in expected if K.SUBSET not in k}
    assert {*K.MAP50_BY_SIZE, K.MAP50_SUBSET, K.MAP50_SMALL_SUBSET} <= set(results)


def test_the_key_table_loads_without_the_evaluator():
    code = (
        "import sys; import yoloz.metrics.keys; "
        "assert 'torchmetrics' not in sys.modules and 'faster_coco_eval' not in sys.modules; "
        "from yoloz.metrics import SizeBinnedMAP; assert 'torchmetrics' in sys.modules"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
