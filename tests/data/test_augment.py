import cv2
import numpy as np
import pytest

from yoloz.data.augment import (
    PAD_VALUE,
    BoxFilter,
    augment_hsv,
    filter_boxes,
    flip_horizontal,
    flip_vertical,
    letterbox,
    mixup,
    random_perspective,
    unletterbox_boxes,
)

RED = (0, 0, 255)


def red_box(img: np.ndarray) -> np.ndarray:
    """Bounding box (x1, y1, x2, y2), pixel-edge convention, of clearly red pixels."""
    mask = (img[:, :, 2] > 150) & (img[:, :, 1] < 100) & (img[:, :, 0] < 100)
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)


@pytest.mark.parametrize(
    ("shape", "target"),
    [((384, 640), 640), ((480, 360), 320), ((100, 100), (256, 128)), ((37, 91), 96)],
)
def test_letterbox_inverse_is_exact(shape, target):
    h0, w0 = shape
    img = np.full((h0, w0, 3), 40, np.uint8)
    x1, y1, x2, y2 = w0 // 4, h0 // 3, w0 // 2, h0 // 2
    img[y1:y2, x1:x2] = RED
    out, ratio, pad = letterbox(img, target)
    th, tw = (target, target) if isinstance(target, int) else target
    assert out.shape == (th, tw, 3)
    box = np.array([[x1, y1, x2, y2]], np.float64)
    mapped = box.copy()
    mapped[:, [0, 2]] = box[:, [0, 2]] * ratio[0] + pad[0]
    mapped[:, [1, 3]] = box[:, [1, 3]] * ratio[1] + pad[1]
    np.testing.assert_allclose(red_box(out), mapped[0], atol=1.0)
    np.testing.assert_allclose(unletterbox_boxes(mapped, ratio, pad), box, atol=1e-9)
    # Padding is grey and sits where pad says.
    if pad[0]:
        assert (out[:, : pad[0]] == PAD_VALUE).all()
    if pad[1]:
        assert (out[: pad[1]] == PAD_VALUE).all()


def test_letterbox_auto_pads_to_stride_only():
    out, ratio, pad = letterbox(np.zeros((384, 600, 3), np.uint8), 640, auto=True, stride=32)
    assert out.shape[:2] == (416, 640) and pad == (0, 3)
    assert ratio == (640 / 600, 410 / 384)


def test_no_scale_up():
    out, ratio, _ = letterbox(np.zeros((100, 50, 3), np.uint8), 320, scale_up=False)
    assert out.shape[:2] == (320, 320) and ratio == (1.0, 1.0)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("rotate", [False, True])
def test_random_perspective_keeps_box_on_the_drawn_pixels(seed, rotate):
    rng = np.random.default_rng(seed)
    img = np.full((400, 400, 3), 90, np.uint8)
    x1, y1 = rng.integers(100, 200, 2)
    x2, y2 = x1 + rng.integers(20, 80), y1 + rng.integers(20, 80)
    img[y1:y2, x1:x2] = RED
    labels = np.array([[3, x1, y1, x2, y2]], np.float32)
    out, kept, counts = random_perspective(
        img,
        labels,
        (320, 320),
        rng,
        BoxFilter(min_side=1, min_area_ratio=0.0),
        degrees=30.0 if rotate else 0.0,
        translate=0.1,
        scale=0.4,
        shear=5.0 if rotate else 0.0,
    )
    assert out.shape == (320, 320, 3) and counts.kept == 1 and kept[0, 0] == 3
    np.testing.assert_allclose(red_box(out), kept[0, 1:], atol=1.5)


def test_perspective_warp_box_hull():
    rng = np.random.default_rng(3)
    img = np.full((300, 300, 3), 90, np.uint8)
    img[120:170, 110:150] = RED
    labels = np.array([[0, 110, 120, 150, 170]], np.float32)
    out, kept, _ = random_perspective(
        img, labels, (300, 300), rng, BoxFilter(), translate=0.0, scale=0.0, perspective=0.0008
    )
    np.testing.assert_allclose(red_box(out), kept[0, 1:], atol=1.5)


def test_filter_counts_each_reason():
    unclipped = np.array(
        [
            [10, 10, 30, 40],  # kept
            [-50, 10, -5, 40],  # outside
            [10, 10, 10.5, 40],  # narrower than 1 px
            [-95, 10, 5, 40],  # 5 % visible
            [0, 0, 200, 2.5],  # aspect 80 ...
            [0, 0, 290, 2.5],  # ... and 116
        ],
        np.float32,
    )
    clipped = unclipped.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, 300)
    keep, counts = filter_boxes(unclipped, clipped, BoxFilter())
    assert keep.tolist() == [True, False, False, False, True, False]
    assert (counts.kept, counts.outside, counts.small_side) == (2, 1, 1)
    assert (counts.small_area_ratio, counts.aspect) == (1, 1)


def yolov5_box_candidates(unclipped: np.ndarray, clipped: np.ndarray) -> np.ndarray:
    """YOLOv5 v7's box_candidates rule (wh_thr 2, ar_thr 100, area_thr 0.1, eps 1e-16) written
    from its definition: box1 is the box before clipping, box2 after."""
    eps = 1e-16
    w1, h1 = unclipped[:, 2] - unclipped[:, 0], unclipped[:, 3] - unclipped[:, 1]
    w2, h2 = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    ar = np.maximum(w2 / (h2 + eps), h2 / (w2 + eps))
    return (w2 > 2) & (h2 > 2) & (w2 * h2 / (w1 * h1 + eps) > 0.1) & (ar < 100)


@pytest.mark.parametrize("seed", range(5))
def test_default_filter_is_yolov5_box_candidates(seed):
    rng = np.random.default_rng(seed)
    n = 4000
    xy = rng.uniform(-40, 300, (n, 2))
    # sizes around the thresholds, with exact 2 px sides, exact 0.1 areas and exact aspects
    wh = np.exp(rng.uniform(np.log(0.5), np.log(120), (n, 2)))
    wh[: n // 8, 0] = 2.0
    wh[n // 8 : n // 4, 1] = 2.0
    wh[n // 4 : n // 3] = [[250.0, 2.5]]
    unclipped = np.concatenate([xy, xy + wh], 1)
    clipped = unclipped.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, 256)
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, 256)
    # boxes cut to exactly 10 % of their area
    cut = slice(n // 3, n // 3 + 50)
    unclipped[cut] = [[-90.0, 10.0, 10.0, 50.0]]
    clipped[cut] = [[0.0, 10.0, 10.0, 50.0]]
    keep, counts = filter_boxes(unclipped, clipped, BoxFilter())
    expected = yolov5_box_candidates(unclipped, clipped)
    np.testing.assert_array_equal(keep, expected)
    assert counts.kept == int(expected.sum()) and 0 < counts.kept < n


def test_hsv_zero_gain_is_identity_and_gain_changes_values():
    img = np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    same = augment_hsv(img.copy(), np.random.default_rng(0), 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(same, img)
    changed = augment_hsv(img.copy(), np.random.default_rng(0), 0.015, 0.7, 0.4)
    assert not np.array_equal(changed, img)


def yolov5_hsv_reference(
    img: np.ndarray, rng: np.random.Generator, gains: tuple[float, float, float]
) -> np.ndarray:
    """YOLOv5's HSV jitter written out per pixel: every channel is multiplied by its gain."""
    r = rng.uniform(-1, 1, 3) * np.asarray(gains) + 1
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.float64)
    hsv[..., 0] = (hsv[..., 0] * r[0]) % 180
    hsv[..., 1] = np.clip(hsv[..., 1] * r[1], 0, 255)
    hsv[..., 2] = np.clip(hsv[..., 2] * r[2], 0, 255)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)


@pytest.mark.parametrize("seed", [0, 2, 3, 4, 11])
@pytest.mark.parametrize(
    "gains", [(0.015, 0.7, 0.4), (0.5, 0.0, 0.0), (0.9, 0.3, 0.9), (0.0, 0.7, 0.0)]
)
def test_hsv_matches_yolov5_multiplicative_hue(seed, gains):
    img = np.random.default_rng(100 + seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    ours_rng, ref_rng = np.random.default_rng(seed), np.random.default_rng(seed)
    out = augment_hsv(img.copy(), ours_rng, *gains)
    np.testing.assert_array_equal(out, yolov5_hsv_reference(img, ref_rng, gains))
    # Same number of draws: the rest of the pipeline's random stream is unchanged.
    assert ours_rng.random() == ref_rng.random()


def test_hsv_hue_gain_scales_hue_and_keeps_red():
    """Hue 0 (pure red) is a fixed point of a hue gain; an additive shift would move it."""
    img = np.zeros((8, 8, 3), np.uint8)
    img[:4] = RED
    img[4:] = (255, 0, 0)  # blue: OpenCV hue 120
    for seed in range(5):
        rng = np.random.default_rng(seed)
        gain = np.random.default_rng(seed).uniform(-1, 1, 3)[0] * 0.5 + 1
        hue = cv2.cvtColor(augment_hsv(img.copy(), rng, 0.5, 0.0, 0.0), cv2.COLOR_BGR2HSV)[..., 0]
        assert (hue[:4] == 0).all()
        assert abs(int(hue[4, 0]) - (120 * gain) % 180) <= 1


def test_flips_move_boxes_with_pixels():
    img = np.full((60, 80, 3), 90, np.uint8)
    img[10:20, 5:25] = RED
    labels = np.array([[1, 5, 10, 25, 20]], np.float32)
    out, flipped = flip_horizontal(img, labels)
    np.testing.assert_allclose(red_box(out), flipped[0, 1:])
    out, flipped = flip_vertical(img, labels)
    np.testing.assert_allclose(red_box(out), flipped[0, 1:])
    assert cv2.countNonZero(out[:, :, 0]) == 60 * 80 - 200


def test_mixup_blends_images_and_keeps_both_label_sets():
    a, b = np.full((8, 8, 3), 200, np.uint8), np.full((8, 8, 3), 100, np.uint8)
    la, lb = np.ones((2, 5), np.float32), np.zeros((3, 5), np.float32)
    out, labels = mixup(a, la, b, lb, np.random.default_rng(0))
    assert 130 < out.mean() < 170 and len(labels) == 5
