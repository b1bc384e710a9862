"""Fixtures of tests/reliability (helpers live in relutil.py, importable by the test modules)."""
import pytest

from relutil import make_tiny_ref


@pytest.fixture(scope="session")
def tiny_ref(tmp_path_factory):
    """The tiny dataset (envs/configs/tiny.py), generated once per session by the CLI."""
    return make_tiny_ref(tmp_path_factory)
