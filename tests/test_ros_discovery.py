"""drivers.ros.discovery: the Fast DDS discovery profile edge-run hands its participants."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from drivers.ros.discovery import (
    PROFILE_FILE_NAME,
    PROFILE_VARIABLES,
    DiscoveryTiming,
    discovery_profile_env,
    profile_xml,
)

NS = {"f": "http://www.eprosima.com"}
DISCOVERY = "f:profiles/f:participant/f:rtps/f:builtin/f:discovery_config"


def seconds(element: ET.Element | None) -> float:
    assert element is not None
    return int(element.findtext("f:sec", namespaces=NS)) + int(
        element.findtext("f:nanosec", namespaces=NS)) / 1e9


def test_the_profile_is_one_default_participant_with_the_discovery_timing_only() -> None:
    timing = DiscoveryTiming(announcement_period_s=0.25, initial_count=7, initial_period_s=0.05,
                             lease_duration_s=20.0)
    root = ET.fromstring(profile_xml(timing))
    participants = root.findall("f:profiles/f:participant", NS)
    assert len(participants) == 1 and participants[0].get("is_default_profile") == "true"
    cfg = root.find(DISCOVERY, NS)
    assert cfg is not None
    assert [child.tag.split("}")[1] for child in cfg] == [
        "leaseDuration", "leaseAnnouncement", "initialAnnouncements"]
    assert seconds(cfg.find("f:leaseDuration", NS)) == 20.0
    assert seconds(cfg.find("f:leaseAnnouncement", NS)) == 0.25
    assert cfg.findtext("f:initialAnnouncements/f:count", namespaces=NS) == "7"
    assert seconds(cfg.find("f:initialAnnouncements/f:period", NS)) == 0.05
    rtps = root.find("f:profiles/f:participant/f:rtps", NS)
    assert rtps is not None and [c.tag.split("}")[1] for c in rtps] == ["builtin"]


def test_an_announcement_period_not_inside_the_lease_is_refused() -> None:
    with pytest.raises(ValueError, match="announcement_period_s = 30"):
        DiscoveryTiming(announcement_period_s=30.0)
    with pytest.raises(ValueError, match="count >= 1"):
        DiscoveryTiming(initial_count=0)


def test_the_variables_point_at_the_written_file_while_the_context_lasts(tmp_path: Path) -> None:
    env: dict[str, str] = {"OTHER": "x"}
    with discovery_profile_env(tmp_path, env, cwd=tmp_path) as line:
        path = tmp_path / PROFILE_FILE_NAME
        assert all(env[name] == str(path) for name in PROFILE_VARIABLES)
        assert path.read_text(encoding="utf-8") == profile_xml()
        assert "announcements every 0.25 s" in line
    assert env == {"OTHER": "x"}


@pytest.mark.parametrize("variable", PROFILE_VARIABLES)
def test_a_users_profile_variable_is_kept_and_named(tmp_path: Path, variable: str) -> None:
    env = {variable: "/home/me/my-fastdds.xml"}
    with discovery_profile_env(tmp_path, env, cwd=tmp_path) as line:
        assert env == {variable: "/home/me/my-fastdds.xml"}
        assert f"{variable}=/home/me/my-fastdds.xml" in line and "kept" in line
    assert env == {variable: "/home/me/my-fastdds.xml"}
    assert not (tmp_path / PROFILE_FILE_NAME).exists()


def test_a_users_profile_in_the_working_folder_is_kept(tmp_path: Path) -> None:
    (tmp_path / "DEFAULT_FASTRTPS_PROFILES.xml").write_text("<dds/>", encoding="utf-8")
    env: dict[str, str] = {}
    with discovery_profile_env(tmp_path / "out", env, cwd=tmp_path) as line:
        assert env == {} and "DEFAULT_FASTRTPS_PROFILES.xml" in line


def _participant_output(profile: Path) -> str:
    """Create one rclpy node with ``profile`` as the Fast DDS default file; what it printed
    (Fast DDS logs to stdout)."""
    pytest.importorskip("rclpy")
    env = {**os.environ, "FASTRTPS_DEFAULT_PROFILES_FILE": str(profile),
           "FASTDDS_DEFAULT_PROFILES_FILE": str(profile),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    code = ("import rclpy; rclpy.init(); n = rclpy.create_node('discovery_profile_check');"
            " n.destroy_node(); rclpy.shutdown(); print('created')")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and "created" in done.stdout, done.stderr
    return done.stdout + done.stderr


def test_fast_dds_reads_the_profile_without_an_error(tmp_path: Path) -> None:
    good = tmp_path / "good.xml"
    good.write_text(profile_xml(), encoding="utf-8")
    assert "XMLPARSER" not in _participant_output(good)
    # The check can fail: Fast DDS does read this file, and names a value it cannot parse.
    bad = tmp_path / "bad.xml"
    bad.write_text(profile_xml().replace("<count>10</count>", "<count>ten</count>"),
                   encoding="utf-8")
    assert "XMLPARSER" in _participant_output(bad)
