"""Bodies the service refuses: too large (413), or not what the schema says (422 naming the field, no echo)."""

from __future__ import annotations

import json

import pytest


def _post(client, path: str, text: str):
    return client.post(path, content=text.encode(), headers={"Content-Type": "application/json"})


@pytest.mark.parametrize("body, field", [
    ('{"name": "x", "description": NaN}', "description"),
    ('{"name": NaN}', "name"),
    ('{"name": "x", "description": Infinity}', "description"),
    ('{"name": "x", "description": -Infinity}', "description"),
])
def test_nan_and_infinity_in_a_body_are_a_422_naming_the_field(client, body, field):
    r = _post(client, "/api/sessions", body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]  # valid JSON: no NaN in it
    assert [d["loc"] for d in detail] == [["body", field]]
    assert "NaN" not in r.text and "Infinity" not in r.text and "input" not in detail[0]


@pytest.mark.parametrize("value", ["1e309", "-1e309", "NaN", "Infinity"])
def test_a_duration_beyond_a_float_is_a_422_naming_it(client, value):
    client.post("/api/sessions", json={"name": "d"})
    r = _post(client, "/api/sessions/d/tracking/start", '{"duration_s": %s}' % value)
    assert r.status_code == 422, r.text
    assert [d["loc"] for d in r.json()["detail"]] == [["body", "duration_s"]]
    assert client.get("/api/sessions/d").json()["state"] == "created"


def test_a_validation_error_names_the_field_without_echoing_the_input(client):
    r = client.post("/api/sessions", json={"name": "x", "description": "y" * 50_000})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "description"] and "1000" in r.json()["detail"][0]["msg"]
    assert len(r.content) < 1000 and "yyyy" not in r.text


def test_a_body_over_the_limit_is_a_413_and_is_not_echoed(client, live):
    r = client.post("/api/sessions", json={"name": "big", "description": "z" * 10_000_000})
    assert r.status_code == 413, r.text[:200]
    assert "at most 65536 bytes" in r.json()["detail"] and len(r.content) < 1000
    assert client.get("/api/sessions").json()["sessions"] == []


def test_a_chunked_body_over_the_limit_is_a_413(client):
    def chunks():
        yield b'{"name": "big", "description": "'
        for _ in range(100):
            yield b"z" * 10_000
        yield b'"}'

    r = client.post("/api/sessions", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text[:200]
    # under the limit, chunked, it is read whole
    r = client.post("/api/sessions", content=iter([b'{"name": "sm', b'all"}']),
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 201 and r.json()["name"] == "small"
    assert json.loads(client.get("/api/sessions").text)["sessions"][0]["name"] == "small"
