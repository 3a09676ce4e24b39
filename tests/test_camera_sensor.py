"""CameraSensor: reader thread, newest frame, stamps, conversion, states, stop, backends."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import (
    BackendUnavailableError,
    CameraConfig,
    CameraFaults,
    CameraSensor,
    ColorOrder,
    RawFrame,
)
from drivers.camera.replay import ReplayBackend, load_script
from edge.errors import DeviceError, DeviceNotFoundError, DeviceTimeoutError, StaleDataError
from edge.sensor import SensorState, sensor_factory
from tests.camera_fakes import FakeClock, ScriptedBackend, StuckBackend, solid

WAIT_S = 20.0  # generous: the machine is shared; every wait below ends on its condition


def config(**kw) -> CameraConfig:
    return CameraConfig(**{"width": 32, "height": 24, **kw})


def image_script(tmp_path: Path, seconds: float, fps: float) -> Path:
    cv2.imwrite(str(tmp_path / "a.png"), solid(64, 48, (255, 0, 0)))  # blue in BGR
    script = tmp_path / "s.toml"
    script.write_text(f'root = "."\nfps = {fps}\n[[segment]]\nfile = "a.png"\n'
                      f'seconds = {seconds}\nlabel = "blue"\n')
    return script


def test_camera_kind_is_registered():
    # The registered factory is a lazy stand-in (OpenCV loads with the first camera built).
    sensor = sensor_factory("camera")(config(), backend=ScriptedBackend([]))
    assert type(sensor) is CameraSensor and sensor.kind == "camera"


def test_frames_are_resized_and_converted_once_in_the_reader():
    raw = RawFrame(solid(64, 48, (255, 0, 0)), ColorOrder.BGR, t_ns=123)
    sensor = CameraSensor(config(color="rgb"), backend=ScriptedBackend([raw]))
    sensor.start(timeout_s=WAIT_S)
    assert sensor.wait_ended(WAIT_S)
    frame = sensor.slot.newest()
    assert frame.image.shape == (24, 32, 3)
    assert frame.image[0, 0].tolist() == [0, 0, 255]  # blue, now in RGB order
    assert not frame.image.flags.writeable
    assert frame.t_ns == 123 and frame.arrival_ns >= 0  # the backend's stamp is kept
    sensor.stop()


@pytest.mark.parametrize(("src", "expected"), [
    ((1280, 960), cv2.INTER_AREA),     # 2x: averaging, as fast as bilinear
    ((1280, 720), cv2.INTER_LINEAR),   # 2 x 1.5: bilinear (area would cost 16x)
    ((1920, 1080), cv2.INTER_AREA),    # 3 x 2.25: bilinear would alias
    ((320, 240), cv2.INTER_LINEAR),    # enlarging 2x
    ((400, 300), cv2.INTER_LINEAR),    # enlarging 1.6x
])
def test_resize_interpolation_fits_the_factor(src: tuple[int, int], expected: int):
    from drivers.camera.camera import interpolation

    assert interpolation(*src, (640, 480)) == expected


def test_without_a_backend_stamp_the_arrival_is_the_time():
    clock = FakeClock(start_ns=5_000)
    raw = RawFrame(solid(32, 24, (0, 0, 0)), ColorOrder.BGR)
    sensor = CameraSensor(config(color="bgr"), backend=ScriptedBackend([raw]), clock=clock)
    sensor.start(timeout_s=WAIT_S)
    assert sensor.wait_ended(WAIT_S)
    frame = sensor.slot.newest()
    assert frame.t_ns == frame.arrival_ns == 5_000 and frame.index == 0
    sensor.stop()


def test_the_reader_keeps_only_the_newest_frame_and_counts_the_rest():
    raws = [RawFrame(solid(32, 24, (i, i, i)), ColorOrder.BGR, index=i) for i in range(6)]
    raws.append(RawFrame(solid(32, 24, (9, 9, 9)), ColorOrder.BGR, index=9))  # 7, 8 lost
    sensor = CameraSensor(config(), backend=ScriptedBackend(raws), clock=FakeClock())
    sensor.start(timeout_s=WAIT_S)
    assert sensor.wait_ended(WAIT_S)
    frame = sensor.read(timeout_s=0.0)  # nobody read while the reader ran: only the newest
    assert frame.index == 9 and int(frame.image[0, 0, 0]) == 9
    stats = sensor.stats()
    assert stats["frames"] == 7
    assert stats["lost"] == 3 and stats["overwritten"] == 6 and stats["ended"]
    assert sensor.state is SensorState.DISCONNECTED
    sensor.stop()


def test_a_stale_frame_is_refused_with_its_age():
    clock = FakeClock(start_ns=1_000_000_000)
    raw = RawFrame(solid(32, 24, (0, 0, 0)), ColorOrder.BGR)
    sensor = CameraSensor(config(max_age_ms=100), backend=ScriptedBackend([raw], then_block=True),
                          clock=clock)
    sensor.start(timeout_s=WAIT_S)
    clock.advance(250_000_000)
    with pytest.raises(StaleDataError, match=r"frame 0 is 250 ms old, more than the profile's "
                                             r"max_age_ms = 100"):
        sensor.read(timeout_s=WAIT_S)
    assert sensor.stats()["stale_refused"] == 1
    with pytest.raises(DeviceTimeoutError, match=r"1 frames so far, the newest is 250 ms old"):
        sensor.read(timeout_s=0.0)
    sensor.stop()


def test_a_replay_on_the_monotonic_clock_stamps_frames_on_the_deadline_grid(tmp_path: Path):
    fps = 50
    # A long max_age: this test is about stamps; a loaded machine must not make frames stale.
    sensor = CameraSensor(config(backend="replay", replay=str(image_script(tmp_path, 0.6, fps)),
                                 max_age_ms=60_000))
    ends = []
    sensor.add_end_listener(lambda: ends.append(True))
    frames = []
    sensor.start(timeout_s=WAIT_S)
    while not sensor.wait_ended(0.0):
        try:
            frames.append(sensor.read(timeout_s=0.5))
        except (DeviceTimeoutError, StaleDataError):
            continue  # a loaded machine: the frame came late or not yet; the end still comes
    assert ends == [True] and frames
    backend = sensor.backend
    assert isinstance(backend, ReplayBackend)
    for f in frames:
        assert f.t_ns == backend.deadline_ns(f.index)  # on the grid, not where the reader woke
        assert f.arrival_ns >= f.t_ns and f.label == "blue"
    stats = sensor.stats()
    # Every scheduled frame is delivered or, on a loaded machine, skipped and counted.
    assert stats["source"]["delivered"] + stats["source"]["skipped_late"] == 30
    assert stats["frames"] == stats["source"]["delivered"]
    sensor.stop()


def test_a_stalled_replay_makes_the_sensor_stalled(tmp_path: Path):
    clock = FakeClock()
    script = load_script(image_script(tmp_path, 10.0, 10), default_fps=10)
    backend = ReplayBackend(script, faults=CameraFaults(stall_after_s=0.5), clock=clock)
    sensor = CameraSensor(config(max_age_ms=200), backend=backend, clock=clock)
    sensor.start(timeout_s=WAIT_S)
    assert sensor.wait_for_state(SensorState.STALLED, WAIT_S)
    assert sensor.stats()["stalls"] == 1 and sensor.slot.newest().index == 4
    sensor.stop()
    assert sensor.state is SensorState.DISCONNECTED


def test_a_disconnected_replay_reconnects_and_counts_it(tmp_path: Path):
    clock = FakeClock()
    script = load_script(image_script(tmp_path, 2.0, 10), default_fps=10)
    backend = ReplayBackend(script, faults=CameraFaults(disconnect_after_s=0.5), clock=clock)
    sensor = CameraSensor(config(), backend=backend, clock=clock)
    states = []
    sensor.add_state_listener(lambda old, new: states.append(new))
    sensor.start(timeout_s=WAIT_S)
    assert sensor.wait_ended(WAIT_S)
    stats = sensor.stats()
    assert stats["disconnects"] == 1 and "fault disconnect_after_s" in stats["error"]
    assert stats["frames"] == 20  # the fake clock did not move during the outage
    assert states[:4] == [SensorState.CONNECTING, SensorState.STREAMING,
                          SensorState.DISCONNECTED, SensorState.CONNECTING]
    sensor.stop()


def test_stop_is_bounded_when_the_reader_is_stuck_in_the_driver():
    backend = StuckBackend()
    sensor = CameraSensor(config(), backend=backend)
    sensor.start(timeout_s=WAIT_S)
    thread = sensor._thread
    sensor.stop(timeout_s=0.2)
    assert sensor.stats()["reader_stuck"] and sensor.state is SensorState.DISCONNECTED
    with pytest.raises(DeviceError, match="still stuck inside the camera driver"):
        sensor.start(timeout_s=WAIT_S)  # never two readers on one camera
    backend.release.set()  # let the left-behind thread finish before the test ends
    thread.join(WAIT_S)
    assert not thread.is_alive()


def test_a_reader_waiting_in_vain_marks_a_blocked_camera_stalled():
    clock = FakeClock()
    backend = StuckBackend()  # blocked in its driver: the reader thread cannot notice anything
    sensor = CameraSensor(config(max_age_ms=100), backend=backend, clock=clock)
    sensor.start(timeout_s=WAIT_S)
    assert sensor.read(timeout_s=0.0).index == 0
    clock.advance(150_000_000)
    with pytest.raises(DeviceTimeoutError, match="state stalled"):
        sensor.read(timeout_s=0.0)
    assert sensor.state is SensorState.STALLED and sensor.stats()["stalls"] == 1
    backend.release.set()
    sensor.stop(timeout_s=WAIT_S)
    assert not sensor.stats()["reader_stuck"]


def test_stop_ends_an_interruptible_reader_and_closes_the_camera():
    backend = ScriptedBackend([RawFrame(solid(32, 24, (0, 0, 0)), ColorOrder.BGR)],
                              then_block=True)
    sensor = CameraSensor(config(), backend=backend)
    sensor.start(timeout_s=WAIT_S)
    thread = sensor._thread
    sensor.stop(timeout_s=WAIT_S)
    assert not thread.is_alive() and backend.closed >= 1 and not sensor.stats()["reader_stuck"]
    sensor.stop()  # stopping twice is harmless


def test_start_times_out_when_no_frame_comes():
    sensor = CameraSensor(config(), backend=ScriptedBackend([], then_block=True))
    with pytest.raises(DeviceTimeoutError, match="delivered no frame within 0.2 s"):
        sensor.start(timeout_s=0.2)
    assert sensor.state is SensorState.DISCONNECTED


def test_picamera2_missing_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)  # import picamera2 -> ImportError
    sensor = CameraSensor(config(backend="picamera2"))
    with pytest.raises(BackendUnavailableError, match=r"sudo apt install python3-picamera2.*"
                                                      r"--system-site-packages"):
        sensor.start(timeout_s=WAIT_S)
    assert sensor.state is SensorState.DISCONNECTED


def test_opencv_backend_names_a_device_it_cannot_open(tmp_path: Path):
    sensor = CameraSensor(config(backend="opencv", device=str(tmp_path / "no-such-video.avi")))
    with pytest.raises(DeviceNotFoundError, match="no-such-video.avi"):
        sensor.start(timeout_s=WAIT_S)


def test_opencv_backend_plays_a_video_file_to_its_end(tmp_path: Path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 100.0, (64, 48))
    for i in range(8):
        writer.write(solid(64, 48, (30 * i, 30 * i, 30 * i)))
    writer.release()
    sensor = CameraSensor(config(backend="opencv", device=str(path), color="bgr"))
    sensor.start(timeout_s=WAIT_S)
    assert sensor.wait_ended(WAIT_S)
    newest = sensor.slot.newest()
    assert sensor.slot.written == 8  # a file is paced, never skipped: every frame arrives
    assert newest.index == 7 and newest.image.shape == (24, 32, 3)
    assert abs(int(np.mean(newest.image)) - 210) < 10
    sensor.stop()


def test_the_timing_report_counts_what_a_replay_delivered(tmp_path: Path, capsys):
    from drivers.camera.__main__ import main

    script = image_script(tmp_path, 0.5, 20)
    assert main(["--replay", str(script), "--width", "32", "--height", "24",
                 "--max-age-ms", "60000"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ended"] and report["labels"] == {"blue": report["read"]}
    assert report["source"]["delivered"] + report["source"]["skipped_late"] == 10
    assert report["frames"] == report["source"]["delivered"]


class _FakeRequest:
    def __init__(self, cam: _FakePicamera2, t_ns: int) -> None:
        self.cam, self.t_ns = cam, t_ns

    def make_array(self, stream: str) -> np.ndarray:
        assert stream == "main"
        return solid(64, 48, (255, 0, 0))  # RGB888 is laid out B, G, R: this is blue

    def get_metadata(self) -> dict:
        return {"SensorTimestamp": self.t_ns}

    def release(self) -> None:
        self.cam.released += 1


class _FakeJob:
    def __init__(self, cam: _FakePicamera2) -> None:
        self.cam = cam

    def get_result(self, timeout: float):
        self.cam.waits.append(timeout)
        if self.cam.ready <= 0:
            raise TimeoutError
        self.cam.ready -= 1
        self.cam.made += 1
        # As libcamera's: on the monotonic clock, a little before the frame reaches the reader.
        self.cam.stamps.append(time.monotonic_ns() - 5_000_000)
        return _FakeRequest(self.cam, self.cam.stamps[-1])


class _FakePicamera2:
    """Stands in for picamera2.Picamera2 (tests only): two frames, then silence."""

    instances: list[_FakePicamera2] = []

    def __init__(self, camera_num: int = 0) -> None:
        self.camera_num = camera_num
        self.calls: list = []
        self.jobs = self.released = self.made = 0
        self.ready = 2
        self.waits: list[float] = []
        self.stamps: list[int] = []
        _FakePicamera2.instances.append(self)

    def create_video_configuration(self, main: dict, controls: dict) -> dict:
        self.calls.append(("create", main, controls))
        return {"main": main}

    def configure(self, config: dict) -> None:
        self.calls.append("configure")

    def start(self) -> None:
        self.calls.append("start")

    def capture_request(self, wait: bool) -> _FakeJob:
        assert wait is False
        self.jobs += 1
        return _FakeJob(self)

    def stop(self) -> None:
        self.calls.append("stop")

    def close(self) -> None:
        self.calls.append("close")


def test_picamera2_backend_stamps_with_the_sensor_timestamp(monkeypatch: pytest.MonkeyPatch):
    import types

    monkeypatch.setitem(sys.modules, "picamera2", types.SimpleNamespace(Picamera2=_FakePicamera2))
    _FakePicamera2.instances.clear()
    sensor = CameraSensor(config(backend="picamera2", device="1", fps=20, color="rgb"))
    sensor.start(timeout_s=WAIT_S)
    assert sensor.read(timeout_s=WAIT_S).index in (0, 1)
    cam = _FakePicamera2.instances[0]
    # Wait until the camera has gone silent and the reader has waited on it at least twice.
    assert sensor.wait_for_state(SensorState.STALLED, WAIT_S)
    sensor.stop(timeout_s=WAIT_S)
    assert cam.camera_num == 1
    assert cam.calls[0] == ("create", {"size": (32, 24), "format": "RGB888"}, {"FrameRate": 20.0})
    assert cam.calls[-2:] == ["stop", "close"]
    assert cam.released == cam.made == 2
    assert cam.jobs == 3  # two frames, then one pending job reused by every timed-out wait
    newest = sensor.slot.newest()
    assert newest.index == 1 and newest.t_ns == cam.stamps[1] < newest.arrival_ns
    assert newest.image[0, 0].tolist() == [0, 0, 255]  # blue in RGB order


@pytest.mark.hardware
def test_a_real_camera_streams_frames_of_the_profile_size():
    """GESTURE_EDGE_CAMERA=backend:device picks the camera (default opencv:0)."""
    import os

    backend, _, device = os.environ.get("GESTURE_EDGE_CAMERA", "opencv:0").partition(":")
    sensor = CameraSensor(config(backend=backend, device=device or "0", width=640, height=480))
    with sensor:
        frames = [sensor.read(timeout_s=5.0) for _ in range(30)]
    assert all(f.image.shape == (480, 640, 3) for f in frames)
    assert [f.index for f in frames] == sorted({f.index for f in frames})
    print(sensor.stats())
