"""Schemathesis against the service's own OpenAPI schema: no 5xx, no response outside the schema, none over 2 s.

Runs on a real uvicorn server (fake controller) in every phase: examples per operation (positive and
negative), the operations on a session that has files, and the stateful phase, where schemathesis chains
the operations by the links it infers (a session created, then recorded, tracked, stopped, replayed,
downloaded...), each scenario from an empty data folder. The event stream (text/event-stream, never
ends by design) is read for its first event (``max-stream-events``), each event against the schema of
its kind. It takes seconds.
"""

from __future__ import annotations

import shutil

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import not_a_server_error
from schemathesis.config import SchemathesisConfig
from schemathesis.generation import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    positive_data_acceptance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.rig.service.conftest import LiveServer
from tests.rig.service.fakes import FakeController

MAX_S = 2.0  # s, the longest any request may take


def answers_in_time(ctx, response, case):
    """A schemathesis check: the request was answered within MAX_S."""
    if response.elapsed > MAX_S:
        raise AssertionError(f"{case.operation.label}: answered in {response.elapsed:.2f} s (at most {MAX_S} s)")


CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance,
          response_headers_conformance, answers_in_time]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("schema") / "data", controller=FakeController(rate_hz=10)) as live:
        yield live


@pytest.fixture
def server(service):
    """The module's service, empty: what one test made (sessions, a run left going) is not in the next's way."""
    _empty(service)
    yield service
    _empty(service)


def test_every_operation_is_documented(server):
    import httpx

    spec = httpx.get(f"{server.url}/openapi.json").json()
    operations = {(m.upper(), p) for p, item in spec["paths"].items() for m in item}
    assert len(operations) == 17
    for path, item in spec["paths"].items():
        for method, op in item.items():
            assert op.get("summary"), (method, path)
            codes = set(op["responses"])
            assert "200" in codes or "201" in codes, (method, path)
            if "{name}" in path:
                assert {"404", "401"} <= codes, (method, path, codes)


def _schema(server):
    # an event stream is read up to its first event: the session's, which every stream opens with
    return schemathesis.openapi.from_url(f"{server.url}/openapi.json",
                                         config=SchemathesisConfig.from_dict({"max-stream-events": 1}))


def _operations(server):
    return [result.ok() for result in _schema(server).get_all_operations()]


def _run(operation, mode, checks, max_examples, **fixed):
    @given(case=operation.as_strategy(generation_mode=mode, **fixed))
    @settings(max_examples=max_examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    def check(case):
        case.call_and_validate(checks=checks, timeout=30)

    check()


def test_api_conforms_to_its_schema(server):
    operations = _operations(server)
    assert len(operations) == 17
    for operation in operations:
        _run(operation, GenerationMode.POSITIVE, [*CHECKS, positive_data_acceptance], 30)


def test_invalid_requests_are_rejected_with_4xx(server):
    # Requests that break the schema (wrong types, missing fields, bad names): a 4xx, never a 5xx or a 2xx.
    no_inputs = []
    for operation in _operations(server):
        try:
            _run(operation, GenerationMode.NEGATIVE, [*CHECKS, negative_data_rejection], 15)
        except Unsatisfiable:
            no_inputs.append(operation.label)  # nothing to break: no parameter, no body
    assert sorted(no_inputs) == ["GET /api/health", "GET /api/sessions"]


def test_operations_on_a_session_with_files_conform(server):
    # Random names mostly miss; here every call names a session that has a recording and results.
    import httpx

    from tests.rig.service.conftest import wait_for

    with httpx.Client(base_url=server.url, timeout=10) as c:
        c.post("/api/sessions", json={"name": "full"})
        c.post("/api/sessions/full/tracking/start", json={"duration_s": 0.3})
        wait_for(lambda: c.get("/api/sessions/full").json()["state"] == "completed", what="the run")
    for operation in _operations(server):
        if "{name}" in operation.path:
            _run(operation, GenerationMode.POSITIVE, CHECKS, 10, path_parameters={"name": "full"})


def test_the_event_stream_conforms_to_its_schema(server):
    # Each event of text/event-stream, as a schema-checking client reads it ({event, id, data}), against the
    # schema of its kind; the data is JSON of that kind's model. A running session sends every kind.
    import httpx
    from schemathesis.config import SchemathesisConfig

    from tests.rig.service.conftest import wait_for

    with httpx.Client(base_url=server.url, timeout=10) as c:
        c.post("/api/sessions", json={"name": "streaming"})
        assert c.post("/api/sessions/streaming/tracking/start", json={}).status_code == 200
        seen: set = set()
        with c.stream("GET", "/api/sessions/streaming/events") as r:  # the fake run sends every kind soon
            for line in r.iter_lines():
                if line.startswith("event: "):
                    seen.add(line[7:])
                if {"session", "status", "preview", "cloud", "topology", "mesh"} <= seen:
                    break
        config = SchemathesisConfig.from_dict({"max-stream-events": 12})
        schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json", config=config)
        events = schema["/api/sessions/{name}/events"]["GET"]
        case = events.Case(path_parameters={"name": "streaming"})
        response = case.call(timeout=10)
        assert response.headers["content-type"][0].startswith("text/event-stream")
        kinds = {line[7:] for line in response.text.splitlines() if line.startswith("event: ")}
        assert {"session", "status", "preview", "cloud", "topology", "mesh"} <= kinds, kinds
        case.validate_response(response, checks=CHECKS)
        c.post("/api/sessions/streaming/stop")
        wait_for(lambda: c.get("/api/sessions/streaming").json()["state"] == "completed", what="the run's end")


def _empty(server) -> None:
    """Back to an empty data folder: every run ended and recorded, every session's folder gone, the index rebuilt."""
    state = server.app.state.service
    for active in list(state.active.values()):
        active.run.stop()
        active.run.wait(10)
        state.finish(active)
    for folder in state.store.sessions_dir.iterdir():
        if folder.is_dir():
            shutil.rmtree(folder)
    state.store._rebuild()
    state.hub.forget_all()


def test_stateful_scenarios_conform_to_the_schema(server):
    # Each scenario starts from an empty data folder, and is its own Hypothesis run (a seed each): the fake
    # runs go on in real time, so a scenario replayed can meet other answers (a run that ended by itself
    # meanwhile), which Hypothesis takes for a flaky strategy when one run's scenarios share their prefixes.
    # Schemathesis' stateful checks beyond the schema's are left out: ensure_resource_availability takes the
    # 404 of a download the new session hasn't made yet (no recording) for a session that vanished.
    calls: dict = {}

    class Scenarios(_schema(server).as_state_machine()):
        def setup(self):
            _empty(server)

        def validate_response(self, response, case, additional_checks=None, **kwargs):
            key = (case.operation.label, response.status_code)
            calls[key] = calls.get(key, 0) + 1
            case.validate_response(response, checks=CHECKS, transport_kwargs=kwargs or None)

    for n in range(60):
        seed(n)(Scenarios)
        Scenarios.run(settings=settings(max_examples=1, stateful_step_count=12, deadline=None, database=None,
                                        suppress_health_check=list(HealthCheck), phases=[Phase.generate]))
    # the scenarios went beyond 404s: sessions made, runs started and stopped, streams read, files downloaded
    for label, code in (("POST /api/sessions", 201), ("POST /api/sessions/{name}/tracking/start", 200),
                        ("POST /api/sessions/{name}/stop", 200), ("GET /api/sessions/{name}/events", 200),
                        ("GET /api/sessions/{name}/status", 200)):
        assert calls.get((label, code)), sorted(calls.items())
