"""GestureMapper: the stop gestures are found once, from a map that cannot change afterwards."""

from __future__ import annotations

import pytest

from edge.commands import GripperCommand, Stop
from edge.mapping import DEFAULT_MAPS, DriveLimits, GestureMapper, stop_gestures


def test_stop_gestures_are_computed_once_from_a_read_only_map() -> None:
    given = dict(DEFAULT_MAPS["shared7_base"], hand_open=Stop())
    mapper = GestureMapper(given, DriveLimits())
    assert mapper.stop_gestures == ("hand_close", "hand_open")
    assert "stop_gestures" in vars(mapper)  # an attribute, not recomputed per call
    with pytest.raises(TypeError):
        mapper.actions["neutral"] = Stop()  # type: ignore[index]
    given["neutral"] = Stop()  # the caller's dict is not the mapper's
    assert mapper.stop_gestures == ("hand_close", "hand_open")
    assert mapper.command("neutral", 0) is None


def test_stop_gestures_of_a_map_without_stop_is_empty() -> None:
    assert stop_gestures({"a": GripperCommand(1.0), "b": None}) == ()
    assert GestureMapper(DEFAULT_MAPS["shared7"], DriveLimits()).stop_gestures == ()
