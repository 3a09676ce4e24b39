"""Camera replay: scripts, pacing on the deadline grid, folders, videos, faults, the end."""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera.backends import CameraDisconnectedError, EndOfStream
from drivers.camera.config import CameraConfig, CameraFaults, camera_config_from_dict
from drivers.camera.replay import ReplayBackend, load_script, video_script
from edge.errors import ConfigError, DatasetError
from edge.frames import Frame, LatestFrame
from tests.camera_fakes import FakeClock, solid

# Grey levels of the test images and video frames, far enough apart for JPEG / MJPG to keep
# them distinguishable.
LEVELS = (0, 60, 120, 180, 240)


def write_images(folder: Path, names: list[str]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for level, name in zip(LEVELS, names, strict=False):
        cv2.imwrite(str(folder / name), solid(32, 24, (level, level, level)))


def write_video(path: Path, frames: int, fps: float) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (32, 24))
    assert writer.isOpened(), "OpenCV cannot write MJPG here"
    for i in range(frames):
        writer.write(solid(32, 24, (20 * i, 20 * i, 20 * i)))
    writer.release()


def write_script(tmp: Path, body: str, fps: float | None = 10) -> Path:
    script = tmp / "script.toml"
    head = 'root = "."\n' + (f"fps = {fps}\n" if fps is not None else "")
    script.write_text(head + body, encoding="utf-8")
    return script


def grey(image: np.ndarray) -> int:
    return int(image.mean())


def level_index(image: np.ndarray) -> int:
    return int(np.argmin([abs(grey(image) - v) for v in LEVELS]))


def drain(backend: ReplayBackend) -> list:
    backend.open()
    out = []
    while True:
        try:
            raw = backend.grab(10.0)
        except EndOfStream:
            return out
        assert raw is not None
        out.append(raw)


@pytest.fixture
def one_image(tmp_path: Path) -> Path:
    write_images(tmp_path / "img", ["a.png"])
    return write_script(tmp_path, '[[segment]]\nfile = "img/a.png"\nseconds = 1.0\nlabel = "x"\n')


# ---------------------------------------------------------------------------- scripts


def test_script_segments_frames_and_labels(tmp_path: Path):
    write_images(tmp_path / "img", ["a.png", "b.png"])
    script = load_script(write_script(tmp_path, """
[[segment]]
file = "img/a.png"
seconds = 1.0
label = "palm"
[[segment]]
file = "img/b.png"
seconds = 0.25
"""), default_fps=30)
    assert script.fps == 10 and script.frames == 10 + 3  # 0.25 s * 10 fps = 2.5 frames, rounded up
    assert [s.label for s in script.segments] == ["palm", None]
    assert script.locate(9)[0].label == "palm" and script.locate(10) == (script.segments[1], 0)


def test_script_fps_defaults_to_the_profile(tmp_path: Path):
    write_images(tmp_path / "img", ["a.png"])
    path = write_script(tmp_path, '[[segment]]\nfile = "img/a.png"\nseconds = 2\n', fps=None)
    assert load_script(path, default_fps=15).frames == 30


@pytest.mark.parametrize(("body", "error", "match"), [
    ('[[segment]]\nfile = "img/none.png"\nseconds = 1\n', DatasetError, r"img/none.png"),
    ('[[segment]]\nfile = "img/a.png"\nfolder = "img"\nseconds = 1\n', ConfigError,
     r"segment 1 names \['file', 'folder'\]"),
    ('[[segment]]\nfile = "img/a.png"\nseconds = 0\n', ConfigError, r"seconds = 0"),
    ('[[segment]]\nfile = "img/a.png"\nseconds = 1\nsecs = 2\n', ConfigError, r"'secs'"),
    ('[[segment]]\nfolder = "nothing"\nseconds = 1\n', DatasetError, r"nothing does not exist"),
    ("", ConfigError, r"at least one \[\[segment\]\]"),
])
def test_bad_scripts_name_the_problem(tmp_path: Path, body: str, error: type, match: str):
    write_images(tmp_path / "img", ["a.png"])
    with pytest.raises(error, match=match):
        load_script(write_script(tmp_path, body), default_fps=10)


def test_data_root_replaces_the_script_root(tmp_path: Path):
    write_images(tmp_path / "data" / "photos" / "img", ["a.png"])
    script = tmp_path / "s.toml"
    script.write_text('root = "/nowhere"\n[[segment]]\nfile = "img/a.png"\nseconds = 1\n')
    config = CameraConfig(backend="replay", replay=str(script), data_subdir="photos")
    backend = ReplayBackend.from_config(config, base_dir=tmp_path, data_root=tmp_path / "data",
                                        clock=FakeClock())
    assert backend.script.root == (tmp_path / "data" / "photos").resolve()
    with pytest.raises(DatasetError, match="nowhere"):
        ReplayBackend.from_config(config, base_dir=tmp_path, data_root=None, clock=FakeClock())


# ---------------------------------------------------------------------------- pacing


def test_frames_are_stamped_on_the_deadline_grid_for_ten_minutes(tmp_path: Path):
    """Frame n is due at t0 + n / fps exactly, however late each grab returns (no drift)."""
    write_images(tmp_path / "img", ["a.png"])
    fps = 30
    path = write_script(tmp_path, '[[segment]]\nfile = "img/a.png"\nseconds = 600\n', fps=fps)
    clock = FakeClock()
    backend = ReplayBackend(load_script(path, default_fps=fps), clock=clock)
    backend.open()
    t0 = clock.monotonic_ns()
    rng = np.random.default_rng(0)
    n = 0
    while True:
        try:
            raw = backend.grab(1.0)
        except EndOfStream:
            break
        assert raw.index == n
        assert raw.t_ns == t0 + n * 1_000_000_000 // fps
        clock.advance(int(rng.integers(0, 30_000_000)))  # processing: up to 0.9 frame periods
        n += 1
    assert n == 600 * fps and backend.skipped_late == 0


def test_a_reader_late_by_more_than_a_period_skips_frames_like_a_camera(one_image: Path):
    clock = FakeClock()
    backend = ReplayBackend(load_script(one_image, default_fps=10), clock=clock)
    backend.open()
    assert backend.grab(1.0).index == 0
    clock.advance(350_000_000)  # frames 1 and 2 are more than a period late, 3 is 50 ms late
    raw = backend.grab(1.0)
    assert raw.index == 3 and backend.skipped_late == 2
    slot = LatestFrame()
    slot.put(Frame(raw.image, 0, 0, 0))
    slot.put(Frame(raw.image, raw.index, 0, 0))
    assert slot.lost_upstream == 2


def test_grab_returns_none_after_its_timeout_when_the_next_frame_is_later(one_image: Path):
    clock = FakeClock()
    backend = ReplayBackend(load_script(one_image, default_fps=10), clock=clock)
    backend.open()
    assert backend.grab(0.01).index == 0
    assert backend.grab(0.01) is None  # frame 1 is due 100 ms after frame 0
    assert backend.grab(1.0).index == 1


# ---------------------------------------------------------------------------- sources


def test_folder_images_play_in_name_order_spread_over_the_segment(tmp_path: Path):
    write_images(tmp_path / "folder", ["d.png", "a.png", "c.png", "b.png"])  # levels 0,60,120,180
    path = write_script(tmp_path, '[[segment]]\nfolder = "folder"\nseconds = 1.0\n')
    frames = drain(ReplayBackend(load_script(path, default_fps=10), clock=FakeClock()))
    by_name = {"d": 0, "a": 1, "c": 2, "b": 3}  # level index of each name as written
    order = [by_name[n] for n in "aaabbcccdd"]  # frame k shows image k * 4 // 10
    assert [level_index(f.image) for f in frames] == order


def test_video_segment_plays_at_its_own_speed_and_loops(tmp_path: Path):
    write_video(tmp_path / "clip.avi", frames=12, fps=10.0)  # frame i has grey 20 * i
    path = write_script(tmp_path, '[[segment]]\nvideo = "clip.avi"\nseconds = 2.0\n', fps=5)
    frames = drain(ReplayBackend(load_script(path, default_fps=5), clock=FakeClock()))
    # At 5 fps, replay frame k is due at k / 5 s: video frame 2k (10 fps), wrapping after 12.
    expected = [(2 * k) % 12 for k in range(10)]
    assert [round(grey(f.image) / 20) for f in frames] == expected


def test_a_video_file_replays_every_frame_at_its_rate_then_ends(tmp_path: Path):
    write_video(tmp_path / "clip.avi", frames=12, fps=25.0)
    script = video_script(tmp_path / "clip.avi")
    assert script.fps == 25 and script.frames == 12
    clock = FakeClock()
    frames = drain(ReplayBackend(script, clock=clock))
    assert [round(grey(f.image) / 20) for f in frames] == list(range(12))
    assert frames[-1].t_ns - frames[0].t_ns == 11 * 40_000_000


def test_looping_keeps_counting_and_starts_the_images_over(tmp_path: Path):
    write_images(tmp_path / "img", ["a.png", "b.png"])
    path = write_script(tmp_path, '[[segment]]\nfile = "img/a.png"\nseconds = 0.2\n'
                                  '[[segment]]\nfile = "img/b.png"\nseconds = 0.2\n')
    backend = ReplayBackend(load_script(path, default_fps=10), loop=True, clock=FakeClock())
    backend.open()
    frames = [backend.grab(1.0) for _ in range(9)]
    assert [f.index for f in frames] == list(range(9))
    assert [level_index(f.image) for f in frames] == [0, 0, 1, 1, 0, 0, 1, 1, 0]


# ---------------------------------------------------------------------------- faults


def dropped_run(path: Path, seed: int) -> tuple[list[int], ReplayBackend]:
    faults = CameraFaults(drop=0.3, seed=seed)
    backend = ReplayBackend(load_script(path, default_fps=10), faults=faults, clock=FakeClock())
    return [f.index for f in drain(backend)], backend


def test_dropped_frames_are_seeded_and_counted_exactly(tmp_path: Path):
    write_images(tmp_path / "img", ["a.png"])
    path = write_script(tmp_path, '[[segment]]\nfile = "img/a.png"\nseconds = 20\n')
    indices, backend = dropped_run(path, seed=3)
    missing = sorted(set(range(200)) - set(indices))
    assert backend.dropped == len(missing) > 0 and backend.delivered == len(indices)
    assert dropped_run(path, seed=3)[0] == indices
    assert dropped_run(path, seed=4)[0] != indices
    slot = LatestFrame()
    image = np.zeros((2, 2, 3), np.uint8)
    for i in indices:
        slot.put(Frame(image, i, 0, 0))
    # The slot sees every drop between the first and the last delivered frame, and only those.
    hidden = [i for i in missing if i < indices[0] or i > indices[-1]]
    assert slot.lost_upstream == backend.dropped - len(hidden)


def test_stall_fault_stops_delivery_with_the_camera_open(one_image: Path):
    clock = FakeClock()
    faults = CameraFaults(stall_after_s=0.5)
    backend = ReplayBackend(load_script(one_image, default_fps=10), faults=faults, clock=clock)
    backend.open()
    got = [backend.grab(1.0) for _ in range(8)]
    assert [f.index for f in got if f is not None] == [0, 1, 2, 3, 4]
    assert got[5:] == [None, None, None] and backend.stalled


def test_disconnect_fault_fails_once_and_a_reopen_resumes_on_the_grid(one_image: Path):
    clock = FakeClock()
    faults = CameraFaults(disconnect_after_s=0.3)
    backend = ReplayBackend(load_script(one_image, default_fps=10), faults=faults, clock=clock)
    backend.open()
    assert [backend.grab(1.0).index for _ in range(3)] == [0, 1, 2]
    with pytest.raises(CameraDisconnectedError, match="frame 3"):
        backend.grab(1.0)
    backend.close()
    clock.advance(400_000_000)  # the outage, from frame 2's deadline (t0 + 0.2 s) to t0 + 0.6 s
    backend.open()
    raw = backend.grab(1.0)
    # Frames 3 and 4 are more than a period late and skipped; frame 5 (due t0 + 0.5 s) is not.
    assert raw.index == 5 and raw.t_ns == backend.deadline_ns(5)
    assert backend.skipped_late == 2


def test_end_of_a_script_is_end_of_stream(one_image: Path):
    frames = drain(ReplayBackend(load_script(one_image, default_fps=10), clock=FakeClock()))
    assert [f.index for f in frames] == list(range(10)) and {f.label for f in frames} == {"x"}


def test_interrupt_wakes_a_waiting_grab(one_image: Path):
    backend = ReplayBackend(load_script(one_image, default_fps=0.1))  # real clock, 10 s apart
    backend.open()
    assert backend.grab(1.0).index == 0
    threading.Timer(0.05, backend.interrupt).start()
    assert backend.grab(30.0) is None


def test_profile_table_builds_a_replay_config(tmp_path: Path):
    config = camera_config_from_dict({"backend": "replay", "replay": "s.toml", "fps": 15,
                                      "faults": {"drop": 0.1, "seed": 2}})
    assert config.faults == CameraFaults(drop=0.1, seed=2) and config.fps == 15.0
    assert config.replay_path(tmp_path) == (tmp_path / "s.toml").resolve()
