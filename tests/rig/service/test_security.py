"""Path traversal refused; loopback by default; a token demanded off loopback and checked on every request."""

from __future__ import annotations

import httpx
import pytest

from rig.service.app import create_app
from rig.service.errors import ServiceError
from rig.service.server import check_bind, is_loopback
from tests.rig.service.conftest import LiveServer, wait_for
from tests.rig.service.fakes import FakeController

TOKEN = "s3cret-token-for-tests"

BAD_NAMES = ["..", "../evil", "a/b", "a\\b", ".hidden", "a..b", "-rf", "", "x" * 65, "a b", "é", "a\nb", "/abs"]


def test_session_names_that_could_leave_the_folder_are_refused(client, live, tmp_path):
    for name in BAD_NAMES:
        r = client.post("/api/sessions", json={"name": name})
        assert r.status_code == 422, (name, r.text)
        assert "session name" in r.text or "name" in str(r.json()["detail"][0]["loc"]), (name, r.text)
    assert client.get("/api/sessions").json()["sessions"] == []
    sessions_dir = tmp_path / "data" / "sessions"
    assert [p.name for p in sessions_dir.iterdir() if not p.name.startswith(".")] == []
    assert not (tmp_path / "data" / "evil").exists()


def test_traversal_in_paths_and_downloads_is_refused(client, live, tmp_path):
    client.post("/api/sessions", json={"name": "s"})
    client.post("/api/sessions/s/tracking/start", json={"duration_s": 0.3})
    wait_for(lambda: client.get("/api/sessions/s").json()["state"] == "completed", what="the run")
    secret = tmp_path / "data" / "secret.txt"
    secret.write_text("outside the sessions")
    raw = [
        "/api/sessions/..%2Fsecret.txt",
        "/api/sessions/%2E%2E/results/meshes.h5",
        "/api/sessions/s/results/..%2Fsession.json",
        "/api/sessions/s/results/..%2F..%2F..%2Fsecret.txt",
        "/api/sessions/s/results/%2E%2E%2Fsession.json",
        "/api/sessions/s/results/session.json",
        "/api/sessions/s/results/exports%2Fmeshes_obj.zip",
        "/api/sessions/s%2F..%2F..%2Fsecret.txt/recording.h5",
        "/static/..%2F..%2Fapp.py",
        "/static/%2E%2E/app.py",
    ]
    for path in raw:
        r = client.get(path)
        assert r.status_code in (404, 422), (path, r.status_code, r.text[:200])
        assert b"outside the sessions" not in r.content and b"def create_app" not in r.content
    assert client.get("/api/sessions/s/results/parameters.json").status_code == 200


def test_bind_rule():
    for host in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"):
        assert is_loopback(host)
        check_bind(host, None)
    for host in ("0.0.0.0", "::", "192.168.1.20", "rig.lab.example.org"):
        assert not is_loopback(host)
        with pytest.raises(ServiceError, match=f"host: {host} is not a loopback address.*token"):
            check_bind(host, None)
        check_bind(host, TOKEN)


def test_serve_refuses_a_public_address_without_a_token(tmp_path, capsys, monkeypatch):
    from rig.cli import main

    monkeypatch.delenv("FACETRACK_TOKEN", raising=False)
    assert main(["serve", "--host", "0.0.0.0", "--port", "0", "--data-dir", str(tmp_path / "d")]) == 2
    assert "demands a token" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # refused before touching anything
    with pytest.raises(ServiceError, match="at least 8 characters"):
        create_app(tmp_path / "d", token="short", controller=FakeController())


def test_token_checked_on_every_request(tmp_path):
    with LiveServer(tmp_path / "data", token=TOKEN) as live:
        with httpx.Client(base_url=live.url, timeout=10) as anon:
            for path in ("/api/health", "/api/sessions", "/", "/static/app.js", "/openapi.json", "/docs"):
                r = anon.get(path)
                assert r.status_code == 401, path
                assert "unauthorized: no token" in r.json()["detail"]
            r = anon.post("/api/sessions", json={"name": "x"})
            assert r.status_code == 401
            r = anon.get("/api/sessions", headers={"Authorization": "Bearer wrong-token-of-some-length"})
            assert r.status_code == 401 and "wrong token" in r.json()["detail"]
            assert anon.get("/api/sessions?token=" + TOKEN[:-1]).status_code == 401
            assert anon.get("/api/sessions", headers={"Cookie": "facetrack_token=nope"}).status_code == 401
        with httpx.Client(base_url=live.url, timeout=10, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
            h = c.get("/api/health").json()
            assert h["token_required"] is True
            assert c.post("/api/sessions", json={"name": "x"}).status_code == 201
        # The browser's way: ?token= on the first load sets an HttpOnly same-site cookie for the page's requests.
        with httpx.Client(base_url=live.url, timeout=10) as browser:
            r = browser.get(f"/?token={TOKEN}")
            assert r.status_code == 303 and r.headers["location"] == "/"
            cookie = r.headers["set-cookie"]
            assert "HttpOnly" in cookie and "SameSite=strict" in cookie
            assert browser.get("/").status_code == 200
            assert browser.get("/api/sessions").json()["sessions"][0]["name"] == "x"
            assert browser.get("/static/app.js").status_code == 200
            with browser.stream("GET", "/api/sessions/x/events") as events:
                assert events.status_code == 200
                assert events.headers["content-type"].startswith("text/event-stream")
                for line in events.iter_lines():
                    if line.startswith("event: session"):
                        break


def test_a_token_in_the_url_counts_only_on_the_dashboards_first_load_and_is_stripped(tmp_path):
    with LiveServer(tmp_path / "data", token=TOKEN) as live:
        with httpx.Client(base_url=live.url, timeout=10) as anon:
            # Anywhere but the dashboard's page, ?token= counts for nothing (URLs leak: history, logs).
            for path in ("/api/sessions", "/api/health", "/static/app.js", "/openapi.json", "/docs"):
                r = anon.get(f"{path}?token={TOKEN}")
                assert r.status_code == 401, path
                assert "only on the dashboard's first page load" in r.json()["detail"] and TOKEN not in r.text
            assert anon.post(f"/api/sessions?token={TOKEN}", json={"name": "x"}).status_code == 401
            assert anon.get(f"/?token={TOKEN[:-1]}").status_code == 401 and "set-cookie" not in anon.get("/").headers
        with httpx.Client(base_url=live.url, timeout=10) as browser:
            # The first load: a redirect to the page without the token (other parameters kept), setting the cookie.
            r = browser.get(f"/?session=a&token={TOKEN}")
            assert r.status_code == 303 and r.headers["location"] == "/?session=a"
            assert TOKEN in r.headers["set-cookie"] and TOKEN not in r.headers["location"]
            page = browser.get(r.headers["location"])
            assert page.status_code == 200 and "set-cookie" not in page.headers
            assert browser.get("/api/sessions").status_code == 200
            # Loaded again with the token (a bookmark): stripped again, the cookie not set again.
            r = browser.get(f"/?token={TOKEN}")
            assert r.status_code == 303 and r.headers["location"] == "/" and "set-cookie" not in r.headers
        with httpx.Client(base_url=live.url, timeout=10, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
            assert c.get(f"/api/sessions?token={TOKEN}").status_code == 200  # the header counts, the URL doesn't
