"""UVC cameras (OpenCV), the framebuffer output and software-synchronized capture with a projector as a display."""

import cv2
import numpy as np
import pytest

from rig.devices import Camera, CameraSettings, DeviceError, DeviceTimeout, PatternSequence, Projector, TriggerMode
from rig.hardware.display import DisplayProjector, FramebufferOutput, capture_software_synced
from rig.hardware.errors import DeviceNotFound
from rig.hardware.uvc import UVCCamera


class Clock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class FakeCapture:
    """cv2.VideoCapture's surface: a camera free-running at ``period_s``, whose frames show ``scene()``."""

    def __init__(self, clock, scene, period_s=1 / 30, stamps=True, drop=()):
        self.clock, self.scene, self.period_s, self.stamps, self.drop = clock, scene, period_s, stamps, set(drop)
        self.props, self.n, self.released = {}, 0, False
        self.t_frame = None

    def isOpened(self):
        return True

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.t_frame * 1000 if self.stamps else -1.0
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return 64.0
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return 48.0
        if prop == cv2.CAP_PROP_EXPOSURE:
            return self.props.get(cv2.CAP_PROP_EXPOSURE, 0.0)
        return 0.0

    def grab(self):
        while True:
            self.n += 1
            self.clock.t += self.period_s  # a frame arrives one period later
            if self.n not in self.drop:
                break
        self.t_frame = self.clock.t  # end of this frame's exposure
        return True

    def retrieve(self):
        return True, np.full((48, 64, 3), self.scene(), np.uint8)

    def release(self):
        self.released = True


def camera_with(capture, clock, **kw):
    return UVCCamera(3, capture=lambda dev, api: capture, clock=clock, **kw)


def test_external_trigger_is_refused_with_the_reason():
    clock = Clock()
    cam = camera_with(FakeCapture(clock, lambda: 0), clock)
    with cam, pytest.raises(DeviceError, match=r"no trigger input.*trigger\.mode: software"):
        cam.configure(CameraSettings(trigger_mode=TriggerMode.external))


def test_free_running_frames_are_numbered_by_their_timestamps():
    clock = Clock()
    cap = FakeCapture(clock, lambda: 9, drop={3})
    cam = camera_with(cap, clock)
    with cam:
        assert isinstance(cam, Camera) and cam.size == (64, 48)
        cam.configure(CameraSettings(trigger_mode=TriggerMode.internal, exposure_us=10000, frame_period_us=33333))
        assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0 and cap.props[cv2.CAP_PROP_EXPOSURE] == 100.0
        assert cap.props[cv2.CAP_PROP_FPS] == pytest.approx(30.0, rel=1e-3)
        assert cam.exposure_us == 10000.0
        cam.start()
        frames = [cam.read(1.0) for _ in range(4)]
    assert [f.trigger_index for f in frames] == [0, 1, 3, 4]  # frame 3 of the camera never arrived
    assert frames[0].image.shape == (48, 64) and frames[0].image[0, 0] == 9
    assert frames[1].timestamp - frames[0].timestamp == pytest.approx(1 / 30)
    assert frames[0].timestamp == pytest.approx(100 + 1 / 30 - 0.01)  # exposure start = stamp - exposure
    assert cap.released


def test_software_sync_takes_the_first_frame_exposed_after_the_display_settled():
    clock = Clock()
    shown = {"level": 0, "at": -1.0}
    latency = 0.05  # the display shows a new frame 50 ms after it was sent

    def scene():
        return shown["level"] if clock.t - 0.01 >= shown["at"] + latency else 255  # 255: the old pattern

    cap = FakeCapture(clock, scene)

    class Display:
        frame_period_us = 1e6 / 60

        def show(self, frame):
            shown["level"], shown["at"] = int(frame[0, 0]), clock.t

    projector = DisplayProjector(Display(), size=(8, 4), clock=clock)
    camera = camera_with(cap, clock, settle_s=0.06)
    patterns = np.stack([np.full((4, 8), v, np.uint8) for v in (10, 20, 30)])
    with projector, camera:
        assert isinstance(projector, Projector)
        projector.configure(patterns, PatternSequence(trigger_mode=TriggerMode.software))
        camera.configure(CameraSettings(trigger_mode=TriggerMode.software, exposure_us=10000))
        projector.start()
        camera.start()
        with pytest.raises(DeviceError, match="needs a trigger"):
            camera.read(0.1)
        frames = capture_software_synced(projector, camera, 6)
    assert [f.pattern_index for f in frames] == [0, 1, 2, 0, 1, 2]
    assert [int(f.image[0, 0]) for f in frames] == [10, 20, 30, 10, 20, 30]  # never the previous pattern
    assert np.all(np.diff([f.trigger_index for f in frames]) >= 2)  # frames were skipped while settling


def test_a_camera_that_never_delivers_times_out():
    clock = Clock()

    class Dead(FakeCapture):
        def grab(self):
            self.clock.t += 0.1
            return False

    cam = camera_with(Dead(clock, lambda: 0), clock)
    with cam:
        cam.configure(CameraSettings(trigger_mode=TriggerMode.internal))
        cam.start()
        with pytest.raises(DeviceTimeout, match="uvc camera 3: no frame within 0.5 s"):
            cam.read(0.5)


def test_missing_video_node(tmp_path):
    class Closed:
        def isOpened(self):
            return False

        def release(self):
            pass

    cam = UVCCamera(7, capture=lambda d, a: Closed(), dev_root=str(tmp_path))
    with pytest.raises(DeviceNotFound, match=r"video7 doesn't exist.*rig devices"):
        cam.connect()


def test_opencv_reads_an_image_sequence_unchanged(tmp_path):
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (48, 64), dtype=np.uint8) for _ in range(3)]
    for k, im in enumerate(images):
        assert cv2.imwrite(str(tmp_path / f"img_{k:02d}.png"), im)
    clock = Clock()
    cam = UVCCamera(str(tmp_path / "img_%02d.png"), clock=clock)
    with cam:
        cam.configure(CameraSettings(trigger_mode=TriggerMode.internal, exposure_us=1000, frame_period_us=10000))
        cam.start()
        got = []
        for _ in range(3):
            clock.t += 0.01
            got.append(cam.read(1.0))
    for f, im in zip(got, images):
        np.testing.assert_array_equal(f.image, im)
    assert [f.trigger_index for f in got] == [0, 1, 2]


# ---------------------------------------------------------------- framebuffer


def framebuffer(tmp_path, bpp, size=(8, 4), stride=None):
    stride = stride or size[0] * bpp // 8 + 16  # padded rows
    info = tmp_path / "sys" / "class" / "graphics" / "fb1"
    info.mkdir(parents=True)
    (info / "virtual_size").write_text(f"{size[0]},{size[1]}\n")
    (info / "bits_per_pixel").write_text(f"{bpp}\n")
    (info / "stride").write_text(f"{stride}\n")
    dev = tmp_path / "fb1"
    dev.write_bytes(bytes(stride * size[1]))
    return FramebufferOutput(dev, refresh_hz=60, sysfs_root=tmp_path / "sys"), dev, stride


def test_framebuffer_32_bits_is_bgrx_with_row_stride(tmp_path):
    out, dev, stride = framebuffer(tmp_path, 32)
    frame = np.zeros((4, 8, 3), np.uint8)
    frame[1, 2] = (10, 20, 30)  # R, G, B
    out.show(frame)
    raw = dev.read_bytes()
    assert raw[1 * stride + 2 * 4: 1 * stride + 2 * 4 + 4] == bytes([30, 20, 10, 0])
    assert sum(raw) == 60 and out.frame_period_us == pytest.approx(16666.67, rel=1e-4)


def test_framebuffer_16_bits_is_rgb565(tmp_path):
    out, dev, stride = framebuffer(tmp_path, 16)
    out.show(np.full((1, 1, 3), (255, 128, 8), np.uint8))
    value = int.from_bytes(dev.read_bytes()[:2], "little")
    assert value == (31 << 11) | (32 << 5) | 1


def test_framebuffer_refuses_a_frame_larger_than_the_screen(tmp_path):
    out, _, _ = framebuffer(tmp_path, 24)
    with pytest.raises(ValueError, match=r"within 8x4"):
        out.show(np.zeros((5, 8), np.uint8))
    with pytest.raises(DeviceError, match="can't read its geometry"):
        FramebufferOutput(tmp_path / "fb9", sysfs_root=tmp_path / "sys")


def test_display_projector_state_errors():
    class Out:
        frame_period_us = None

        def show(self, f):
            pass

    p = DisplayProjector(Out(), size=(8, 4))
    with pytest.raises(DeviceError, match="connect"):
        p.configure(np.zeros((3, 4, 8), np.uint8))
    with p:
        with pytest.raises(ValueError, match="expected software"):
            p.configure(np.zeros((3, 4, 8), np.uint8), PatternSequence())
        p.configure(np.zeros((2, 4, 8), np.uint8), PatternSequence(trigger_mode=TriggerMode.software, repeat=False))
        with pytest.raises(DeviceError, match="needs a started projector"):
            p.trigger()
        p.start()
        p.trigger()
        p.trigger()
        with pytest.raises(DeviceError, match="shown once"):
            p.trigger()

