"""Fixtures of tests/reliability (helpers live in relutil.py, importable by the test modules)."""
import pytest


@pytest.fixture(scope="session")
def tiny_ref(tiny_model_data):
    """The tiny dataset (envs/configs/tiny.py), generated once per session by the CLI
    (tests/conftest.py's `tiny_model_data`; never modified by a test)."""
    return tiny_model_data
