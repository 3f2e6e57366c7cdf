"""Fixtures of tests/kinemetric/io/; the helpers they use live in helpers.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.kinemetric.io.helpers import (
    BANDAI_DASH,
    HDM05_SQUAT,
    HDM05_SQUAT_ASF,
)


@pytest.fixture(scope="session")
def bandai_dash(mocap_dev: Path) -> Path:
    """The Bandai Namco clip whose motion is carried by ``joint_Root``."""
    return mocap_dev / BANDAI_DASH


@pytest.fixture(scope="session")
def hdm05_squat(mocap_dev: Path) -> tuple[Path, Path]:
    """One HDM05 AMC clip and its ASF."""
    return mocap_dev / HDM05_SQUAT, mocap_dev / HDM05_SQUAT_ASF
