"""The FastAPI service of the rig (``rig serve``) and its web dashboard.

* :mod:`rig.service.app`: ``create_app(data_dir, token=None, controller=None)`` and the lifespan
* :mod:`rig.service.routers`: the endpoints, one router per resource (sessions, control, files, events)
* :mod:`rig.service.deps`: the handlers' dependencies (the state, a session by name)
* :mod:`rig.service.errors`: ``ServiceError`` and the HTTP answers to the store's errors
* :mod:`rig.service.auth`: the token and the middleware that demands it
* :mod:`rig.service.settings`: ``ServiceSettings``, from ``rig serve``'s flags and the environment
* :mod:`rig.service.state`: what the handlers share (store, live hub, controller, the run in progress)
* :mod:`rig.service.controller`: the interface through which the service drives the pipeline
* :mod:`rig.service.pipeline_controller`: that interface over :class:`rig.pipeline.Pipeline`
* :mod:`rig.service.store`: sessions on disk, indexed in SQLite
* :mod:`rig.service.results`: the results file and the downloads made from it
* :mod:`rig.service.live`: live events to the browsers (Server-Sent Events)
* :mod:`rig.service.server`: uvicorn (the ``rig serve`` command is :mod:`rig.cli.serve`)
* ``static/``: the dashboard (hand-written HTML, CSS and JavaScript; no external code)
"""
