"""``/api/sessions/{name}/events``: the session's live updates as Server-Sent Events."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse

from rig.service.deps import SessionDep, StateDep
from rig.service.errors import ERR_401, ERR_404

__all__ = ["router"]

router = APIRouter(prefix="/api/sessions/{name}", tags=["live"], responses={**ERR_401, **ERR_404})


@router.get("/events", response_class=StreamingResponse, summary="Live updates (Server-Sent Events)",
            description="A text/event-stream of the session's events: `session`, `status`, `preview`, `cloud`, "
                        "`topology`, `mesh`, `message` (their JSON is described in rig.service.live). The latest "
                        "event of each kind comes first; a comment line every few seconds keeps it open.",
            responses={200: {"content": {"text/event-stream": {"schema": {"type": "string"}}},
                             "description": "the event stream"}})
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
