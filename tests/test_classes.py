import pytest

from yoloz.classes import (
    CONE_CLASSES,
    FSOCO_CLASSES,
    STUDY_SUBSET,
    default_class_subset,
    normalise_class_name,
    resolve_class_subset,
)
from yoloz.errors import ConfigError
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


def test_class_subsets():
    assert normalise_class_name("Yellow-Cone") == "yellow"
    assert normalise_class_name("large orange") == "large_orange"
    assert default_class_subset(["yellow", "blue", "orange", "large_orange"]) == ["yellow", "blue"]
    fsoco = ["blue_cone", "yellow_cone", "orange_cone", "large_orange_cone"]
    assert default_class_subset(fsoco) == ["yellow_cone", "blue_cone"]
    assert default_class_subset(["car", "person"]) is None
    assert resolve_class_subset("auto", fsoco) == ["yellow_cone", "blue_cone"]
    assert resolve_class_subset(None, fsoco) is None
    assert resolve_class_subset("none", fsoco) is None
    assert resolve_class_subset(["orange_cone"], fsoco) == ["orange_cone"]
    assert resolve_class_subset("blue_cone", fsoco) == ["blue_cone"]
    with pytest.raises(ConfigError, match=r"\['white'\] are not classes"):
        resolve_class_subset(["white"], fsoco)
