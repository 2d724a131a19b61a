import dataclasses

import pytest
import torch

from yoloz.ops import (
    DEFAULT_IMG_SIZE,
    boxes_to_input,
    boxes_to_original,
    clip_boxes,
    detections_to_original,
    non_max_suppression,
    targets_from_meta,
    xywh_to_xyxy,
    xyxy_to_xywh,
)
from yoloz.settings import EVAL, NMSSettings

#: Floating-point results: `.ci/run` repeats these under a second CPU instruction set.
pytestmark = pytest.mark.numerics


def _iou(a: list[float], b: list[float]) -> float:
    """IoU of two xyxy boxes, written out by hand."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def reference_nms(pred, conf_thres, iou_thres, max_det, multi_label=False, agnostic=False):
    """Brute force: enumerate candidates, greedy suppression in score order, pure Python."""
    out = []
    for x in pred.double():
        cands = []
        for row in x.tolist():
            cx, cy, w, h, obj = row[:5]
            box = [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]
            scores = [obj * p for p in row[5:]]
            if multi_label:
                cands += [(s, c, box) for c, s in enumerate(scores) if s > conf_thres]
            else:
                c = max(range(len(scores)), key=lambda k: scores[k])
                if scores[c] > conf_thres:
                    cands.append((scores[c], c, box))
        cands.sort(key=lambda t: -t[0])
        kept = []
        for s, c, box in cands:
            rivals = [k for k in kept if agnostic or k[1] == c]
            if all(_iou(box, k[2]) <= iou_thres for k in rivals):
                kept.append((s, c, box))
        rows = [[*box, s, float(c)] for s, c, box in kept[:max_det]]
        out.append(torch.tensor(rows, dtype=torch.float64).reshape(-1, 6))
    return out


def random_predictions(seed: int, batch: int = 3, n: int = 120, nc: int = 4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    # Clustered boxes so that suppression actually happens.
    centres = torch.rand(batch, 6, 2, generator=g) * 200 + 20
    pick = torch.randint(0, 6, (batch, n), generator=g)
    xy = torch.gather(centres, 1, pick[..., None].expand(-1, -1, 2))
    xy = xy + torch.randn(batch, n, 2, generator=g) * 6
    wh = torch.rand(batch, n, 2, generator=g) * 40 + 8
    obj = torch.rand(batch, n, 1, generator=g)
    cls = torch.rand(batch, n, nc, generator=g)
    return torch.cat((xy, wh, obj, cls), -1)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(
    "kwargs",
    [
        {"conf_thres": 0.001, "iou_thres": 0.6, "max_det": 300},
        {"conf_thres": 0.25, "iou_thres": 0.45, "max_det": 300},
        {"conf_thres": 0.1, "iou_thres": 0.5, "max_det": 7},
        {"conf_thres": 0.05, "iou_thres": 0.6, "max_det": 300, "multi_label": True},
        {"conf_thres": 0.05, "iou_thres": 0.5, "max_det": 300, "agnostic": True},
    ],
)
def test_nms_matches_brute_force(seed, kwargs):
    pred = random_predictions(seed)
    got = non_max_suppression(pred, NMSSettings(**{"multi_label": False, **kwargs}))
    ref = reference_nms(pred, **kwargs)
    assert len(got) == len(ref)
    for g, r in zip(got, ref, strict=True):
        assert g.shape == r.shape
        assert torch.allclose(g.double(), r, atol=1e-4)


def test_nms_defaults_and_sorting():
    pred = random_predictions(7)
    out = non_max_suppression(pred, EVAL)
    for det in out:
        assert det.shape[1] == 6
        assert len(det) <= 300
        assert (det[:, 4] > 0.001).all()
        assert (det[1:, 4] <= det[:-1, 4]).all()


def test_nms_empty_and_class_filter():
    pred = random_predictions(3)
    pred[0, :, 4] = 0.0  # image 0: no objectness anywhere
    out = non_max_suppression(pred, dataclasses.replace(EVAL, conf_thres=0.1, classes=[2]))
    assert out[0].shape == (0, 6)
    assert len(out[1]) > 0 and (out[1][:, 5] == 2).all()


def test_nms_rejects_bad_shape():
    with pytest.raises(ValueError, match="5 \\+ num_classes"):
        non_max_suppression(torch.zeros(2, 10), EVAL)


def test_box_format_round_trip():
    g = torch.Generator().manual_seed(0)
    xyxy = torch.rand(50, 2, generator=g) * 100
    xyxy = torch.cat((xyxy, xyxy + torch.rand(50, 2, generator=g) * 50 + 1), 1)
    assert torch.allclose(xywh_to_xyxy(xyxy_to_xywh(xyxy)), xyxy, atol=1e-5)


def letterbox_meta(h0: int, w0: int, size: int) -> dict:
    """Forward letterbox geometry following the data pipeline's meta convention."""
    gain = min(size / h0, size / w0)
    new_w, new_h = round(w0 * gain), round(h0 * gain)
    ratio = (new_w / w0, new_h / h0)
    pad = ((size - new_w) / 2, (size - new_h) / 2)
    return {"ratio": ratio, "pad": pad, "orig_shape": (h0, w0)}


@pytest.mark.parametrize("shape", [(480, 640), (640, 480), (375, 500), (1080, 1920), (37, 91)])
def test_letterbox_inverse_round_trip(shape):
    h0, w0 = shape
    meta = letterbox_meta(h0, w0, 640)
    g = torch.Generator().manual_seed(h0 * w0)
    x1y1 = torch.rand(40, 2, generator=g) * torch.tensor([w0, h0]) * 0.8
    wh = torch.rand(40, 2, generator=g) * torch.tensor([w0, h0]) * 0.2
    boxes = torch.cat((x1y1, x1y1 + wh), 1)
    inp = boxes_to_input(boxes, meta["ratio"], meta["pad"])
    # Input-frame boxes lie inside the letterboxed canvas, offset by the padding.
    assert (inp[:, 0] >= meta["pad"][0] - 1e-4).all() and (inp[:, 2] <= 640 + 1e-4).all()
    back = boxes_to_original(inp, meta["ratio"], meta["pad"], meta["orig_shape"])
    assert torch.allclose(back, boxes, atol=1e-3, rtol=0)
    back64 = boxes_to_original(boxes_to_input(boxes.double(), **_geom(meta)), **_geom(meta))
    assert torch.allclose(back64, boxes.double(), atol=1e-9, rtol=0)


def _geom(meta: dict) -> dict:
    return {"ratio": meta["ratio"], "pad": meta["pad"]}


def test_boxes_to_original_clips_to_image():
    meta = letterbox_meta(100, 200, 64)
    boxes = torch.tensor([[-5.0, -5.0, 70.0, 70.0]])
    out = boxes_to_original(boxes, meta["ratio"], meta["pad"], meta["orig_shape"])
    assert out.tolist() == [[0.0, 0.0, 200.0, 100.0]]
    assert clip_boxes(torch.tensor([[-1.0, 2.0, 300.0, 50.0]]), (40, 100)).tolist() == [
        [0.0, 2.0, 100.0, 40.0]
    ]


def test_detections_and_targets_to_metric_format():
    meta = letterbox_meta(320, 640, 640)
    meta["boxes"] = [[10.0, 20.0, 50.0, 60.0]]
    meta["labels"] = [3]
    box_in = boxes_to_input(torch.tensor(meta["boxes"]), meta["ratio"], meta["pad"])
    det = torch.cat((box_in, torch.tensor([[0.9, 3.0]])), 1)
    (pred,) = detections_to_original([det], [meta])
    assert torch.allclose(pred["boxes"], torch.tensor(meta["boxes"]), atol=1e-4)
    assert pred["labels"].dtype == torch.int64 and pred["labels"].tolist() == [3]
    assert pred["scores"].tolist() == pytest.approx([0.9])
    (tgt,) = targets_from_meta([meta])
    assert tgt["boxes"].shape == (1, 4) and tgt["labels"].tolist() == [3]


def test_the_default_input_size_is_the_training_configs():
    import inspect

    from yoloz.config import compose
    from yoloz.data.datamodule import YoloDataModule

    assert DEFAULT_IMG_SIZE == compose("train").img_size == 640
    default = inspect.signature(YoloDataModule).parameters["img_size"].default
    assert default == DEFAULT_IMG_SIZE
    for overlay in ("none", "quickstart_gpu", "study_yolov5", "study_yoloz"):
        assert compose("train", [f"experiment={overlay}"]).img_size == DEFAULT_IMG_SIZE
