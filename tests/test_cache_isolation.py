import os

import pytest


@pytest.fixture(scope="session")
def session_cache_dir() -> str | None:
    """What a session fixture sees: set up before the tests' function fixtures."""
    return os.environ.get("YOLOZ_CACHE_DIR")


def test_session_fixtures_already_see_the_temporary_cache(session_cache_dir, tmp_path_factory):
    assert session_cache_dir == str(tmp_path_factory.getbasetemp() / "yoloz-cache")
    assert not session_cache_dir.startswith(os.path.expanduser("~"))
