"""Uploads and the artefact store: strict PLY and skeleton checks, hostile inputs refused with
a 4xx that names the problem, and the store unchanged after every refusal."""
from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from api.app import create_app
from api.ply import PlyError, check_ply, read_ply_points
from api_fixtures import settings, skeleton_doc, write_ply


@pytest.fixture
def service(tmp_path):
    s = settings(tmp_path / "data", max_upload_bytes=200_000, max_cloud_points=5000)
    app = create_app(s)
    with TestClient(app) as client:
        yield client, app.state.queue.store


@pytest.fixture
def cloud_file(tmp_path):
    rng = np.random.default_rng(1)
    return write_ply(tmp_path / "ok.ply", rng.normal(0, 50, (300, 3)))


def _refused(client, store, url, status, content, field=None, **kw):
    before = store.file_count(), store.list()[1]
    r = client.post(url, content=content, **kw)
    assert r.status_code == status, r.text
    body = r.json()
    assert body["message"] and body["error"]
    if field:
        assert body["fields"][0]["field"] == field
    assert (store.file_count(), store.list()[1]) == before, "a refused upload changed the store"
    return body


# -- the PLY reader against open3d's writer -----------------------------------------------------

@pytest.mark.parametrize("ascii", [False, True])
def test_ply_reader_reads_what_open3d_wrote(tmp_path, ascii):
    pts = np.random.default_rng(2).uniform(-100, 100, (257, 3))
    path = write_ply(tmp_path / "c.ply", pts, ascii=ascii)
    info = check_ply(path, 1000)
    assert info.vertex_count == 257 and info.format == ("ascii" if ascii else "binary_little_endian")
    got = read_ply_points(path, 1000)
    # open3d writes ascii with 6 significant digits
    np.testing.assert_allclose(got, pts, rtol=0, atol=1e-4 if ascii else 0)
    np.testing.assert_allclose(info.bbox_min, pts.min(0), atol=1e-4)


def _binary_ply(n_declared: int, rows: np.ndarray, extra: bytes = b"") -> bytes:
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n_declared}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    return head + rows.astype("<f4").tobytes() + extra


@pytest.mark.parametrize("data, words", [
    (b"plx\nformat ascii 1.0\n", "magic"),
    (_binary_ply(10, np.zeros((9, 3))), "truncated"),
    (_binary_ply(10, np.zeros((10, 3)), b"junk"), "follow the header"),
    (_binary_ply(10 ** 8, np.zeros((10, 3))), "exceed the limit"),
    (_binary_ply(3, np.array([[0, 0, 0], [1, np.nan, 0], [2, 2, 2]])), "vertex 1: property 'y'"),
    (_binary_ply(2, np.array([[0, 0, 0], [np.inf, 1, 1]])), "vertex 1: property 'x'"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"end_header\n" + b"\0" * 8, "no 'z'"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
     b"element face 1\nproperty list uchar int vertex_indices\nend_header\n", "list property"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n10 20 30\n40 50\n", "vertex lines"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n1 2 3\n4 nan 6\n", "not a finite"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n1 2 3\n\n4 5 6\n", "2 data lines but the body has 3"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty uchar z\n"
     b"end_header\n1 2 3\n4 5 6\n", "'z' must be float"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
     b"property uchar red\nend_header\n1 2 3 4\n4 5 6 300\n", "'red' is not a u1 integer"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n" + b"comment " + b"a" * 70000, "end_header"),
])
def test_ply_reader_names_the_problem(tmp_path, data, words):
    p = tmp_path / "bad.ply"
    p.write_bytes(data)
    with pytest.raises(PlyError, match=words.replace("(", r"\(")):
        check_ply(p, 1000)


@hsettings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, 400), flip=st.integers(0, 400), byte=st.integers(0, 255))
def test_ply_reader_never_crashes_on_damaged_files(tmp_path, cut, flip, byte):
    """Any truncation or single-byte change of a valid file is either still a valid cloud or a
    PlyError; never another exception, never a non-finite point."""
    pts = np.random.default_rng(3).normal(0, 10, (20, 3))
    good = _binary_ply(20, pts)
    data = bytearray(good[:len(good) - cut] if cut < len(good) else b"")
    if data and flip < len(data):
        data[flip] = byte
    p = tmp_path / "fuzz.ply"
    p.write_bytes(bytes(data))
    try:
        info = check_ply(p, 1000)
    except PlyError:
        return
    assert np.isfinite(read_ply_points(p, 1000)).all() and info.vertex_count >= 1


# -- uploads through the API --------------------------------------------------------------------

def test_cloud_upload_list_download_roundtrip(service, cloud_file):
    client, store = service
    data = cloud_file.read_bytes()
    r = client.post("/api/v1/clouds?name=scan1.ply", content=data)
    assert r.status_code == 201, r.text
    art = r.json()
    import hashlib
    assert art["id"] == hashlib.sha256(data).hexdigest()
    assert art["meta"]["points"] == 300 and art["kind"] == "cloud"
    again = client.post("/api/v1/clouds?name=other.ply", content=data).json()
    assert again["id"] == art["id"] and client.get("/api/v1/clouds").json()["total"] == 1
    got = client.get(art["content_url"])
    assert got.status_code == 200 and got.content == data
    assert client.get(f"/api/v1/artefacts/{art['id']}").json()["name"] == "scan1.ply"


def test_multipart_upload_takes_the_file_name(service, cloud_file):
    client, store = service
    r = client.post("/api/v1/clouds", files={"file": ("my scan (1).ply", cloud_file.read_bytes())})
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "my scan _1_.ply"
    _refused(client, store, "/api/v1/clouds", 422, None, "body.file.filename",
             files={"file": ("../../etc/passwd", cloud_file.read_bytes())})
    _refused(client, store, "/api/v1/clouds", 422, None, "body.other",
             files={"other": ("x.ply", cloud_file.read_bytes())})


def test_skeleton_upload_validates_with_the_skeleton_model(service):
    client, store = service
    doc = skeleton_doc()
    r = client.post("/api/v1/skeletons?name=a.json", content=json.dumps(doc))
    assert r.status_code == 201 and r.json()["meta"]["nodes"] == 9
    wrong = dict(doc, format="scanrig.skeleton/v2")
    assert "format" in _refused(client, store, "/api/v1/skeletons", 422, json.dumps(wrong))["message"]
    bad_edge = dict(doc, edges=doc["edges"] + [[0, 99]])
    assert "edge" in _refused(client, store, "/api/v1/skeletons", 422, json.dumps(bad_edge))["message"]
    nan = json.dumps(doc).replace("20.0", "NaN", 1)
    assert "NaN" in _refused(client, store, "/api/v1/skeletons", 422, nan)["message"]
    huge = json.dumps(doc).replace("20.0", "1e400", 1)
    assert "finite" in _refused(client, store, "/api/v1/skeletons", 422, huge)["message"]
    _refused(client, store, "/api/v1/skeletons", 422, b"\xff\xfe{}")
    _refused(client, store, "/api/v1/skeletons", 422, "[" * 100000)
    _refused(client, store, "/api/v1/skeletons", 422, b"", "body")


def test_hostile_clouds_are_refused_and_leave_the_store_unchanged(service, cloud_file):
    client, store = service
    good = cloud_file.read_bytes()
    _refused(client, store, "/api/v1/clouds", 422, good[:-7], "body")            # truncated
    _refused(client, store, "/api/v1/clouds", 422, _binary_ply(10 ** 8, np.zeros((4, 3))))
    _refused(client, store, "/api/v1/clouds", 422, _binary_ply(2, np.array([[0, 0, 0], [np.nan, 0, 0]])))
    _refused(client, store, "/api/v1/clouds", 422, b"GIF89a" + b"\0" * 100)
    for name in ("../../x.ply", "a/b.ply", "..", ".hidden", "x\x00.ply", "a" * 200):
        _refused(client, store, "/api/v1/clouds", 422, good, "query.name", params={"name": name})
    assert store.list()[1] == 0


def test_oversized_bodies_are_refused_while_streaming(service):
    client, store = service
    big = b"ply\n" + b"\0" * 300_000
    # Declared too large: refused before reading.
    assert _refused(client, store, "/api/v1/clouds", 413, big)["error"] == "too_large"

    def chunks():  # no Content-Length: counted as it streams
        for _ in range(100):
            yield b"\0" * 10_000
    _refused(client, store, "/api/v1/clouds", 413, chunks())
    _refused(client, store, "/api/v1/skeletons", 413, chunks())


def test_ids_are_checked_before_any_file_access(service):
    client, store = service
    for bad in ("..%2F..%2Fetc%2Fpasswd", "abc", "A" * 64, "g" * 64):
        r = client.get(f"/api/v1/artefacts/{bad}/content")
        assert r.status_code in (404, 422), r.text
        assert r.json()["error"] in ("invalid", "not_found")
    r = client.get("/api/v1/artefacts/" + "0" * 64)
    assert r.status_code == 404 and r.json()["fields"][0]["field"] == "path.artefact_id"
    r = client.get("/api/v1/artefacts/" + "z" * 64)
    assert r.status_code == 422 and r.json()["fields"][0]["field"] == "path.artefact_id"


def test_listing_paginates(service):
    client, store = service
    ids = []
    for bend in range(5):
        ids.append(client.post("/api/v1/skeletons", content=json.dumps(skeleton_doc(bend * 10.0))).json()["id"])
    page = client.get("/api/v1/skeletons", params={"limit": 2, "offset": 2}).json()
    assert page["total"] == 5 and [a["id"] for a in page["items"]] == ids[2:4]
    r = client.get("/api/v1/skeletons", params={"limit": 0})
    assert r.status_code == 422 and r.json()["fields"][0]["field"] == "query.limit"
    assert client.get("/api/v1/artefacts", params={"kind": "Bogus!"}).status_code == 422
    assert client.get("/api/v1/artefacts", params={"kind": "bogus"}).json()["total"] == 0


def test_oversized_bodies_over_a_real_socket(tmp_path):
    """Through uvicorn: a 20 MB body against a 200 kB limit is answered 413 (not a reset
    connection) and the server goes on serving."""
    import httpx

    from api_fixtures import live_server
    s = settings(tmp_path / "data", max_upload_bytes=200_000)
    with live_server(s) as url:
        r = httpx.post(url + "/api/v1/clouds", content=b"\0" * 20_000_000, timeout=20)
        assert r.status_code == 413 and r.json()["error"] == "too_large"
        r = httpx.post(url + "/api/v1/clouds", content=(b"\0" * 100_000 for _ in range(200)), timeout=20)
        assert r.status_code == 413
        assert httpx.get(url + "/api/v1/clouds").json()["total"] == 0
