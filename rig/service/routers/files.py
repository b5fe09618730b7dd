"""``/api/sessions/{name}/...``: a session's files, the raw recording and the downloads of its results."""

from __future__ import annotations

from enum import Enum

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, JSONResponse, Response

from rig.service.deps import NameParam, SessionDep, StateDep, session_or_404
from rig.service.errors import ERR_401, ERR_404, ERR_409
from rig.service.models import RunKind, Session
from rig.service.results import (EXPORTS, ResultsError, export_zip, markers_csv, markers_json, parameters_csv,
                                 parameters_json, read_results)
from rig.service.state import ServiceState
from rig.service.store import RECORDING_NAME, RESULTS_NAME

__all__ = ["router", "ExportName"]

router = APIRouter(prefix="/api/sessions/{name}", tags=["results"], responses={**ERR_401, **ERR_404, **ERR_409})


class ExportName(str, Enum):
    """The downloads made from a session's results."""

    meshes_h5 = "meshes.h5"
    meshes_obj_zip = "meshes_obj.zip"
    meshes_ply_zip = "meshes_ply.zip"
    parameters_json = "parameters.json"
    parameters_csv = "parameters.csv"
    markers_json = "markers.json"
    markers_csv = "markers.csv"


@router.get("/recording.h5", response_class=FileResponse, summary="The raw fringe recording (HDF5)",
            responses={200: {"content": {"application/x-hdf5": {"schema": {"type": "string", "format": "binary"}}},
                             "description": "the recording"}})
def recording(session: SessionDep, state: StateDep):
    name = session.name
    if session.recording is None:
        raise HTTPException(404, f"session {name!r}: has no recording")
    if name in state.active and state.active[name].kind not in (RunKind.replay, RunKind.batch):
        raise HTTPException(409, f"session {name!r}: is still recording; download it when the run ended")
    return FileResponse(state.store.file_path(name, RECORDING_NAME), media_type="application/x-hdf5",
                        filename=f"{name}_recording.h5")


_CONTENT = {media: {"schema": {"type": "string", "format": "binary"} if media not in ("application/json",)
                    else {"type": "object"}} for media in sorted({m for m, _ in EXPORTS.values()})}


def _zip_export(state: ServiceState, name: str, file: ExportName, results_path, media: str) -> FileResponse:
    """The meshes as a zip of OBJ or PLY files, made once per results file (and again when it changed)."""
    out = state.store.file_path(name, f"exports/{file.value}")
    if not out.is_file() or out.stat().st_mtime < results_path.stat().st_mtime:
        try:
            export_zip(read_results(results_path), "obj" if "obj" in file.value else "ply", out)
        except OSError as exc:
            raise HTTPException(507, f"session {name!r}: can't write {file.value}: {exc.strerror or exc}") from exc
    return FileResponse(out, media_type=media, filename=f"{name}_{file.value}")


def _table_export(name: str, file: ExportName, results_path) -> Response:
    """The parameters or the markers as JSON or CSV."""
    res = read_results(results_path)
    if file is ExportName.parameters_json:
        return JSONResponse(parameters_json(res))
    if file is ExportName.markers_json:
        return JSONResponse(markers_json(res))
    text = parameters_csv(res) if file is ExportName.parameters_csv else markers_csv(res)
    return Response(text, media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="{name}_{file.value}"'})


def _check_results(state: ServiceState, session: Session) -> None:
    active = state.active.get(session.name)
    # a run that tracks is busy with its results even before their file holds its first block
    if active is not None and (session.results is not None or active.kind in (RunKind.track, RunKind.replay)):
        raise HTTPException(409, f"session {session.name!r}: is {session.state.value}; its results are ready when "
                            "the run ended")
    if session.results is None:
        raise HTTPException(404, f"session {session.name!r}: has no tracked results (track live or replay a "
                            "recording)")


@router.get("/results/{file}", summary="Download the tracked results",
            description="\n".join(f"* `{k}`: {d}" for k, (_, d) in EXPORTS.items()),
            responses={200: {"content": _CONTENT, "description": "the file"}}, response_class=Response)
def results(name: NameParam, file: ExportName, state: StateDep):
    _check_results(state, session_or_404(state, name))
    path = state.store.file_path(name, RESULTS_NAME)
    media = EXPORTS[file.value][0]
    if file is ExportName.meshes_h5:
        return FileResponse(path, media_type=media, filename=f"{name}_meshes.h5")
    try:
        if file in (ExportName.meshes_obj_zip, ExportName.meshes_ply_zip):
            return _zip_export(state, name, file, path, media)
        return _table_export(name, file, path)
    except ResultsError as exc:
        raise HTTPException(404 if "no tracked markers" in str(exc) else 409, str(exc)) from exc
