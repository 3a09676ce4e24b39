"""The mhi10 preset: the paper's mapping, mirrored for a person facing the robot."""

from __future__ import annotations

from app.profile import profile_from_dict
from edge.commands import CartesianStep, GripperCommand, JointTarget, Stop
from edge.mapping import DEFAULT_MAPS, MAX_STEP_M, PRESET_LABELS
from edge.mhi_map import MHI10_LABELS, MHI_HOME_RAD
from export.render_gestures import LABELS


def test_the_preset_is_registered_with_the_renderer_labels():
    assert PRESET_LABELS["mhi10"] == MHI10_LABELS == LABELS
    assert set(DEFAULT_MAPS["mhi10"]) == set(MHI10_LABELS)


def test_directions_are_mirrored_and_steps_bounded():
    m = DEFAULT_MAPS["mhi10"]
    assert m["outward"] == CartesianStep("x", -0.05)  # the person's outward is the robot's -x
    assert m["inward"] == CartesianStep("x", +0.05)
    assert m["left"] == CartesianStep("y", -0.05)  # the person's left is the robot's right
    assert m["right"] == CartesianStep("y", +0.05)
    assert m["up"] == CartesianStep("z", +0.05) and m["down"] == CartesianStep("z", -0.05)
    assert m["open"] == GripperCommand(0.0) and m["close"] == GripperCommand(1.0)
    assert m["start"] == JointTarget(MHI_HOME_RAD) and m["stop"] == Stop()
    assert m["none"] is None
    assert all(abs(c.metres) <= MAX_STEP_M for c in m.values() if isinstance(c, CartesianStep))


def test_a_profile_can_name_the_preset():
    profile = profile_from_dict({"model": {"manifest": "models/mhi/manifest.json"},
                                 "decision": {"rest": ["none"]}, "map": {"preset": "mhi10"}})
    assert profile.actions()["up"] == CartesianStep("z", 0.05)
