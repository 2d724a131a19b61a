"""The YOLOv5 training recipe as a LightningModule.

`YoloZModule` owns the detector, the loss, the optimiser and the EMA of the weights; the
Trainer owns the loops, devices, precision, checkpointing and logging. The recipe follows
YOLOv5's ``hyp.scratch-low`` training:

- SGD with Nesterov momentum (or Adam/AdamW) over three parameter groups: biases (no weight
  decay, warm-up learning rate starting at ``warmup_bias_lr``), conv/linear weights (weight
  decay scaled to the nominal batch) and normalisation weights (no weight decay).
- Gradient accumulation to the nominal batch of 64 images, with manual optimisation: one
  optimiser step every ``accumulate`` batches, where ``accumulate`` ramps up from 1 during the
  warm-up iterations exactly as YOLOv5 does (Lightning's ``accumulate_grad_batches`` is fixed,
  so it cannot express the ramp). ``trainer.global_step`` therefore counts optimiser steps.
- Warm-up per iteration (learning rate, momentum, accumulation), then linear or cosine decay
  per epoch to ``lr0 * lrf``.
- EMA of the weights (decay 0.9999 ramped by ``1 - exp(-updates / 2000)``), updated after each
  optimiser step, used for validation and testing, and saved in every checkpoint.
- Gradient-norm clipping at ``clip_grad_norm`` (10, as YOLOv5); mixed precision through the
  Trainer's ``precision``.
- A non-finite loss skips the batch with a warning; ``max_nonfinite_steps`` in a row stop the
  run with `NonFiniteLossError`.

Auto-anchor is `yoloz.callbacks.AutoAnchor`: at the start of a fresh fit it checks (and
refits) the anchors and calls `YoloZModule.set_anchors`; the module declares one in
`YoloZModule.configure_callbacks` when the Trainer has none. Resumed fits keep the anchors
stored in the checkpoint.

Checkpoints hold plain containers, tensors, numbers and strings only (`yoloz.checkpoint`), so
they load with ``torch.load(..., weights_only=True)``; `YoloZModule.load_from_checkpoint` loads
that way and rebuilds the model from the stored hyperparameters, without Hydra.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from yoloz.acceleration import (
    check_optimizer_impl,
    check_switch,
    fast_deterministic_mode,
    optimizer_kwargs,
    use_channels_last,
    use_compile,
)
from yoloz.autoanchor import check_anchor_init, check_autoanchor
from yoloz.callbacks.autoanchor import AutoAnchor
from yoloz.checkpoint import load_checkpoint_file
from yoloz.detections import predict_batch
from yoloz.errors import CheckpointError, ConfigError, YolozError
from yoloz.loss import YoloLoss
from yoloz.models import build_model_from_config, component_plugins, require_plugins
from yoloz.ops import DEFAULT_IMG_SIZE, evaluation_outputs
from yoloz.optim import (
    ModelEMA,
    apply_warmup,
    build_optimizer,
    freeze_parameters,
    freeze_prefixes,
    hyp_lr_lambda,
    num_warmup_iters,
    optimizer_warmup_values,
)
from yoloz.plain import to_plain
from yoloz.plugins import PluginError
from yoloz.schema import complete, complete_hyp, module_defaults
from yoloz.settings import EVAL, NMSSettings

log = logging.getLogger(__name__)

#: Key under which the module's own training state is stored in a checkpoint.
STATE_KEY = "yoloz_state"

#: The defaults of the ``module`` keywords: ``conf/train.yaml``'s ``module`` node (`yoloz.schema`).
MODULE_DEFAULTS = module_defaults()


class NonFiniteLossError(YolozError):
    """Training produced a non-finite loss too many times in a row."""


class YoloZModule(L.LightningModule):
    """Trains and evaluates a YOLO-Z / YOLOv5 detector with the YOLOv5 recipe.

    Args:
        model: Plain model config (the Hydra ``model`` group node), see
            `yoloz.models.build_model_from_config`.
        num_classes: Number of classes.
        class_names: Class names, index order.
        hyp: Hyperparameters (``conf/hyp`` keys: optimizer, lr0, lrf, lr_schedule, momentum,
            box, cls, obj, anchor_t, ...); missing keys take the defaults of
            `yoloz.schema.complete_hyp` (``conf/hyp/scratch_low.yaml``), unknown keys raise
            `ConfigError`. Stored complete in the hyperparameters.
        img_size: Training image size (pixels), scales the objectness gain.
        batch_size: Global batch size (all devices together).
        nominal_batch_size: Batch the gradients are accumulated to (64 in YOLOv5).
        clip_grad_norm: Max gradient norm (None or 0 disables clipping).
        ema_decay: EMA decay; 0 disables the EMA (the raw weights are evaluated).
        ema_tau: EMA ramp constant in optimiser steps.
        warmup_min_iters: Smallest number of warm-up iterations (100 in YOLOv5).
        lr_lag: After warm-up, epoch ``e >= 1`` trains at ``lr0 * f(e - 1)`` as in YOLOv5's
            train.py (its scheduler starts one epoch behind); False: ``f(e)``.
        max_nonfinite_steps: Non-finite losses in a row that stop training.
        autoanchor: Read by `yoloz.callbacks.AutoAnchor` at fit start: True/"check" checks
            the anchors and recomputes them when BPR < 0.98, "force" always recomputes,
            False/"off" keeps them (see `yoloz.callbacks.autoanchor.anchor_mode`).
        anchor_generations: Genetic-evolution generations of auto-anchor.
        anchor_init: Start of the anchor evolution, ``"kmeans"`` (YOLOv5's) or ``"fittest"``
            (see `yoloz.autoanchor.initial_anchors`).
        freeze: Parameters kept at their initial values (YOLOv5's ``--freeze``): None/0
            nothing, an int ``N`` the backbone's first ``N`` units, ``"backbone"``,
            ``"backbone+neck"`` or a list of module prefixes (`yoloz.optim.freeze_prefixes`).
            They get ``requires_grad=False`` and no optimiser group; the EMA copies them;
            BatchNorm statistics among them still update (YOLOv5 does the same).
        channels_last: Train in the channels-last memory format: True, False or ``"auto"``
            (see `yoloz.acceleration`; speed only).
        compile: ``torch.compile`` the training forward: True, False or ``"auto"``.
        optimizer_impl: ``"fused"``, ``"foreach"``, ``"for_loop"`` or ``"auto"``.
        seed: Seed of auto-anchor.
        eval_cfg: NMS settings for validation/test (conf_thres, iou_thres, max_det,
            multi_label); missing keys take their defaults.
        plugins: The plugin module of each component a plugin registered (``{"neck":
            "mylab.necks"}``), as a checkpoint recorded it; those modules are imported when
            their components are not registered yet (`yoloz.models.require_plugins`). The
            stored value is what the model's components need (`yoloz.models.component_plugins`).

    The defaults from ``clip_grad_norm`` to ``eval_cfg`` are ``conf/train.yaml``'s ``module``
    node (`MODULE_DEFAULTS`, typed by `yoloz.schema.ModuleSchema`): one set of values for the
    command and for Python.
    """

    def __init__(
        self,
        model: Mapping[str, Any],
        num_classes: int,
        class_names: Sequence[str],
        hyp: Mapping[str, Any],
        img_size: int = DEFAULT_IMG_SIZE,
        batch_size: int = 16,
        nominal_batch_size: int = 64,
        clip_grad_norm: float | None = MODULE_DEFAULTS["clip_grad_norm"],
        ema_decay: float = MODULE_DEFAULTS["ema_decay"],
        ema_tau: float = MODULE_DEFAULTS["ema_tau"],
        warmup_min_iters: int = MODULE_DEFAULTS["warmup_min_iters"],
        lr_lag: bool = MODULE_DEFAULTS["lr_lag"],
        max_nonfinite_steps: int = MODULE_DEFAULTS["max_nonfinite_steps"],
        autoanchor: bool | str = MODULE_DEFAULTS["autoanchor"],
        anchor_generations: int = MODULE_DEFAULTS["anchor_generations"],
        anchor_init: str = MODULE_DEFAULTS["anchor_init"],
        freeze: int | str | Sequence[str] | None = MODULE_DEFAULTS["freeze"],
        channels_last: bool | str = MODULE_DEFAULTS["channels_last"],
        compile: bool | str = MODULE_DEFAULTS["compile"],
        optimizer_impl: str = MODULE_DEFAULTS["optimizer_impl"],
        seed: int = 0,
        eval_cfg: Mapping[str, Any] | None = None,
        plugins: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__()
        model = to_plain(model)
        require_plugins(model, plugins)
        hyp = complete_hyp(hyp)
        eval_cfg = complete("module.eval_cfg", eval_cfg)
        class_names = [str(n) for n in class_names]
        if len(class_names) != int(num_classes):
            raise ConfigError(f"{len(class_names)} class names given for {num_classes} classes")
        self.save_hyperparameters(
            {
                "model": model,
                "num_classes": int(num_classes),
                "class_names": class_names,
                "hyp": hyp,
                "img_size": int(img_size),
                "batch_size": int(batch_size),
                "nominal_batch_size": int(nominal_batch_size),
                "clip_grad_norm": None if clip_grad_norm is None else float(clip_grad_norm),
                "ema_decay": float(ema_decay),
                "ema_tau": float(ema_tau),
                "warmup_min_iters": int(warmup_min_iters),
                "lr_lag": bool(lr_lag),
                "max_nonfinite_steps": int(max_nonfinite_steps),
                "autoanchor": check_autoanchor(autoanchor),
                "anchor_generations": int(anchor_generations),
                "anchor_init": check_anchor_init(anchor_init),
                "freeze": to_plain(freeze),
                "channels_last": check_switch("channels_last", channels_last),
                "compile": check_switch("compile", compile),
                "optimizer_impl": check_optimizer_impl(optimizer_impl),
                "seed": int(seed),
                "eval_cfg": eval_cfg,
                "plugins": component_plugins(model),
            }
        )
        self.automatic_optimization = False
        self.model = build_model_from_config(model, int(num_classes))
        #: Names of the parameters ``freeze`` keeps at their initial values.
        self.frozen: list[str] = freeze_parameters(self.model, freeze_prefixes(self.model, freeze))
        self.ema: ModelEMA | None = (
            ModelEMA(self.model, decay=ema_decay, tau=ema_tau, frozen=self.frozen)
            if ema_decay > 0
            else None
        )
        self.loss_fn: nn.Module | None = None
        #: Report of the last auto-anchor check (set by `yoloz.callbacks.AutoAnchor`; saved in
        #: checkpoints).
        self.anchor_report: dict[str, Any] | None = None
        self.memory_format = torch.contiguous_format  # set for the fit by `setup`
        self._compiled_model: nn.Module | None = None  # not a submodule: no state_dict keys
        self._compile_pending = False
        self._iteration = 0  # batches seen since the start of the fit, across epochs
        self._last_opt_iteration = -1
        self._nonfinite_in_a_row = 0
        #: NMS settings of validation and test (``eval_cfg`` unless `set_evaluation` changed
        #: them for a test); the stored hyperparameters keep what the model was trained with.
        self.eval_settings: NMSSettings = NMSSettings.from_mapping(
            eval_cfg, EVAL, "module.eval_cfg"
        )
        #: Long side of the test input (the training image size unless `set_evaluation`).
        self.eval_img_size = int(img_size)

    # ----------------------------------------------------------------------------- building

    def set_evaluation(
        self, eval_cfg: NMSSettings | Mapping[str, Any] | None = None, img_size: int | None = None
    ) -> None:
        """Evaluates with other NMS settings or input size (``yoloz-test``'s options).

        The stored hyperparameters stay those of the training run, so a checkpoint saved
        afterwards and the test's ``results.json`` still say how the model was trained.

        Args:
            eval_cfg: The settings (an `NMSSettings`), or keys of ``module.eval_cfg`` to replace
                (conf_thres, iou_thres, ...).
            img_size: Long side of the test input.
        """
        if isinstance(eval_cfg, NMSSettings):
            self.eval_settings = eval_cfg
        elif eval_cfg:
            self.eval_settings = NMSSettings.from_mapping(
                eval_cfg, self.eval_settings, "module.eval_cfg"
            )
        if img_size is not None:
            self.eval_img_size = int(img_size)

    @property
    def eval_model(self) -> nn.Module:
        """The model used for validation, test and export: the EMA when there is one."""
        return self.ema.module if self.ema is not None else self.model

    def build_loss(self) -> nn.Module:
        """Builds `yoloz.loss.YoloLoss` for the current anchors with per-model gain scaling."""
        head = self.model.head
        return YoloLoss.from_hyp(
            self.hparams.hyp,
            self.hparams.num_classes,
            head.anchors.detach().clone(),
            list(self.model.strides),
            img_size=self.hparams.img_size,
        ).to(head.anchors.device)

    def _loss(self) -> nn.Module:
        anchors = self.model.head.anchors
        if (
            self.loss_fn is None
            or self.loss_fn.anchors.shape != anchors.shape
            or not torch.equal(self.loss_fn.anchors.to(anchors.device), anchors)
        ):
            self.loss_fn = self.build_loss()
        return self.loss_fn

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Builds the three-group optimiser of `yoloz.optim.build_optimizer`.

        Its kernels follow ``optimizer_impl`` (`yoloz.acceleration.optimizer_kwargs`).
        """
        hyp = self.hparams.hyp
        return build_optimizer(
            self.model,
            hyp,
            batch_size=self.hparams.batch_size,
            nominal_batch=self.hparams.nominal_batch_size,
            impl=optimizer_kwargs(
                self.hparams.get("optimizer_impl", "auto"),
                hyp["optimizer"],
                grad_scaler=self._grad_scaler_in_use(),
            ),
        )

    def _grad_scaler_in_use(self) -> bool:
        """Whether the trainer's precision plugin scales the loss (fp16 mixed precision)."""
        plugin = getattr(self._trainer, "precision_plugin", None)
        return getattr(plugin, "scaler", None) is not None

    # ------------------------------------------------------------------------ speed

    def setup(self, stage: str) -> None:
        """For a fit, applies the speed settings for the trainer's device (`prepare_training`)."""
        if stage == "fit" and self._trainer is not None:
            self.prepare_training(self.trainer.strategy.root_device)

    def prepare_training(self, device: torch.device) -> None:
        """Memory format and compilation of the training step on ``device``.

        Channels-last converts the model and its EMA (batches follow in `training_step` and
        validation); compilation wraps the model for the training forward only (the EMA, which
        validation runs, stays eager). Idempotent.
        """
        hp = self.hparams
        channels_last = use_channels_last(hp.get("channels_last", False), device)
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.model.to(memory_format=self.memory_format)
        if self.ema is not None:
            self.ema.module.to(memory_format=self.memory_format)
        if use_compile(hp.get("compile", False), device) and self._compiled_model is None:
            self._compiled_model = torch.compile(self.model)
            self._compile_pending = True

    def train_forward(self, images: Tensor) -> list[Tensor]:
        """The training forward (compiled when `prepare_training` compiled it)."""
        if self._compiled_model is None:
            return self.model(images)
        if not self._compile_pending:
            return self._compiled_model(images)
        start = time.perf_counter()  # the first call compiles: its time is told once
        out = self._compiled_model(images)
        self._compile_pending = False
        log.info("torch.compile: first training forward took %.1f s", time.perf_counter() - start)
        return out

    def on_fit_start(self) -> None:
        """Deterministic algorithms without torch's NaN fill of new tensors (see acceleration)."""
        fast_deterministic_mode()

    # -------------------------------------------------------------------------- auto-anchor

    @torch.no_grad()
    def set_anchors(self, anchors: Tensor) -> None:
        """Replaces the anchors (pixels ``[L, A, 2]``) of the model, its EMA and the loss."""
        self.model.set_anchors(anchors.to(self.model.head.anchors.device))
        if self.ema is not None:
            self.ema.module.set_anchors(anchors.to(self.ema.module.head.anchors.device))
        self.loss_fn = None

    def configure_callbacks(self) -> list[L.Callback]:
        """An `yoloz.callbacks.AutoAnchor` (no file) when the Trainer has none.

        A plain ``Trainer.fit(module)`` thereby keeps auto-anchor; a Trainer given its own
        ``AutoAnchor`` (e.g. the training command's, writing ``anchors.yaml``) keeps that one.
        """
        if any(isinstance(cb, AutoAnchor) for cb in self.trainer.callbacks):
            return []
        return [AutoAnchor()]

    # ---------------------------------------------------------------------------- training

    def num_warmup_iters(self) -> int:
        """Warm-up length in batches: ``max(round(warmup_epochs * batches), warmup_min_iters)``."""
        return num_warmup_iters(
            float(self.hparams.hyp["warmup_epochs"]),
            max(int(self.trainer.num_training_batches), 1),
            self.hparams.warmup_min_iters,
        )

    def world_size(self) -> int:
        """Number of processes the global batch is split over."""
        return int(self.trainer.world_size) if self.trainer is not None else 1

    def apply_schedule(self, optimizer: torch.optim.Optimizer, iteration: int) -> int:
        """Sets lr and momentum of every group for ``iteration``; returns ``accumulate``.

        See `yoloz.optim.warmup_values`: per-iteration warm-up of lr, momentum and
        accumulation, then ``initial_lr * f(epoch)`` with the linear or cosine decay ``f`` of
        ``hyp.lr_schedule`` (``f(epoch - 1)`` from epoch 1 with ``lr_lag``, as YOLOv5). The
        values are a function of (iteration, epoch) only, so no
        scheduler state is needed and a resumed run continues on the same curve.

        Args:
            optimizer: The optimiser of `yoloz.optim.build_optimizer`.
            iteration: Batches seen since the start of training.

        Returns:
            Batches to accumulate per optimiser step at this iteration.
        """
        values = optimizer_warmup_values(
            optimizer,
            iteration=iteration,
            epoch=self.current_epoch,
            num_warmup=self.num_warmup_iters(),
            hyp=self.hparams.hyp,
            lr_lag=bool(self.hparams.lr_lag),
            epoch_start=self.current_epoch * max(int(self.trainer.num_training_batches), 1),
            lr_factor=hyp_lr_lambda(self.hparams.hyp, max(int(self.trainer.max_epochs or 1), 1)),
            batch_size=self.hparams.batch_size,
            nominal_batch=self.hparams.nominal_batch_size,
        )
        apply_warmup(optimizer, values)
        return values.accumulate

    def on_train_start(self) -> None:
        """Records each group's base lr (``initial_lr``) unless the optimiser already has it."""
        optimizer = self.optimizers().optimizer
        for group in optimizer.param_groups:
            group.setdefault("initial_lr", group["lr"])

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor | None:
        """One batch: schedule, forward, loss, backward; every ``accumulate`` batches a step.

        The step clips the gradient norm, steps the optimiser and updates the EMA.

        Args:
            batch: ``{"images": uint8 [B, 3, H, W], "targets": [N, 6], "meta": [...]}``.
            batch_idx: Index of the batch in the epoch.

        Returns:
            The detached loss, or None when the batch was skipped (non-finite loss).
        """
        optimizer = self.optimizers()
        iteration = self._iteration
        accumulate = self.apply_schedule(optimizer.optimizer, iteration)
        images = self.batch_images(batch)
        preds = self.train_forward(images)
        loss, parts = self._loss()(preds, batch["targets"].to(images.dtype))
        finite = bool(torch.isfinite(loss).item())
        finite = bool(self.trainer.strategy.reduce_boolean_decision(finite, all=True))
        self._iteration += 1
        if not finite:
            self._skip_nonfinite(loss, optimizer)
            return None
        self._nonfinite_in_a_row = 0
        # DDP averages gradients over ranks; scaling by the world size makes them the sum over
        # the global batch, as in one process (YOLOv5 does the same).
        self.manual_backward(loss * self.world_size())
        if iteration - self._last_opt_iteration >= accumulate:
            self._optimizer_step(optimizer)
            self._last_opt_iteration = iteration
        bs = images.shape[0]
        self.log("train/loss", loss.detach() / bs, prog_bar=True, batch_size=bs)
        for name, value in zip(("box", "obj", "cls"), parts, strict=True):
            self.log(f"train/{name}_loss", value, batch_size=bs)
        for j, group in enumerate(optimizer.optimizer.param_groups):
            self.log(f"lr/pg{j}", group["lr"], batch_size=bs)
        return loss.detach()

    def batch_images(self, batch: Mapping[str, Any]) -> Tensor:
        """Float [B, 3, H, W] in [0, 1] from the batch's uint8 images, in `memory_format`."""
        return batch["images"].contiguous(memory_format=self.memory_format).float() / 255.0

    def _optimizer_step(self, optimizer: Any) -> None:
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        self.update_ema()

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        """Clips the gradient norm; Lightning calls this after unscaling under mixed precision."""
        clip = self.hparams.clip_grad_norm
        if clip:
            self.clip_gradients(optimizer, gradient_clip_val=clip, gradient_clip_algorithm="norm")

    def _skip_nonfinite(self, loss: Tensor, optimizer: Any) -> None:
        self._nonfinite_in_a_row += 1
        limit = self.hparams.max_nonfinite_steps
        warnings.warn(
            f"non-finite training loss ({loss.item()}) at epoch {self.current_epoch}, "
            f"iteration {self._iteration - 1}: batch skipped "
            f"({self._nonfinite_in_a_row}/{limit} in a row)",
            RuntimeWarning,
            stacklevel=2,
        )
        if self._nonfinite_in_a_row >= limit:
            raise NonFiniteLossError(
                f"training loss was non-finite for {limit} batches in a row (last: "
                f"{loss.item()}) at epoch {self.current_epoch}; lower hyp.lr0, check the "
                "labels for degenerate boxes, or use full precision"
            )

    def update_ema(self) -> None:
        """One EMA step towards the current weights (YOLOv5's ramp, see `ModelEMA`)."""
        if self.ema is not None:
            self.ema.update(self.model)

    # ----------------------------------------------------------------------- val and test

    def _eval_step(self, batch: Mapping[str, Any], stage: str) -> dict[str, Any]:
        model = self.eval_model
        images = self.batch_images(batch)
        raw = model.forward_raw(images)
        bs = images.shape[0]
        if batch.get("targets") is not None:
            loss, parts = self._loss()([r.float() for r in raw], batch["targets"].float())
            # A float batch size: Lightning averages the per-rank counts as integers when it
            # syncs a mean (Lightning-AI/pytorch-lightning#21859), which truncates once the
            # unpadded evaluation sampler gives ranks different image counts.
            weight = float(bs)
            self.log(f"{stage}/loss", loss / bs, sync_dist=True, batch_size=weight, prog_bar=True)
            for name, value in zip(("box", "obj", "cls"), parts, strict=True):
                self.log(f"{stage}/{name}_loss", value, sync_dist=True, batch_size=weight)
        return evaluation_outputs(model.head.decode(raw), batch["meta"], self.eval_settings)

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        """Val loss (logged as ``val/loss``) and detections in original-image pixels.

        Returns:
            ``{"preds": [{"boxes", "scores", "labels"}], "target": [{"boxes", "labels"}]}``
            for `yoloz.callbacks.SizeBinnedMAPCallback`.
        """
        return self._eval_step(batch, "val")

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        """As `validation_step`, logged under ``test/``."""
        return self._eval_step(batch, "test")

    def predict_step(
        self, batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0
    ) -> list[Any]:
        """Detections of a prediction batch in original-image pixels, for ``Trainer.predict``.

        The evaluation model (the EMA when there is one) with detection NMS (`yoloz.ops`
        ``DETECT_*``: score 0.25, IoU 0.45, best class per box), the same settings and output
        as `yoloz.inference.Predictor`; boxes are mapped back with the batch's ``meta``.

        Args:
            batch: ``{"images": uint8 [B, 3, H, W], "meta": [...]}`` with ``ratio``, ``pad``
                and ``orig_shape`` (and ``path``) per image, as `YoloDataModule`'s
                ``predict_dataloader`` gives.
            batch_idx: Index of the batch.
            dataloader_idx: Index of the prediction loader.

        Returns:
            One `yoloz.detections.Detections` per image on the CPU: ``boxes`` [n, 4] xyxy
            original pixels, ``scores`` [n], ``labels`` [n], ``names``, ``path``, ``orig_shape``.
        """
        return predict_batch(self, batch["images"], batch["meta"], self.hparams.class_names)

    def forward(self, images: Tensor) -> Tensor:
        """Decoded predictions of the evaluation model.

        Args:
            images: float ``[B, 3, H, W]`` in 0..1.

        Returns:
            ``[B, N, 5 + nc]`` (cx, cy, w, h px, objectness, class probabilities).
        """
        model = self.eval_model
        return model.head.decode(model.forward_raw(images))

    # ------------------------------------------------------------------------ checkpoints

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Stores the module's counters and keeps the checkpoint weights_only-loadable."""
        checkpoint[STATE_KEY] = {
            "iteration": int(self._iteration),
            "last_opt_iteration": int(self._last_opt_iteration),
            "nonfinite_in_a_row": int(self._nonfinite_in_a_row),
            "anchor_report": to_plain(self.anchor_report),
        }
        for key in ("hyper_parameters", "datamodule_hyper_parameters"):
            if key in checkpoint:
                checkpoint[key] = to_plain(dict(checkpoint[key]))

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Restores the counters saved by `on_save_checkpoint`."""
        state = checkpoint.get(STATE_KEY, {})
        self._iteration = int(state.get("iteration", 0))
        self._last_opt_iteration = int(state.get("last_opt_iteration", -1))
        self._nonfinite_in_a_row = int(state.get("nonfinite_in_a_row", 0))
        self.anchor_report = state.get("anchor_report")
        self.loss_fn = None

    @classmethod
    def load_from_checkpoint(  # type: ignore[override]
        cls,
        checkpoint_path: str | Path,
        map_location: str | torch.device = "cpu",
        strict: bool = True,
        **overrides: Any,
    ) -> YoloZModule:
        """Rebuilds a module from a checkpoint, with ``weights_only=True`` loading and no Hydra.

        Args:
            checkpoint_path: A ``.ckpt`` written by training.
            map_location: Device for the tensors.
            strict: Whether every state key must match.
            **overrides: Replace stored hyperparameters (e.g. ``eval_cfg``).

        Returns:
            The module in eval mode with model, EMA and anchors restored.

        Raises:
            CheckpointError: If the file is missing, unsafe or not a yoloz checkpoint.
        """
        ckpt = load_checkpoint_file(checkpoint_path, map_location=map_location)
        hparams = {**ckpt["hyper_parameters"], **overrides}
        try:
            module = cls(**hparams)
        except PluginError as exc:
            raise CheckpointError(f"{checkpoint_path}: {exc}") from None
        try:
            module.load_state_dict(ckpt["state_dict"], strict=strict)
        except RuntimeError as exc:
            raise CheckpointError(
                f"{checkpoint_path}: weights do not match its config ({exc})"
            ) from None
        module.on_load_checkpoint(ckpt)
        return module.eval()
