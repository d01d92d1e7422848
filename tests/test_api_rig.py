"""The rig over HTTP, on the simulated rig: status, moves, one owner at a time, and an
emergency stop that answers at once whatever is running; plus bearer-token access."""
from __future__ import annotations

import logging
import threading
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from api.auth import match_token
from api_fixtures import live_server, settings

SLOW_RIG = """
[turntable]
driver = "sim"
speed_deg_s = 40.0
accel_deg_s2 = 400.0
[arm]
driver = "sim"
speed_deg_s = 60.0
"""


@pytest.fixture
def slow_rig(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(SLOW_RIG)
    s = settings(tmp_path / "data", rig_config=cfg, rig_stop_timeout_s=0.5)
    with live_server(s) as url:
        yield url


def client(url: str, name: str) -> httpx.Client:
    return httpx.Client(base_url=url + "/api/v1", headers={"X-Scanrig-Client": name}, timeout=30)


def test_status_and_moves(tmp_path):
    with TestClient(create_app(settings(tmp_path / "data"))) as c:
        st = c.get("/api/v1/rig").json()
        assert set(st["devices"]) == {"projector", "camera", "turntable", "arm"}
        assert all(d["connected"] for d in st["devices"].values()) and st["estop"] is None
        r = c.post("/api/v1/rig/move", json={"turntable_deg": 45, "elevation_deg": 12.5})
        assert r.status_code == 200 and r.json() == pytest.approx({"turntable_deg": 45, "elevation_deg": 12.5})
        # Outside the arm's soft limits [0, 80]: refused before anything moves, field named.
        r = c.post("/api/v1/rig/move", json={"turntable_deg": 90, "elevation_deg": 95})
        assert r.status_code == 422 and r.json()["fields"][0]["field"] == "body.elevation_deg"
        assert c.get("/api/v1/rig").json()["devices"]["turntable"]["detail"]["position_deg"] == pytest.approx(45)
        r = c.post("/api/v1/rig/move", json={})
        assert r.status_code == 422 and "turntable_deg" in r.json()["message"]
        for bad in ('{"turntable_deg": "fast"}', '{"turntable_deg": NaN}', '{"turntable_deg": true}'):
            r = c.post("/api/v1/rig/move", content=bad, headers={"Content-Type": "application/json"})
            assert r.status_code == 422 and r.json()["fields"][0]["field"] == "body.turntable_deg", r.text
        assert c.post("/api/v1/rig/home").json() == pytest.approx({"turntable_deg": 0, "elevation_deg": 0})


def test_second_mover_gets_409_naming_the_first_and_stop_interrupts_at_once(slow_rig):
    alice, bob = client(slow_rig, "alice"), client(slow_rig, "bob")
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("r", alice.post("/rig/move", json={"turntable_deg": 300})))
    t.start()
    time.sleep(0.5)  # the 300° move takes about 8 s
    r = bob.post("/rig/move", json={"turntable_deg": 10})
    assert r.status_code == 409 and r.json()["error"] == "rig_busy" and "'alice'" in r.json()["message"]
    t0 = time.monotonic()
    stop = bob.post("/rig/stop")
    assert time.monotonic() - t0 < 1.0  # against a move of about 8 s
    assert stop.status_code == 200 and stop.json()["confirmed"] is True
    assert stop.json()["interrupted"]["holder"] == "alice"
    t.join(10)
    assert out["r"].status_code == 502 and "stopped at" in out["r"].json()["message"]
    st = bob.get("/rig").json()
    assert st["estop"]["by"] == "bob" and st["operation"] is None
    # Latched: nothing moves until reset.
    r = alice.post("/rig/move", json={"turntable_deg": 0})
    assert r.status_code == 409 and r.json()["error"] == "estop_latched"
    assert alice.post("/rig/reset").status_code == 204
    assert alice.post("/rig/move", json={"elevation_deg": 3}).status_code == 200


def test_stop_answers_when_a_device_hangs(tmp_path):
    s = settings(tmp_path / "data", rig_stop_timeout_s=0.3)
    app = create_app(s)
    with TestClient(app) as c:
        app.state.rig.rig.turntable.world.faults.add("turntable", "stop", kind="hang")
        t0 = time.monotonic()
        r = c.post("/api/v1/rig/stop")
        assert time.monotonic() - t0 < 1.0
        # Answered by the stop timeout (0.3 s), not after the hung device's 1 s reply timeout.
        assert r.status_code == 200 and r.json()["confirmed"] is False
        assert r.json()["failures"] == ["no answer within the stop timeout"]
        app.state.rig.rig.turntable.world.faults.clear()


def test_lease_gives_one_owner(slow_rig):
    alice, bob = client(slow_rig, "alice"), client(slow_rig, "bob")
    r = alice.post("/rig/lease", json={"purpose": "scan session", "ttl_s": 60})
    assert r.status_code == 200 and r.json()["holder"] == "alice"
    r = bob.post("/rig/move", json={"elevation_deg": 5})
    assert r.status_code == 409 and r.json()["error"] == "rig_leased"
    assert "'alice'" in r.json()["message"] and "scan session" in r.json()["message"]
    assert bob.post("/rig/lease", json={}).status_code == 409
    assert bob.delete("/rig/lease").status_code == 409
    assert alice.post("/rig/move", json={"elevation_deg": 2}).status_code == 200
    assert bob.get("/rig/lease").json()["holder"] == "alice"
    assert alice.delete("/rig/lease").status_code == 204
    assert bob.get("/rig/lease").json() is None
    assert bob.post("/rig/move", json={"elevation_deg": 1}).status_code == 200


TOKENS = {"alice": "alice-secret-0123", "bob": "bob-secret-4567"}


def test_bearer_tokens_off_loopback(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    s = settings(tmp_path / "data", host="0.0.0.0", tokens=TOKENS)
    assert s.auth_enabled and "alice-secret" not in repr(s)
    with TestClient(create_app(s)) as c:
        r = c.get("/api/v1/jobs")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert r.json()["fields"][0]["field"] == "header.authorization"
        r = c.get("/api/v1/jobs", headers={"Authorization": "Bearer alice-secret-0124"})
        assert r.status_code == 401 and "alice-secret" not in r.text
        ok = c.post("/api/v1/rig/lease", json={}, headers={"Authorization": f"Bearer {TOKENS['bob']}"})
        assert ok.status_code == 200 and ok.json()["holder"] == "bob"
    assert not any("secret" in rec.getMessage() for rec in caplog.records)


def test_auth_configuration(tmp_path):
    s = settings(tmp_path / "data", tokens=TOKENS)
    assert not s.auth_enabled  # loopback bind
    assert settings(tmp_path / "d", auth="on", tokens=TOKENS).auth_enabled
    assert match_token(TOKENS["bob"], s) == "bob" and match_token("bob-secret-456", s) is None
    with pytest.raises(ValueError, match="no tokens"):
        create_app(settings(tmp_path / "d2", host="10.1.2.3"))
    with pytest.raises(ValueError, match="shorter than 8"):
        settings(tmp_path / "d3", tokens={"x": "short"})
