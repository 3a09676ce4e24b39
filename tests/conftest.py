"""Shared test set-up: where the real data is, ROS isolation, hardware opt-in."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# The shared data is read in place; GESTURE_EDGE_DATA points elsewhere.
DATA = Path(os.environ.get("GESTURE_EDGE_DATA", REPO.parent / "shared" / "data"))

# Keep every ROS 2 participant of this test run on this machine and on its own domain,
# so parallel runs (another developer, CI) never see each other's topics.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 100)))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--hardware", action="store_true", help="run tests that need a real armband or camera"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs hardware; pass --hardware to run")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real recordings in ../shared/data (fails loudly when absent: they are required)."""
    if not (DATA / "myo-armband-dataset").is_dir():
        pytest.fail(f"shared data not found at {DATA}; set GESTURE_EDGE_DATA to its folder")
    return DATA


@pytest.fixture(scope="session")
def myo_root(shared_data: Path) -> Path:
    return shared_data / "myo-armband-dataset" / "PreTrainingDataset"
