import lightning as L
import pytest
import torch

from yoloz.callbacks import LatencyCallback, format_latency


def check_sane(res: dict) -> None:
    for key in ("preprocess_ms", "inference_ms", "nms_ms", "latency_ms"):
        assert res[f"{key}_p90"] >= res[key] > 0, key
        assert res[f"{key}_mean"] > 0
    assert res["latency_ms"] >= res["inference_ms"]
    assert res["latency_ms_mean"] == pytest.approx(
        res["preprocess_ms_mean"] + res["inference_ms_mean"] + res["nms_ms_mean"], rel=1e-9
    )
    assert res["fps"] == pytest.approx(1000 / res["latency_ms"])
    assert res["batch_size"] == 1 and res["precision"] == "fp32"
    assert res["device"].startswith("CPU")
    assert res["threads"] == torch.get_num_threads() and res["cpu_model"]
    assert isinstance(res["under_load"], bool) and "host_other_share" in res


def test_latency_in_a_test_run(tmp_path, tiny_module_class, tiny_loader):
    module = tiny_module_class()
    cb = LatencyCallback(num_images=15, warmup=3)
    trainer = L.Trainer(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[cb],
        default_root_dir=tmp_path,
    )
    logged = trainer.test(module, tiny_loader(6, batch_size=4), verbose=False)[0]
    res = cb.results
    check_sane(res)
    assert res["img_size"] == [64, 64] and res["num_images"] == 15
    assert res["params"] == sum(p.numel() for p in module.model.parameters())
    assert res["gflops"] > 0
    assert logged["test/latency_ms"] == pytest.approx(res["latency_ms"], rel=1e-6)
    assert "test/inference_ms_p90" in logged and "test/fps" in logged
    assert not module.model.fused  # the timed model is a fused copy
    assert "inference" in format_latency(res)


def test_times_the_fused_ema_weights_of_the_real_module():
    from yoloz.models import model_config
    from yoloz.module import YoloZModule

    module = YoloZModule(model_config("yolov5_n"), 2, ["a", "b"], {}, img_size=64, batch_size=2)
    callback = LatencyCallback(num_images=2, warmup=0, log=False)
    assert callback.model_to_time(module) is module.eval_model is module.ema.module
    assert LatencyCallback(use_ema=False).model_to_time(module) is module.model
    image = torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8)
    res = callback.measure(callback.model_to_time(module), iter([image] * 3), "cpu")
    assert res["fused"] and res["batchnorm_layers"] == 0  # every BatchNorm folded
    unfused = LatencyCallback(num_images=1, warmup=0, fuse=False, log=False)
    assert unfused.measure(module.model, iter([image] * 2), "cpu")["batchnorm_layers"] == 57


def test_refuses_to_time_unfusable_models_or_modules_without_eval_model():
    with pytest.raises(TypeError, match="fuse"):
        LatencyCallback(log=False).measure(torch.nn.Conv2d(3, 3, 1), iter([]), "cpu")
    with pytest.raises(TypeError, match="eval_model"):
        LatencyCallback().model_to_time(L.LightningModule())


def test_measure_on_a_real_detector():
    yoloz = pytest.importorskip("yoloz")
    model = yoloz.build_model("yolov5_n", num_classes=2)
    images = iter([torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8)] * 6)
    res = LatencyCallback(num_images=4, warmup=1, log=False).measure(model, images, "cpu")
    check_sane(res)
    assert res["params"] == sum(p.numel() for p in model.parameters())
    assert 0.02 < res["gflops"] < 0.1  # 4.5 GFLOPs at 640 scales to ~0.045 at 64


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="when"):
        LatencyCallback(when="middle")
    with pytest.raises(ValueError, match="num_images"):
        LatencyCallback(num_images=0)


def test_channels_last_times_a_channels_last_copy():
    yoloz = pytest.importorskip("yoloz")
    model = yoloz.build_model("yolov5_n", num_classes=2)
    callback = LatencyCallback(num_images=2, warmup=0, channels_last=True, log=False)
    timed = callback._prepare(model, torch.device("cpu"), half=False)
    weights = [m.weight for m in timed.modules() if isinstance(m, torch.nn.Conv2d)]
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in weights)
    image = torch.randint(0, 256, (3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        expected = model.eval()(image.float().div(255).unsqueeze(0))
        got = timed(
            image.float().div(255).unsqueeze(0).contiguous(memory_format=torch.channels_last)
        )
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-3)
    res = callback.measure(model, iter([image] * 3), "cpu")
    assert res["memory_format"] == "channels_last"
    assert (
        LatencyCallback(num_images=1, warmup=0, log=False).measure(model, iter([image] * 2), "cpu")[
            "memory_format"
        ]
        == "contiguous"
    )


@pytest.mark.parametrize("name", ["yolov5_n", "yoloz_n"])
def test_gflops_scale_exactly_with_the_pixels_at_stride_multiples(name):
    import yoloz
    from yoloz.callbacks.latency import exported_shape, gflops_at_shape
    from yoloz.models.summary import count_gflops

    model = yoloz.build_model(name, num_classes=4).eval()
    square = float(count_gflops(model, (256, 256)))
    rect = float(count_gflops(model, (160, 256)))
    assert gflops_at_shape(square, (256, 256), (160, 256)) == pytest.approx(rect, rel=1e-9)
    assert exported_shape({"export_shape": [1, 3, 256, 320], "img_size": 320}) == (256, 320)
    assert exported_shape({"img_size": 320}) == (320, 320)


def test_the_timed_nms_is_the_tested_modules_unless_given(
    tmp_path, tiny_module_class, tiny_loader, quiet_trainer, monkeypatch
):
    import dataclasses

    from yoloz.callbacks import latency
    from yoloz.settings import EVAL

    timed = []
    real_nms = latency.non_max_suppression
    monkeypatch.setattr(
        latency, "non_max_suppression", lambda out, s: timed.append(s) or real_nms(out, s)
    )
    module = tiny_module_class()
    assert latency.evaluation_settings(module) is EVAL  # a module without eval_settings
    module.eval_settings = dataclasses.replace(EVAL, conf_thres=0.3, max_det=7)
    quiet_trainer([LatencyCallback(num_images=2, warmup=0)], tmp_path).test(
        module, tiny_loader(4), verbose=False
    )
    assert timed == [module.eval_settings] * 2
    given = dataclasses.replace(EVAL, iou_thres=0.5)
    timed.clear()
    quiet_trainer([LatencyCallback(num_images=1, warmup=0, nms=given)], tmp_path).test(
        module, tiny_loader(4), verbose=False
    )
    assert timed == [given]


def test_the_arguments_rebuild_the_callback():
    from yoloz.settings import DETECT, LatencySettings

    callback = LatencyCallback(
        num_images=3, warmup=0, when="start", use_ema=False, half=False, fuse=False, nms=DETECT
    )
    again = LatencyCallback(**callback.arguments())
    assert again.arguments() == callback.arguments()
    assert again.settings == LatencySettings(3, 0, False, False) and again.nms is DETECT
    assert LatencyCallback.from_settings(again.settings).settings == again.settings
