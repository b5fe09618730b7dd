"""Schemathesis against the service's own OpenAPI schema: no 5xx, no response outside the schema.

Runs on a real uvicorn server (fake controller) with a few examples per operation, so that it takes
seconds. The event stream (text/event-stream, never ends by design) is read for its first events: each
one against the schema of its kind.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.checks import not_a_server_error
from schemathesis.generation import GenerationMode

from tests.rig.service.conftest import LiveServer
from tests.rig.service.fakes import FakeController

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance,
          response_headers_conformance]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("schema") / "data", controller=FakeController(rate_hz=10)) as live:
        yield live


def test_every_operation_is_documented(server):
    import httpx

    spec = httpx.get(f"{server.url}/openapi.json").json()
    operations = {(m.upper(), p) for p, item in spec["paths"].items() for m in item}
    assert len(operations) == 14
    for path, item in spec["paths"].items():
        for method, op in item.items():
            assert op.get("summary"), (method, path)
            codes = set(op["responses"])
            assert "200" in codes or "201" in codes, (method, path)
            if "{name}" in path:
                assert {"404", "401"} <= codes, (method, path, codes)


def _operations(server):
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json").exclude(path_regex=r".*/events$")
    return [result.ok() for result in schema.get_all_operations()]


def _run(operation, mode, checks, max_examples, **fixed):
    @given(case=operation.as_strategy(generation_mode=mode, **fixed))
    @settings(max_examples=max_examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    def check(case):
        case.call_and_validate(checks=checks, timeout=30)

    check()


def test_api_conforms_to_its_schema(server):
    operations = _operations(server)
    assert len(operations) == 13
    for operation in operations:
        _run(operation, GenerationMode.POSITIVE, CHECKS, 30)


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
