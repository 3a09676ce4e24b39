"""Shared test set-up: where the real data is, ROS isolation, hardware opt-in."""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path

import pytest

from drivers.ros.discovery import PROFILE_FILE_NAME, PROFILE_VARIABLES, profile_xml, users_profile

REPO = Path(__file__).resolve().parents[1]
# The shared data is read in place; GESTURE_EDGE_DATA points elsewhere.
DATA = Path(os.environ.get("GESTURE_EDGE_DATA", REPO.parent / "shared" / "data"))

# Keep every ROS 2 participant of this test run on this machine and on its own domain,
# so parallel runs (another developer, CI) never see each other's topics.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 100)))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

# This process's own participants (the tests' probes) announce themselves as often as those
# edge-run starts (drivers.ros.discovery). A probe made before the robots start is otherwise
# found by them only at its next periodic announcement, up to 3 s later, and misses what the
# robots publish meanwhile. Fast DDS reads the file once, at this process's first participant,
# so it is set here, at import. A Fast DDS profile of the user's is kept.
if users_profile(os.environ, Path.cwd()) is None:
    HARNESS_DDS_PROFILE = Path(tempfile.mkdtemp(prefix="gesture-edge-tests-")) / PROFILE_FILE_NAME
    HARNESS_DDS_PROFILE.write_text(profile_xml(), encoding="utf-8")
    for _name in PROFILE_VARIABLES:
        os.environ[_name] = str(HARNESS_DDS_PROFILE)
    # Children started through tests/test_e2e_run.child_env() do not inherit it, so that
    # edge-run writes and reports its own profile, as it does for a user.
    os.environ["GESTURE_EDGE_TEST_DDS_PROFILE"] = str(HARNESS_DDS_PROFILE)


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
