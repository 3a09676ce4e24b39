"""``CameraSensor``: a reader thread that keeps only the newest frame in a ``LatestFrame``.

The reader thread takes a raw frame from the backend, stamps its arrival on the monotonic clock
first, then resizes it to the profile's size and converts it to the profile's colour order
(once, here, so no consumer repeats it), and puts it into the slot, overwriting any frame
nobody took. Frames carry the backend's counter where it has one (a replay's), so frames lost
before the slot show as index jumps and are counted exactly; the slot also counts frames
overwritten before anyone read them and stale frames it refused.

States: ``connecting`` while opening, ``streaming`` once frames arrive, ``stalled`` when none
arrived for ``max_age_ms``, ``disconnected`` when stopped, at the end of a finite replay, or
after the camera went away (it is then reopened every ``RECONNECT_INTERVAL_S`` unless
``camera.reconnect`` is false).
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.camera.backends import (
    CameraBackend,
    Clock,
    EndOfStream,
    MonotonicClock,
    RawFrame,
    make_backend,
)
from drivers.camera.config import CameraConfig, ColorOrder
from edge.errors import DeviceError, DeviceTimeoutError, GestureEdgeError
from edge.frames import Frame, LatestFrame
from edge.sensor import Sensor, SensorState

logger = logging.getLogger(__name__)

# A camera that went away is tried again this often: a USB camera re-enumerates within a
# second or two after a reset, and trying faster only spins on a failing open.
RECONNECT_INTERVAL_S = 0.5
# The frame rate in stats() is measured over this many frames (about a second at 30 fps).
FPS_WINDOW = 30

EndListener = Callable[[], None]


def interpolation(src_width: int, src_height: int, size: tuple[int, int]) -> int:
    """The OpenCV interpolation for a resize from (src_width, src_height) to ``size``.

    INTER_AREA averages pixels (no aliasing) and is as fast as bilinear for integer factors,
    but about 16x slower for others (1280x720 -> 640x480: 9.8 ms against 0.6 ms on one core
    here), too much for a reader on a 2-core budget. So, when shrinking: INTER_AREA for integer
    factors and for factors of 2 or more (where bilinear would alias), INTER_LINEAR for factors
    under 2 (slight aliasing); INTER_LINEAR when enlarging.
    """
    fx, fy = src_width / size[0], src_height / size[1]
    if min(fx, fy) >= 1.0 and (fx.is_integer() and fy.is_integer() or min(fx, fy) >= 2.0):
        return cv2.INTER_AREA
    return cv2.INTER_LINEAR


def convert(raw: RawFrame, size: tuple[int, int], color: ColorOrder) -> np.ndarray:
    """``raw.image`` as ``size`` (width, height), 3 channels in ``color`` order, read-only.

    The image is resized to exactly ``size`` (no crop: set the profile's size to the camera's
    aspect ratio); see ``interpolation`` for how.
    """
    image = raw.image
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR if raw.color is ColorOrder.BGR
                             else cv2.COLOR_RGBA2RGB)
    width, height = size
    if image.shape[1] != width or image.shape[0] != height:
        image = cv2.resize(image, (width, height),
                           interpolation=interpolation(image.shape[1], image.shape[0], size))
    if raw.color is not color:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)  # the same swap both ways
    if image is raw.image:
        image = image.view()  # a read-only view; the backend's array itself stays writable
    image.flags.writeable = False  # shared by every reader of the slot
    return image


class CameraSensor(Sensor):
    """One camera as a ``Sensor``; frames go into ``self.slot`` (a ``LatestFrame``).

    ``backend`` replaces the one ``config.backend`` names (tests pass a simulator); ``base_dir``
    anchors a relative ``camera.replay``; ``data_root`` is ``edge-run --data`` (a replay script's
    root becomes ``data_root / camera.data_subdir``); ``clock`` paces a replay and stamps
    arrivals (``time.monotonic_ns`` if None).
    """

    kind = "camera"

    def __init__(self, config: CameraConfig, *, backend: CameraBackend | None = None,
                 base_dir: Path = Path("."), data_root: Path | None = None,
                 clock: Clock | None = None, slot: LatestFrame | None = None) -> None:
        super().__init__()
        self.config = config
        self.clock: Clock = clock or MonotonicClock()
        self._backend = backend
        self._base_dir = base_dir
        self._data_root = data_root
        self.reconnect = config.reconnect
        self.slot = slot if slot is not None else LatestFrame()
        self._stop = threading.Event()
        self._ended = threading.Event()
        self._first = threading.Event()
        self._thread: threading.Thread | None = None
        self._end_listeners: list[EndListener] = []
        self._error: BaseException | None = None
        self._count = 0  # frames numbered by the sensor for backends without a counter
        self._recent: collections.deque[int] = collections.deque(maxlen=FPS_WINDOW)
        self.stalls = 0
        self._stall_lock = threading.Lock()
        self.disconnects = 0
        self.reader_stuck = False
        self._stuck: threading.Thread | None = None  # a reader left behind by stop()

    # ------------------------------------------------------------------ lifecycle
    @property
    def backend(self) -> CameraBackend:
        if self._backend is None:
            self._backend = make_backend(self.config, base_dir=self._base_dir,
                                         data_root=self._data_root, clock=self.clock)
        return self._backend

    def start(self, timeout_s: float = 20.0) -> None:
        """Open the camera and start the reader; return once the first frame is in the slot.

        Blocks up to ``timeout_s`` (on failure up to 5 s more, the bounded stop of the reader).
        Raises what opening raised (``DeviceError`` naming the camera,
        ``BackendUnavailableError`` with the install hint) or ``DeviceTimeoutError``.
        """
        if self._thread is not None and self._thread.is_alive():
            return
        if self._stuck is not None and self._stuck.is_alive():
            raise DeviceError(
                f"camera ({self.config.backend}, device {self.config.device!r}): the reader of "
                "the last run is still stuck inside the camera driver; unplug or reset the "
                "camera, or restart the program")
        backend = self.backend  # build it here, so a bad script fails in the caller's thread
        self._stop.clear()
        self._ended.clear()
        self._first.clear()
        self._error = None
        self._set_state(SensorState.CONNECTING)
        self._thread = threading.Thread(target=self._run, args=(backend,), name="camera-reader",
                                        daemon=True)
        self._thread.start()
        if not self._first.wait(timeout_s):
            self.stop()
            raise DeviceTimeoutError(
                f"camera ({self.config.backend}, device {self.config.device!r}) delivered no"
                f" frame within {timeout_s:g} s of starting; is it connected and not in use?")
        if self._error is not None and self.slot.written == 0:
            error = self._error
            self.stop()
            raise error

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the reader and close the camera. Blocks up to ``timeout_s``; never raises.

        A reader stuck inside a driver call past ``timeout_s`` is left behind (it is a daemon
        thread), logged and reported as ``reader_stuck`` in ``stats()``.
        """
        self._stop.set()
        thread = self._thread
        if self._backend is not None:
            self._backend.interrupt()
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                self.reader_stuck = True
                self._stuck = thread
                logger.warning("camera reader still inside %s after %.1f s; left behind",
                               self.backend.name or type(self.backend).__name__, timeout_s)
        self._thread = None
        self._set_state(SensorState.DISCONNECTED)

    # ------------------------------------------------------------------ reading
    def read(self, timeout_s: float) -> Frame:
        """The newest frame not read before, waiting up to ``timeout_s``.

        Raises ``StaleDataError`` (with the age) when it is older than ``camera.max_age_ms``,
        and ``DeviceTimeoutError`` with the sensor's state and counts when none came (a
        streaming sensor whose newest frame is older than ``max_age_ms`` is then ``stalled``).
        """
        frame = self.slot.read(timeout_s, self.config.max_age_ms, clock=self.clock.monotonic_ns)
        if frame is None:
            newest = self.slot.newest()
            if (newest is not None and self.state is SensorState.STREAMING
                    and self.clock.monotonic_ns() - newest.t_ns > self.config.max_age_ms * 1e6):
                # A backend blocked inside its driver (OpenCV's V4L2 read waits up to 10 s)
                # cannot report the stall itself; the reader that waited in vain does.
                self._stall()
            age = ("none yet" if newest is None else
                   f"the newest is {(self.clock.monotonic_ns() - newest.t_ns) / 1e6:.0f} ms old")
            raise DeviceTimeoutError(
                f"no new camera frame within {timeout_s:g} s (state {self.state},"
                f" {self.slot.written} frames so far, {age}"
                + (f", ended: {self._error}" if self._error else "")
                + (", the replay has ended" if self.ended else "")
                + "); is the camera still streaming?")
        return frame

    @property
    def ended(self) -> bool:
        """True once a finite source (non-looping replay, video file) played its last frame."""
        return self._ended.is_set()

    def wait_ended(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` until the source ended; return whether it did."""
        return self._ended.wait(timeout_s)

    def add_end_listener(self, callback: EndListener) -> None:
        """``callback()`` runs on the reader thread once, when a finite source ends."""
        self._end_listeners.append(callback)

    def stats(self) -> dict[str, Any]:
        recent = list(self._recent)
        fps = ((len(recent) - 1) * 1e9 / (recent[-1] - recent[0])
               if len(recent) > 1 and recent[-1] > recent[0] else 0.0)
        return {
            "state": str(self.state),
            "backend": self.backend.name if self._backend is not None else str(
                self.config.backend),
            "frames": self.slot.written,
            "lost": self.slot.lost_upstream,
            "overwritten": self.slot.overwritten,
            "stale_refused": self.slot.stale_refused,
            "fps": fps,
            "stalls": self.stalls,
            "disconnects": self.disconnects,
            "ended": self.ended,
            "error": str(self._error) if self._error else None,
            "reader_stuck": self.reader_stuck,
            **({"source": self._backend.stats()} if self._backend is not None else {}),
        }

    # ------------------------------------------------------------------ reader thread
    def _run(self, backend: CameraBackend) -> None:
        try:
            while not self._stop.is_set():
                if not self._open(backend):
                    return
                try:
                    self._stream(backend)
                except EndOfStream as end:
                    logger.info("%s", end)
                    self._finish()
                    return
                except DeviceError as exc:
                    self._lost(exc)
                    backend.close()
                    if not self.reconnect:
                        return
                    self._stop.wait(RECONNECT_INTERVAL_S)
        except GestureEdgeError as exc:  # an undecodable replay image: end, say why in stats()
            logger.error("camera reader ends: %s", exc)
            self._fail(exc)
        except BaseException as exc:  # a bug: keep it for start()/stats() and let it show
            self._fail(exc)
            raise
        finally:
            backend.close()

    def _open(self, backend: CameraBackend) -> bool:
        """Open ``backend``, retrying while reconnecting; False if the reader should end."""
        while not self._stop.is_set():
            self._set_state(SensorState.CONNECTING)
            try:
                backend.open()
                return True
            except DeviceError as exc:
                if self.slot.written == 0 or not self.reconnect:
                    self._fail(exc)  # start() raises it
                    return False
                self._error = exc
                logger.warning("camera reopen failed: %s", exc)
                self._stop.wait(RECONNECT_INTERVAL_S)
        return False

    def _stream(self, backend: CameraBackend) -> None:
        max_age_ns = int(self.config.max_age_ms * 1e6)
        # Wake at least twice per max_age so a stall is noticed within 1.5 x max_age_ms.
        wait_s = min(self.config.max_age_ms / 2e3, 0.5)
        last_ns = self.clock.monotonic_ns()
        while not self._stop.is_set():
            raw = backend.grab(wait_s)
            arrival_ns = self.clock.monotonic_ns()  # before any processing (STYLE 5)
            if raw is None:
                if arrival_ns - last_ns > max_age_ns:
                    self._stall()
                continue
            last_ns = arrival_ns
            index = raw.index if raw.index is not None else self._count
            self._count = index + 1
            frame = Frame(convert(raw, self.config.size, self.config.color), index,
                          raw.t_ns if raw.t_ns is not None else arrival_ns, arrival_ns, raw.label)
            self.slot.put(frame)
            self._recent.append(frame.t_ns)
            if not self._stop.is_set():  # a reader that outlived stop() must not revive it
                self._set_state(SensorState.STREAMING)
            self._first.set()

    def _stall(self) -> None:
        with self._stall_lock:  # the reader and a waiting consumer may both notice it
            if self.state is SensorState.STREAMING:
                self.stalls += 1
                self._set_state(SensorState.STALLED)

    def _fail(self, exc: BaseException) -> None:
        self._error = exc
        self._first.set()
        self._set_state(SensorState.DISCONNECTED)

    def _lost(self, exc: DeviceError) -> None:
        logger.warning("camera lost: %s", exc)
        self._error = exc
        self.disconnects += 1
        self._set_state(SensorState.DISCONNECTED)

    def _finish(self) -> None:
        self._set_state(SensorState.DISCONNECTED)
        self._ended.set()
        self._first.set()
        for callback in list(self._end_listeners):
            callback()


def make_camera_sensor(config: CameraConfig, **kwargs: Any) -> CameraSensor:
    """The factory registered as sensor kind ``camera`` (keyword arguments as ``CameraSensor``)."""
    return CameraSensor(config, **kwargs)
