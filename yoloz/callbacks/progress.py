"""The training progress: ``Epoch k/N`` bars on a terminal, one plain line an epoch elsewhere."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterator
from typing import Any, TextIO

import lightning as L
from lightning.pytorch.callbacks import ProgressBar, TQDMProgressBar
from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm
from lightning.pytorch.trainer.states import TrainerFn

#: Loggers whose console handlers write between the bars' redraws (Lightning's own handler is
#: on ``lightning.pytorch`` when the root logger had none).
CONSOLE_LOGGERS = ("", "lightning.pytorch")


def is_terminal(stream: Any) -> bool:
    """Whether ``stream`` is an interactive terminal (False for files, pipes and captures)."""
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty()) if callable(isatty) else False
    except ValueError:  # a closed stream
        return False


class BarSafeStream:
    """A console stream that writes above the progress bars (tqdm clears and redraws them).

    A logging handler writing straight to the terminal would continue the line of a bar.
    """

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, text: str) -> int:
        """Writes ``text`` on lines of its own above the bars."""
        Tqdm.write(text, file=self.stream, end="")
        return len(text)

    def flush(self) -> None:
        """Flushes the underlying stream."""
        self.stream.flush()

    def isatty(self) -> bool:
        """Whether the underlying stream is a terminal."""
        return is_terminal(self.stream)


def console_handlers() -> Iterator[logging.StreamHandler]:
    """The stream handlers of `CONSOLE_LOGGERS` that write to standard output or error."""
    for name in CONSOLE_LOGGERS:
        for handler in logging.getLogger(name).handlers:
            console = not isinstance(handler, logging.FileHandler) and getattr(
                handler, "stream", None
            ) in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__)
            if isinstance(handler, logging.StreamHandler) and console:
                yield handler


class EpochProgressBar(TQDMProgressBar):
    """Lightning's TQDM bar reading ``Epoch k/N`` (from 1); one line an epoch without a terminal.

    On a terminal, bars as Lightning draws them, with log records printed above the bars rather
    than glued to them. Elsewhere (output to a file or a pipe, where tqdm's redraws would pile up)
    no bars: one line per training epoch, ``Epoch k/N: train/loss ..., val/loss ..., val mAP@0.5
    ..., 12.3 s``, joining the epoch's val line (`yoloz.callbacks.ResultsCallback` prints it
    through the bar) with the losses; nothing for validation or test runs of their own.

    Args:
        refresh_rate: `TQDMProgressBar`'s.
        leave: `TQDMProgressBar`'s.
        plain: One line an epoch instead of bars; None (default): when standard output is not a
            terminal.
    """

    def __init__(self, refresh_rate: int = 1, leave: bool = False, plain: bool | None = None):
        super().__init__(refresh_rate=refresh_rate, leave=leave)
        self.plain = plain
        self._held: list[str] = []
        self._epoch_started = 0.0
        self._streams: list[tuple[logging.StreamHandler, TextIO]] = []

    @property
    def is_plain(self) -> bool:
        """Whether this run prints plain lines (the ``plain`` argument, or no terminal)."""
        return self.plain if self.plain is not None else not is_terminal(sys.stdout)

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Disables the bars for plain lines, or puts the console log above the bars."""
        super().setup(trainer, pl_module, stage)
        if self.is_plain:
            self.disable()
        elif not self._streams:
            self._streams = [(h, h.setStream(BarSafeStream(h.stream))) for h in console_handlers()]

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Gives the console log handlers their streams back."""
        self._restore_streams()
        super().teardown(trainer, pl_module, stage)

    def on_train_end(self, *args: Any) -> None:
        """Closes the bar; plain: prints a val line held by an epoch that did not end."""
        super().on_train_end(*args)
        self._print_held()

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        """Prints what is held and gives the console log handlers their streams back."""
        self._print_held()
        self._restore_streams()
        super().on_exception(trainer, pl_module, exception)

    def _print_held(self) -> None:
        for line in self._held:
            print(line, flush=True)
        self._held = []

    def _restore_streams(self) -> None:
        for handler, stream in self._streams:
            handler.setStream(stream)
        self._streams = []

    def epoch_prefix(self, trainer: L.Trainer) -> str:
        """``Epoch k/N`` of the running epoch (``Epoch k`` without a maximum)."""
        total = trainer.max_epochs
        text = f"Epoch {trainer.current_epoch + 1}"
        return f"{text}/{total}" if total is not None and total > 0 else text

    def _line_start(self, trainer: L.Trainer) -> str:
        return f"{self.epoch_prefix(trainer)}: "

    def on_train_epoch_start(self, trainer: L.Trainer, *_: object) -> None:
        """Resets the bar and names the epoch out of ``max_epochs``."""
        super().on_train_epoch_start(trainer)
        self.train_progress_bar.set_description(self.epoch_prefix(trainer))
        self._held = []
        self._epoch_started = time.perf_counter()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Plain: prints the epoch's line (losses, the held val line, duration)."""
        super().on_train_epoch_end(trainer, pl_module)
        if not self.is_plain or not trainer.is_global_zero:
            return
        prefix = self._line_start(trainer)
        parts = [
            f"{key} {_number(value)}"
            for key, value in self.get_metrics(trainer, pl_module).items()
            if key != "v_num"
        ]
        parts += [line.removeprefix(prefix) for line in self._held]
        parts.append(f"{time.perf_counter() - self._epoch_started:.1f} s")
        print(prefix + ", ".join(parts), flush=True)
        self._held = []

    def print(self, *args: Any, sep: str = " ", **kwargs: Any) -> None:
        """Prints a line above the bars; plain: holds this epoch's line for the epoch's end."""
        if not self.is_plain:
            super().print(*args, sep=sep, **kwargs)
            return
        text = sep.join(map(str, args))
        trainer = getattr(self, "_trainer", None)
        fitting = trainer is not None and trainer.state.fn == TrainerFn.FITTING
        if fitting and not trainer.sanity_checking and text.startswith(self._line_start(trainer)):
            self._held.append(text)
        else:
            print(text, flush=True)


def _number(value: Any) -> str:
    """A metric for the epoch line: four significant digits for a number."""
    try:
        return f"{float(value):.4g}"
    except (TypeError, ValueError):
        return str(value)


def add_default_progress_bar(callbacks: list[Any], enabled: bool) -> None:
    """Appends an `EpochProgressBar` to ``callbacks`` when the bar is on and none is given.

    Fits and tests get the same bar this way, not Lightning's default (rich when installed).
    """
    if enabled and not any(isinstance(c, ProgressBar) for c in callbacks):
        callbacks.append(EpochProgressBar())
