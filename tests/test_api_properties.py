"""Property-based tests of the HTTP surface: whatever a client sends, the answer is a success
or a 4xx with the error body, never a 5xx, and a refused request leaves the store as it was."""
from __future__ import annotations

import json
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from api.app import create_app
from api_fixtures import settings, skeleton_doc

HSET = hsettings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    s = settings(tmp_path_factory.mktemp("props") / "data", max_upload_bytes=4096)
    app = create_app(s)
    with TestClient(app) as c:
        sk = c.post("/api/v1/skeletons", content=json.dumps(skeleton_doc())).json()["id"]
        yield c, app.state.queue.store, sk


def _error_body(r) -> None:
    assert 400 <= r.status_code < 500, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"error", "message", "fields"} and body["message"]
    for f in body["fields"]:
        assert f["field"] and f["reason"]


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=20),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                           max_leaves=12)


@HSET
@given(data=st.data())
def test_any_job_submission_is_accepted_or_refused_cleanly(service, data):
    c, store, sk = service
    ref = st.sampled_from([sk, "0" * 64, "../" * 3, "", "A" * 64]) | st.text(max_size=70)
    body = data.draw(st.fixed_dictionaries(
        {"kind": st.sampled_from(["skeleton", "match", "joints", "wait", "transfer"]) | st.text(max_size=10)},
        optional={"skeleton_a": ref, "skeleton_b": ref, "cloud": ref, "skeletons": st.lists(ref, max_size=4),
                  "k": json_values, "length_weight": json_values, "extra": json_values}))
    r = c.post("/api/v1/jobs", json=body)
    if r.status_code == 201:
        assert r.json()["state"] == "queued" and r.json()["kind"] == body["kind"]
    else:
        assert r.status_code == 422
        _error_body(r)


@HSET
@given(payload=st.binary(max_size=6000), kind=st.sampled_from(["clouds", "skeletons"]))
def test_any_upload_is_stored_or_refused_without_a_trace(service, payload, kind):
    c, store, _ = service
    before = store.file_count(), store.list()[1]
    r = c.post(f"/api/v1/{kind}", content=payload)
    if r.status_code == 201:
        assert r.json()["size"] == len(payload)
    else:
        _error_body(r)
        assert (store.file_count(), store.list()[1]) == before


@HSET
@given(params=st.dictionaries(st.sampled_from(["kind", "state", "limit", "offset"]), st.text(max_size=12), max_size=4),
       ident=st.text(max_size=80))
def test_any_query_or_id_is_answered_cleanly(service, params, ident):
    c, _, _ = service
    r = c.get("/api/v1/jobs", params=params)
    assert r.status_code == 200 or _error_body(r) is None
    r = c.get("/api/v1/artefacts", params=params)
    assert r.status_code == 200 or _error_body(r) is None
    quoted = quote(ident, safe="")
    for url in (f"/api/v1/jobs/{quoted}", f"/api/v1/artefacts/{quoted}/content"):
        r = c.get(url, params={})
        if r.status_code != 200:
            assert r.status_code in (404, 405, 422), (url, r.status_code, r.text)
            if r.headers.get("content-type", "").startswith("application/json"):
                _error_body(r)
