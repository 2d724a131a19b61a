"""YoloLoss against the shared YOLOv5 reference case and against a literal per-target oracle."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

from yoloz.loss import (
    YoloLoss,
    assign_level_targets,
    bbox_ciou,
    default_balance,
    last_write_mask,
    scaled_loss_gains,
)
from yoloz.schema import complete_hyp

#: Floating-point results: `.ci/run` repeats these under a second CPU instruction set.
pytestmark = pytest.mark.numerics


def _load_loss_case() -> ModuleType:
    """The seeded reference cases of ``tests/reference/loss_case.py`` (not a package)."""
    spec = importlib.util.spec_from_file_location(
        "loss_case", Path(__file__).parent / "reference" / "loss_case.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


loss_case = _load_loss_case()

REL = 1e-6


def _bce_mean(logits: np.ndarray, target: np.ndarray) -> float:
    x, z = logits.astype(np.float64), target.astype(np.float64)
    return float(np.mean(np.maximum(x, 0) - x * z + np.log1p(np.exp(-np.abs(x)))))


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def _ciou(p: tuple[float, ...], t: tuple[float, ...], eps: float = 1e-7) -> float:
    """CIoU of two (cx, cy, w, h) boxes written out on scalars."""
    px1, px2, py1, py2 = p[0] - p[2] / 2, p[0] + p[2] / 2, p[1] - p[3] / 2, p[1] + p[3] / 2
    tx1, tx2, ty1, ty2 = t[0] - t[2] / 2, t[0] + t[2] / 2, t[1] - t[3] / 2, t[1] + t[3] / 2
    iw = max(min(px2, tx2) - max(px1, tx1), 0.0)
    ih = max(min(py2, ty2) - max(py1, ty1), 0.0)
    inter = iw * ih
    w1, h1, w2, h2 = px2 - px1, py2 - py1 + eps, tx2 - tx1, ty2 - ty1 + eps
    iou = inter / (w1 * h1 + w2 * h2 - inter + eps)
    cw, ch = max(px2, tx2) - min(px1, tx1), max(py2, ty2) - min(py1, ty1)
    rho2 = ((tx1 + tx2 - px1 - px2) ** 2 + (ty1 + ty2 - py1 - py2) ** 2) / 4
    v = 4 / math.pi**2 * (math.atan(w2 / h2) - math.atan(w1 / h1)) ** 2
    alpha = v / (v - iou + 1 + eps)
    return iou - (rho2 / (cw**2 + ch**2 + eps) + v * alpha)


def oracle_loss(
    preds,
    targets,
    anchors,
    strides,
    nc,
    anchor_t=4.0,
    gains=(0.05, 1.0, 0.5),
    balance=None,
    smoothing=0.0,
):
    """YOLOv5's loss written as plain loops over offsets, anchors and targets, in that order."""
    balance = balance or default_balance(len(preds))
    cp, cn = 1 - smoothing / 2, smoothing / 2
    box_sum = obj_sum = cls_sum = 0.0
    moves = [(0, 0), (-1, 0), (0, -1), (1, 0), (0, 1)]  # centre, left, up, right, down
    for level, pred in enumerate(preds):
        _, na, gh, gw, _ = pred.shape
        tobj = np.zeros(pred.shape[:4])
        ious, bces = [], []
        for move in range(5):
            for a in range(na):
                aw, ah = (
                    anchors[level][a][0] / strides[level],
                    anchors[level][a][1] / strides[level],
                )
                for t in targets:
                    gx, gy, tw, th = t[2] * gw, t[3] * gh, t[4] * gw, t[5] * gh
                    ratios = (tw / aw, th / ah)
                    if max(max(r, 1 / r) for r in ratios) >= anchor_t:
                        continue
                    dx, dy = moves[move]
                    if dx == -1 and not (gx % 1 < 0.5 and gx > 1):
                        continue
                    if dy == -1 and not (gy % 1 < 0.5 and gy > 1):
                        continue
                    if dx == 1 and not ((gw - gx) % 1 < 0.5 and gw - gx > 1):
                        continue
                    if dy == 1 and not ((gh - gy) % 1 < 0.5 and gh - gy > 1):
                        continue
                    ci = min(max(int(gx + dx * 0.5), 0), gw - 1)
                    cj = min(max(int(gy + dy * 0.5), 0), gh - 1)
                    b = int(t[0])
                    raw = pred[b, a, cj, ci]
                    px, py = 2 * _sigmoid(raw[0]) - 0.5, 2 * _sigmoid(raw[1]) - 0.5
                    pw, ph = (2 * _sigmoid(raw[2])) ** 2 * aw, (2 * _sigmoid(raw[3])) ** 2 * ah
                    iou = _ciou((px, py, pw, ph), (gx - ci, gy - cj, tw, th))
                    ious.append(iou)
                    tobj[b, a, cj, ci] = max(iou, 0.0)
                    if nc > 1:
                        target = np.full(nc, cn)
                        target[int(t[1])] = cp
                        bces.append((raw[5:], target))
        if ious:
            box_sum += float(np.mean([1 - i for i in ious]))
            if nc > 1:
                cls_sum += _bce_mean(np.stack([b[0] for b in bces]), np.stack([b[1] for b in bces]))
        obj_sum += _bce_mean(pred[..., 4], tobj) * balance[level]
    box, obj, cls = box_sum * gains[0], obj_sum * gains[1], cls_sum * gains[2]
    return (box + obj + cls) * preds[0].shape[0], (box, obj, cls)


def _run(case, **kwargs):
    loss = YoloLoss(case["nc"], torch.tensor(case["anchors"]), case["strides"], **kwargs).double()
    preds = [torch.tensor(p) for p in case["preds"]]
    total, parts = loss(preds, torch.tensor(case["targets"]).reshape(-1, 6))
    return total.item(), parts.tolist()


def _case(name, spec):
    return loss_case.make_case(name, spec)


def test_shared_reference_case_equals_yolov5():
    case = loss_case.make_case("p345_na3_nc4")
    expected = loss_case.EXPECTED["p345_na3_nc4"]
    total, (box, obj, cls) = _run(case)
    assert total == pytest.approx(expected["total"], rel=REL)
    assert box == pytest.approx(expected["box"], rel=REL)
    assert obj == pytest.approx(expected["obj"], rel=REL)
    assert cls == pytest.approx(expected["cls"], rel=REL)


def test_oracle_equals_shared_reference():
    """The oracle used for the other cases reproduces YOLOv5's numbers too."""
    case = loss_case.make_case("p345_na3_nc4")
    total, parts = oracle_loss(
        case["preds"], case["targets"], case["anchors"], case["strides"], case["nc"]
    )
    assert total == pytest.approx(loss_case.EXPECTED["p345_na3_nc4"]["total"], rel=REL)
    assert parts[1] == pytest.approx(loss_case.EXPECTED["p345_na3_nc4"]["obj"], rel=REL)


OWN_CASES = {
    # name: (seed, nc, na, strides, img, batch, n_targets)
    "p2345_na5_nc3": (2, 3, 5, (4, 8, 16, 32), 128, 2, 25),
    "p345_na3_nc1": (3, 1, 3, (8, 16, 32), 160, 2, 15),
    "p2345_na3_nc4_edges": (4, 4, 3, (4, 8, 16, 32), 128, 2, 20),
    "p345_na5_nc2_edges": (5, 2, 5, (8, 16, 32), 160, 3, 30),
    "p234_na5_nc6": (6, 6, 5, (4, 8, 16), 96, 2, 40),
}


@pytest.mark.parametrize("name", sorted(OWN_CASES))
def test_own_cases_equal_oracle(name):
    case = _case(name, OWN_CASES[name])
    total, parts = _run(case)
    expected_total, expected_parts = oracle_loss(
        case["preds"], case["targets"], case["anchors"], case["strides"], case["nc"]
    )
    assert total == pytest.approx(expected_total, rel=REL)
    assert parts == pytest.approx(list(expected_parts), rel=REL, abs=1e-12)
    if case["nc"] == 1:
        assert parts[2] == 0.0


def test_exact_cell_and_image_borders():
    """Centres exactly on cell borders, at 0 and at 1 (clamped into the last cell)."""
    case = _case("p345_na3_nc4_border", (7, 4, 3, (8, 16, 32), 128, 2, 12))
    t = case["targets"]
    t[:, 2] = [0.0, 1.0, 0.5, 0.25, 1 / 16, 0.999999, 0.0, 1.0, 3 / 16, 0.5, 0.125, 0.75]
    t[:, 3] = [0.0, 1.0, 0.0, 1.0, 0.5, 5 / 16, 0.75, 0.0, 1.0, 0.5, 0.875, 0.0]
    total, parts = _run(case)
    expected_total, expected_parts = oracle_loss(
        case["preds"], t, case["anchors"], case["strides"], case["nc"]
    )
    assert total == pytest.approx(expected_total, rel=REL)
    assert parts == pytest.approx(list(expected_parts), rel=REL)


def test_label_smoothing_and_custom_balance():
    case = _case("p345_na3_nc4", loss_case.CASES["p345_na3_nc4"])
    total, parts = _run(case, label_smoothing=0.1, balance=[2.0, 1.0, 0.5], box=0.1, cls=0.3)
    expected_total, expected_parts = oracle_loss(
        case["preds"],
        case["targets"],
        case["anchors"],
        case["strides"],
        case["nc"],
        gains=(0.1, 1.0, 0.3),
        balance=[2.0, 1.0, 0.5],
        smoothing=0.1,
    )
    assert total == pytest.approx(expected_total, rel=REL)
    assert parts == pytest.approx(list(expected_parts), rel=REL)


def test_empty_targets_give_pure_objectness_loss():
    case = loss_case.make_case("p345_na3_nc4")
    case["targets"] = np.zeros((0, 6))
    total, (box, obj, cls) = _run(case)
    assert box == 0.0 and cls == 0.0
    expected_obj = sum(
        _bce_mean(p[..., 4], np.zeros(p.shape[:4])) * w
        for p, w in zip(case["preds"], [4.0, 1.0, 0.4], strict=True)
    )
    assert obj == pytest.approx(expected_obj, rel=REL)
    assert total == pytest.approx(expected_obj * 2, rel=REL)


def test_batch_image_without_targets():
    case = _case("p345_na3_nc4_b3", (8, 4, 3, (8, 16, 32), 128, 3, 10))
    case["targets"][:, 0] = np.where(case["targets"][:, 0] == 1, 2, case["targets"][:, 0])
    assert 1 not in case["targets"][:, 0]
    total, parts = _run(case)
    expected_total, _ = oracle_loss(
        case["preds"], case["targets"], case["anchors"], case["strides"], case["nc"]
    )
    assert total == pytest.approx(expected_total, rel=REL)


def test_gradients_flow_and_float32_agrees():
    case = loss_case.make_case("p345_na3_nc4")
    loss = YoloLoss(case["nc"], torch.tensor(case["anchors"]), case["strides"])
    preds = [torch.tensor(p, dtype=torch.float32, requires_grad=True) for p in case["preds"]]
    total, parts = loss(preds, torch.tensor(case["targets"], dtype=torch.float32))
    total.backward()
    assert all(torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0 for p in preds)
    assert not parts.requires_grad
    assert total.item() == pytest.approx(loss_case.EXPECTED["p345_na3_nc4"]["total"], rel=1e-5)


def test_half_predictions_are_evaluated_in_float32():
    case = loss_case.make_case("p345_na3_nc4")
    loss = YoloLoss(case["nc"], torch.tensor(case["anchors"]), case["strides"])
    preds = [torch.tensor(p).half() for p in case["preds"]]
    total, _ = loss(preds, torch.tensor(case["targets"]))
    assert total.dtype == torch.float32
    assert total.item() == pytest.approx(loss_case.EXPECTED["p345_na3_nc4"]["total"], rel=1e-2)


def test_assignment_order_and_neighbours():
    # One target at grid (2.3, 5.7) on an 8x8 grid: centre, left (x frac < .5), down (y frac > .5).
    targets = torch.tensor([[0, 0, 2.3 / 8, 5.7 / 8, 1 / 8, 1 / 8]], dtype=torch.float64)
    anchors = torch.tensor([[1.0, 1.0], [1.2, 0.9], [9.0, 9.0]], dtype=torch.float64)
    out = assign_level_targets(targets, anchors, (8, 8), 4.0)
    assert out.anchor.tolist() == [0, 1, 0, 1, 0, 1]
    assert out.grid_x.tolist() == [2, 2, 1, 1, 2, 2]
    assert out.grid_y.tolist() == [5, 5, 5, 5, 6, 6]
    expected_xy = [0.3, 0.7] * 2 + [1.3, 0.7] * 2 + [0.3, -0.3] * 2
    assert out.box[:, :2].flatten().tolist() == pytest.approx(expected_xy)


def test_last_write_mask_keeps_last_occurrence():
    idx = torch.tensor([3, 1, 3, 0, 1, 3])
    assert last_write_mask(idx).tolist() == [False, False, False, True, True, True]
    assert last_write_mask(torch.zeros(0, dtype=torch.long)).tolist() == []


def test_ciou_identical_boxes_is_one():
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    assert bbox_ciou(box, box).item() == pytest.approx(1.0, abs=1e-6)
    far = torch.tensor([[10.0, 20.0, 1.0, 8.0]], dtype=torch.float64)
    assert bbox_ciou(box, far).item() == pytest.approx(_ciou(box[0].tolist(), far[0].tolist()))


def test_default_balance_and_gain_scaling():
    assert default_balance(3) == [4.0, 1.0, 0.4]
    assert default_balance(4) == [4.0, 1.0, 0.25, 0.06]
    assert default_balance(5) == [4.0, 1.0, 0.25, 0.06, 0.02]
    with pytest.raises(ValueError, match="balance"):
        default_balance(6)
    gains = scaled_loss_gains({"box": 0.05, "obj": 1.0, "cls": 0.5}, 4, 4, 320)
    assert gains["box"] == pytest.approx(0.05 * 3 / 4)
    assert gains["cls"] == pytest.approx(0.5 * 4 / 80 * 3 / 4)
    assert gains["obj"] == pytest.approx(0.25 * 3 / 4)
    loss = YoloLoss.from_hyp(
        complete_hyp(
            {"box": 0.05, "obj": 1.0, "cls": 0.5, "anchor_t": 3.0, "label_smoothing": 0.2}
        ),
        num_classes=4,
        anchors=torch.ones(4, 3, 2),
        strides=[4, 8, 16, 32],
        img_size=320,
    )
    assert (loss.box_gain, loss.obj_gain, loss.cls_gain) == pytest.approx(
        (gains["box"], gains["obj"], gains["cls"])
    )
    assert loss.anchor_t == 3.0 and loss.cls_pos == pytest.approx(0.9)
    assert loss.balance == [4.0, 1.0, 0.25, 0.06]


def test_set_anchors_and_bad_inputs():
    loss = YoloLoss(2, torch.ones(3, 3, 2), [8, 16, 32])
    loss.set_anchors(torch.full((3, 3, 2), 5.0))
    assert loss.anchors.eq(5.0).all()
    with pytest.raises(ValueError, match="anchors shape"):
        loss.set_anchors(torch.ones(3, 5, 2))
    with pytest.raises(ValueError, match="5 \\+ num_classes"):
        loss([torch.zeros(1, 3, 4, 4, 9)] * 3, torch.zeros(0, 6))
    with pytest.raises(ValueError, match="prediction levels"):
        loss([torch.zeros(1, 3, 4, 4, 7)] * 2, torch.zeros(0, 6))
    with pytest.raises(ValueError, match="balance"):
        YoloLoss(2, torch.ones(3, 3, 2), [8, 16, 32], balance=[1.0, 1.0])
