"""The [camera] profile section: validated on load, errors naming field, value and allowed."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.camera import CameraSensor
from drivers.camera.config import Backend, CameraConfig, ColorOrder, camera_config_from_dict
from drivers.camera.replay import ReplayBackend, load_script
from edge.errors import ConfigError
from edge.frames import Frame, LatestFrame
from tests.camera_fakes import FakeClock

REPO = Path(__file__).resolve().parents[1]


class _Recorder(LatestFrame):
    """A slot that also keeps every frame put into it (to check a whole replay)."""

    def __init__(self, seen: list[Frame]) -> None:
        super().__init__()
        self.seen = seen

    def put(self, frame: Frame) -> None:
        self.seen.append(frame)
        super().put(frame)


def test_defaults_and_a_full_table():
    assert CameraConfig().backend is Backend.OPENCV and CameraConfig().size == (640, 480)
    config = camera_config_from_dict({
        "backend": "picamera2", "device": 0, "width": 320, "height": 240, "fps": 15,
        "color": "bgr", "max_age_ms": 150, "reconnect": False})
    assert config.backend is Backend.PICAMERA2 and config.device == "0"
    assert config.color is ColorOrder.BGR and config.fps == 15.0 and not config.reconnect
    assert config.period_ns == 66_666_667


@pytest.mark.parametrize(("table", "match"), [
    ({"backend": "v4l2"}, r"camera.backend = 'v4l2' is not allowed; allowed: \['picamera2', "
                          r"'opencv', 'replay'\]"),
    ({"color": "yuv"}, r"camera.color = 'yuv'"),
    ({"width": 4000}, r"camera.width = 4000 is not allowed; allowed: pixels 16..1920"),
    ({"fps": 0}, r"camera.fps = 0.0"),
    ({"fps": "30"}, r"camera.fps = '30' is not allowed; allowed: a finite number"),
    ({"max_age_ms": -1}, r"camera.max_age_ms"),
    ({"loop": 1}, r"camera.loop = 1 is not allowed; allowed: true or false"),
    ({"frame_rate": 30}, r"unknown field 'camera.frame_rate'"),
    ({"backend": "replay"}, r"camera.replay = .. .*\(backend replay needs one\)"),
    ({"backend": "opencv", "faults": {"drop": 0.1}}, r"only for backend replay"),
    ({"backend": "replay", "replay": "x.toml", "faults": {"drop": 1.0}},
     r"camera.faults.drop = 1.0 is not allowed; allowed: a fraction in \[0, 1\)"),
    ({"backend": "replay", "replay": "x.toml", "faults": {"stall_after": 1}},
     r"unknown field 'camera.faults.stall_after'"),
])
def test_bad_values_name_field_value_and_allowed(table: dict, match: str):
    with pytest.raises(ConfigError, match=match):
        camera_config_from_dict(table)


def test_a_replay_override_switches_the_backend_and_keeps_the_rest():
    live = camera_config_from_dict({"backend": "picamera2", "width": 320, "height": 240})
    replay = live.with_replay("/tmp/x.toml")
    assert replay.backend is Backend.REPLAY and replay.replay == "/tmp/x.toml"
    assert replay.size == (320, 240)


def test_the_camera_demo_script_plays_real_photos(shared_data: Path):
    script = load_script(REPO / "profiles" / "camera-demo-script.toml", default_fps=30,
                         root=shared_data / "hand-photos")
    labels = [s.label for s in script.segments]
    assert all(labels) and len(set(labels)) >= 3
    assert all(p.is_file() for s in script.segments for p in s.images)
    seen: list[Frame] = []
    clock = FakeClock()
    sensor = CameraSensor(CameraConfig(backend="replay", replay=str(script.path)),
                          backend=ReplayBackend(script, clock=clock), clock=clock,
                          slot=_Recorder(seen))
    sensor.start(timeout_s=20.0)
    assert sensor.wait_ended(20.0)
    sensor.stop()
    assert len(seen) == script.frames == 8 * 30  # 8 photos for 2 s at 15 fps
    assert {f.image.shape for f in seen} == {(480, 640, 3)}
    assert [seen[i].label for i in range(0, len(seen), 30)] == labels
