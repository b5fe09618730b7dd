"""What the service's handlers share: the store, the live hub, the controller and the run in progress.

One :class:`ServiceState` per app, made by :func:`rig.service.app.create_app` and handed to the
handlers through :data:`rig.service.deps.StateDep`. :func:`monitor` runs in the app's lifespan:
it publishes the running session's figures and records the end of a run that ended.
"""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass

from rig.service.controller import Controller, Run, RunStatus
from rig.service.live import LiveHub, SessionSink
from rig.service.models import ACTIVE_STATES, RunKind, Session, SessionState, Status
from rig.service.store import SessionStore, StoreError

__all__ = ["ActiveRun", "ServiceState", "monitor"]


@dataclass
class ActiveRun:
    """The run a session has going: what kind, its handle and live sink, when it started, and the sessions whose
    files it writes besides its own (a batch's: their results)."""

    session: str
    kind: RunKind
    run: Run
    sink: SessionSink
    started: float
    stop_requested: bool = False
    writes: tuple[str, ...] = ()


class ServiceState:
    """What the handlers share: the store, the hub, the controller and the run in progress."""

    def __init__(self, store: SessionStore, controller: Controller, hub: LiveHub, poll_s: float = 0.25):
        self.store = store
        self.controller = controller
        self.hub = hub
        self.poll_s = poll_s
        self.active: dict[str, ActiveRun] = {}
        self.run_lock = threading.RLock()

    def status_of(self, name: str) -> Status:
        """The session's figures: the run's while one is active, else the last run's final ones.

        ``running`` follows the session's state (the run is going on until the monitor has recorded its end),
        so the two never disagree, whatever the run's own figures say in its last moments.
        """
        session = self.store.get(name)
        active = self.active.get(name)
        if active is not None:
            st = active.run.status()
            st = RunStatus(**{**st.as_dict(), "running": session.state in ACTIVE_STATES})
        elif session.runs and session.runs[-1].final_status:
            known = set(RunStatus.__dataclass_fields__)
            st = RunStatus(**{k: v for k, v in session.runs[-1].final_status.items() if k in known})
            st = RunStatus(**{**st.as_dict(), "running": False})
        else:
            st = RunStatus()
        d = st.as_dict()
        if session.state is SessionState.failed or session.state is SessionState.interrupted:
            d["error"] = d.get("error") or session.error
        return Status(session=name, state=session.state, **d)

    def mark_stopping(self, active: ActiveRun) -> Session:
        """Record that ``active`` was asked to stop (state ``stopping``), unless its end is recorded already."""
        with self.run_lock:
            if self.active.get(active.session) is not active:
                return self.store.get(active.session)
            session = self.store.get(active.session)
            if session.state is not SessionState.stopping:
                session = self.store.update(active.session, state=SessionState.stopping)
                self.hub.publish(active.session, "session", session.model_dump(mode="json"))
            return session

    def finish(self, active: ActiveRun) -> Session:
        """Record a run that ended (by the monitor, on stop or on shutdown; once per run)."""
        with self.run_lock:
            if self.active.get(active.session) is not active:
                return self.store.get(active.session)
            return self._finish(active)

    def _finish(self, active: ActiveRun) -> Session:
        st = active.run.status()
        if st.error:
            state, outcome = SessionState.failed, "failed"
        else:
            state, outcome = SessionState.completed, "stopped" if active.stop_requested else "completed"
        final = {k: v for k, v in st.as_dict().items() if k != "running"}
        final["running"] = False
        session = self.store.update(active.session, state=state, error=st.error,
                                    end_run={"ended": time.time(), "outcome": outcome, "error": st.error,
                                             "final_status": final})
        session = self.store.refresh_files(active.session)
        for other in active.writes:  # a batch replaced their results: their files' sizes and counts again
            if other != active.session:
                self.hub.publish(other, "session", self.store.refresh_files(other).model_dump(mode="json"))
        self.active.pop(active.session, None)
        self.hub.publish(active.session, "session", session.model_dump(mode="json"))
        self.hub.publish(active.session, "status", self.status_of(active.session).model_dump(mode="json"))
        return session


async def monitor(state: ServiceState) -> None:
    """Publish the running sessions' figures and close the runs that ended."""
    while True:
        for active in list(state.active.values()):
            try:
                done = active.run.done()
                if done:
                    await asyncio.to_thread(state.finish, active)
                else:
                    st = await asyncio.to_thread(state.status_of, active.session)
                    state.hub.publish(active.session, "status", st.model_dump(mode="json"))
            except (StoreError, OSError, ValueError) as exc:
                state.hub.publish(active.session, "message", {"text": f"service: {exc}", "time": time.time()})
        await asyncio.sleep(state.poll_s)
