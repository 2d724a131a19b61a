import pytest

from yoloz.errors import ConfigError, installed_version, report_errors


def test_a_torchvision_built_for_another_torch_is_one_line_naming_both_versions(capsys):
    @report_errors
    def task():
        raise RuntimeError("operator torchvision::nms does not exist")

    with pytest.raises(SystemExit) as stopped:
        task()
    assert stopped.value.code == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith(f"error: torchvision {installed_version('torchvision')} does not ")
    assert f"with torch {installed_version('torch')}" in line and "\n" not in line


def test_user_errors_exit_2_and_bugs_exit_1(capsys):
    for error, code, prefix in [
        (ConfigError("bad value"), 2, "error: bad value"),
        (KeyError("x"), 1, "internal error (KeyError): 'x'"),
    ]:

        @report_errors
        def task(error=error):
            raise error

        with pytest.raises(SystemExit) as stopped:
            task()
        assert stopped.value.code == code
        assert capsys.readouterr().err.startswith(prefix)
    assert installed_version("no-such-distribution-here") == "not installed"
