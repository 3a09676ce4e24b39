"""Fast DDS participant discovery that does not wait for the periodic announcement.

A Fast DDS participant announces itself (SPDP ``DATA(p)``) a few times at start
(``initialAnnouncements``: 5 at 100 ms by default) and then once per ``leaseAnnouncement``
period (3 s by default). ``edge-run`` starts its ROS node after the simulated robots are up,
so the node often joins after the robots' initial announcements and, in about half the runs,
found them only at their next periodic one: start to first decision 6.2-6.5 s instead of
2.2-2.7 s (profiles/reports/dev-2core-startup.md). ``discovery_profile_env`` writes a
participant profile with a short announcement period and, while it lasts, points Fast DDS at
it through the environment, so every participant ``edge-run`` creates (its node, and the
simulators, which inherit the environment) is found within one short period of joining,
whatever the order.

Only discovery timing changes: no QoS, transport, domain or discovery range. A user's own
profile file (``FASTRTPS_DEFAULT_PROFILES_FILE`` for Fast DDS 2.x, as in Jazzy,
``FASTDDS_DEFAULT_PROFILES_FILE`` for 3.x, or a ``DEFAULT_FASTRTPS_PROFILES.xml`` /
``DEFAULT_FASTDDS_PROFILES.xml`` in the working folder) is kept as it is and nothing is
written; ``edge-run`` says so. Other RMWs ignore these variables.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping, MutableMapping
from dataclasses import dataclass
from pathlib import Path

# The variable each Fast DDS generation reads its default profiles file from (2.x: Jazzy).
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
# The file each generation loads from the working folder when its variable is unset.
WORKING_FOLDER_FILES = ("DEFAULT_FASTRTPS_PROFILES.xml", "DEFAULT_FASTDDS_PROFILES.xml")
PROFILE_FILE_NAME = "gesture-edge-fastdds-discovery.xml"


@dataclass(frozen=True)
class DiscoveryTiming:
    """Announcement timing of the participants ``edge-run`` creates, in seconds.

    ``announcement_period_s`` bounds how long a participant that joins late waits to hear
    of the others: 0.25 s against Fast DDS's 3 s. It costs one small datagram per
    participant and peer per period (a run's 4 participants: a few dozen a second on
    loopback, each a few hundred bytes).
    ``lease_duration_s`` is Fast DDS's default (20 s): how long a silent peer counts as
    alive is unchanged. The initial burst (10 at 50 ms) covers the first half second.
    """

    announcement_period_s: float = 0.25
    initial_count: int = 10
    initial_period_s: float = 0.05
    lease_duration_s: float = 20.0

    def __post_init__(self) -> None:
        if not 0 < self.announcement_period_s < self.lease_duration_s:
            raise ValueError(f"announcement_period_s = {self.announcement_period_s}; allowed:"
                             f" 0 < period < lease_duration_s ({self.lease_duration_s}), or"
                             " peers would drop each other between announcements")
        if self.initial_count < 1 or self.initial_period_s <= 0:
            raise ValueError(f"initial announcements {self.initial_count} at"
                             f" {self.initial_period_s} s; allowed: count >= 1, period > 0")


def _duration_xml(tag: str, seconds: float, indent: str) -> str:
    sec = int(seconds)
    nanosec = round((seconds - sec) * 1e9)
    return (f"{indent}<{tag}>\n{indent}    <sec>{sec}</sec>\n"
            f"{indent}    <nanosec>{nanosec}</nanosec>\n{indent}</{tag}>\n")


def profile_xml(timing: DiscoveryTiming = DiscoveryTiming()) -> str:
    """The Fast DDS XML: one default participant profile holding only the discovery timing
    (``rtps/builtin/discovery_config``), so everything else keeps Fast DDS's and the RMW's
    defaults."""
    ind = " " * 24
    body = (_duration_xml("leaseDuration", timing.lease_duration_s, ind)
            + _duration_xml("leaseAnnouncement", timing.announcement_period_s, ind)
            + f"{ind}<initialAnnouncements>\n{ind}    <count>{timing.initial_count}</count>\n"
            + _duration_xml("period", timing.initial_period_s, ind + "    ")
            + f"{ind}</initialAnnouncements>\n")
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n'
            "<!-- Written by edge-run (drivers.ros.discovery): discovery timing only. -->\n"
            '<dds xmlns="http://www.eprosima.com">\n'
            "    <profiles>\n"
            '        <participant profile_name="gesture_edge_discovery"'
            ' is_default_profile="true">\n'
            "            <rtps>\n"
            "                <builtin>\n"
            "                    <discovery_config>\n"
            f"{body}"
            "                    </discovery_config>\n"
            "                </builtin>\n"
            "            </rtps>\n"
            "        </participant>\n"
            "    </profiles>\n"
            "</dds>\n")


def users_profile(environ: Mapping[str, str], cwd: Path) -> str | None:
    """Where the user's own Fast DDS profile comes from (a variable or a file in ``cwd``),
    or None when there is none."""
    for name in PROFILE_VARIABLES:
        if environ.get(name):
            return f"{name}={environ[name]}"
    for name in WORKING_FOLDER_FILES:
        if (cwd / name).is_file():
            return str(cwd / name)
    return None


@contextlib.contextmanager
def discovery_profile_env(folder: Path, environ: MutableMapping[str, str] | None = None,
                          cwd: Path | None = None,
                          timing: DiscoveryTiming = DiscoveryTiming()) -> Iterator[str]:
    """Write the discovery profile into ``folder`` and point ``environ`` (default
    ``os.environ``) at it while the context lasts, for this process's participants and every
    child started meanwhile; yields one line for the user. The variables are restored on
    exit. With a profile of the user's, changes nothing and says so. Enter it before the
    first participant is created: Fast DDS reads the file once per process, then. Never
    blocks beyond writing one small file."""
    env = os.environ if environ is None else environ
    theirs = users_profile(env, Path.cwd() if cwd is None else cwd)
    if theirs is not None:
        yield (f"your Fast DDS profile ({theirs}) is kept; a participant that joins late may"
               " wait for its peers' periodic announcement")
        return
    path = folder / PROFILE_FILE_NAME
    path.write_text(profile_xml(timing), encoding="utf-8")
    before = {name: env.get(name) for name in PROFILE_VARIABLES}
    for name in PROFILE_VARIABLES:
        env[name] = str(path)
    try:
        yield f"announcements every {timing.announcement_period_s:g} s ({PROFILE_FILE_NAME})"
    finally:
        for name, value in before.items():
            if value is None:
                env.pop(name, None)
            else:
                env[name] = value
