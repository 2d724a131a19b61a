from yoloz.classes import (
    CONE_CLASSES,
    FSOCO_CLASSES,
    STUDY_SUBSET,
    normalise_class_name,
)
from yoloz.evaluate import default_class_subset
from yoloz.viz import CONE_COLORS


def test_cone_classes_in_class_id_order_with_the_study_subset():
    assert CONE_CLASSES == ("yellow", "blue", "orange", "large_orange")
    assert STUDY_SUBSET == ("yellow", "blue") and set(STUDY_SUBSET) <= set(CONE_CLASSES)
    assert default_class_subset(CONE_CLASSES) == list(STUDY_SUBSET)


def test_fsoco_titles_map_to_the_class_ids_of_their_names():
    assert FSOCO_CLASSES == {
        "yellow_cone": 0,
        "blue_cone": 1,
        "orange_cone": 2,
        "large_orange_cone": 3,
    }
    for title, index in FSOCO_CLASSES.items():
        assert normalise_class_name(title) == CONE_CLASSES[index]


def test_every_cone_class_has_its_colour():
    assert list(CONE_COLORS) == list(CONE_CLASSES)
    assert normalise_class_name("Big Orange") == "large_orange"
