"""Profiles: the committed ones load, errors name the field, the value and what is allowed."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import tomllib
from hypothesis import given, settings
from hypothesis import strategies as st

from app.profile import load_profile, profile_from_dict
from edge.commands import BaseVelocity, CartesianStep, GripperCommand, JointJog, Stop
from edge.errors import ConfigError
from edge.mapping import (
    DEFAULT_MAPS,
    PRESET_LABELS,
    DriveLimiter,
    DriveLimits,
    GestureMapper,
    parse_action,
)

REPO = Path(__file__).resolve().parents[1]
PROFILES = sorted((REPO / "profiles").glob("*.toml"))
DEVICE_PROFILES = [p for p in PROFILES if not p.name.endswith("-script.toml")]  # replay scripts


def minimal(**sections: dict[str, object]) -> dict[str, object]:
    table: dict[str, object] = {"model": {"manifest": "m.json"}}
    table.update(sections)
    return table


@pytest.mark.parametrize("path", DEVICE_PROFILES, ids=lambda p: p.name)
def test_committed_profiles_load(path: Path) -> None:
    profile = load_profile(path)
    assert profile.device.cores >= 1
    cfg = profile.decision_config()
    assert set(cfg.rest) <= set(cfg.labels)
    assert profile.model.intra_threads <= profile.device.cores


@pytest.mark.parametrize("path", DEVICE_PROFILES, ids=lambda p: p.name)
def test_device_profiles_state_what_issue_4_asks_rather_than_lean_on_defaults(
        path: Path) -> None:
    """Each names sensor, mode, model, threads, decision settings, robot targets, topics."""
    table = tomllib.loads(path.read_text(encoding="utf-8"))
    # what names the sensor depends on its kind: an armband's source and mode, a camera's
    # backend and size
    kind = table.get("sensor", {}).get("kind", "myo")
    sensor_keys = {"myo": ("source", "mode"), "camera": ("backend", "width", "height")}[kind]
    for section, key in (("device", "cores"), *(("sensor", k) for k in sensor_keys),
                         ("model", "manifest"), ("model", "variant"),
                         ("model", "intra_threads"), ("decision", "threshold"),
                         ("robots", "targets"), ("robots", "watchdog_ms")):
        assert key in table.get(section, {}), f"{path.name}: {section}.{key} is not stated"
    profile = load_profile(path)
    topics = table.get("topics", {})
    # every topic the profile's robots use is named in the file
    wanted = {"ur3": ("trajectory", "joint_states", "program_running"),
              "gripper": ("gripper_action",), "base": ("base_cmd",)}
    for robot in profile.robots.targets:
        for key in wanted[robot]:
            assert key in topics, f"{path.name}: robot {robot} needs topics.{key}"
    assert {"events", "diagnostics"} <= set(topics), f"{path.name}: events/diagnostics topics"


def test_the_three_devices_are_there() -> None:
    names = {load_profile(p).device.name for p in DEVICE_PROFILES}
    assert {"dev-2core", "rpi4", "jetson-nano"} <= names


def test_demo_script_names_real_recordings(myo_root: Path) -> None:
    script = REPO / "profiles" / "demo-script.toml"
    table = tomllib.loads(script.read_text())
    root = (script.parent / table["root"]).resolve()
    assert root == myo_root.resolve()
    labels = [s["label"] for s in table["segment"]]
    assert labels[:6] == ["neutral", "hand_close", "neutral", "hand_open", "neutral",
                          "wrist_flexion"]
    for seg in table["segment"]:
        f = root / seg["file"]
        assert f.is_file(), f
        i = int(f.stem.split("_")[1])
        assert PRESET_LABELS["shared7"][i % 7] == seg["label"]
        samples = f.stat().st_size // 16
        assert seg["seconds"] * 200 <= samples  # the segment fits in the recording


def test_relative_paths_resolve_against_the_profile(tmp_path: Path) -> None:
    (tmp_path / "p.toml").write_text('[model]\nmanifest = "../models/x.json"\n'
                                     '[sensor]\nreplay = "s.toml"\n')
    p = load_profile(tmp_path / "p.toml")
    assert p.manifest_path == (tmp_path.parent / "models" / "x.json").resolve()
    assert p.replay_path == tmp_path / "s.toml"


def test_unknown_field_names_it_and_the_allowed_ones() -> None:
    with pytest.raises(ConfigError) as exc:
        profile_from_dict(minimal(model={"manifest": "m.json", "threads": 2}))
    msg = str(exc.value)
    assert "model.threads" in msg and "intra_threads" in msg and "variant" in msg


def test_unknown_section_is_refused() -> None:
    with pytest.raises(ConfigError, match="'robot'.*robots"):
        profile_from_dict(minimal(robot={}))


@pytest.mark.parametrize(
    ("sections", "fragments"),
    [
        (dict(model={"manifest": "m", "variant": "int4"}), ["model.variant", "int4", "int8"]),
        (dict(sensor={"mode": "emg"}), ["sensor.mode", "emg", "smoothed"]),
        (dict(sensor={"source": "usb"}), ["sensor.source", "usb", "ble"]),
        (dict(robots={"gripper_interface": "Gripper"}), ["gripper_interface",
                                                         "ParallelGripperCommand"]),
        (dict(robots={"base_topic_type": "Twist3"}), ["base_topic_type", "TwistStamped"]),
        (dict(robots={"watchdog_ms": 2000}), ["robots.watchdog_ms", "2000", "500"]),
        (dict(robots={"targets": ["ur5"]}), ["robots.targets[0]", "ur5", "gripper"]),
        (dict(model={"manifest": "m", "intra_threads": "2"}), ["intra_threads", "integer"]),
        (dict(decision={"threshold": 2.0}), ["threshold", "2.0"]),
        (dict(arm={"reach_m": 0.8}), ["arm.reach_m", "0.8", "0.5"]),
        (dict(topics={"joint_states": "joint_states"}), ["topics.joint_states", "absolute"]),
        (dict(qos={"reliability": "best_effort"}), ["qos.reliability", "best_effort",
                                                    "reliable"]),
        (dict(qos={"depth": 10}), ["qos.depth", "10", "[1]"]),
        (dict(decision={"rest": ["relax"]}), ["decision.rest", "relax", "neutral"]),
        (dict(map={"gestures": {"wave": {"kind": "stop"}}}), ["map.gestures", "wave"]),
        (dict(map={"gestures": {"hand_close": {"kind": "jump"}}}), ["kind", "jump", "gripper"]),
        (dict(map={"gestures": {"hand_close": {"kind": "joint", "joint": "knee",
                                               "delta_deg": 5}}}), ["joint", "knee",
                                                                    "elbow_joint"]),
        (dict(map={"gestures": {"hand_close": {"kind": "joint", "joint": "elbow",
                                               "delta_deg": 90}}}), ["delta_deg", "15"]),
    ],
)
def test_bad_values_name_field_value_and_allowed(
    sections: dict[str, dict[str, object]], fragments: list[str]
) -> None:
    table = minimal()
    table.update(sections)
    with pytest.raises(ConfigError) as exc:
        profile_from_dict(table)
    for fragment in fragments:
        assert fragment in str(exc.value), (fragment, str(exc.value))


def test_missing_manifest_is_named() -> None:
    with pytest.raises(ConfigError, match="model.manifest"):
        profile_from_dict({"model": {}})


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\nmanifest = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_profile(bad)
    with pytest.raises(ConfigError, match="cannot read profile"):
        load_profile(tmp_path / "nope.toml")


def test_map_overrides_and_stop_gestures() -> None:
    p = profile_from_dict(minimal(map={"preset": "shared7", "gestures": {
        "hand_open": {"kind": "stop"},
        "wrist_flexion": {"kind": "cartesian", "axis": "z", "metres": 0.05},
        "hand_close": {"kind": "none"},
    }}))
    actions = p.actions()
    assert actions["hand_open"] == Stop()
    assert actions["wrist_flexion"] == CartesianStep("z", 0.05)
    assert actions["hand_close"] is None
    assert p.decision_config().stop == ("hand_open",)


def test_default_maps_follow_the_papers() -> None:
    myo = DEFAULT_MAPS["myo10"]
    assert myo["close"] == GripperCommand(1.0) and myo["open"] == GripperCommand(0.0)
    assert myo["fist"] == GripperCommand(0.5)
    right, left = myo["right"], myo["left"]
    assert isinstance(right, JointJog) and isinstance(left, JointJog)
    assert right.joint == left.joint == "shoulder_pan_joint"
    assert right.delta_rad < 0 < left.delta_rad
    assert {myo["thumb_up"].joint, myo["thumb_down"].joint} == {"shoulder_lift_joint"}  # type: ignore[union-attr]
    assert {myo["supination"].joint, myo["pronation"].joint} == {"wrist_3_joint"}  # type: ignore[union-attr]
    s7 = DEFAULT_MAPS["shared7"]
    assert s7["neutral"] is None
    assert s7["hand_close"] == GripperCommand(1.0) and s7["hand_open"] == GripperCommand(0.0)
    assert s7["wrist_flexion"].joint == "shoulder_pan_joint"  # type: ignore[union-attr]
    assert s7["radial_deviation"].joint == "shoulder_lift_joint"  # type: ignore[union-attr]
    for preset, actions in DEFAULT_MAPS.items():
        assert set(actions) <= set(PRESET_LABELS[preset])


def test_parse_action_kinds() -> None:
    assert parse_action("a", {"kind": "gripper", "position": 0.5}) == GripperCommand(0.5)
    jog = parse_action("a", {"kind": "joint", "joint": "wrist_3", "delta_deg": -10})
    assert jog == JointJog("wrist_3_joint", math.radians(-10))
    assert parse_action("a", {"kind": "drive", "v": 0.1}) == BaseVelocity(0.1, 0.0)
    with pytest.raises(ConfigError, match="unknown field 'speed'.*allowed"):
        parse_action("a", {"kind": "drive", "speed": 1})


def test_drive_limiter_ramps_and_clamps() -> None:
    lim = DriveLimiter(DriveLimits(max_v=0.3, max_acc=0.5, first_dt_s=0.1))
    ms = 1_000_000
    out = [lim.step(BaseVelocity(1.0, 0.0), i * 100 * ms) for i in range(10)]
    vs = [round(c.v, 6) for c in out]
    assert vs[:3] == [0.05, 0.1, 0.15]
    assert max(vs) == 0.3
    # After more than idle_s without a command, the base has braked: ramp from zero again.
    assert lim.step(BaseVelocity(0.3, 0.0), 10 * 100 * ms + 600 * ms).v == pytest.approx(0.05)


def test_held_gripper_gesture_is_sent_once_but_jogs_repeat() -> None:
    m = GestureMapper(DEFAULT_MAPS["shared7"], DriveLimits())
    assert m.command("hand_close", 0) == GripperCommand(1.0)
    assert m.command("hand_close", 1, repeat=True) is None
    assert isinstance(m.command("wrist_flexion", 2, repeat=True), JointJog)
    assert m.command("neutral", 3) is None


@pytest.mark.parametrize("name", ["max_v", "max_acc", "idle_s"])
def test_drive_limits_must_be_positive(name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        DriveLimits(**{name: 0.0})


EXPORTED = REPO / "models" / "emg-raw" / "manifest.json"


@pytest.mark.skipif(not EXPORTED.is_file(), reason="no exported model in models/emg-raw yet")
def test_demo_person_is_held_out_of_the_models_training() -> None:
    import json

    persons = json.loads(EXPORTED.read_text())["training"]["persons"]
    table = tomllib.loads((REPO / "profiles" / "demo-script.toml").read_text())
    person = table["segment"][0]["file"].split("/")[0]
    assert person in persons["test"]
    assert person not in persons["train"] and person not in persons["validation"]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.integers(0, 800)),
                min_size=1, max_size=60))
def test_drive_limiter_never_exceeds_its_limits(stream: list[tuple[float, float, int]]) -> None:
    lim = DriveLimits()
    limiter = DriveLimiter(lim)
    t, prev, prev_t = 0, BaseVelocity(0.0, 0.0), None
    for v, w, dt_ms in stream:
        t += dt_ms * 1_000_000
        out = limiter.step(BaseVelocity(v, w), t)
        assert abs(out.v) <= lim.max_v + 1e-12 and abs(out.w) <= lim.max_w + 1e-12
        if prev_t is None or (t - prev_t) / 1e9 > lim.idle_s:
            prev, dt = BaseVelocity(0.0, 0.0), lim.first_dt_s  # braked meanwhile
        else:
            dt = (t - prev_t) / 1e9
        assert abs(out.v - prev.v) <= lim.max_acc * dt + 1e-9
        assert abs(out.w - prev.w) <= lim.max_alpha * dt + 1e-9
        prev, prev_t = out, t
