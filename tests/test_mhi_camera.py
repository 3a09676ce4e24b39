"""Camera to command, in process: the real camera sensor replays rendered clips at 30 fps and
640x480, the MHI recogniser (a real onnxruntime session) fires, the mhi10 map turns labels into
robot commands. (The ROS side across processes: tests/test_e2e_camera_arm.py.)"""

from __future__ import annotations

import time
from pathlib import Path

from drivers.camera import CameraSensor, camera_config_from_dict
from edge.commands import CartesianStep
from edge.errors import DeviceTimeoutError, StaleDataError
from edge.mapping import DEFAULT_MAPS, DriveLimits, GestureMapper
from edge.mhi import MhiRecogniser
from export.render_gestures import write_dataset
from tests.mhi_fakes import model_folder


def test_replayed_renders_through_the_camera_sensor_give_mapped_commands(tmp_path: Path):
    renders = tmp_path / "renders"
    infos = write_dataset(renders, seed=31, clips=4)
    rec = MhiRecogniser.from_manifest(model_folder(tmp_path, {"up": 0.95}), "fp32")
    mapper = GestureMapper(DEFAULT_MAPS["mhi10"], DriveLimits())
    config = camera_config_from_dict({"backend": "replay", "replay": str(renders / "replay.toml"),
                                      "width": 640, "height": 480, "fps": 30})
    sensor = CameraSensor(config)
    commands = []
    frames = 0
    sensor.start(timeout_s=20)
    give_up = time.monotonic() + 120  # the replay lasts about 6 s; a bound, not a timing check
    try:
        while time.monotonic() < give_up:
            try:
                frame = sensor.read(timeout_s=0.5)
            except StaleDataError:
                continue
            except DeviceTimeoutError:
                if sensor.ended:
                    break
                continue
            assert frame.image.shape == (480, 640, 3)
            frames += 1
            r = rec.push(frame.image, frame.t_ns)
            if r is not None and r.label is not None:
                commands.append(mapper.command(r.label, frame.t_ns))
        assert sensor.ended, "the replay did not end within 120 s"
    finally:
        sensor.stop()
    assert frames > 0.5 * sum(i.frames for i in infos)  # most frames reach the recogniser
    assert commands, "moving arms gave no firing"
    assert set(commands) == {CartesianStep("z", 0.05)}  # "up" is +z for the robot
    assert len(commands) <= len(infos) + 1
