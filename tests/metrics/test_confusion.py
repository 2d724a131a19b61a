import torch

from yoloz.metrics import DetectionConfusionMatrix
from yoloz.settings import DETECT, NMSSettings


def test_confusion_counts_matches_misses_and_false_alarms():
    cm = DetectionConfusionMatrix(num_classes=2, settings=NMSSettings(0.25, 0.45, 300, False))
    gt = {
        "boxes": torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30], [50, 50, 60, 60]]),
        "labels": torch.tensor([0, 1, 1]),
    }
    pred = {
        "boxes": torch.tensor(
            [[0.0, 0, 10, 10], [20, 20, 30, 31], [80, 80, 90, 90], [0, 0, 10, 10], [50, 50, 60, 60]]
        ),
        "scores": torch.tensor([0.9, 0.8, 0.7, 0.6, 0.1]),  # the last is below conf_thres
        "labels": torch.tensor([0, 0, 1, 0, 1]),
    }
    cm.update([pred], [gt])
    m = cm.compute()
    expected = torch.zeros(3, 3, dtype=torch.long)
    expected[0, 0] = 1  # yellow found as yellow
    expected[0, 1] = 1  # blue detected as yellow
    expected[2, 1] = 1  # blue at (50, 50) missed: its detection scores below the threshold
    expected[1, 2] = 1  # false alarm at (80, 80)
    expected[0, 2] = 1  # duplicate of the first box: each ground truth matches once
    assert torch.equal(m, expected)


def test_confusion_empty_images():
    cm = DetectionConfusionMatrix(num_classes=3)
    cm.update(
        [{"boxes": torch.zeros(0, 4), "scores": torch.zeros(0), "labels": torch.zeros(0)}],
        [{"boxes": torch.tensor([[0.0, 0, 4, 4]]), "labels": torch.tensor([2])}],
    )
    m = cm.compute()
    assert m.sum() == 1 and m[3, 2] == 1


def test_default_thresholds_are_the_detection_settings():
    cm = DetectionConfusionMatrix(num_classes=2)
    assert cm.settings is DETECT
    assert (cm.settings.conf_thres, cm.settings.iou_thres) == (0.25, 0.45)
