"""The live and replay pipeline: capture or replay -> decode -> ZeroMQ stream -> tracking worker -> results.

- :class:`Pipeline` (:mod:`rig.pipeline.pipeline`): the session across OS processes, supervised;
- :mod:`rig.pipeline.status`: its live figures (:class:`PipelineStatus`);
- :mod:`rig.pipeline.modes`: the source modes (:class:`SourceMode`; the clocks are :class:`rig.sim.clock.ClockKind`);
- :mod:`rig.pipeline.source`: the decoder process;
- :mod:`rig.pipeline.hardware`: its hardware source (the devices of a rig configuration through the capture loop);
- :mod:`rig.pipeline.results`: the results file (tracked meshes, HDF5);
- :mod:`rig.pipeline.bench`: ``rig bench pipeline``.

The ``rig replay`` command is :mod:`rig.cli.replay`.
"""

from rig.pipeline.modes import SourceMode
from rig.sim.clock import ClockKind
from rig.pipeline.pipeline import Event, Pipeline, PipelineError, Subscription
from rig.pipeline.results import ResultsError, ResultsWriter, TrackedResults, load_results
from rig.pipeline.status import DropFigures, LatencyFigures, PipelineStatus, ResidualFigures, WorkerFigures

__all__ = ["Pipeline", "PipelineError", "PipelineStatus", "LatencyFigures", "ResidualFigures", "DropFigures",
           "WorkerFigures", "ClockKind", "SourceMode", "Event", "Subscription", "ResultsWriter", "ResultsError",
           "TrackedResults", "load_results"]
