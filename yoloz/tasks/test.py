"""The test task: a checkpoint on a test split, with results.json, predictions and plots.

`run_test` is shared by the training task (after fit, on ``best.ckpt``) and `evaluate`, which is
what ``yoloz-test`` runs: both write the same ``results.json``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import yaml
from omegaconf import DictConfig, OmegaConf

from yoloz.callbacks import LatencyCallback, SizeBinnedMAPCallback, TestBatchPlot
from yoloz.callbacks.progress import add_default_progress_bar
from yoloz.checkpoint import to_plain
from yoloz.classes import CONE_CLASSES, default_class_subset, resolve_class_subset
from yoloz.config import required
from yoloz.errors import ConfigError
from yoloz.export.formats import BACKENDS
from yoloz.export.runtime import RuntimeModule, is_runtime, load_runtime
from yoloz.loading import load_module
from yoloz.metrics.keys import METRIC_KEYS
from yoloz.models import check_img_size, model_summary
from yoloz.outputs import METRICS_FILE, PREDICTIONS_FILE, RESULTS_FILE, to_plain_json
from yoloz.provenance import provenance
from yoloz.registry import CALLBACKS
from yoloz.settings import (
    DETECT,
    EVAL,
    NMSSettings,
    latency_settings,
    slice_options,
    unit_interval,
)
from yoloz.tasks.build import build_datamodule, instantiate_group, trainer_kwargs

log = logging.getLogger(__name__)


RUN_CONFIG = "config.yaml"


def default_test_callbacks(
    module: Any,
    out_dir: str | os.PathLike | None = None,
    metrics: Sequence[str] | None = None,
    latency: LatencyCallback | None = None,
) -> list[Any]:
    """The after-fit test's callbacks: size-binned mAP, batch-1 latency and the batch plots.

    ``yoloz-train`` tests its best checkpoint with these (``yoloz-test`` composes its own from
    ``conf/test_callbacks/``): the mAP callback (the study's class subset, yellow and blue,
    when the dataset has both; plots in ``out_dir``; ``metrics`` the registered metrics it runs
    beside its own), ``latency`` (default `~yoloz.callbacks.LatencyCallback`) and, with
    ``out_dir``, `~yoloz.callbacks.TestBatchPlot`'s ``val_batch*_labels.jpg`` / ``_pred.jpg``.
    """
    subset = default_class_subset(list(module.hparams.class_names))
    map_callback = SizeBinnedMAPCallback(class_subset=subset, plot_dir=out_dir, metrics=metrics)
    callbacks = [map_callback, latency or LatencyCallback()]
    if out_dir is not None:
        callbacks.append(TestBatchPlot(out_dir))
    return callbacks


def run_test(
    module: Any,
    datamodule: Any,
    trainer_cfg: Any,
    out_dir: str | os.PathLike,
    config: Mapping[str, Any] | None = None,
    callbacks: Sequence[Any] | None = None,
    loggers: Sequence[Any] | bool = False,
    training_config: Mapping[str, Any] | None = None,
    metrics: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Tests ``module`` on the test split and writes ``results.json``; shared by the commands.

    ``yoloz-train`` calls it after fit with the best checkpoint, ``yoloz-test`` for a given
    checkpoint. The Trainer is built from ``trainer_cfg`` (checkpointing off, no loggers unless
    given, `~yoloz.callbacks.EpochProgressBar` unless the bar is off or another is given).
    The callbacks are ``callbacks``, or `default_test_callbacks` when None; one of them is a
    `~yoloz.callbacks.SizeBinnedMAPCallback` (the results come from it), the first
    `~yoloz.callbacks.LatencyCallback` gives ``latency``.

    Args:
        module: A `yoloz.module.YoloZModule` (its EMA/eval model is tested).
        datamodule: The data module providing the test split.
        trainer_cfg: The ``trainer`` config node or a mapping of Trainer arguments.
        out_dir: Folder receiving ``results.json`` (and the default callbacks' plots).
        config: Resolved config stored under ``"config"`` in the results.
        callbacks: The test's callbacks (None: `default_test_callbacks`).
        loggers: Loggers for the test Trainer (False: none).
        training_config: The resolved config the model was trained with (its fingerprint goes
            into ``provenance``); None when unknown.
        metrics: Registered metrics of the default mAP callback (given callbacks have their
            own).

    Raises:
        ConfigError: If no callback is a `~yoloz.callbacks.SizeBinnedMAPCallback`.

    Returns:
        The results written to ``results.json``: ``model``, ``params``, ``gflops``,
        ``img_size``, ``device``, ``precision``, ``class_names``, ``metrics`` (every key of
        the size-binned mAP and of the registered metrics that ran, ``per_class``, the test
        losses), ``metric_keys`` (what those metrics publish about their keys: meaning,
        table header, digits; `yoloz.metrics.keys.MetricKey`), ``latency`` (the latency
        callback's figures), ``latency_ms`` (median batch-1 total), ``model_config``,
        ``config``, ``provenance`` (`yoloz.provenance.provenance`: code version and commit,
        library versions, the training fingerprint and seed).
    """
    out = Path(out_dir)
    chosen = (
        list(callbacks) if callbacks is not None else default_test_callbacks(module, out, metrics)
    )
    map_cb = map_callback_of(chosen)
    kwargs = trainer_kwargs(trainer_cfg)
    for key in ("max_epochs", "sync_batchnorm", "fast_dev_run", "limit_train_batches"):
        kwargs.pop(key, None)
    add_default_progress_bar(chosen, kwargs.get("enable_progress_bar", True))
    kwargs.update(
        callbacks=chosen,
        logger=list(loggers) if loggers else False,
        enable_checkpointing=False,
        default_root_dir=str(out),
    )
    trainer = L.Trainer(**kwargs)
    trainer.test(module, datamodule=datamodule, verbose=False)
    latency_cb = next((c for c in chosen if isinstance(c, LatencyCallback)), None)
    metrics = map_cb.plain_results("test")
    for key, value in trainer.callback_metrics.items():
        if key.startswith("test/") and key.endswith("loss"):
            metrics[key.removeprefix("test/")] = to_plain_json(value)
    latency = to_plain_json(dict(latency_cb.results)) if latency_cb is not None else {}
    if is_runtime(module.eval_model):
        metadata = module.eval_model.metadata
        summary = {"params": metadata["params"], "gflops": metadata["gflops"]}
    else:
        summary = model_summary(module.eval_model, img_size=int(module.eval_img_size))
    results = {
        "model": module.hparams.model.get("name"),
        "params": int(summary["params"]),
        "gflops": float(summary["gflops"]),
        "img_size": int(module.eval_img_size),
        "device": str(trainer.strategy.root_device),
        "precision": str(trainer.precision),
        "class_names": list(module.hparams.class_names),
        "class_subset": _subset_names(map_cb.class_subset, module.hparams.class_names),
        "metrics": metrics,
        METRIC_KEYS: map_cb.published_keys(),
        "latency": latency,
        "latency_ms": latency.get("latency_ms"),
        "model_config": to_plain_json(dict(module.hparams.model)),
        "config": to_plain_json(dict(config)) if config is not None else None,
        "backend": "torch",
        "provenance": provenance(training_config),
    }
    if is_runtime(module.eval_model):
        results.update(
            backend=module.eval_model.backend,
            model_file=str(module.eval_model.path),
            precision=module.eval_model.precision,
        )
    if trainer.is_global_zero:
        out.mkdir(parents=True, exist_ok=True)
        (out / RESULTS_FILE).write_text(json.dumps(results, indent=2))
    return results


def map_callback_of(callbacks: Sequence[Any]) -> SizeBinnedMAPCallback:
    """The size-binned mAP callback among a test's callbacks (the first).

    Raises:
        ConfigError: If there is none (``results.json`` is built from it).
    """
    found = next((c for c in callbacks if isinstance(c, SizeBinnedMAPCallback)), None)
    if found is None:
        raise ConfigError(
            "the test needs a size-binned mAP callback (callbacks.size_binned_map of "
            "conf/test_callbacks/default.yaml): results.json is built from it"
        )
    return found


def _subset_names(
    subset: Sequence[str | int] | None, class_names: Sequence[str]
) -> list[str] | None:
    """The names of the classes averaged into the ``*_subset`` figures (None: no subset)."""
    if not subset:
        return None
    return [class_names[c] if isinstance(c, int) else str(c) for c in subset]


def run_config_of(ckpt: Path) -> dict[str, Any] | None:
    """The resolved training config saved next to a checkpoint (``config.yaml``), if any."""
    path = ckpt.parent / RUN_CONFIG
    if not path.is_file():
        return None
    try:
        config = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        log.warning("%s: unreadable (%s); ignoring it", path, exc)
        return None
    return config if isinstance(config, dict) else None


def data_node(cfg: DictConfig, ckpt: Path, class_names: Sequence[str]) -> tuple[dict, str]:
    """The data module config to test on, and where it came from.

    Order: ``data=...`` on the command line; the training run's ``config.yaml`` next to the
    checkpoint; the synthetic cones when the checkpoint's classes are theirs.

    Raises:
        ConfigError: If none applies.
    """
    if cfg.get("data") is not None:
        return to_plain(cfg.data), "data=..."
    run_config = run_config_of(ckpt)
    if run_config and isinstance(run_config.get("data"), dict):
        return dict(run_config["data"]), str(ckpt.parent / RUN_CONFIG)
    if tuple(class_names) == CONE_CLASSES:  # the synthetic cones' classes
        return {"_target_": "yoloz.data.datamodule.YoloDataModule", "data": "synthetic"}, (
            "the synthetic cones (the checkpoint's classes)"
        )
    raise ConfigError(
        f"no dataset given and no {RUN_CONFIG} next to {ckpt}: pass data=path/to/data.yaml"
    )


def build_test_datamodule(
    node: Mapping[str, Any], img_size: int, batch_size: int, workers: int, stride: int
) -> Any:
    """Instantiates a data module config for testing at ``img_size``.

    ``stride`` is the tested model's `~yoloz.models.Detector.size_divisibility`.
    """
    data_cfg = OmegaConf.create(
        {"data": dict(node), "img_size": img_size, "workers": workers, "hyp": node.get("hyp") or {}}
    )
    return build_datamodule(data_cfg, batch_size, stride=stride)


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Runs ``yoloz-test`` with a composed ``conf/test.yaml`` config (without slicing).

    Returns:
        The results written to ``results.json``.

    Raises:
        CheckpointError: If the checkpoint is missing, unsafe or not a yoloz checkpoint.
        ConfigError: For a bad setting or a dataset whose classes differ from the model's.
        DatasetError: If the dataset cannot be used.
    """
    if slice_options(cfg.get("slice")) is not None:
        raise ConfigError(
            "slice.enabled=true is the sliced test: run yoloz.tasks.sliced_test.evaluate_sliced"
        )
    setup = prepare_test(cfg)
    log.info("testing %s on %s", setup.ckpt, setup.origin)
    return finish_test(cfg, setup, setup.module)


@dataclass
class TestSetup:
    """What ``yoloz-test`` has resolved before testing: the model, the data, the mAP callback.

    Attributes:
        module: The tested module (`YoloZModule`, or `yoloz.export.runtime.RuntimeModule`).
        ckpt: The checkpoint whose run the test belongs to.
        nms: The evaluation NMS settings (`yoloz.settings.EVAL` with the command's values).
        img_size: The test image size.
        subset: The class subset averaged again, or None.
        node: The data module config tested on.
        origin: Where that config came from (for the log).
        datamodule: The prepared data module.
        out_dir: The output folder.
        callbacks: The test's callbacks, from the config's ``callbacks`` node
            (``conf/test_callbacks/default.yaml`` and the command's additions), in order.
        map_callback: Their size-binned mAP callback.
    """

    module: Any
    ckpt: Path
    nms: NMSSettings
    img_size: int
    subset: list[str] | None
    node: dict[str, Any]
    origin: str
    datamodule: Any
    out_dir: Path
    callbacks: list[Any]
    map_callback: Any


def prepare_test(cfg: DictConfig) -> TestSetup:
    """Checks the thresholds, loads the tested module, builds its data and the callbacks.

    Raises:
        CheckpointError: If the checkpoint is missing, unsafe or not a yoloz checkpoint.
        ConfigError: For a bad setting or a dataset whose classes differ from the model's.
        DatasetError: If the dataset cannot be used.
    """
    nms = NMSSettings.from_mapping({key: cfg[key] for key in EVAL.thresholds()}, EVAL)
    confusion_settings(cfg)
    latency_settings(cfg.get("latency"))
    callbacks = instantiate_group(cfg.get("callbacks"), CALLBACKS)
    map_callback = map_callback_of(callbacks)
    module, ckpt = tested_module(cfg, nms)
    class_names = list(module.hparams.class_names)
    img_size = int(module.eval_img_size)
    multiple = int(module.eval_model.size_divisibility)
    subset = resolve_class_subset(to_plain(cfg.class_subset), class_names)
    node, origin = data_node(cfg, ckpt, class_names)
    datamodule = build_test_datamodule(
        node, img_size, int(cfg.batch_size), int(cfg.workers), stride=multiple
    )
    datamodule.prepare_data()
    if list(datamodule.class_names) != class_names:
        raise ConfigError(
            f"the dataset's classes {list(datamodule.class_names)} differ from the "
            f"checkpoint's {class_names} ({ckpt})"
        )
    out_dir = Path(str(cfg.paths.output_dir))
    return TestSetup(
        module,
        ckpt,
        nms,
        img_size,
        subset,
        node,
        origin,
        datamodule,
        out_dir,
        callbacks,
        map_callback,
    )


def confusion_settings(cfg: DictConfig) -> NMSSettings:
    """The confusion matrix's score and match thresholds (``confusion_conf``, ``confusion_iou``).

    Raises:
        ConfigError: For a threshold outside [0, 1], named by its key.
    """
    conf = unit_interval("confusion_conf", cfg.confusion_conf)
    iou = unit_interval("confusion_iou", cfg.confusion_iou)
    return dataclasses.replace(DETECT, conf_thres=conf, iou_thres=iou)


def finish_test(
    cfg: DictConfig,
    setup: TestSetup,
    tested: Any,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Tests ``tested`` with the setup's data and callbacks, writes every file, prints a line.

    Args:
        cfg: The composed ``conf/test.yaml``.
        setup: What `prepare_test` resolved (its ``callbacks`` are the test's).
        tested: The LightningModule to test (the setup's module, or a wrapper of it).
        extra: Keys added to ``results.json`` (e.g. the slicing options).

    Returns:
        The results written to ``results.json``.
    """
    out_dir = setup.out_dir
    resolved = OmegaConf.to_container(cfg, resolve=True)
    resolved["data"] = {
        **setup.node,
        "img_size": setup.img_size,
        "batch_size": int(cfg.batch_size),
        "num_workers": int(cfg.workers),
    }
    results = run_test(
        tested,
        setup.datamodule,
        cfg.trainer,
        out_dir,
        config=resolved,
        callbacks=setup.callbacks,
        training_config=run_config_of(setup.ckpt),
    )
    results.update(extra or {})
    mosaics = [p.name for c in setup.callbacks if isinstance(c, TestBatchPlot) for p in c.paths]
    results = add_test_details(results, setup.map_callback, setup.ckpt, out_dir, mosaics)
    print(summary_line(results, out_dir))
    return results


def tested_module(cfg: DictConfig, nms: NMSSettings) -> tuple[Any, Path]:
    """The module ``yoloz-test`` tests, and the checkpoint whose run it belongs to.

    ``backend=torch`` (default): the checkpoint's `YoloZModule`. Another backend (or a
    ``model_file``): a `yoloz.export.runtime.RuntimeModule` of the export; its run (the dataset, the
    ``config.yaml``) is that of the checkpoint it was exported from, else the export folder's.

    Raises:
        ConfigError: For a missing ``ckpt``/``model_file``, a bad image size or backend.
        CheckpointError: If the checkpoint is not a yoloz checkpoint.
    """
    backend = str(cfg.get("backend") or "torch")
    model_file = cfg.get("model_file")
    if model_file is not None:
        return _runtime_module(cfg, str(model_file), backend, nms)
    if backend != "torch":
        raise ConfigError(
            f"backend={backend} runs an exported model: pass model_file=PATH (from yoloz-export)"
        )
    ckpt = Path(str(required(cfg, "ckpt", "yoloz-test ckpt=PATH [data=...]"))).expanduser()
    module = load_module(ckpt)
    img_size = check_img_size(
        cfg.img_size or module.hparams.img_size, module.eval_model.size_divisibility
    )
    module.set_evaluation(nms, img_size)
    return module, ckpt


def _runtime_module(
    cfg: DictConfig, model_file: str, backend: str, nms: NMSSettings
) -> tuple[Any, Path]:
    """A `yoloz.export.runtime.RuntimeModule` of an export, on the trainer's device."""
    if backend == "torch":
        raise ConfigError(
            f"model_file= is an export: name its runtime, backend={'|'.join(BACKENDS)} "
            "(backend=torch tests ckpt=PATH)"
        )
    accelerator = str(cfg.trainer.get("accelerator", "cpu"))
    device = {"auto": "auto", "gpu": "cuda", "cuda": "cuda"}.get(accelerator, "cpu")
    runtime = load_runtime(model_file, backend, device)
    img_size = runtime.input_size(cfg.img_size, letterbox=False)
    source = (runtime.metadata.get("source") or {}).get("checkpoint")
    ckpt = Path(source) if source and Path(source).is_file() else runtime.path
    log.info("testing %s", runtime.describe())
    return RuntimeModule(runtime, nms, img_size), ckpt


def add_test_details(
    results: dict[str, Any],
    callback: SizeBinnedMAPCallback,
    ckpt: Path,
    out_dir: Path,
    extra_files: Sequence[str] = (),
) -> dict[str, Any]:
    """Adds the checkpoint, image count and file list to ``results.json``.

    The file list: ``results.json``, ``predictions.json``, ``metrics.csv``, the plots of
    ``callback`` (the test's mAP callback: PR, F1/P/R-confidence curves, mAP by size, confusion
    matrix) and ``extra_files`` (the ``val_batch*`` mosaics), those that exist.
    """
    results["checkpoint"] = str(ckpt)
    if "test" in callback.details:
        results["num_images"] = int(callback.details["test"]["num_images"])
    files = [RESULTS_FILE, PREDICTIONS_FILE, METRICS_FILE]
    files += [Path(p).name for p in callback.plot_paths.values()]
    files += list(extra_files)
    results["files"] = [
        name for name in files if (out_dir / name).is_file() or name == RESULTS_FILE
    ]
    (out_dir / RESULTS_FILE).write_text(json.dumps(results, indent=2))
    return results


def summary_line(results: Mapping[str, Any], out_dir: Path) -> str:
    """One line: the headline numbers and where the files are."""
    metrics = results.get("metrics", {})
    parts = [f"{results.get('model')}: mAP@0.5 {metrics.get('map50', float('nan')):.4f}"]
    if "map50_small" in metrics:
        parts.append(f"small {metrics['map50_small']:.4f}")
    if "map50_subset" in metrics:
        parts.append(f"subset {metrics['map50_subset']:.4f}")
    if results.get("latency_ms") is not None:
        parts.append(f"latency {results['latency_ms']:.1f} ms")
    return ", ".join(parts) + f" -> {out_dir}"
