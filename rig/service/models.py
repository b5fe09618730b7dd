"""The service's request and response bodies (pydantic), as the OpenAPI schema documents them.

Every endpoint of :mod:`rig.service.app` takes and returns these models, so
``/openapi.json`` describes each request and response; errors are
:class:`ErrorBody` (``{"detail": "..."}``) with a 4xx status and a message
that names what was wrong.
"""

from __future__ import annotations

import enum
import re
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints, field_validator

__all__ = [
    "SESSION_NAME_PATTERN",
    "check_session_name",
    "SessionState",
    "RunKind",
    "ErrorBody",
    "SessionCreate",
    "RecordRequest",
    "TrackRequest",
    "ReplayRequest",
    "BatchRequest",
    "MIN_LANDMARKS",
    "LandmarkSource",
    "LandmarksPut",
    "Landmarks",
    "RunRecord",
    "FileInfo",
    "Session",
    "SessionList",
    "Status",
    "PreviewData",
    "CloudData",
    "TopologyData",
    "MeshData",
    "MessageData",
    "Health",
]

#: A session name: 1-64 letters, digits, ``.``, ``_`` or ``-``, starting with a letter or a digit;
#: it names a folder under ``<data_dir>/sessions``, so it can hold no path separator and no ``..``.
#: (every '.' is followed by a character other than '.', or ends the name; at most 64 characters)
SESSION_NAME_PATTERN = r"^[A-Za-z0-9](?:[A-Za-z0-9_-]|\.[A-Za-z0-9_-])*\.?$"
_NAME_RE = re.compile(SESSION_NAME_PATTERN)
_SessionNameItem = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=SESSION_NAME_PATTERN)]


def check_session_name(name: str) -> str:
    """Return ``name`` if it is a valid session name, else raise ValueError saying why."""
    if not isinstance(name, str) or len(name) > 64 or not _NAME_RE.fullmatch(name) or ".." in name:
        raise ValueError(f"session name: expected 1-64 letters, digits, '.', '_' or '-', starting with a letter "
                         f"or digit and without '..', got {name!r}")
    return name


class SessionState(str, enum.Enum):
    """Where a session stands."""

    created = "created"  #: nothing run yet
    recording = "recording"  #: recording raw fringe frames (without tracking)
    tracking = "tracking"  #: live capture, tracked (and recorded, when asked)
    replaying = "replaying"  #: a recording played back through decode -> stream -> track
    batch = "batch"  #: re-tracking a set of sessions' recordings as one batch (rig.batch, on Dask)
    stopping = "stopping"  #: a stop was asked; the run is finishing what it captured and closing its files
    completed = "completed"  #: the last run ended normally
    failed = "failed"  #: the last run stopped on an error (see ``error``)
    interrupted = "interrupted"  #: the service stopped (crash, kill) while a run was going on


ACTIVE_STATES = frozenset({SessionState.recording, SessionState.tracking, SessionState.replaying,
                           SessionState.batch, SessionState.stopping})


class RunKind(str, enum.Enum):
    """What a run does."""

    record = "record"
    track = "track"
    replay = "replay"
    batch = "batch"


class ErrorBody(BaseModel):
    """An error: ``detail`` says what was wrong, naming the field or resource."""

    detail: str = Field(description="what was wrong, in words")


class SessionCreate(BaseModel):
    """A new session."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="session name: 1-64 letters, digits, '.', '_' or '-', starting with a letter "
                      "or digit (it names a folder, so no path separator and no '..')",
                      examples=["smile-01"], min_length=1, max_length=64, pattern=SESSION_NAME_PATTERN)
    description: str = Field("", max_length=1000, description="free text, for people")

    @field_validator("name")
    @classmethod
    def _name(cls, value: str) -> str:
        return check_session_name(value)


class RecordRequest(BaseModel):
    """Start recording raw fringe frames from the rig."""

    model_config = ConfigDict(extra="forbid")

    duration_s: float | None = Field(None, gt=0.0, le=3600.0,
                                     description="stop by itself after this many seconds; null: run until stopped")


class TrackRequest(BaseModel):
    """Start live tracking from the rig."""

    model_config = ConfigDict(extra="forbid")

    record: bool = Field(True, description="also record the raw fringe frames (lossless, never waits on the tracker)")
    duration_s: float | None = Field(None, gt=0.0, le=3600.0,
                                     description="stop by itself after this many seconds; null: run until stopped")
    mode: str = Field("set", pattern=r"^(set|sliding)$",
                      description="'set': one 3D frame per phase-shift set; 'sliding': one per camera frame")


class ReplayRequest(BaseModel):
    """Replay a recording through decode -> stream -> track, into this session's results."""

    model_config = ConfigDict(extra="forbid")

    source: str | None = Field(None, min_length=1, max_length=64, pattern=SESSION_NAME_PATTERN,
                               description="session whose recording to replay; null: this session's own")
    realtime: bool = Field(False, description="pace the frames at their recorded timestamps; false: as fast as possible")
    mode: str = Field("set", pattern=r"^(set|sliding)$", description="as in TrackRequest")
    overwrite: bool = Field(False, description="replace the session's existing results")

    @field_validator("source")
    @classmethod
    def _source(cls, value: str | None) -> str | None:
        return None if value is None else check_session_name(value)


class BatchRequest(BaseModel):
    """Re-track the recordings of a set of sessions as one batch (one Dask task per recording), each into its
    session's results; the batch's progress is the status of the session that runs it."""

    model_config = ConfigDict(extra="forbid")

    sessions: list[_SessionNameItem] | None = Field(None, min_length=1, max_length=1000,
                                       description="the sessions whose recordings to re-track; null: this "
                                       "session's own")
    workers: int | None = Field(None, ge=1, le=256, description="worker processes of the local Dask cluster; "
                                "null: one per core")
    overwrite: bool = Field(False, description="re-track every recording; false: a session whose results are "
                            "complete and newer than its recording is skipped")

    @field_validator("sessions")
    @classmethod
    def _sessions(cls, value: list[str] | None) -> list[str] | None:
        if value is None:
            return None
        names = [check_session_name(v) for v in value]
        if len(set(names)) != len(names):
            raise ValueError("sessions: expected each session once")
        return names


#: landmarks the tracker's first fit needs at least (as ``rig serve --landmarks`` demands)
MIN_LANDMARKS = 6
_IBUG_PATTERN = r"^(?:[1-9]|[1-5][0-9]|6[0-8])$"
_IBUG_RE = re.compile(_IBUG_PATTERN)


def _ibug_number(key: str) -> str:
    if not _IBUG_RE.fullmatch(key):
        raise ValueError("expected an iBUG-68 landmark number 1..68, as a string without leading zeros (e.g. '31')")
    return key


#: an iBUG-68 landmark number (1-based, as DESIGN.md's landmarks JSON writes it: "31" is the nose tip)
IbugNumber = Annotated[str, AfterValidator(_ibug_number)]
#: a coordinate in mm: a finite JSON number (no NaN, no Infinity, no string)
Millimetres = Annotated[float, Field(strict=True, allow_inf_nan=False)]
#: a landmark's position, [x, y, z] mm in the scan's (camera) frame
LandmarkPoint = tuple[Millimetres, Millimetres, Millimetres]


class LandmarkSource(str, enum.Enum):
    """Where a session's landmarks came from."""

    given = "given"  #: PUT by a client (a person who placed them, a detector of its own)


class LandmarksPut(BaseModel):
    """The first frame's landmarks for the session's tracking or replay run (given before its first run)."""

    model_config = ConfigDict(extra="forbid")

    landmarks: dict[IbugNumber, LandmarkPoint] = Field(
        description="DESIGN.md's landmarks JSON: iBUG-68 number (1..68, as a string) -> [x, y, z] in mm, in the "
        f"scan's (camera) frame, at least {MIN_LANDMARKS} of them",
        json_schema_extra={"minProperties": MIN_LANDMARKS, "maxProperties": 68,
                           "propertyNames": {"pattern": _IBUG_PATTERN}},
        examples=[{"31": [1.5, -2.0, 712.4], "37": [-33.0, -38.5, 742.0], "46": [31.8, -38.9, 741.2],
                   "49": [-22.1, 28.0, 731.6], "55": [23.4, 27.6, 730.9], "9": [0.8, 68.3, 738.2]}])
    sigma_mm: float | None = Field(None, gt=0.0, allow_inf_nan=False, strict=True,
                                   description="the landmarks' error per axis, mm; null: the tracker's default for "
                                   "given landmarks")

    @field_validator("landmarks")
    @classmethod
    def _enough(cls, value: dict) -> dict:
        if len(value) < MIN_LANDMARKS:
            raise ValueError(f"expected at least {MIN_LANDMARKS} landmarks for the tracker's first fit, "
                             f"got {len(value)}")
        return value


class Landmarks(BaseModel):
    """A session's stored landmarks (its ``landmarks.json``), as its next tracking or replay run takes them."""

    landmarks: dict[str, list[float]] = Field(description="iBUG-68 number -> [x, y, z] mm, camera frame, "
                                              "in iBUG order")
    sigma_mm: float | None = Field(None, description="their error per axis, mm; null: the tracker's default")
    source: LandmarkSource = Field(description="where they came from")
    updated: float = Field(description="when they were stored, s since the epoch")


class RunRecord(BaseModel):
    """One run of a session (recording, live tracking or replay)."""

    kind: RunKind
    started: float = Field(description="start time, s since the epoch")
    ended: float | None = Field(None, description="end time, s since the epoch; null while running")
    outcome: str | None = Field(None, description="'completed', 'stopped', 'failed' or 'interrupted'; null while running")
    error: str | None = Field(None, description="what went wrong, when the run failed")
    source: str | None = Field(None, description="replay: the session whose recording was played")
    sessions: list[str] | None = Field(None, description="batch: the sessions whose recordings were re-tracked")
    final_status: dict[str, float | int | str | bool | None] = Field(
        default_factory=dict, description="the run's last status figures (see Status)")


class FileInfo(BaseModel):
    """A file of a session, as found on disk."""

    name: str = Field(description="file name inside the session folder")
    size_bytes: int = Field(ge=0)
    n_frames: int | None = Field(None, ge=0, description="frames it holds (camera frames of a recording, tracked "
                                 "frames of results); null when it can't be read")
    complete: bool | None = Field(None, description="the writer closed it normally (false: killed mid-write)")


class Session(BaseModel):
    """A capture session: its state, its runs and its files."""

    name: str
    description: str = ""
    created: float = Field(description="s since the epoch")
    state: SessionState
    error: str | None = Field(None, description="why the last run failed or was interrupted")
    runs: list[RunRecord] = Field(default_factory=list)
    recording: FileInfo | None = Field(None, description="the raw fringe recording (recording.h5), if any")
    results: FileInfo | None = Field(None, description="the tracked meshes (results.h5), if any")
    landmarks: FileInfo | None = Field(None, description="the first frame's landmarks given for its tracking or "
                                       "replay run (landmarks.json; GET .../landmarks), if any")


class SessionList(BaseModel):
    """All sessions, oldest first."""

    sessions: list[Session]


class Status(BaseModel):
    """Live figures of a session's run (the last run's final figures when nothing runs)."""

    session: str
    state: SessionState
    running: bool = Field(description="a run is going on: true exactly while the session's state is recording, "
                          "tracking, replaying or stopping")
    elapsed_s: float = Field(0.0, ge=0.0, description="time since the run started, s")
    frames: int = Field(0, ge=0, description="camera frames received")
    recorded_frames: int = Field(0, ge=0, description="camera frames written to the recording")
    scans: int = Field(0, ge=0, description="3D frames decoded")
    tracked: int = Field(0, ge=0, description="3D frames tracked")
    fps: float = Field(0.0, ge=0.0, description="tracked 3D frames per second (recent)")
    capture_fps: float = Field(0.0, ge=0.0, description="decoded 3D frames per second (recent)")
    dropped_frames: int = Field(0, ge=0, description="camera frames lost (gaps in the trigger indices)")
    dropped_preview: int = Field(0, ge=0, description="preview messages dropped (lossy path, by design)")
    dropped_lossless: int = Field(0, ge=0, description="scans lost on the lossless tracking path (must be 0)")
    latency_p50_ms: float | None = Field(None, description="camera frame -> tracked mesh, median, ms")
    latency_p99_ms: float | None = Field(None, description="camera frame -> tracked mesh, 99th percentile, ms")
    residual_rms_mm: float | None = Field(None, description="tracker residual of the last tracked frame, mm RMS")
    inlier_fraction: float | None = Field(None, description="share of the mesh samples with a correspondence")
    worker_restarts: int = Field(0, ge=0, description="times the tracking worker died and was restarted")
    batch_recordings: int = Field(0, ge=0, description="batch: recordings in the batch")
    batch_done: int = Field(0, ge=0, description="batch: recordings finished (tracked, skipped or failed)")
    batch_skipped: int = Field(0, ge=0, description="batch: recordings whose results were up to date")
    batch_failed: int = Field(0, ge=0, description="batch: recordings that could not be tracked")
    error: str | None = None


class PreviewData(BaseModel):
    """A ``preview`` event: the fringe-free texture of a 3D frame, scaled down, as a JPEG."""

    frame: int = Field(description="the 3D frame's index")
    width: int = Field(ge=1, description="px")
    height: int = Field(ge=1, description="px")
    jpeg: str = Field(description="base64 JPEG, 8-bit grayscale")


class CloudData(BaseModel):
    """A ``cloud`` event: the decoded point cloud of a 3D frame, subsampled."""

    frame: int = Field(description="the 3D frame's index")
    n: int = Field(ge=0, description="points")
    points: str = Field(description="base64 little-endian float32, (n, 3), mm, camera frame")


class TopologyData(BaseModel):
    """A ``topology`` event: the tracked mesh's triangles, once per run before its first ``mesh``."""

    n_faces: int = Field(ge=0)
    faces: str = Field(description="base64 little-endian int32, (n_faces, 3), vertex indices")


class MeshData(BaseModel):
    """A ``mesh`` event: a tracked mesh (the triangles of the run's ``topology``)."""

    frame: int = Field(description="the 3D frame's index")
    n: int = Field(ge=0, description="vertices")
    vertices: str = Field(description="base64 little-endian float32, (n, 3), mm, camera frame")
    residual_rms_mm: float | None = Field(None, description="tracker residual, mm RMS")
    inlier_fraction: float | None = None
    latency_ms: float | None = Field(None, description="camera frame -> tracked mesh, ms")


class MessageData(BaseModel):
    """A ``message`` event: a line for the people watching (worker restarted, a frame not tracked, ...)."""

    text: str
    time: float = Field(description="s since the epoch")


class Health(BaseModel):
    """The service is up."""

    ok: bool
    version: str
    controller: str = Field(description="what drives the rig (e.g. 'pipeline (simulated rig)')")
    token_required: bool
