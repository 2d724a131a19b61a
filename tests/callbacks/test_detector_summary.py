import io
import logging
from types import SimpleNamespace

from omegaconf import OmegaConf

from yoloz.callbacks import DetectorSummary, EpochProgressBar
from yoloz.models import model_config
from yoloz.models.summary import count_gflops
from yoloz.module import YoloZModule
from yoloz.tasks.train import run_callbacks


def test_summary_names_the_model_and_counts_its_gflops():
    module = YoloZModule(model_config("yolov5_n"), 2, ["a", "b"], {}, img_size=64)
    trainer = SimpleNamespace(is_global_zero=True, strategy=object())
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    logger = logging.getLogger("lightning.pytorch")  # where Lightning prints its table
    logger.addHandler(handler)
    try:
        DetectorSummary().on_fit_start(trainer, module)
    finally:
        logger.removeHandler(handler)
    text = stream.getvalue()
    gflops = count_gflops(module.model, 64)
    assert f"Model yolov5_n: {gflops:.3g} GFLOPs at 64x64" in text
    assert "Total Flops" in text and "0         Total Flops" not in text


def test_summary_callback_follows_enable_model_summary(tmp_path):
    for enabled in (True, False):
        cfg = OmegaConf.create(
            {
                "callbacks": None,
                "trainer": {"enable_model_summary": enabled, "enable_progress_bar": False},
            }
        )
        callbacks = run_callbacks(cfg, tmp_path, {})
        assert any(isinstance(c, DetectorSummary) for c in callbacks) is enabled
        assert not any(isinstance(c, EpochProgressBar) for c in callbacks)
