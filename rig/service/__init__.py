"""The FastAPI service of the rig (``rig serve``) and its web dashboard.

* :mod:`rig.service.app`: ``create_app(data_dir, token=None, controller=None)``, the endpoints
* :mod:`rig.service.controller`: the interface through which the service drives the pipeline
* :mod:`rig.service.pipeline_controller`: that interface over :class:`rig.pipeline.Pipeline`
* :mod:`rig.service.store`: sessions on disk, indexed in SQLite
* :mod:`rig.service.results`: the results file and the downloads made from it
* :mod:`rig.service.live`: live events to the browsers (Server-Sent Events)
* :mod:`rig.service.server`: uvicorn (the ``rig serve`` command is :mod:`rig.cli.serve`)
* ``static/``: the dashboard (hand-written HTML, CSS and JavaScript; no external code)
"""
