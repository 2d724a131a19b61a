"""The export formats and runtime backends: one table each, a row per name with all its rules.

A `Format` row says what an export folder of that format holds and how it is written: the model
file, the backend that runs it by default, the writer, how ``half=true`` works, the int8
quantiser (if any), whether ``dynamic=true`` is offered, whether it is written through an
intermediate ONNX file, and the packages whose versions the metadata records. A `Backend` row
says what runs exports: the formats it runs, the package it imports, the pip extra installing
it and its `~yoloz.export.runtime.RuntimeModel` class. The exporter, the metadata checks, the
runtimes, the export task's hints, the Predictor's path test and the latency benchmark read
these tables, so a new format is one row of each, here or in a plugin::

    from yoloz.export.formats import Backend, Format, register_backend, register_format

    register_format(Format("tsplain", "model.tsplain", "tsplain", writer="mylab.fmt:write"))
    register_backend(Backend("tsplain", ("tsplain",), "torch", "", runtime="mylab.fmt:Runtime"))

A row names its writer, quantiser and runtime class by reference (``"module:attribute"``, or
the object itself), resolved on use (`resolve`): this module is read by command-line checks
before PyTorch is imported and imports nothing of it. Plugin rows come through the doors of
`yoloz.plugins`: the tables import the ``yoloz.plugins`` entry points on their first read, and
a ``plugins: [mylab.fmt]`` module registers its rows when a command imports it. A name
registered twice names both owners (`FORMATS.owner`); an export's ``metadata.yaml`` can only
name a registered row, so reading one imports nothing it names.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from yoloz.errors import ConfigError
from yoloz.plugins import importing
from yoloz.registry import Registry, RegistryError

if TYPE_CHECKING:
    from torch import Tensor, nn

#: ``half=true`` traces the model and its input in fp16 on a CUDA device.
HALF_ON_CUDA = "cuda"
#: ``half=true`` traces in fp32 and the writer stores fp16 weights (any device).
HALF_WEIGHTS = "weights"
#: ``half=true`` is not offered.
HALF_NONE = "none"
HALF_RULES = (HALF_ON_CUDA, HALF_WEIGHTS, HALF_NONE)

#: The intermediate ONNX file of the formats written through ONNX (removed after writing).
INTERMEDIATE_ONNX = "model.onnx"
#: The owner of yoloz's own rows.
BUILTIN_OWNER = "yoloz.export.formats"

#: A writer, quantiser or runtime class: ``"module:attribute"`` or the object itself.
Reference = str | Callable[..., Any]


def resolve(reference: Reference, what: str) -> Any:
    """The object a row refers to, imported on use.

    Args:
        reference: ``"package.module:attribute"`` (``attribute`` may be dotted) or the object.
        what: What it is, for the error (``writer of format 'onnx'``).

    Returns:
        The object.

    Raises:
        ConfigError: In one line naming the reference, if it is malformed, its module fails to
            import or lacks the attribute.
    """
    if not isinstance(reference, str):
        return reference
    module_name, colon, attribute = reference.partition(":")
    if not colon or not module_name or not attribute:
        raise ConfigError(f"{what} {reference!r}: not a 'module:attribute' reference")
    try:
        found: Any = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - any failure of the named module is one line
        cause = " ".join(str(exc).split())
        raise ConfigError(
            f"{what} {reference!r} does not resolve: {type(exc).__name__}: {cause}"
        ) from None
    for part in attribute.split("."):
        if not hasattr(found, part):
            raise ConfigError(
                f"{what} {reference!r} does not resolve: {module_name} has no attribute "
                f"{attribute!r}"
            )
        found = getattr(found, part)
    return found


def _module_of(reference: Reference) -> str:
    """The module a reference lives in (``mylab.fmt`` for ``"mylab.fmt:write"``)."""
    if isinstance(reference, str):
        return reference.partition(":")[0] or "?"
    return str(getattr(reference, "__module__", None) or "?")


@dataclass(frozen=True)
class WriteRequest:
    """What a format's writer is given: one signature for every format.

    Attributes:
        format: The format's row.
        model: The fused eval-mode detector without gradients, mapping float ``[B, 3, H, W]``
            in 0..1 to decoded ``[B, N, 5 + nc]`` (``[B, max_det, 6]`` with in-graph NMS), on
            the export device, in fp16 when ``half`` and the row's ``half`` is `HALF_ON_CUDA`.
        example: An input of the export shape ``[B, 3, H, W]`` and dtype, on that device.
        path: The model file to write (``<folder>/<row.model_file>``).
        dynamic: Batch, height and width symbolic.
        half: fp16 asked for (see the row's ``half`` rule).
        simplify: Simplify the ONNX graph (onnxslim), for the formats written through ONNX.
        calibration: int8 calibration inputs, each float ``[1, 3, H, W]``; None without int8.
        onnx_path: Where to write the intermediate ONNX file (rows with ``via_onnx``; the
            exporter removes it after writing), else None.
    """

    format: Format
    model: nn.Module
    example: Tensor
    path: Path
    dynamic: bool
    half: bool
    simplify: bool
    calibration: Sequence[Tensor] | None = None
    onnx_path: Path | None = None

    @property
    def int8(self) -> bool:
        """Static int8 quantisation asked for."""
        return self.calibration is not None

    def quantize(self, source: Path, target: Path) -> dict[str, Any]:
        """Runs the row's int8 quantiser on an ONNX file with the calibration images.

        Args:
            source: The float ONNX file.
            target: The quantised model file to write (may be ``source``).

        Returns:
            The calibration's record for the metadata.

        Raises:
            ConfigError: Without calibration images, or if the row has no quantiser.
        """
        if self.calibration is None or self.format.quantizer is None:
            raise ConfigError(f"format={self.format.name}: int8 was not asked for or offered")
        quantizer = resolve(self.format.quantizer, f"int8 quantiser of format {self.format.name!r}")
        return dict(quantizer(source, target, self.calibration))


#: A format's writer: writes ``request.path``; returns the int8 calibration record, or None.
Writer = Callable[[WriteRequest], Mapping[str, Any] | None]


@dataclass(frozen=True)
class Format:
    """One export format and its rules.

    Attributes:
        name: The ``format=`` value.
        model_file: The model file's name in the export folder (its suffix marks an export).
        backend: The runtime backend that runs it when none is named.
        writer: The `Writer` (a `Reference`).
        half: How ``half=true`` works: `HALF_ON_CUDA`, `HALF_WEIGHTS` or `HALF_NONE`.
        quantizer: The int8 quantiser ``(onnx source, target, images) -> record`` (a
            `Reference`), or None: ``int8=true`` is not offered.
        dynamic: ``dynamic=true`` (symbolic batch, height and width) is offered; without it
            the default is a fixed shape.
        via_onnx: Written through an intermediate ONNX file (`INTERMEDIATE_ONNX`), which the
            writer gets as ``request.onnx_path``.
        packages: Python packages whose versions the metadata records.
    """

    name: str
    model_file: str
    backend: str
    writer: Reference
    half: str = HALF_NONE
    quantizer: Reference | None = None
    dynamic: bool = True
    via_onnx: bool = False
    packages: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.half not in HALF_RULES:
            raise ConfigError(
                f"format {self.name!r}: half={self.half!r}; one of {', '.join(HALF_RULES)}"
            )
        if "." not in self.model_file:
            raise ConfigError(
                f"format {self.name!r}: model_file {self.model_file!r} needs a suffix"
            )

    @property
    def int8(self) -> bool:
        """Static int8 quantisation is offered (``int8=true``)."""
        return self.quantizer is not None

    @property
    def half_needs_cuda(self) -> bool:
        """fp16 (``half=true``) is traced on a CUDA device."""
        return self.half == HALF_ON_CUDA

    @property
    def suffix(self) -> str:
        """The model file's suffix (``.onnx``)."""
        return "." + self.model_file.rsplit(".", 1)[1]

    @property
    def extra(self) -> str:
        """The pip extra of yoloz installing its default backend (that row's ``extra``)."""
        backend = BACKENDS.get(self.backend)
        return backend.extra if backend is not None else ""

    def write(self, request: WriteRequest) -> dict[str, Any] | None:
        """Writes an export with the row's writer.

        Returns:
            The int8 calibration's record, or None.

        Raises:
            ConfigError: If the writer does not resolve, or for what the writer raises.
        """
        writer = resolve(self.writer, f"writer of format {self.name!r}")
        record = writer(request)
        return None if record is None else dict(record)


@dataclass(frozen=True)
class Backend:
    """One runtime backend.

    Attributes:
        name: The ``backend=`` value.
        formats: The formats it runs, its own first.
        package: The module it imports.
        extra: The pip extra of yoloz that installs that module (empty: not one of yoloz's
            extras; the vendor's wheels).
        runtime: Its `~yoloz.export.runtime.RuntimeModel` subclass (a `Reference`).
    """

    name: str
    formats: tuple[str, ...]
    package: str
    extra: str
    runtime: Reference

    def runtime_class(self) -> type:
        """The runtime class, imported on use.

        Raises:
            ConfigError: If the reference does not resolve or is not a class.
        """
        found = resolve(self.runtime, f"runtime of backend {self.name!r}")
        if not isinstance(found, type):
            raise ConfigError(f"runtime of backend {self.name!r} {self.runtime!r}: not a class")
        return found


Row = TypeVar("Row", Format, Backend)


class Table(Mapping[str, Row], Generic[Row]):
    """Rows by name, in their order, each with its owner: a `yoloz.registry.Registry` of rows.

    Reading a table imports the ``yoloz.plugins`` entry points first
    (`yoloz.plugins.load_entry_points`, once per process), so their rows are in it wherever it
    is read; an unknown name is a `yoloz.registry.RegistryError` (a ``KeyError``) naming the
    close matches, a name added twice names both owners.

    Args:
        kind: What a row is, for errors (``export format``).
        rows: yoloz's own rows (owned by `BUILTIN_OWNER`).
    """

    def __init__(self, kind: str, rows: Iterable[Row]) -> None:
        self.kind = kind
        #: The rows' registry (the table reads and adds through it).
        self.registry = Registry(kind, BUILTIN_OWNER)
        for row in rows:
            self.registry.add(row.name, row, BUILTIN_OWNER)

    def __getitem__(self, name: str) -> Row:
        return self.registry.get(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self.registry.in_order())

    def __len__(self) -> int:
        return len(self.registry)

    def __repr__(self) -> str:
        return f"Table({self.kind!r}, {list(self)})"

    def owner(self, name: str) -> str:
        """The module that registered ``name``: a plugin module, or `BUILTIN_OWNER`."""
        return self.registry.owner(name)

    def add(self, row: Row, owner: str) -> Row:
        """Adds ``row`` owned by ``owner``.

        Raises:
            RegistryError: If its name is registered already (naming both owners).
        """
        return self.registry.add(row.name, row, owner)


def _owner(reference: Reference) -> str:
    """Who registers a row: the plugin being imported, else the module its reference names."""
    return importing() or _module_of(reference)


FORMATS: Table[Format] = Table(
    "export format",
    (
        Format(
            "onnx",
            "model.onnx",
            "onnxruntime",
            writer="yoloz.export.writers:write_onnx",
            half=HALF_ON_CUDA,
            quantizer="yoloz.export.quantize:quantize_onnx",
            packages=("onnx", "onnxruntime"),
        ),
        Format(
            "torchscript",
            "model.torchscript",
            "torchscript",
            writer="yoloz.export.writers:write_torchscript",
            half=HALF_ON_CUDA,
        ),
        Format(
            "openvino",
            "model.xml",
            "openvino",
            writer="yoloz.export.writers:write_openvino",
            half=HALF_WEIGHTS,
            quantizer="yoloz.export.quantize:quantize_openvino",
            via_onnx=True,
            packages=("onnx", "openvino"),
        ),
        Format(
            "tensorrt",
            "model.engine",
            "tensorrt",
            writer="yoloz.export.writers:write_tensorrt",
            half=HALF_ON_CUDA,
            via_onnx=True,
            packages=("tensorrt",),
        ),
    ),
)
BACKENDS: Table[Backend] = Table(
    "runtime backend",
    (
        Backend(
            "onnxruntime", ("onnx",), "onnxruntime", "onnx", "yoloz.export.runtime:OnnxRuntimeModel"
        ),
        Backend(
            "openvino",
            ("openvino", "onnx"),
            "openvino",
            "openvino",
            "yoloz.export.runtime:OpenVinoModel",
        ),
        Backend(
            "torchscript", ("torchscript",), "torch", "", "yoloz.export.runtime:TorchScriptModel"
        ),
        Backend("tensorrt", ("tensorrt",), "tensorrt", "", "yoloz.export.runtime:TensorRtModel"),
    ),
)
#: The backend name of eager PyTorch (a checkpoint), which no export table row stands for.
TORCH_BACKEND = "torch"


def register_format(row: Format) -> Format:
    """Registers an export format (a plugin's ``format=`` value).

    Its backend may be registered before or after it (`register_backend`); a backend that
    runs it must exist when it is exported.

    Returns:
        ``row``.

    Raises:
        RegistryError: If the name is taken (naming both owners), or another format writes a
            model file of the same suffix (an export's path would be ambiguous).
    """
    owner = _owner(row.writer)
    for other in FORMATS.values():
        if other.name != row.name and other.suffix == row.suffix:
            raise RegistryError(
                f"export format {row.name!r} of {owner} writes {row.model_file}; *{row.suffix} "
                f"is format {other.name!r}'s, registered by {FORMATS.owner(other.name)}"
            )
    return FORMATS.add(row, owner)


def register_backend(row: Backend) -> Backend:
    """Registers a runtime backend (a plugin's ``backend=`` value).

    Returns:
        ``row``.

    Raises:
        RegistryError: If the name is taken (naming both owners) or is ``torch``.
    """
    owner = _owner(row.runtime)
    if row.name == TORCH_BACKEND:
        raise RegistryError(f"runtime backend 'torch' of {owner}: the name is eager PyTorch's")
    return BACKENDS.add(row, owner)


def get_format(name: str) -> Format:
    """The row of ``format=name`` (case-insensitive).

    Raises:
        ConfigError: For an unknown format, listing every registered one (plugins' included).
    """
    key = str(name).lower()
    if key not in FORMATS:
        raise ConfigError(f"unknown format {key!r}; one of {', '.join(FORMATS)}")
    return FORMATS[key]


def plugin_of(format_name: str) -> str | None:
    """The plugin module that registered a format, or None for yoloz's own (or unknown)."""
    if format_name not in FORMATS:
        return None
    owner = FORMATS.owner(format_name)
    return None if owner == BUILTIN_OWNER else owner


def all_backends() -> tuple[str, ...]:
    """Every ``backend=`` value of the commands: ``torch`` (a checkpoint), then the runtimes."""
    return (TORCH_BACKEND, *BACKENDS)


def model_suffixes() -> frozenset[str]:
    """The model files' suffixes, by which a path is recognised as an export."""
    return frozenset(row.suffix for row in FORMATS.values())
