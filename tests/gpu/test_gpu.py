"""The GPU tier (``pytest -m gpu``): skipped on machines without CUDA.

A short fp16 training run, DDP on every visible GPU, fp16 batch-1 latency (eager, CUDA graphs,
TensorRT when installed) and the TensorRT export. ``tools/gpu_check.py`` runs this tier and
the GPU quickstart and prints the figures.
"""

import json
import math

import pytest
import torch

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def _train(overrides, out):
    from yoloz.tasks.api import train_from_overrides

    return train_from_overrides(overrides, output_dir=out)


@pytest.fixture(scope="module")
def gpu_run(tmp_path_factory):
    """Two epochs of yolov5_n at 320 px in fp16 mixed precision on one GPU."""
    out = tmp_path_factory.mktemp("gpu") / "fp16"
    result = _train(
        [
            "model=yolov5_n",
            "data=synthetic_cones",
            "data.synthetic.num_images=64",
            "img_size=320",
            "batch_size=16",
            "workers=2",
            "trainer=gpu",
            "trainer.devices=1",
            "trainer.precision=16-mixed",
            "trainer.max_epochs=2",
            "logger=none",
        ],
        out,
    )
    return out, result


def test_fp16_training_runs_and_tests(gpu_run):
    out, _ = gpu_run
    results = json.loads((out / "results.json").read_text())
    assert results["device"].startswith("cuda") and "16" in results["precision"]
    assert math.isfinite(results["metrics"]["loss"])
    assert results["latency"]["precision"] == "fp16"
    assert (out / "best.ckpt").is_file()


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="DDP needs two or more GPUs")
def test_ddp_on_every_visible_gpu(tmp_path):
    count = torch.cuda.device_count()
    result = _train(
        [
            "model=yolov5_n",
            "data=synthetic_cones",
            "data.synthetic.num_images=64",
            "img_size=256",
            "batch_size=8",
            "workers=2",
            "trainer=ddp",
            f"trainer.devices={count}",
            "trainer.max_epochs=1",
            "logger=none",
        ],
        tmp_path / "ddp",
    )
    results = json.loads((tmp_path / "ddp" / "results.json").read_text())
    assert results["num_images"] > 0 and result is not None


def test_fp16_latency_eager_and_cuda_graphs():
    from yoloz import build_model
    from yoloz.callbacks import LatencyCallback

    model = build_model("yolov5_s", 4)
    images = iter(lambda: torch.randint(0, 255, (3, 640, 640), dtype=torch.uint8), None)
    eager = LatencyCallback(num_images=50, warmup=10, log=False).measure(model, images, "cuda")
    assert eager["precision"] == "fp16" and eager["inference_ms"] < 50
    fused = model.cuda().eval().fuse().half()
    static = torch.zeros(1, 3, 640, 640, device="cuda", dtype=torch.half)
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream), torch.no_grad():
        for _ in range(3):
            fused(static)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph), torch.no_grad():
        out = fused(static)
    static.copy_(torch.rand_like(static))
    graph.replay()
    torch.cuda.synchronize()
    with torch.no_grad():
        expected = fused(static)
    torch.testing.assert_close(out, expected, atol=1e-1, rtol=1e-2)


def test_tensorrt_export_passes_its_self_check(tmp_path):
    pytest.importorskip("tensorrt")
    from yoloz.export import export, load_runtime

    result = export(
        model="yolov5_n", format="tensorrt", half=True, img_size=640, device="cuda", out=tmp_path
    )
    assert result.check["passed"] and result.metadata["precision"] == "fp16"
    runtime = load_runtime(tmp_path, device="cuda")
    out = runtime(torch.rand(1, 3, 640, 640, device="cuda"))
    assert out.is_cuda and out.shape[-1] == 9


def test_onnx_export_runs_on_cuda_provider(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        pytest.skip("onnxruntime without the CUDA provider (pip install onnxruntime-gpu)")
    from yoloz.export import export, load_runtime

    export(model="yolov5_n", img_size=320, out=tmp_path, device="cpu")
    runtime = load_runtime(tmp_path, device="cuda")
    assert "CUDAExecutionProvider" in runtime.session.get_providers()


def test_deterministic_gpu_runs_repeat(tmp_path):
    """``trainer.deterministic=true`` on a GPU: two short fp32 runs of a seed end with equal
    weights (the README states what the setting costs and what stays nondeterministic)."""
    from yoloz.tasks.api import train_from_overrides

    overrides = [
        "experiment=none",
        "model=yolov5_n",
        "data.synthetic.num_images=64",
        "img_size=256",
        "batch_size=16",
        "nominal_batch_size=16",
        "workers=2",
        "trainer=gpu",
        "trainer.precision=32-true",
        "trainer.deterministic=true",
        "trainer.benchmark=false",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=3",
        "trainer.limit_val_batches=1",
        "module.anchor_generations=20",
        "logger=none",
        "test_after_fit=false",
    ]
    weights = []
    for name in ("a", "b"):
        train_from_overrides(overrides, output_dir=tmp_path / name)
        ckpt = torch.load(tmp_path / name / "last.ckpt", map_location="cpu", weights_only=True)
        weights.append(ckpt["state_dict"])
    assert [k for k in weights[0] if not torch.equal(weights[0][k], weights[1][k])] == []


@pytest.mark.parametrize(
    ("precision", "channels_last", "compile"),
    [
        ("32-true", False, False),
        ("32-true", True, False),
        ("16-mixed", True, False),
        ("bf16-mixed", True, False),
        ("16-mixed", True, True),
    ],
)
def test_training_step_speed_modes_learn_on_a_gpu(precision, channels_last, compile):
    """Each speed mode a GPU user expects: a few steps with a finite, falling loss."""
    from yoloz.models import model_config
    from yoloz.module import YoloZModule

    if compile:
        pytest.importorskip("triton")
    device = torch.device("cuda")
    torch.manual_seed(0)
    module = YoloZModule(
        model_config("yolov5_n"),
        4,
        ["a", "b", "c", "d"],
        {"lr0": 0.01},
        320,
        batch_size=8,
        nominal_batch_size=8,
        channels_last=channels_last,
        compile=compile,
        autoanchor=False,
    ).to(device)
    module.prepare_training(device)
    dtype = {"16-mixed": torch.float16, "bf16-mixed": torch.bfloat16}.get(precision)
    scaler = torch.amp.GradScaler("cuda") if dtype is torch.float16 else None
    optimizer = torch.optim.SGD(module.model.parameters(), lr=0.01, momentum=0.9)
    loss_fn = module.build_loss()
    images = torch.randint(0, 256, (8, 3, 320, 320), dtype=torch.uint8, device=device)
    targets = torch.tensor([[i, i % 4, 0.5, 0.5, 0.1, 0.15] for i in range(8)], device=device)
    losses = []
    for _ in range(5):
        with torch.autocast("cuda", dtype=dtype or torch.float32, enabled=dtype is not None):
            preds = module.train_forward(module.batch_images({"images": images}))
            loss, _ = loss_fn(preds, targets)
        (scaler.scale(loss) if scaler else loss).backward()
        if scaler:
            scaler.step(optimizer)
            scaler.update()
        else:
            optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        losses.append(float(loss))
    assert all(math.isfinite(v) for v in losses) and losses[-1] < losses[0]
