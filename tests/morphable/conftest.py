"""Build the built-in head once per test session, into a temporary ``SUNSTAGE_HOME``.

The anny wheel is reused from the user's cache (or ``$SUNSTAGE_ANNY_WHEEL``) when present,
so the session downloads it at most once; it is hash-checked either way.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from morphable.assets import ANNY_WHEEL_NAME
from morphable.builtin import build_builtin, load_builtin, sunstage_home


@pytest.fixture(scope="session")
def built_home(tmp_path_factory) -> Path:
    home = tmp_path_factory.mktemp("sunstage_home")
    cached = sunstage_home() / "downloads" / ANNY_WHEEL_NAME
    saved = os.environ.get("SUNSTAGE_ANNY_WHEEL")
    if not saved and cached.is_file():
        os.environ["SUNSTAGE_ANNY_WHEEL"] = str(cached)
    try:
        build_builtin(home)
    finally:
        if saved is None:
            os.environ.pop("SUNSTAGE_ANNY_WHEEL", None)
    return home


@pytest.fixture(scope="session")
def model(built_home):
    return load_builtin(0, built_home, build=False)


@pytest.fixture(scope="session")
def model_lod1(built_home):
    return load_builtin(1, built_home, build=False)


@pytest.fixture(scope="session")
def wheel_path(built_home) -> Path:
    env = os.environ.get("SUNSTAGE_ANNY_WHEEL")
    if env:
        return Path(env)
    cached = sunstage_home() / "downloads" / ANNY_WHEEL_NAME
    return cached if cached.is_file() else built_home / "downloads" / ANNY_WHEEL_NAME
