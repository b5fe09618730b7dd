"""``/api/sessions/{name}/events``: the session's live updates as Server-Sent Events."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse

from rig.service.deps import SessionDep, StateDep
from rig.service.errors import ERR_401, ERR_404
from rig.service.models import CloudData, MeshData, MessageData, PreviewData, TopologyData

__all__ = ["router", "EVENT_KINDS"]

router = APIRouter(prefix="/api/sessions/{name}", tags=["live"], responses={**ERR_401, **ERR_404})


#: the stream's events: kind -> (the JSON schema of its data, what it is)
EVENT_KINDS = {
    "session": ({"$ref": "#/components/schemas/Session"}, "the session (its state, runs and files), on every change"),
    "status": ({"$ref": "#/components/schemas/Status"}, "the run's figures, every few tenths of a second"),
    "preview": (PreviewData.model_json_schema(), PreviewData.__doc__),
    "cloud": (CloudData.model_json_schema(), CloudData.__doc__),
    "topology": (TopologyData.model_json_schema(), TopologyData.__doc__),
    "mesh": (MeshData.model_json_schema(), MeshData.__doc__),
    "message": (MessageData.model_json_schema(), MessageData.__doc__),
}


def _event_schema(kind: str, data: dict, what: str) -> dict:
    """One event of the stream as Server-Sent Events deliver it: its kind, its id, its data (JSON text)."""
    return {"type": "object", "title": f"{kind} event", "description": what,
            "properties": {"event": {"const": kind},
                           "id": {"type": "string", "pattern": "^[0-9]+$",
                                  "description": "increasing across the service's events"},
                           "data": {"type": "string", "contentMediaType": "application/json", "contentSchema": data}},
            "required": ["event", "data"]}


# OpenAPI 3.1 has the schema of a text/event-stream describe each event (3.2 calls it itemSchema)
_STREAM = {"text/event-stream": {"schema": {"oneOf": [_event_schema(k, d, w) for k, (d, w) in EVENT_KINDS.items()],
                                            "description": "one event of the stream"}}}


@router.get("/events", response_class=StreamingResponse, summary="Live updates (Server-Sent Events)",
            description="A text/event-stream of the session's events, each `event: KIND`, `id: N` and `data: JSON` "
                        "(" + ", ".join(f"`{k}`" for k in EVENT_KINDS) + "; the schema gives each one's data). "
                        "It opens with `retry: 2000` and the latest event of each kind; a comment line every few "
                        "seconds keeps it open; it never ends by itself.",
            responses={200: {"content": _STREAM, "description": "the event stream"}})
async def events(session: SessionDep, request: Request, state: StateDep):
    name = session.name
    hub = state.hub
    sub = hub.subscribe(name)
    hub.publish(name, "session", session.model_dump(mode="json"))

    async def stream():
        try:
            yield b"retry: 2000\n\n"
            while not hub.closed:
                try:
                    event = await asyncio.wait_for(sub.queue.get(), timeout=5.0)
                except asyncio.TimeoutError:
                    if await request.is_disconnected():
                        break
                    yield b": keep-alive\n\n"
                    continue
                if event is None:
                    break
                yield event.encode()
        finally:
            hub.unsubscribe(sub)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})
