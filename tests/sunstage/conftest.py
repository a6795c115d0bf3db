"""Fixtures of the photometric tests: one synthetic capture per test worker."""

import pytest

from tests.sunstage.photometric_cases import synthetic_capture


@pytest.fixture(scope="session")
def model():
    from morphable import load_builtin

    return load_builtin()


@pytest.fixture(scope="session")
def sunny(tmp_path_factory, model):
    """12 frames at 96² rendered with the fit's own image model (our renderer), built once
    for all test workers."""
    return synthetic_capture(tmp_path_factory, model, "sunny", shared=True)
