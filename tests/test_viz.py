import numpy as np
import torch

from yoloz.classes import CONE_CLASSES
from yoloz.detections import Detections
from yoloz.viz import (
    CONE_COLORS,
    MISS_COLOR,
    class_colors,
    draw_box,
    draw_detections,
    line_width_for,
    palette_color,
    to_bgr,
    to_hex,
)

CONE_NAMES = list(CONE_CLASSES)


def test_one_cone_table_for_every_spelling():
    assert list(CONE_COLORS) == CONE_NAMES
    spellings = (
        ["yellow_cone", "Blue Cone", "orange-cone", "large_orange_cone"],
        ["Yellow", "blue", "Orange", "large orange"],
        ["yellow", "blue", "orange", "big_orange"],
    )
    for names in spellings:
        assert class_colors(names) == [CONE_COLORS[n] for n in CONE_NAMES]
    assert len(set(CONE_COLORS.values())) == 4 and MISS_COLOR not in CONE_COLORS.values()
    assert class_colors(["car", "yellow"]) == [palette_color(0), palette_color(1)]
    assert len({palette_color(i) for i in range(20)}) == 20


def test_conversions():
    assert to_bgr((1, 2, 3)) == (3, 2, 1)
    assert to_hex((255, 0, 16)) == "#ff0010"
    assert line_width_for((100, 300)) == 1 and line_width_for((1080, 1920)) == 4


def test_plots_use_the_same_palette():
    from yoloz.callbacks import plots

    assert plots._colours(CONE_NAMES) == [to_hex(CONE_COLORS[n]) for n in CONE_NAMES]
    assert plots._colours(["car", "person"]) == [to_hex(palette_color(i)) for i in range(2)]


def test_rgb_and_bgr_drawing_agree():
    rgb = np.full((60, 80, 3), 128, np.uint8)
    rows = torch.tensor([[5.0, 5.0, 40.0, 30.0, 0.9, 1.0], [30.0, 20.0, 70.0, 55.0, 0.5, 0.0]])
    drawn_rgb = draw_detections(rgb, rows, CONE_NAMES)
    drawn_bgr = draw_detections(np.ascontiguousarray(rgb[:, :, ::-1]), rows, CONE_NAMES, bgr=True)
    assert np.array_equal(drawn_rgb, drawn_bgr[:, :, ::-1])
    assert not np.array_equal(drawn_rgb, rgb)  # a copy was drawn on
    assert (rgb == 128).all()
    blue = np.all(drawn_rgb == CONE_COLORS["blue"], axis=-1)
    assert blue[5, 5:40].any()  # the top edge of box 0 (class 1) is blue in RGB


def test_draw_detections_takes_detections():
    img = np.zeros((40, 40, 3), np.uint8)
    det = Detections(
        boxes=torch.tensor([[2.0, 2.0, 20.0, 30.0]]),
        scores=torch.tensor([0.8]),
        labels=torch.tensor([3]),
        names=["large_orange"],
        orig_shape=(40, 40),
    )
    rows = det.to_tensor()
    assert np.array_equal(
        draw_detections(img, det, CONE_NAMES), draw_detections(img, rows, CONE_NAMES)
    )
    assert np.array_equal(
        draw_detections(img, rows[:0], CONE_NAMES), img
    )  # nothing to draw: a plain copy


def test_draw_box_in_place_with_label():
    img = np.zeros((50, 50, 3), np.uint8)
    draw_box(img, (10, 20, 40, 45), MISS_COLOR, "x", 3, bgr=True)
    assert np.all(img[25:40, 9:12] == (0, 0, 255), axis=-1).any()  # red in BGR: left edge
    assert img[5:20, 10:30].any()  # the label tag sits above the box
