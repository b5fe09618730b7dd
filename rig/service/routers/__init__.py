"""The service's routers, one per resource: sessions, their control (runs and status), a batch of sessions'
recordings re-tracked, their files, live events, the first frame's landmarks."""

from rig.service.routers.batch import router as batch
from rig.service.routers.control import router as control
from rig.service.routers.events import router as events
from rig.service.routers.files import router as files
from rig.service.routers.landmarks import router as landmarks
from rig.service.routers.sessions import router as sessions

__all__ = ["sessions", "landmarks", "control", "batch", "files", "events"]
