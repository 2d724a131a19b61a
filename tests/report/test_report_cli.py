import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

from yoloz.cli.report import main

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def test_console_script_is_declared():
    text = PYPROJECT.read_text()
    (target,) = re.findall(r'^yoloz-report = "([\w.:]+)"$', text, flags=re.MULTILINE)
    module, _, name = target.partition(":")
    assert getattr(importlib.import_module(module), name) is main
    assert re.search(r'^    "yoloz\.report",$', text, flags=re.MULTILINE)


def test_main_writes_the_report(multirun, tmp_path, capsys):
    out = tmp_path / "cli"
    main([str(multirun), "--out", str(out)])
    captured = capsys.readouterr()
    assert "## Scale S" in captured.out
    assert "| yolov5 | 2 | 0.9100 ± 0.0141 | 0.8200 ± 0.0283 | 0.9000 ± 0.0141 |" in captured.out
    assert captured.err.strip() == f"wrote 9 files to {out}"
    assert (out / "report.md").read_text() == captured.out


def _error_line(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    return err.strip()


def test_user_errors_are_one_line_exit_2(tmp_path, write_run, model_cfg, capsys):
    out = str(tmp_path / "out")
    missing = tmp_path / "missing"
    assert _error_line([str(missing), "--out", out], capsys) == (
        f"error: {missing}: no such file or folder"
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _error_line([str(empty), "--out", out], capsys) == (
        f"error: {empty}: no usable results.json found"
    )
    broken = tmp_path / "runs" / "bad" / "results.json"
    write_run(tmp_path / "runs" / "ok", model_cfg("s"), 0.9, 0.8, 100.0)
    broken.parent.mkdir()
    broken.write_text('{"metrics": ')
    line = _error_line([str(tmp_path / "runs"), "--out", out], capsys)
    assert line.startswith(f"error: {broken}: not valid JSON")
    main([str(tmp_path / "runs"), "--out", out, "--skip-broken"])
    assert f"warning: skipped {broken}: not valid JSON" in capsys.readouterr().err


def test_command_line_process(multirun, tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "yoloz.cli.report", str(tmp_path / "nope"), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 2
    assert done.stderr == f"error: {tmp_path / 'nope'}: no such file or folder\n"
