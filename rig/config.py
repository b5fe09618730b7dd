"""The rig configuration: one validated file naming the devices and how they are wired.

A YAML (or JSON) file with the sections of :class:`RigConfig`; every key is
optional except ``calibration``, and a misspelt key is an error. Relative
paths are relative to the file. ``deploy/rig.example.yaml`` is a complete,
commented example. Errors name the field, what was expected and what came::

    rig configuration /etc/facetrack/rig.yaml: camera.exposure_us: expected at most
    projector.exposure_us (8333 µs), the camera would see the next pattern; got 9000.0

The backends are chosen here and made in one place,
:func:`rig.hardware.factory.open_devices`.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rig.devices import CameraSettings, PatternSequence, TriggerMode
from rig.settings_file import read_mapping, validation_problems

__all__ = [
    "RigConfigError",
    "ProjectorBackend",
    "CameraBackend",
    "ProjectorTransport",
    "PatternSourceName",
    "SyncMode",
    "TriggerWiring",
    "ProjectorConfig",
    "CameraConfig",
    "RigConfig",
    "load_rig_config",
    "parse_rig_config",
]


class RigConfigError(ValueError):
    """A rig configuration that can't be used; the message names the field."""


class ProjectorBackend(str, enum.Enum):
    simulated = "simulated"  #: the simulated DLPC350 (rig.sim)
    dlpc350 = "dlpc350"  #: a TI DLP LightCrafter 4500 over USB HID
    display = "display"  #: any projector used as a monitor through a framebuffer (software sync)


class CameraBackend(str, enum.Enum):
    simulated = "simulated"
    genicam = "genicam"  #: any GenICam camera through harvesters and a GenTL producer
    basler = "basler"  #: a Basler camera through pypylon
    uvc = "uvc"  #: a UVC webcam through OpenCV (no trigger input: software sync only)


class ProjectorTransport(str, enum.Enum):
    usb = "usb"  #: the LightCrafter on USB HID (hidapi)
    emulated = "emulated"  #: no hardware: the fake HID transport with the emulated DLPC350 behind it (dry runs, tests)


class PatternSourceName(str, enum.Enum):
    flash = "flash"
    video = "video"


class SyncMode(str, enum.Enum):
    """How the camera is synchronized with the projector (``trigger.mode``)."""

    hardware = "hardware"  #: a cable from the projector's trigger output to the camera's trigger input
    software = "software"  #: the host shows each pattern on a display, then takes a camera frame


_LED_NAMES = Literal["red", "green", "blue", "yellow", "magenta", "cyan", "white"]


class TriggerWiring(BaseModel):
    """How the projector's trigger output reaches the camera."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: SyncMode = Field(SyncMode.hardware, description=(
        "hardware: a cable from the projector's trigger output to the camera's trigger input; software: the "
        "projector is driven as a display and the camera synchronized in software (UVC cameras)"))
    projector_output: Literal["TRIG_OUT_1", "TRIG_OUT_2"] = Field("TRIG_OUT_1", description=(
        "TRIG_OUT_1 pulses at each pattern (one camera frame per pattern); TRIG_OUT_2 once per set"))
    camera_line: str = Field("Line1", min_length=1, description="the camera's input (SFNC TriggerSource) it goes to")
    activation: Literal["RisingEdge", "FallingEdge"] = Field("RisingEdge", description="SFNC TriggerActivation")
    inverted: bool = Field(False, description="the projector drives its trigger output active low")
    delay_us: Annotated[float, Field(ge=-20.05, le=2.787, description=(
        "rising-edge delay of the projector's trigger output, µs (107.2 ns steps)"))] = 0.0
    settle_ms: Annotated[float, Field(ge=0.0, le=2000.0, description=(
        "software mode: time from showing a pattern until a camera frame counts, ms"))] = 60.0


class ProjectorConfig(BaseModel):
    """The projector."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: ProjectorBackend = ProjectorBackend.simulated
    serial: str | None = Field(None, description="USB serial number of the projector (several on one machine)")
    transport: ProjectorTransport = Field(ProjectorTransport.usb, description=(
        "dlpc350: usb (the LightCrafter over hidapi) or emulated (no projector: the fake HID transport and the "
        "emulated DLPC350, which shows the patterns from the built-in flash of the pattern specification; its "
        "timer and trigger cable are emulated in software: each camera frame pulses TRIG_IN_1, then triggers "
        "the camera)"))
    source: PatternSourceName = Field(PatternSourceName.flash, description=(
        "flash: the packed frame is stored in the projector's flash; video: the host shows it on the video port"))
    flash_images: list[Annotated[int, Field(ge=0, le=255)]] = Field(
        default_factory=lambda: [0], min_length=1, max_length=64,
        description="flash image index of each 24-bit frame of three patterns")
    bit_depth: Literal[7, 8] = Field(8, description="bits per pattern on the DMD")
    leds: _LED_NAMES = "white"
    exposure_us: Annotated[int, Field(gt=0, le=10_000_000, description="display time of each pattern, µs")] = 8333
    period_us: Annotated[int, Field(gt=0, le=10_000_000, description="pattern to pattern, µs")] = 8333
    framebuffer: Path | None = Field(None, description="framebuffer of the projector's video input (/dev/fbN), "
                                                       "for the video source and the display backend")
    refresh_hz: Annotated[float, Field(gt=0, le=1000)] = 60.0
    size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]] = Field(
        (912, 1140), description="(width, height) of the display backend's projector, pixels")
    usb_timeout_s: Annotated[float, Field(gt=0, le=60)] = 2.0

    @model_validator(mode="after")
    def _check(self) -> "ProjectorConfig":
        if self.exposure_us > self.period_us:
            raise ValueError(f"projector.exposure_us: expected at most projector.period_us ({self.period_us}), "
                             f"got {self.exposure_us}")
        if self.exposure_us != self.period_us and self.period_us - self.exposure_us < 230:
            raise ValueError(f"projector.exposure_us: expected equal to period_us ({self.period_us}) or at least "
                             f"230 µs shorter (the DLPC350's black fill), got {self.exposure_us}")
        minimum = {7: 4500, 8: 8333}[self.bit_depth]
        if self.backend is ProjectorBackend.dlpc350 and self.exposure_us < minimum:
            raise ValueError(f"projector.exposure_us: the DLPC350 shows {self.bit_depth}-bit patterns for at least "
                             f"{minimum} µs, got {self.exposure_us}")
        if self.transport is ProjectorTransport.emulated:
            if self.backend is not ProjectorBackend.dlpc350:
                raise ValueError(f"projector.transport: emulated is the DLPC350's fake HID transport; expected "
                                 f"backend dlpc350, got {self.backend.value}")
            if self.source is not PatternSourceName.flash:
                raise ValueError("projector.source: the emulated DLPC350 shows the patterns from its flash; "
                                 f"expected flash, got {self.source.value}")
        needs_fb = self.backend is ProjectorBackend.display or (
            self.backend is ProjectorBackend.dlpc350 and self.source is PatternSourceName.video)
        if needs_fb and self.framebuffer is None:
            raise ValueError("projector.framebuffer: the display backend and the video source show frames on the "
                             "projector's video input; expected a framebuffer such as /dev/fb1, got none")
        return self


class CameraConfig(BaseModel):
    """The camera."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: CameraBackend = CameraBackend.simulated
    serial: str | None = Field(None, description="serial number of the camera (genicam, basler)")
    gentl_producer: Path | None = Field(None, description="GenTL producer (.cti file) for the genicam backend")
    device: int | str = Field(0, description="uvc: the /dev/videoN index or path")
    device_class: Literal["BaslerUsb", "BaslerGigE", "BaslerCamEmu"] | None = Field(None, description=(
        "basler: look on this pylon transport layer only (BaslerCamEmu: pylon's camera emulator, for dry runs); "
        "null asks them all (GigE enumeration broadcasts a discovery packet on every interface)"))
    emulator_images: Path | None = Field(None, description=(
        "BaslerCamEmu: a folder of images the emulator replays in name order (their size must be camera.size)"))
    size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]] | None = Field(
        None, description="(width, height) to set on the camera, pixels; null: the camera's own")
    exposure_us: Annotated[float, Field(gt=0.0, le=10_000_000.0, description="exposure time, µs")] = 8000.0
    gain: Annotated[float, Field(ge=0.1, le=64.0, description="gain factor (1 = unity)")] = 1.0
    pixel_format: Literal["Mono8", "Mono10", "Mono12", "Mono16"] = Field(
        "Mono8", description="SFNC PixelFormat; deeper formats are shifted to 8 bits")
    frame_timeout_s: Annotated[float, Field(gt=0, le=60)] = 1.0

    @model_validator(mode="after")
    def _check(self) -> "CameraConfig":
        if self.device_class is not None and self.backend is not CameraBackend.basler:
            raise ValueError(f"camera.device_class: a pylon transport layer, for the basler backend only; got "
                             f"backend {self.backend.value}")
        if self.emulator_images is not None and self.device_class != "BaslerCamEmu":
            raise ValueError(f"camera.emulator_images: only pylon's camera emulator replays images; expected "
                             f"device_class BaslerCamEmu, got {self.device_class}")
        return self


class RigConfig(BaseModel):
    """The whole rig: devices, wiring, patterns and calibration."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    projector: ProjectorConfig = Field(default_factory=ProjectorConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    trigger: TriggerWiring = Field(default_factory=TriggerWiring)
    patterns: Path | None = Field(None, description="pattern specification (JSON/YAML); default the built-in one")
    calibration: Path = Field(description="calibration file (OpenCV FileStorage YAML)")

    @model_validator(mode="after")
    def _check(self) -> "RigConfig":
        p, c, t = self.projector, self.camera, self.trigger
        simulated = (p.backend is ProjectorBackend.simulated, c.backend is CameraBackend.simulated)
        if simulated[0] != simulated[1]:
            raise ValueError(f"camera.backend: the simulated camera only sees the simulated projector (and back); "
                             f"got projector {p.backend.value} with camera {c.backend.value}")
        if c.backend is CameraBackend.uvc and t.mode is not SyncMode.software:
            raise ValueError("trigger.mode: a UVC camera has no trigger input; expected software (projector driven "
                             "as a display), got hardware")
        if t.mode is SyncMode.software and p.backend is not ProjectorBackend.display:
            raise ValueError(f"projector.backend: software-synchronized capture drives the projector as a display; "
                             f"expected display, got {p.backend.value}")
        if p.backend is ProjectorBackend.display and t.mode is not SyncMode.software:
            raise ValueError("trigger.mode: a projector driven as a display has no trigger output; expected software, "
                             "got hardware")
        emulated = p.transport is ProjectorTransport.emulated
        if c.device_class == "BaslerCamEmu" and not emulated:
            raise ValueError("camera.device_class: pylon's camera emulator has no trigger input, it only follows "
                             "the emulated projector; expected projector.transport emulated, got "
                             f"{p.transport.value}")
        if c.backend is CameraBackend.genicam and c.gentl_producer is None:
            raise ValueError("camera.gentl_producer: the genicam backend needs the camera maker's GenTL producer "
                             "(.cti file); got none")
        if t.mode is SyncMode.hardware and t.projector_output == "TRIG_OUT_1" and c.exposure_us > p.exposure_us:
            raise ValueError(f"camera.exposure_us: expected at most projector.exposure_us ({p.exposure_us} µs), the "
                             f"camera would see the next pattern; got {c.exposure_us}")
        return self

    # -- what the devices take

    @property
    def software_triggered(self) -> bool:
        """Both devices triggered by the host: software sync, or the emulated projector (no timer, no cable)."""
        return self.trigger.mode is SyncMode.software or self.projector.transport is ProjectorTransport.emulated

    def pattern_sequence(self, repeat: bool = True) -> PatternSequence:
        """The projector's sequence timing (its own timer; host-triggered in :attr:`software_triggered` rigs)."""
        mode = TriggerMode.software if self.software_triggered else TriggerMode.internal
        return PatternSequence(exposure_us=self.projector.exposure_us, period_us=self.projector.period_us,
                               trigger_mode=mode, repeat=repeat)

    def camera_settings(self) -> CameraSettings:
        """The camera's settings: its trigger follows the wiring (the host's in :attr:`software_triggered` rigs)."""
        mode = TriggerMode.software if self.software_triggered else TriggerMode.external
        return CameraSettings(exposure_us=self.camera.exposure_us, gain=self.camera.gain, trigger_mode=mode,
                              frame_period_us=self.projector.period_us)

    def missing_files(self) -> list[str]:
        """``field: problem`` for each file the configuration names that isn't there."""
        out = []
        for name, path in (("calibration", self.calibration), ("patterns", self.patterns),
                           ("camera.gentl_producer", self.camera.gentl_producer)):
            if path is not None and not Path(path).is_file():
                out.append(f"{name}: no such file {path}")
        images = self.camera.emulator_images
        if images is not None and not Path(images).is_dir():
            out.append(f"camera.emulator_images: no such folder {images}")
        return out


def _resolve(data: dict, base: Path) -> dict:
    """Make the relative paths of ``data`` relative to ``base`` (the configuration's folder)."""
    data = dict(data)
    for key in ("calibration", "patterns"):
        if isinstance(data.get(key), str) and not Path(data[key]).is_absolute():
            data[key] = str(base / data[key])
    cam = data.get("camera")
    if isinstance(cam, dict):
        cam = dict(cam)
        for key in ("gentl_producer", "emulator_images"):
            if isinstance(cam.get(key), str) and not Path(cam[key]).is_absolute():
                cam[key] = str(base / cam[key])
        data["camera"] = cam
    return data


def parse_rig_config(data, source: str = "rig configuration", base: Path | None = None) -> RigConfig:
    """Validate an already-read mapping; ``source`` names it in errors, ``base`` anchors relative paths."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise RigConfigError(f"{source}: expected a mapping of sections, got {type(data).__name__}")
    if base is not None:
        data = _resolve(data, base)
    try:
        return RigConfig.model_validate(data)
    except ValidationError as exc:
        raise RigConfigError(f"{source}: {validation_problems(exc)}") from exc


def load_rig_config(path: str | Path, check_files: bool = True) -> RigConfig:
    """Read and validate a rig configuration (YAML, or JSON by its ``.json`` suffix).

    With ``check_files`` the calibration, pattern specification and GenTL
    producer it names must exist.
    """
    path = Path(path)
    data = read_mapping(path, "rig configuration", RigConfigError)
    config = parse_rig_config(data, f"rig configuration {path}", base=path.parent.resolve())
    if check_files:
        missing = config.missing_files()
        if missing:
            raise RigConfigError(f"rig configuration {path}: {'; '.join(missing)}")
    return config
