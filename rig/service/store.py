"""Sessions on disk, indexed in SQLite.

Layout of the data folder::

    <data_dir>/
        index.sqlite              the index (stdlib sqlite3): sessions, recordings, results
        .lock                     held (flock) by the one service using this folder
        sessions/<name>/
            session.json          the session record (the truth; written atomically)
            recording.h5          raw fringe frames (rig.record layout), when recorded
            results.h5            tracked meshes (rig.service.results layout), when tracked
            landmarks.json        the first frame's landmarks given for its tracking or replay run, when given
            exports/              downloads made from results.h5 (zips), rebuilt when stale

The files are the truth: at start the index is rebuilt from the session
folders (rows without a folder go, folders without a row come in, file
sizes and frame counts are read again), and a session whose record says it
was running, when no service is running it any more, is marked
``interrupted`` with the time its files last changed.

``session.json``: ``{"format": "facetrack-session", "format_version": 1,
"name", "description", "created", "state", "error", "runs": [RunRecord...]}``.

``landmarks.json``: ``{"format": "facetrack-landmarks", "format_version": 1, "source": "given",
"sigma_mm": float or null, "updated", "landmarks": {iBUG number: [x, y, z] mm}}`` (the last DESIGN.md's
landmarks JSON; :class:`rig.service.models.Landmarks` without the first two), written atomically.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import sqlite3
import tempfile
import threading
import time
from pathlib import Path

from rig.service.models import (
    ACTIVE_STATES,
    FileInfo,
    Landmarks,
    LandmarkSource,
    RunRecord,
    Session,
    SessionState,
    check_session_name,
)

__all__ = ["StoreError", "SessionExists", "SessionNotFound", "LandmarksUnreadable", "SessionStore", "RECORDING_NAME",
           "RESULTS_NAME", "LANDMARKS_NAME"]

SESSION_FILE = "session.json"
RECORDING_NAME = "recording.h5"
RESULTS_NAME = "results.h5"
LANDMARKS_NAME = "landmarks.json"
LANDMARKS_FORMAT = "facetrack-landmarks"
FORMAT = "facetrack-session"
FORMAT_VERSION = 1
_KEEP = object()  # update(): leave the field as it is


class StoreError(RuntimeError):
    """The data folder can't be used (unwritable, full, locked by another service)."""


class SessionExists(StoreError):
    """A session of that name exists already."""


class SessionNotFound(StoreError, KeyError):
    """No session of that name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class LandmarksUnreadable(StoreError):
    """A session's landmarks.json that can't be read back (edited by hand, damaged)."""


def _h5_info(path: Path, frames_dataset: str) -> FileInfo | None:
    """Size, frame count and completeness of an HDF5 file (None when absent)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return None
    n_frames = complete = None
    try:
        import h5py

        try:  # also a file still being written, or whose writer was killed (both written in SWMR mode)
            f = h5py.File(path, "r", swmr=True, locking=False)
        except (OSError, ValueError):
            f = h5py.File(path, "r", locking=False)
        with f:
            if frames_dataset in f:
                n_frames = int(f[frames_dataset].shape[0])
            if "complete" in f.attrs:
                complete = bool(f.attrs["complete"])
    except (OSError, KeyError, ValueError, TypeError):
        pass  # unreadable (being written, truncated): reported as unknown, the file stays
    return FileInfo(name=path.name, size_bytes=size, n_frames=n_frames, complete=complete)


def _write_json_atomic(path: Path, data: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class SessionStore:
    """The sessions of one data folder: their records, their files and the SQLite index.

    Thread-safe (one lock around every operation). Open it with :meth:`open`,
    which checks that the folder is usable, takes the folder's lock (one
    service per folder) and rebuilds the index from the disk.

    Parameters
    ----------
    data_dir : the data folder (created if missing)
    """

    def __init__(self, data_dir: str | Path):
        self.data_dir = Path(data_dir).expanduser().absolute()
        self.sessions_dir = self.data_dir / "sessions"
        self._lock = threading.RLock()
        self._db: sqlite3.Connection | None = None
        self._lock_file = None
        #: sessions marked interrupted when the store opened
        self.interrupted_at_open: list[str] = []

    # ------------------------------------------------------------------ life cycle

    def open(self) -> "SessionStore":
        """Check the folder, lock it, open and rebuild the index. Raises StoreError with the reason."""
        try:
            self.sessions_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"data_dir {self.data_dir}: can't create it: {exc.strerror or exc}") from exc
        if not os.access(self.data_dir, os.W_OK | os.X_OK) or not os.access(self.sessions_dir, os.W_OK | os.X_OK):
            raise StoreError(f"data_dir {self.data_dir}: not writable by this user (uid {os.getuid()})")
        try:
            probe = tempfile.NamedTemporaryFile(dir=self.sessions_dir, prefix=".probe-")
            probe.write(b"x" * 4096)
            probe.flush()
            probe.close()
        except OSError as exc:
            raise StoreError(f"data_dir {self.data_dir}: can't write a file there: {exc.strerror or exc}") from exc
        lock_path = self.data_dir / ".lock"
        try:
            self._lock_file = open(lock_path, "a+")
            fcntl.flock(self._lock_file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if self._lock_file is not None:
                self._lock_file.seek(0)
                holder = self._lock_file.read().strip() or "?"
                self._lock_file.close()
                self._lock_file = None
            else:
                holder = "?"
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise StoreError(f"data_dir {self.data_dir}: in use by another service (pid {holder})") from exc
            raise StoreError(f"data_dir {self.data_dir}: can't lock {lock_path}: {exc.strerror or exc}") from exc
        self._lock_file.seek(0)
        self._lock_file.truncate()
        self._lock_file.write(str(os.getpid()))
        self._lock_file.flush()
        try:
            self._db = sqlite3.connect(self.data_dir / "index.sqlite", check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.executescript("""
                CREATE TABLE IF NOT EXISTS sessions (
                    name TEXT PRIMARY KEY, description TEXT NOT NULL, created REAL NOT NULL,
                    state TEXT NOT NULL, error TEXT, runs TEXT NOT NULL, updated REAL NOT NULL);
                CREATE TABLE IF NOT EXISTS recordings (
                    session TEXT PRIMARY KEY REFERENCES sessions(name) ON DELETE CASCADE,
                    path TEXT NOT NULL, size_bytes INTEGER NOT NULL, n_frames INTEGER, complete INTEGER);
                CREATE TABLE IF NOT EXISTS results (
                    session TEXT PRIMARY KEY REFERENCES sessions(name) ON DELETE CASCADE,
                    path TEXT NOT NULL, size_bytes INTEGER NOT NULL, n_frames INTEGER, complete INTEGER);
            """)
            self._rebuild()
        except (sqlite3.Error, OSError) as exc:
            self.close()
            raise StoreError(f"data_dir {self.data_dir}: can't use the index index.sqlite: {exc}") from exc
        return self

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None
            if self._lock_file is not None:
                self._lock_file.close()
                self._lock_file = None

    # ------------------------------------------------------------------ paths

    def session_dir(self, name: str) -> Path:
        """The folder of session ``name`` (validated: never outside ``sessions/``)."""
        check_session_name(name)
        path = (self.sessions_dir / name).resolve()
        if path.parent != self.sessions_dir.resolve():
            raise ValueError(f"session name: {name!r} leads outside the sessions folder")
        return path

    def file_path(self, name: str, file_name: str) -> Path:
        """A file of session ``name``; ``file_name`` is one of the service's own names, never user input."""
        base = self.session_dir(name)
        path = (base / file_name).resolve()
        if base not in path.parents:
            raise ValueError(f"file: {file_name!r} leads outside the session folder")
        return path

    # ------------------------------------------------------------------ records

    def _record_from_disk(self, folder: Path) -> dict:
        path = folder / SESSION_FILE
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(data, dict) or data.get("format") != FORMAT:
                raise ValueError(f"not a {FORMAT} file")
            record = {
                "name": folder.name,
                "description": str(data.get("description", "")),
                "created": float(data["created"]),
                "state": SessionState(data["state"]).value,
                "error": data.get("error"),
                "runs": [RunRecord.model_validate(r).model_dump(mode="json") for r in data.get("runs", [])],
            }
        except (OSError, ValueError, KeyError, TypeError) as exc:
            # The folder is there (the truth) but its record is not readable: keep the session, say so.
            stamps = [p.stat().st_mtime for p in folder.iterdir() if p.is_file()] or [folder.stat().st_mtime]
            record = {"name": folder.name, "description": "", "created": min(stamps),
                      "state": SessionState.interrupted.value,
                      "error": f"{SESSION_FILE} missing or unreadable ({exc}); rebuilt from the files", "runs": []}
            self._write_record(record)
        return record

    def _write_record(self, record: dict) -> None:
        folder = self.session_dir(record["name"])
        data = {"format": FORMAT, "format_version": FORMAT_VERSION, **record}
        _write_json_atomic(folder / SESSION_FILE, data)

    def _index(self, record: dict) -> None:
        db = self._db
        name = record["name"]
        db.execute("INSERT INTO sessions (name, description, created, state, error, runs, updated) "
                   "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT(name) DO UPDATE SET description=excluded.description, "
                   "created=excluded.created, state=excluded.state, error=excluded.error, runs=excluded.runs, "
                   "updated=excluded.updated",
                   (name, record["description"], record["created"], record["state"], record["error"],
                    json.dumps(record["runs"]), time.time()))
        self._index_files(name)

    def _index_files(self, name: str) -> None:
        folder = self.session_dir(name)
        for table, file_name, frames in (("recordings", RECORDING_NAME, "frames"),
                                         ("results", RESULTS_NAME, "frame_index")):
            info = _h5_info(folder / file_name, frames)
            if info is None:
                self._db.execute(f"DELETE FROM {table} WHERE session = ?", (name,))
            else:
                self._db.execute(
                    f"INSERT INTO {table} (session, path, size_bytes, n_frames, complete) VALUES (?, ?, ?, ?, ?) "
                    "ON CONFLICT(session) DO UPDATE SET path=excluded.path, size_bytes=excluded.size_bytes, "
                    "n_frames=excluded.n_frames, complete=excluded.complete",
                    (name, str(folder / file_name), info.size_bytes, info.n_frames,
                     None if info.complete is None else int(info.complete)))

    def _rebuild(self) -> None:
        with self._lock:
            on_disk = {}
            for folder in sorted(self.sessions_dir.iterdir()):
                if not folder.is_dir() or folder.is_symlink():
                    continue
                try:
                    check_session_name(folder.name)
                except ValueError:
                    continue
                on_disk[folder.name] = self._record_from_disk(folder)
            self._db.execute("BEGIN")
            try:
                known = {row[0] for row in self._db.execute("SELECT name FROM sessions")}
                for gone in known - set(on_disk):
                    for table in ("recordings", "results"):
                        self._db.execute(f"DELETE FROM {table} WHERE session = ?", (gone,))
                    self._db.execute("DELETE FROM sessions WHERE name = ?", (gone,))
                for name, record in on_disk.items():
                    if SessionState(record["state"]) in ACTIVE_STATES:
                        self._mark_interrupted(record)
                    self._index(record)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def _mark_interrupted(self, record: dict) -> None:
        """A session the service stopped during (its record says it was running): interrupted, on disk too."""
        name = record["name"]
        folder = self.sessions_dir / name
        last = max(p.stat().st_mtime for p in folder.iterdir() if p.is_file())
        was = record["state"]
        record["state"] = SessionState.interrupted.value
        record["error"] = (f"interrupted: the service stopped while this session was {was}; "
                           "its files hold what was written before that")
        if was == SessionState.tracking.value and (folder / RECORDING_NAME).is_file():
            record["error"] += ("; a replay of its recording (overwrite=true, or rig replay) tracks every "
                                "frame it holds again")
        for run in record["runs"]:
            if run.get("outcome") is None:
                run["outcome"] = "interrupted"
                run["ended"] = last
                run["error"] = "interrupted: the service stopped during the run"
        self._write_record(record)
        self.interrupted_at_open.append(name)

    def _row_to_session(self, row) -> Session:
        name, description, created, state, error, runs = row
        files = {}
        for table in ("recordings", "results"):
            r = self._db.execute(f"SELECT path, size_bytes, n_frames, complete FROM {table} WHERE session = ?",
                                 (name,)).fetchone()
            files[table] = None if r is None else FileInfo(
                name=Path(r[0]).name, size_bytes=r[1], n_frames=r[2], complete=None if r[3] is None else bool(r[3]))
        return Session(name=name, description=description, created=created, state=SessionState(state), error=error,
                       runs=[RunRecord.model_validate(x) for x in json.loads(runs)],
                       recording=files["recordings"], results=files["results"], landmarks=self._landmarks_info(name))

    def _landmarks_info(self, name: str) -> FileInfo | None:
        try:
            size = (self.session_dir(name) / LANDMARKS_NAME).stat().st_size
        except FileNotFoundError:
            return None
        return FileInfo(name=LANDMARKS_NAME, size_bytes=size)

    # ------------------------------------------------------------------ API

    def list(self) -> list[Session]:
        with self._lock:
            rows = self._db.execute("SELECT name, description, created, state, error, runs FROM sessions "
                                    "ORDER BY created, name").fetchall()
            return [self._row_to_session(r) for r in rows]

    def get(self, name: str) -> Session:
        check_session_name(name)
        with self._lock:
            row = self._db.execute("SELECT name, description, created, state, error, runs FROM sessions "
                                   "WHERE name = ?", (name,)).fetchone()
            if row is None:
                raise SessionNotFound(f"session {name!r}: no such session")
            return self._row_to_session(row)

    def create(self, name: str, description: str = "") -> Session:
        """Make the session's folder and record. SessionExists, or StoreError when the disk refuses."""
        with self._lock:
            folder = self.session_dir(name)
            try:
                folder.mkdir(parents=False, exist_ok=False)
            except FileExistsError as exc:
                raise SessionExists(f"session {name!r}: exists already") from exc
            except OSError as exc:
                raise StoreError(f"session {name!r}: can't create its folder {folder}: {exc.strerror or exc}") from exc
            record = {"name": name, "description": description, "created": time.time(),
                      "state": SessionState.created.value, "error": None, "runs": []}
            try:
                self._write_record(record)
            except OSError as exc:
                for p in folder.iterdir():
                    p.unlink()
                folder.rmdir()
                raise StoreError(f"session {name!r}: can't write {SESSION_FILE}: {exc.strerror or exc}") from exc
            self._index(record)
            return self.get(name)

    def update(self, name: str, *, state: SessionState | None = None, error: str | None | object = _KEEP,
               new_run: RunRecord | None = None, end_run: dict | None = None) -> Session:
        """Change a session's record on disk, then in the index.

        ``error`` left out keeps the recorded one; ``new_run`` appends a run; ``end_run`` (fields of RunRecord) completes the last one.
        """
        with self._lock:
            folder = self.session_dir(name)
            record = self._record_from_disk(folder)
            if state is not None:
                record["state"] = state.value
            if error is not _KEEP:
                record["error"] = error
            if new_run is not None:
                record["runs"].append(new_run.model_dump(mode="json"))
            if end_run is not None and record["runs"]:
                record["runs"][-1].update(end_run)
            try:
                self._write_record(record)
            except OSError as exc:
                raise StoreError(f"session {name!r}: can't write {SESSION_FILE}: {exc.strerror or exc}") from exc
            self._index(record)
            return self.get(name)

    def landmarks(self, name: str) -> Landmarks | None:
        """The session's stored landmarks (None when it has none); LandmarksUnreadable when its file can't be read."""
        path = self.session_dir(name) / LANDMARKS_NAME
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(data, dict) or data.get("format") != LANDMARKS_FORMAT:
                raise ValueError(f"not a {LANDMARKS_FORMAT} file")
            return Landmarks.model_validate(data)
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
            raise LandmarksUnreadable(f"session {name!r}: its {LANDMARKS_NAME} can't be read ({exc})") from exc

    def put_landmarks(self, name: str, landmarks: dict[str, tuple[float, float, float]],
                      sigma_mm: float | None) -> Landmarks:
        """Store the session's given landmarks (iBUG number -> [x, y, z] mm, validated) in its landmarks.json."""
        stored = Landmarks(landmarks={k: list(landmarks[k]) for k in sorted(landmarks, key=int)}, sigma_mm=sigma_mm,
                           source=LandmarkSource.given, updated=time.time())
        with self._lock:
            self.get(name)
            try:
                _write_json_atomic(self.session_dir(name) / LANDMARKS_NAME,
                                   {"format": LANDMARKS_FORMAT, "format_version": 1, **stored.model_dump(mode="json")})
            except OSError as exc:
                raise StoreError(f"session {name!r}: can't write {LANDMARKS_NAME}: {exc.strerror or exc}") from exc
        return stored

    def refresh_files(self, name: str) -> Session:
        """Read the session's file sizes and frame counts again (after a run)."""
        with self._lock:
            self._index_files(name)
            return self.get(name)
