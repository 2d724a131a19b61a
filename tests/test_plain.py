"""yoloz.plain: plain values of configs, arrays, tensors and paths, without importing them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
import yaml

from yoloz.plain import to_plain


def test_to_plain_converts_configs_numpy_tensors_and_paths():
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"a": {"b": [1, 2]}, "c": "${a.b}", 3: (4, 5)})
    assert to_plain(cfg) == {"a": {"b": [1, 2]}, "c": [1, 2], "3": [4, 5]}
    value = {
        "np_int": np.int64(3),
        "np_float": np.float32(0.5),
        "array": np.arange(3),
        "scalar_tensor": torch.tensor(2.5),
        "one_element": torch.tensor([7]),
        "tensor": torch.tensor([[1, 2], [3, 4]]),
        "path": Path("/tmp/x"),
        "tuple": (1, (2, 3)),
        "plain": [None, True, 1, 1.5, "s"],
    }
    plain = to_plain(value)
    assert plain == {
        "np_int": 3,
        "np_float": 0.5,
        "array": [0, 1, 2],
        "scalar_tensor": 2.5,
        "one_element": 7,
        "tensor": [[1, 2], [3, 4]],
        "path": "/tmp/x",
        "tuple": [1, [2, 3]],
        "plain": [None, True, 1, 1.5, "s"],
    }
    assert type(plain["np_int"]) is int and type(plain["np_float"]) is float
    yaml.safe_dump(plain)  # nothing but plain types left


def test_to_plain_leaves_other_objects_or_applies_default():
    class Thing:
        def __str__(self) -> str:
            return "thing"

    thing = Thing()
    assert to_plain({"x": [thing]})["x"][0] is thing
    assert to_plain({"x": [thing], "n": np.float64(1.0)}, default=str) == {"x": ["thing"], "n": 1.0}


def test_the_module_imports_no_array_or_config_library():
    code = (
        "import sys; import yoloz.plain; "
        "print([m for m in ('torch', 'numpy', 'omegaconf') if m in sys.modules])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
