import numpy as np
import torch

from yoloz.callbacks import (
    plot_confidence_curve,
    plot_confusion_matrix,
    plot_map_by_size,
    plot_pr_curves,
    save_test_plots,
)
from yoloz.metrics import SizeBinnedMAP


def computed_metric():
    metric = SizeBinnedMAP(3, class_names=["yellow", "blue", "orange"], class_subset=[0, 1])
    g = torch.Generator().manual_seed(0)
    for _ in range(6):
        xy = torch.rand(6, 2, generator=g) * 300
        wh = torch.rand(6, 2, generator=g) * 120 + 4
        gt = torch.cat((xy, xy + wh), 1)
        labels = torch.randint(0, 2, (6,), generator=g)  # no "orange" ground truth
        det = gt + torch.randn(6, 4, generator=g) * 3
        metric.update(
            [{"boxes": det, "scores": torch.rand(6, generator=g), "labels": labels}],
            [{"boxes": gt, "labels": labels}],
        )
    return metric, metric.compute()


def test_plots_are_pngs(tmp_path):
    metric, results = computed_metric()
    paths = [
        plot_pr_curves(metric.details, tmp_path / "pr.png"),
        plot_map_by_size(results, metric.details, tmp_path / "size.png"),
        plot_confusion_matrix(np.eye(4, dtype=int) * 5, metric.class_names, tmp_path / "cm.png"),
    ]
    for path in paths:
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_confidence_curves_agree_with_best_f1(tmp_path):
    metric, results = computed_metric()
    d = metric.details
    grid = d["confidence_grid"].numpy()
    f1, p, r = (d[k].numpy() for k in ("f1_conf", "precision_conf", "recall_conf"))
    assert grid.shape == (101,) and f1.shape == p.shape == r.shape == (3, 101)
    assert (np.diff(r, axis=1) <= 1e-12).all() and (r[2] == 0).all()  # no orange ground truth
    assert np.allclose(f1, np.divide(2 * p * r, p + r, out=np.zeros_like(p), where=p + r > 0))
    # The best mean F1 on the grid is at most the best over every score (the metric's own).
    mean_f1 = f1[:2].mean(0)
    assert mean_f1.max() <= float(results["f1"]) + 1e-9
    assert mean_f1.max() > float(results["f1"]) - 0.1
    paths = save_test_plots(results, d, np.eye(4, dtype=int), tmp_path)
    for kind in ("F1_curve", "P_curve", "R_curve"):
        assert paths[kind] == tmp_path / f"{kind}.png"
        assert paths[kind].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_confidence_curve_stays_small_at_80_classes(tmp_path):
    names = [f"class{k}" for k in range(80)]
    details = {
        "confidence_grid": np.linspace(0, 1, 101),
        "f1_conf": np.sin(np.linspace(0, np.pi, 101))[None] * np.linspace(0.2, 1, 80)[:, None],
        "num_gt_per_class": np.ones(80, dtype=int),
        "class_names": names,
    }
    path = plot_confidence_curve(details, "F1_curve", tmp_path / "F1_curve.png")
    from PIL import Image

    with Image.open(path) as image:
        assert max(image.size) <= 1400  # the class names are not in the legend
