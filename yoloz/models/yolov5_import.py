"""Importing official YOLOv5 v6/v7 checkpoints (``yolov5s.pt``) as yoloz detectors.

A YOLOv5 ``.pt`` file pickles the whole model: ultralytics classes (``models.yolo.Model`` or
``DetectionModel``, ``models.common.Conv/C3/SPPF``, ``models.yolo.Detect``) and ``torch.nn``
modules. It is read with `yoloz.checkpoint.inert_load`, which maps those classes to inert
stand-ins that only hold state, so none of their code is imported or run; any other global
(``os.system``, ...) is refused.

The weights are then placed on the matching yoloz preset (``yolov5_n`` .. ``yolov5_x``, the
same layers with the same parameter counts). YOLOv5 numbers its layers ``model.0`` ..
``model.24``; `YOLOV5_LAYERS` names our module for each layer with weights::

    YOLOv5 layer   0    1-2    3-4    5-6    7-9        10         13            14
    yoloz module   stem p2.0-1 p3.0-1 p4.0-1 p5.0-2     lateral.p5 top_down.p4   lateral.p4
    YOLOv5 layer   17           18       20            21       23            24
    yoloz module   top_down.p3  down.p4  bottom_up.p4  down.p5  bottom_up.p5  head

(11, 12, 15, 16, 19, 22 are upsampling and concatenation, without weights.) Within a layer the
tensors are paired in definition order and their shapes checked. YOLOv5 keeps anchors in grid
units (pixels / stride) in ``model.24.anchors``; they are converted to pixels. The class names
(``model.names``, a list or an index-to-name dict) are kept: `import_yolov5` puts them on the
detector's ``class_names``.

`is_yolov5_checkpoint` tells a YOLOv5 file apart without unpickling anything: it reads the
names of the classes the archive's pickle refers to (its opcodes, not its objects), so a
command given ``yolov5s.pt`` where it expects a yoloz checkpoint can say what the file is.
"""

from __future__ import annotations

import logging
import pickletools
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from yoloz.checkpoint import InertObject, inert_load
from yoloz.errors import CheckpointError
from yoloz.models.builder import build_model
from yoloz.models.detector import Detector

log = logging.getLogger(__name__)

#: Module prefixes of the classes a YOLOv5 checkpoint pickles (repository and pip package;
#: numpy for the ``best_fitness`` scalar and pathlib for paths in ``opt`` of unstripped runs).
#: All of them become inert stand-ins.
YOLOV5_MODULES = ("models", "utils", "yolov5.models", "yolov5.utils", "numpy", "pathlib")
#: Our module (prefix of its state names) for each YOLOv5 layer index that has weights.
YOLOV5_LAYERS: dict[int, str] = {
    0: "backbone.stem",
    1: "backbone.stages.p2.0",
    2: "backbone.stages.p2.1",
    3: "backbone.stages.p3.0",
    4: "backbone.stages.p3.1",
    5: "backbone.stages.p4.0",
    6: "backbone.stages.p4.1",
    7: "backbone.stages.p5.0",
    8: "backbone.stages.p5.1",
    9: "backbone.stages.p5.2",
    10: "neck.lateral.p5",
    13: "neck.top_down.p4",
    14: "neck.lateral.p4",
    17: "neck.top_down.p3",
    18: "neck.down.p4",
    20: "neck.bottom_up.p4",
    21: "neck.down.p5",
    23: "neck.bottom_up.p5",
    24: "head",
}
#: Index of YOLOv5's Detect layer in the P3-P5 models.
DETECT_LAYER = 24
#: Stem output channels (``64 * width_multiple``) and C3 repeats of layer 2 of each preset.
PRESETS: dict[int, tuple[str, int]] = {
    16: ("yolov5_n", 1),
    32: ("yolov5_s", 1),
    48: ("yolov5_m", 2),
    64: ("yolov5_l", 3),
    80: ("yolov5_x", 4),
}
#: Head entries that are not weights (taken from the file's anchors, or constant).
HEAD_CONSTANTS = ("head.anchors", "head.stride")
#: Modules of YOLOv5's model classes (repository layout and pip package): a pickle that refers
#: to a class of one of them is a YOLOv5 checkpoint (`is_yolov5_checkpoint`).
YOLOV5_MODEL_MODULES = (
    "models.yolo",
    "models.common",
    "yolov5.models.yolo",
    "yolov5.models.common",
)


@dataclass
class YoloV5Checkpoint:
    """What an official YOLOv5 checkpoint holds, read without running its code.

    Attributes:
        state: The model's state dict with YOLOv5 names (``model.0.conv.weight``, ...).
        preset: The matching yoloz preset (``yolov5_s``, ...).
        num_classes: Number of classes.
        anchors: ``[L, A, 2]`` anchors in pixels.
        names: Class names by index, when the file has one for every class.
        epoch: The stored epoch (``-1`` for released weights), when present.
        img_size: The training image size (``opt['imgsz']`` of a YOLOv5 run), when present.
    """

    state: dict[str, torch.Tensor]
    preset: str
    num_classes: int
    anchors: torch.Tensor
    names: list[str] = field(default_factory=list)
    epoch: int | None = None
    img_size: int | None = None


def read_yolov5(path: str | Path) -> YoloV5Checkpoint:
    """Reads an official YOLOv5 v6/v7 checkpoint without importing or running ultralytics code.

    Args:
        path: The ``.pt`` file (``{'model': Model, 'ema': ..., 'epoch': ...}``).

    Returns:
        Its weights, preset, class count, anchors (pixels) and class names.

    Raises:
        CheckpointError: If the file is unsafe (any global other than tensor rebuilding and the
            ultralytics/``torch.nn`` classes), unreadable, or not a YOLOv5 P3-P5 detection model
            of a known width.
    """
    path = Path(path)
    ckpt = inert_load(path, YOLOV5_MODULES)
    model = ckpt.get("ema") or ckpt.get("model") if isinstance(ckpt, dict) else ckpt
    if not isinstance(model, InertObject) or "model" not in model.state.get("_modules", {}):
        raise CheckpointError(f"{path}: not a YOLOv5 checkpoint (no 'model' with layers)")
    layers = model.state["_modules"]["model"].state.get("_modules", {})
    state = _state_dict(model)
    detect = layers.get(str(DETECT_LAYER))
    if len(layers) != DETECT_LAYER + 1 or type(detect).__name__ != "Detect":
        raise CheckpointError(
            f"{path}: a YOLOv5 model with {len(layers)} layers; only the P3-P5 detection models "
            "(yolov5n/s/m/l/x, 25 layers ending in Detect) can be imported"
        )
    stem = state.get("model.0.conv.weight")
    if stem is None or int(stem.shape[0]) not in PRESETS:
        raise CheckpointError(f"{path}: stem width not one of YOLOv5 n/s/m/l/x ({sorted(PRESETS)})")
    preset, repeats = PRESETS[int(stem.shape[0])]
    found = len({key.split(".")[3] for key in state if key.startswith("model.2.m.")})
    if found != repeats:
        raise CheckpointError(
            f"{path}: width of {preset} but {found} bottlenecks in layer 2 (expected {repeats})"
        )
    grid_anchors = state[f"model.{DETECT_LAYER}.anchors"].float()
    stride = detect.state.get("stride", getattr(model, "state", {}).get("stride"))
    if not isinstance(stride, torch.Tensor) or stride.numel() != grid_anchors.shape[0]:
        stride = torch.tensor([8.0, 16.0, 32.0])
    anchors = grid_anchors * stride.float().view(-1, 1, 1)
    out_channels = int(state[f"model.{DETECT_LAYER}.m.0.weight"].shape[0])
    num_anchors = int(grid_anchors.shape[1])
    num_classes = out_channels // num_anchors - 5
    if out_channels % num_anchors or num_classes < 1:
        raise CheckpointError(
            f"{path}: Detect has {out_channels} outputs for {num_anchors} anchors"
        )
    info = ckpt if isinstance(ckpt, dict) else {}
    names = class_names_of(model.state.get("names") or info.get("names"), num_classes)
    epoch = info.get("epoch")
    opt = info.get("opt")
    img_size = opt.get("imgsz") if isinstance(opt, dict) else None
    return YoloV5Checkpoint(
        state=state,
        preset=preset,
        num_classes=num_classes,
        anchors=anchors,
        names=names,
        epoch=epoch if isinstance(epoch, int) else None,
        img_size=img_size if isinstance(img_size, int) and img_size > 0 else None,
    )


def class_names_of(names: object, num_classes: int) -> list[str]:
    """YOLOv5's ``names`` (a list, or a dict from class index to name) as a list by index.

    Returns:
        One name per class, or an empty list when ``names`` does not name every class.
    """
    if isinstance(names, Mapping):
        try:
            by_index = {int(key): value for key, value in names.items()}
        except (TypeError, ValueError):
            return []
        names = [by_index.get(index) for index in range(num_classes)]
    if not isinstance(names, list | tuple) or len(names) != num_classes:
        return []
    if any(not isinstance(name, str | int) for name in names):
        return []
    return [str(name) for name in names]


def import_yolov5(path: str | Path) -> Detector:
    """Builds the yoloz detector of an official YOLOv5 v6/v7 checkpoint, with its weights.

    The preset (n/s/m/l/x) comes from the channel widths, the class count from the Detect
    convolutions, the anchors from the file (converted to pixels), the class names from the
    file's ``names`` (on the detector's ``class_names``; ``"0"``, ``"1"``, ... when the file
    has none). Eval-mode outputs equal those of the YOLOv5 model.

    Example::

        model = yoloz.models.import_yolov5("yolov5s.pt")   # yolov5_s, 80 classes
        predictor = yoloz.Predictor(model, class_names=model.class_names)

    `yoloz.loading.convert_yolov5` writes the same model as a yoloz checkpoint, for the
    commands.

    Raises:
        CheckpointError: See `read_yolov5`; also if a tensor's shape does not fit the preset.
    """
    return yolov5_detector(read_yolov5(path), path)


def yolov5_detector(source: YoloV5Checkpoint, path: str | Path = "checkpoint") -> Detector:
    """The yoloz detector of what `read_yolov5` read, in eval mode (see `import_yolov5`).

    Raises:
        CheckpointError: If a tensor's shape does not fit the preset.
    """
    model = build_model(source.preset, source.num_classes)
    model.load_state_dict(yolov5_to_yoloz(source.state, model, path))
    model.set_anchors(source.anchors)
    model.class_names = source.names or [str(i) for i in range(source.num_classes)]
    model.eval()
    log.info(
        "imported %s: %s, %d classes, %d tensors",
        path,
        source.preset,
        source.num_classes,
        len(source.state),
    )
    return model


def is_yolov5_checkpoint(path: str | Path) -> bool:
    """Whether a file is a YOLOv5 checkpoint, told without unpickling anything.

    The pickle of a torch zip archive (``<archive>/data.pkl``) is read as opcodes only
    (``pickletools.genops``): no object is built and no class looked up. The file is YOLOv5's
    when the pickle refers to a class of `YOLOV5_MODEL_MODULES` (``models.yolo.DetectionModel``,
    ``models.common.Conv``, ...). Any file that cannot be read that way gives False.
    """
    try:
        with zipfile.ZipFile(Path(path)) as archive:
            pickles = [name for name in archive.namelist() if _is_archive_pickle(name)]
            if not pickles:
                return False
            data = archive.read(pickles[0])
        modules = pickled_modules(data)
    except (OSError, zipfile.BadZipFile, ValueError, KeyError, IndexError, EOFError):
        return False
    return any(module in YOLOV5_MODEL_MODULES for module in modules)


def pickled_modules(data: bytes) -> set[str]:
    """The modules of the globals (classes, functions) a pickle refers to, from its opcodes.

    ``GLOBAL`` and ``INST`` name module and class in their argument (protocols 0-3, torch's
    2); ``STACK_GLOBAL`` (protocol 4+) takes them from the two strings pushed before it.

    Raises:
        ValueError: If ``data`` is not a well-formed pickle.
    """
    modules: set[str] = set()
    strings: list[str] = []
    for opcode, arg, _ in pickletools.genops(data):
        if opcode.name in ("GLOBAL", "INST") and isinstance(arg, str):
            modules.add(arg.split(" ", 1)[0])
        elif opcode.name == "STACK_GLOBAL" and len(strings) >= 2:
            modules.add(strings[-2])
        if isinstance(arg, str):
            strings.append(arg)
    return modules


def _is_archive_pickle(name: str) -> bool:
    """Whether a member of a torch zip archive is its object pickle (``<archive>/data.pkl``)."""
    parts = name.split("/")
    return len(parts) == 2 and parts[1] == "data.pkl"


def yolov5_to_yoloz(
    state: Mapping[str, torch.Tensor], model: Detector, path: str | Path = "checkpoint"
) -> dict[str, torch.Tensor]:
    """Renames a YOLOv5 state dict to ``model``'s names (see the module docstring).

    Args:
        state: YOLOv5 names (``model.<layer>.<...>``) to tensors.
        model: The yoloz preset the weights belong to.
        path: For messages.

    Returns:
        A complete state dict for ``model`` (its own anchors and strides for the constants).

    Raises:
        CheckpointError: If a layer's tensor count or any shape differs.
    """
    ours = model.state_dict()
    mapped: dict[str, torch.Tensor] = {key: ours[key] for key in HEAD_CONSTANTS if key in ours}
    for index, prefix in YOLOV5_LAYERS.items():
        theirs = [
            (key, value)
            for key, value in state.items()
            if key.startswith(f"model.{index}.") and not key.endswith(".anchors")
        ]
        mine = [key for key in ours if key.startswith(prefix + ".") and key not in HEAD_CONSTANTS]
        if len(theirs) != len(mine):
            raise CheckpointError(
                f"{path}: YOLOv5 layer {index} has {len(theirs)} tensors, {prefix} has {len(mine)}"
            )
        for (their_key, value), key in zip(theirs, mine, strict=True):
            if tuple(value.shape) != tuple(ours[key].shape):
                raise CheckpointError(
                    f"{path}: {their_key} {tuple(value.shape)} does not fit {key} "
                    f"{tuple(ours[key].shape)}"
                )
            mapped[key] = value.to(ours[key].dtype)
    missing = sorted(set(ours) - set(mapped))
    if missing:
        raise CheckpointError(f"{path}: no YOLOv5 tensors for {missing[:5]}")
    return mapped


def _state_dict(module: InertObject, prefix: str = "") -> dict[str, torch.Tensor]:
    """The state dict of a pickled ``nn.Module`` stand-in, in ``nn.Module.state_dict`` order."""
    state: dict[str, torch.Tensor] = {}
    attributes = module.state
    for name, value in (attributes.get("_parameters") or {}).items():
        if isinstance(value, torch.Tensor):
            state[prefix + name] = value.detach()
    skipped = attributes.get("_non_persistent_buffers_set") or set()
    for name, value in (attributes.get("_buffers") or {}).items():
        if isinstance(value, torch.Tensor) and name not in skipped:
            state[prefix + name] = value.detach()
    for name, child in (attributes.get("_modules") or {}).items():
        if isinstance(child, InertObject):
            state.update(_state_dict(child, f"{prefix}{name}."))
    return state
