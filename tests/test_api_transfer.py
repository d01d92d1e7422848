"""Animations and the transfer job kind through the real app and its Huey workers: real BVH and
glTF uploads checked before they are stored, a CMU clip carried onto a skeleton extracted from
a sampled humanoid, as BVH (read back and compared with the transfer it must equal) and as a
skinned .glb over the cloud's Poisson surface (Khronos validator), and the refusals."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from api.app import create_app
from api.queue import JobQueue
from api.client import ScanrigClient
from api_fixtures import (live_server, running_workers, settings, skeleton_doc, start_worker, stop_process,
                          wait_for)
from test_gltf import validate, validator  # noqa: F401  (validator is a fixture)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
BVH = DATA / "bvh" / "131_03.bvh"
FOX = DATA / "gltf" / "Fox" / "glTF-Binary" / "Fox.glb"
ANIMATION_LIMIT = 1_000_000  # bytes: 131_03.bvh (794 kB) fits


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    s = settings(tmp_path_factory.mktemp("transfer") / "data", max_animation_bytes=ANIMATION_LIMIT,
                 max_animation_frames=5000, max_animation_joint_frames=100_000)
    queue = JobQueue(s)
    app = create_app(s, queue)
    with TestClient(app) as c, running_workers(queue, 2):
        yield c, app.state.queue.store


@pytest.fixture(scope="module")
def humanoid(service, tmp_path_factory):
    """A humanoid's sampled cloud (with normals, as a merged scan has) and the skeleton
    extracted from it, both uploaded."""
    import open3d as o3d

    from sim.figures import make_figure
    from sim.figures.sampling import sample_cloud
    from skeleton.extract import run_extraction
    c, _ = service
    fig = make_figure("humanoid", "rest")
    pts, normals = sample_cloud(fig, 6000, seed=0)
    sk = run_extraction(pts).skeleton
    path = tmp_path_factory.mktemp("cloud") / "humanoid.ply"
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    assert o3d.io.write_point_cloud(str(path), pcd)
    cloud = c.post("/api/v1/clouds", content=path.read_bytes(), params={"name": "humanoid.ply"})
    skel = c.post("/api/v1/skeletons", content=json.dumps(sk.to_json()))
    assert cloud.status_code == skel.status_code == 201, (cloud.text, skel.text)
    return {"cloud": cloud.json()["id"], "skeleton": skel.json()["id"], "sk": sk, "fig": fig}


def _upload(c, content: bytes, name: str | None = None):
    return c.post("/api/v1/animations", content=content, params={"name": name} if name else None)


def _done(c, job_id, timeout_s=60):
    return wait_for(lambda: (j := c.get(f"/api/v1/jobs/{job_id}").json())["state"] in
                    ("succeeded", "failed", "cancelled") and j, timeout_s)


def _run(c, **params):
    r = c.post("/api/v1/jobs", json={"kind": "transfer", **params})
    assert r.status_code == 201, r.text
    return _done(c, r.json()["id"])


@pytest.fixture(scope="module")
def bvh_id(service):
    c, _ = service
    r = _upload(c, BVH.read_bytes(), "131_03.bvh")
    assert r.status_code == 201, r.text
    return r.json()["id"]


# -- uploads -----------------------------------------------------------------------------------

def test_a_real_bvh_is_stored_with_its_description(service, bvh_id):
    c, _ = service
    art = c.get(f"/api/v1/artefacts/{bvh_id}").json()
    assert art["kind"] == "animation" and art["name"] == "131_03.bvh"
    m = art["meta"]
    # 131_03: 31 ROOT/JOINT entries, 1102 frames at 0.0083333 s.
    assert (m["format"], m["joints"], m["frames"]) == ("bvh", 31, 1102)
    assert m["fps"] == pytest.approx(120, abs=0.01) and m["duration_s"] == pytest.approx(1101 * 0.0083333)
    assert bvh_id in [a["id"] for a in c.get("/api/v1/animations").json()["items"]]
    assert c.get(art["content_url"]).content == BVH.read_bytes()


def test_the_khronos_fox_is_stored_with_its_three_clips(service):
    c, _ = service
    r = _upload(c, FOX.read_bytes())  # no name: the format gives the suffix
    assert r.status_code == 201, r.text
    m = r.json()["meta"]
    assert r.json()["name"] == "animation.glb" and m["format"] == "glb" and m["joints"] == 24
    assert [k["name"] for k in m["clips"]] == ["Survey", "Walk", "Run"]
    assert all(k["frames"] > 1 and k["duration_s"] > 0 for k in m["clips"])


def _glb_without_animation() -> bytes:
    g = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0"), nodes=[pygltflib.Node(name="a")],
                        scenes=[pygltflib.Scene(nodes=[0])], scene=0)
    return b"".join(g.save_to_bytes())


def _fox_with(edit) -> bytes:
    """The Fox glb with its JSON chunk (a dict) and BIN chunk (a bytearray) edited by `edit`."""
    import struct
    data = FOX.read_bytes()
    n_json = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n_json])
    n_bin = struct.unpack_from("<I", data, 20 + n_json)[0]
    blob = bytearray(data[28 + n_json:28 + n_json + n_bin])
    edit(doc, blob)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + bytes(blob)
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _past_the_buffer(doc, blob):
    doc["accessors"][doc["animations"][0]["samplers"][0]["output"]]["count"] = 10 ** 7


def _buffer_uri(doc, blob):
    doc["buffers"][0]["uri"] = "../../secrets.bin"


def _nan_key(doc, blob):
    acc = doc["accessors"][doc["animations"][0]["samplers"][0]["output"]]
    view = doc["bufferViews"][acc["bufferView"]]
    at = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    blob[at:at + 4] = np.float32(np.nan).tobytes()


def _bad_uploads() -> list[tuple[str, bytes, int, str]]:
    text = BVH.read_text()
    lines = text.splitlines()
    motion = lines.index("MOTION")
    nan_line = lines[motion + 10].split()
    nan_line[7] = "nan"
    with_nan = lines[:motion + 10] + [" ".join(nan_line)] + lines[motion + 11:]
    short = lines[:motion + 3] + [" ".join(lines[motion + 3].split()[:-2])] + lines[motion + 4:]
    tiny = ["HIERARCHY", "ROOT a", "{", "OFFSET 0 0 0", "CHANNELS 3 Zrotation Yrotation Xrotation",
            "End Site", "{", "OFFSET 0 1 0", "}", "}", "MOTION", "Frames: 6000", "Frame Time: 0.01"]
    many = "\n".join(tiny + ["0 0 0"] * 6000) + "\n"
    ends = ["HIERARCHY", "ROOT a", "{", "OFFSET 0 0 0", "CHANNELS 1 Xrotation"] + \
        ["End Site", "{", "OFFSET 0 1 0", "}"] * 100 + ["}", "MOTION", "Frames: 1000", "Frame Time: 0.01"]
    wide = "\n".join(ends + ["0"] * 1000) + "\n"
    return [
        ("truncated.bvh", "\n".join(lines[:motion + 50]).encode(), 422,
         f"truncated.bvh:{motion + 50}: 'Frames: 1102' but only 47 frame lines"),
        ("nan.bvh", "\n".join(with_nan).encode(), 422, f"nan.bvh:{motion + 11}: frame 7, value 8 is nan"),
        ("channels.bvh", "\n".join(short).encode(), 422,
         f"channels.bvh:{motion + 4}: frame 0 has 94 values, the hierarchy declares 96 channels"),
        ("declared.bvh", text.replace("CHANNELS 3 Zrotation Yrotation Xrotation",
                                      "CHANNELS 3 Zrotation Yrotation", 1).encode(), 422,
         "declared.bvh:9: bad CHANNELS line"),
        ("frames.bvh", many.encode(), 422, "frames.bvh: 6000 frames exceed the limit of 5000"),
        # CI's fuzzer found these two: a JOINT line without its name, a CHANNELS count in
        # digits that str.isdigit accepts and int() does not.
        ("noname.bvh", text.replace("JOINT LHipJoint", "JOINT", 1).encode(), 422,
         "noname.bvh:6: JOINT without a name"),
        ("digits.bvh", text.replace("CHANNELS 3 Zrotation Yrotation Xrotation",
                                    "CHANNELS \u00b3 Zrotation Yrotation Xrotation", 1).encode(), 422,
         "digits.bvh:9: bad CHANNELS line"),
        ("wide.bvh", wide.encode(), 422, "wide.bvh: 101 joints (end sites included) × 1000 frames exceed"),
        ("texture.glb", (DATA / "gltf" / "Fox" / "glTF" / "Texture.png").read_bytes(), 422,
         "texture.glb: neither a BVH file"),
        ("walk.glb", text.encode(), 422, "walk.glb: named .glb but the content is a BVH file"),
        ("Fox.gltf", (DATA / "gltf" / "Fox" / "glTF" / "Fox.gltf").read_bytes(), 422,
         ".gltf JSON with side files is not accepted: upload the .glb"),
        ("fox.glb", FOX.read_bytes()[:-4000], 422, "fox.glb: header declares 162852 bytes but the file has 158852"),
        ("static.glb", _glb_without_animation(), 422, "static.glb: has no skin"),
        ("past.glb", _fox_with(_past_the_buffer), 422, "past.glb: animation 0 ('Survey') cannot be read"),
        ("uri.glb", _fox_with(_buffer_uri), 422, "uri.glb: must hold one buffer, the embedded BIN chunk"),
        ("nan.glb", _fox_with(_nan_key), 422, "nan.glb: animation 0 ('Survey')"),
        ("big.bvh", text.encode() + b"0" * ANIMATION_LIMIT, 413, "exceeds the limit of 1000000 bytes"),
    ]


@pytest.mark.parametrize("name,content,status,message", _bad_uploads(),
                         ids=lambda v: v if isinstance(v, str) and v.endswith(("bvh", "glb")) else "")
def test_a_bad_animation_is_refused_naming_the_problem_and_the_store_is_unchanged(
        service, name, content, status, message):
    c, store = service
    before = store.file_count(), store.list()[1]
    r = _upload(c, content, name)
    assert r.status_code == status, r.text
    assert message in r.json()["message"], r.json()["message"]
    assert r.json()["fields"][0]["field"] == "body"
    assert (store.file_count(), store.list()[1]) == before, "a refused upload changed the store"


_SMALL_BVH = BVH.read_bytes()[:BVH.read_bytes().index(b"MOTION")] + b"MOTION\nFrames: 2\nFrame Time: 0.01\n" + \
    b"\n".join(BVH.read_bytes().split(b"\n")[188:190]) + b"\n"


@hsettings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(which=st.sampled_from(["glb", "bvh"]), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)),
                                                            min_size=1, max_size=4))
def test_a_corrupted_animation_is_described_or_refused_never_an_unexpected_error(tmp_path_factory, which, flips):
    from api.animations import check_animation
    from api.errors import InvalidInput
    data = bytearray(FOX.read_bytes() if which == "glb" else _SMALL_BVH)
    for at, value in flips:
        # Most of the Fox is its BIN chunk; aim half the flips at the JSON chunk.
        span = len(data) if which == "bvh" or value % 2 else 20 + int.from_bytes(data[12:16], "little")
        data[min(int(at * span), span - 1)] = value
    path = tmp_path_factory.mktemp("fuzz") / "upload"
    path.write_bytes(bytes(data))
    try:
        meta = check_animation(path, f"x.{which}", settings(path.parent))
    except InvalidInput as e:
        assert e.message.startswith(f"x.{which}") and e.status == 422
    else:
        assert meta["format"] == which and meta["frames"] >= 1 and np.isfinite(meta["duration_s"])


# -- transfer jobs -------------------------------------------------------------------------------

def _transfer_locally(sk, seconds: float, fps: float):
    """The transfer the job must have done: the clip resampled, onto the skeleton with its
    coincident nodes merged (first occurrence kept, order kept)."""
    from skeleton.bvh import read_bvh
    from skeleton.animation import Animation
    from skeleton.transfer import transfer_animation
    anim = Animation.from_bvh(read_bvh(BVH))
    anim = anim.resample(np.arange(int(np.floor(seconds * fps + 1e-9)) + 1) / fps)
    _, first, inverse = np.unique(sk.nodes, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    relabel = np.empty_like(order)
    relabel[order] = np.arange(len(order))
    edges = relabel[inverse.reshape(-1)[sk.edges]]
    edges = np.unique(np.sort(edges[edges[:, 0] != edges[:, 1]], axis=1), axis=0)
    return transfer_animation(anim, sk.nodes[first[order]], edges), len(order)


def _target_nodes(names: list[str], parents: np.ndarray) -> dict[int, int]:
    """Target node -> BVH joint. The rig names a node's joint n<v>, a branch node's joint per
    child bone n<u>_to_<c> (at u, skipped), and an end n<v>_end; BVH end sites carry no name,
    so the reader calls them <parent joint>_end."""
    out = {}
    for j, nm in enumerate(names):
        if m := re.fullmatch(r"n(\d+)", nm):
            out[int(m.group(1))] = j
        elif m := re.fullmatch(r"n\d+_to_(\d+)_end", nm):
            out[int(m.group(1))] = j
        elif m := re.fullmatch(r"n(\d+)_end", nm):
            (child,) = np.flatnonzero(parents == int(m.group(1)))
            out[int(child)] = j
    return out


def test_transfer_to_bvh_is_the_transfer_of_the_clip_onto_the_target(service, humanoid, bvh_id, tmp_path):
    from skeleton.animation import Animation
    from skeleton.bvh import read_bvh
    c, _ = service
    job = _run(c, animation=bvh_id, target=humanoid["skeleton"], format="bvh", max_seconds=1.0, fps=30.0)
    assert job["state"] == "succeeded", job["error"]
    assert job["progress"] == 1
    art = c.get(f"/api/v1/artefacts/{job['result']}").json()
    m = art["meta"]
    assert art["kind"] == "animation" and art["name"].endswith(".bvh") and m["format"] == "bvh"
    assert m["frames"] == 31 and m["fps"] == pytest.approx(30) and m["animation"] == bvh_id
    path = tmp_path / "out.bvh"
    path.write_bytes(c.get(art["content_url"]).content)
    motion = read_bvh(path)
    want, n_distinct = _transfer_locally(humanoid["sk"], 1.0, 30.0)
    nodes = _target_nodes(motion.names, want.parents)
    assert m["target_input_nodes"] + m["dropped_nodes"] == n_distinct
    assert m["merged_nodes"] == len(humanoid["sk"].nodes) - n_distinct
    assert sorted(nodes) == list(range(m["target_nodes"])) and m["target_nodes"] >= m["target_input_nodes"]
    assert motion.n_frames == 31 and m["driven_bones"] > 0.8 * (m["target_nodes"] - 1)
    # The file is the transfer itself: its forward kinematics (y up mm -> z up) give the
    # transferred node positions of every frame.
    got = Animation.from_bvh(motion, scale=1.0).positions()
    ids = np.array(sorted(nodes))
    err = np.abs(got[:, [nodes[v] for v in ids]] - want.positions[:, ids]).max()
    assert err < 0.01, f"BVH differs from the transfer by {err:.4f} mm"
    # Rest pose: every node of the input skeleton (of its one piece) where it was extracted.
    rest = Animation.from_bvh(motion, scale=1.0).rest
    d = np.linalg.norm(humanoid["sk"].nodes[:, None] - rest[None], axis=2).min(axis=1)
    assert np.sort(d)[len(d) - m["dropped_nodes"] - 1] < 0.01
    # The motion moves the figure: hands travel in a walk.
    assert np.ptp(want.positions[:, ids], axis=0).max() > 20


def test_transfer_with_a_cloud_gives_a_skinned_glb_that_passes_the_khronos_validator(
        service, humanoid, bvh_id, validator, tmp_path):  # noqa: F811
    c, _ = service
    job = _run(c, animation=bvh_id, target=humanoid["skeleton"], cloud=humanoid["cloud"], format="glb",
               max_seconds=0.5, fps=24.0, poisson_depth=7)
    assert job["state"] == "succeeded", job["error"]
    art = c.get(f"/api/v1/artefacts/{job['result']}").json()
    m = art["meta"]
    assert art["kind"] == "model" and art["media_type"] == "model/gltf-binary" and art["name"].endswith(".glb")
    r = c.get(art["content_url"])
    assert r.headers["content-type"] == "model/gltf-binary"
    path = tmp_path / "out.glb"
    path.write_bytes(r.content)
    report = validate(validator, path)
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
    g = pygltflib.GLTF2().load(str(path))
    assert len(g.skins) == 1 and len(g.animations) == 1 and len(g.skins[0].joints) == m["joints"]
    prim = g.meshes[0].primitives[0]
    assert g.accessors[prim.indices].count == 3 * m["triangles"] and m["triangles"] > 5000
    assert g.accessors[g.animations[0].samplers[0].input].count == m["frames"] == 13
    assert m["normals"] == "from the cloud" and m["driven_bones"] > 0 and m["fps"] == pytest.approx(24)
    # The surface is the figure's: its vertices lie within a few mm of the true mesh.
    lo, hi = humanoid["fig"].vertices.min(0), humanoid["fig"].vertices.max(0)
    pos = g.accessors[prim.attributes.POSITION]
    assert np.allclose(np.array(pos.max)[[0, 2, 1]] * [1e3, -1e3, 1e3], [hi[0], lo[1], hi[2]], atol=8)


def test_the_same_transfer_twice_gives_the_same_glb_to_the_byte(service, humanoid, bvh_id):
    # open3d's Poisson on several threads gave two meshes of one cloud that differed (the
    # demo's walk: 79278 or 79279 triangles); the job runs it on one.
    c, _ = service
    runs = [_run(c, animation=bvh_id, target=humanoid["skeleton"], cloud=humanoid["cloud"], format="glb",
                 max_seconds=0.25, fps=12.0, poisson_depth=7) for _ in range(2)]
    assert runs[0]["id"] != runs[1]["id"]
    blobs = []
    for job in runs:
        assert job["state"] == "succeeded", job["error"]
        art = c.get(f"/api/v1/artefacts/{job['result']}").json()
        blobs.append(c.get(art["content_url"]).content)
    assert len(blobs[0]) > 10000 and blobs[0] == blobs[1]


def test_a_glb_clip_chosen_by_name_onto_the_target(service, humanoid):
    c, store = service
    r = _upload(c, FOX.read_bytes())  # its own upload: tests of a module may run in other workers
    assert r.status_code in (200, 201), r.text
    fox = r.json()
    job = _run(c, animation=fox["id"], target=humanoid["skeleton"], clip="Walk")
    assert job["state"] == "succeeded", job["error"]
    m = c.get(f"/api/v1/artefacts/{job['result']}").json()["meta"]
    assert m["frames"] == next(k["frames"] for k in fox["meta"]["clips"] if k["name"] == "Walk")
    job = _run(c, animation=fox["id"], target=humanoid["skeleton"], clip="Swim")
    assert job["state"] == "failed" and "clip 'Swim'" in job["error"] and "Walk" in job["error"]


def test_skin_weights_of_a_skinned_glb_are_carried_onto_the_surface(service, humanoid, bvh_id, validator,
                                                                   tmp_path):  # noqa: F811
    c, _ = service
    r = _upload(c, FOX.read_bytes())
    assert r.status_code in (200, 201), r.text
    fox = r.json()["id"]
    job = _run(c, animation=bvh_id, target=humanoid["skeleton"], cloud=humanoid["cloud"], format="glb",
               weights=fox, max_seconds=0.2, poisson_depth=6)
    assert job["state"] == "succeeded", job["error"]
    art = c.get(f"/api/v1/artefacts/{job['result']}").json()
    w = art["meta"]["weights"]
    assert w["method"] == "skeleton texture mapping" and 0.3 < w["reliable_fraction"] <= 1, w
    path = tmp_path / "skinned.glb"
    path.write_bytes(c.get(art["content_url"]).content)
    report = validate(validator, path)
    assert report["errors"] == 0, report["messages"]
    # Without `weights`: nearest bones, said so.
    job = _run(c, animation=bvh_id, target=humanoid["skeleton"], cloud=humanoid["cloud"], format="glb",
               max_seconds=0.2, poisson_depth=6)
    assert c.get(f"/api/v1/artefacts/{job['result']}").json()["meta"]["weights"] == {"method": "nearest bones"}
    # A BVH has no skin: the job fails naming it.
    job = _run(c, animation=bvh_id, target=humanoid["skeleton"], cloud=humanoid["cloud"], format="glb",
               weights=bvh_id, max_seconds=0.2, poisson_depth=6)
    assert job["state"] == "failed" and "skin weights come from a skinned glb, this is bvh" in job["error"]


def test_a_target_without_usable_limbs_fails_with_the_reason(service, bvh_id):
    c, _ = service
    ring = [[50 * np.cos(t), 0.0, 100 + 50 * np.sin(t)] for t in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    doc = {"format": "scanrig.skeleton/v1", "units": "mm", "root": 0,
           "nodes": [{"id": i, "xyz": p} for i, p in enumerate(ring)], "edges": [[i, (i + 1) % 8] for i in range(8)]}
    loop = c.post("/api/v1/skeletons", content=json.dumps(doc)).json()["id"]
    job = _run(c, animation=bvh_id, target=loop, max_seconds=0.2)
    assert job["state"] == "failed" and "no usable limbs" in job["error"], job["error"]
    assert job["attempts"] == 1 and job["result"] is None


def test_transfer_parameters_are_checked_at_submit(service, humanoid, bvh_id):
    c, _ = service
    cases = [({"format": "glb"}, "format 'glb' needs a mesh"),
             ({"target": None}, "exactly one of 'target'"),
             ({"joints": humanoid["skeleton"]}, "exactly one of 'target'"),
             ({"cloud": humanoid["cloud"]}, "'cloud' and 'weights' are only used by format 'glb'"),
             ({"weights": bvh_id}, "'cloud' and 'weights' are only used by format 'glb'"),
             ({"fps": 0}, "fps"), ({"clip": -1}, "clip")]
    for extra, message in cases:
        body = {"kind": "transfer", "animation": bvh_id, "target": humanoid["skeleton"], **extra}
        r = c.post("/api/v1/jobs", json={k: v for k, v in body.items() if v is not None})
        assert r.status_code == 422 and message in r.json()["message"], (extra, r.text)
    r = c.post("/api/v1/jobs", json={"kind": "transfer", "animation": humanoid["cloud"],
                                     "target": humanoid["skeleton"]})
    assert r.status_code == 422 and r.json()["fields"][0]["field"] == "body.animation", r.text


def test_the_client_uploads_and_a_worker_process_transfers(tmp_path):
    """uvicorn serving the API without worker threads, the job run by a separate worker
    process on the SQLite queue, everything through `ScanrigClient`."""
    from skeleton.bvh import read_bvh
    s = settings(tmp_path / "data", workers=0)
    worker = start_worker(s)
    try:
        with live_server(s) as url, ScanrigClient(url) as c:
            art = c.upload_animation(BVH)
            assert (art["kind"], art["name"], art["meta"]["frames"]) == ("animation", "131_03.bvh", 1102)
            assert c.download(art["id"], tmp_path / "back.bvh").read_bytes() == BVH.read_bytes()
            target = c.upload("skeleton", _write(tmp_path / "t.json", json.dumps(skeleton_doc(0.0))))
            job = c.wait(c.submit("transfer", animation=art["id"], target=target["id"], max_seconds=0.5)["id"], 60)
            assert job["state"] == "succeeded", job["error"]
            motion = read_bvh(c.download(job["result"], tmp_path / "out.bvh"))
            assert motion.n_frames == int(0.5 * 120) + 1 and np.isfinite(motion.frames).all()
    finally:
        stop_process(worker)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_transfer_onto_the_union_skeleton_of_a_joints_result(service, bvh_id):
    c, _ = service
    ids = [c.post("/api/v1/skeletons", content=json.dumps(skeleton_doc(b))).json()["id"] for b in (0.0, 40.0, 80.0)]
    joints = _done(c, c.post("/api/v1/jobs", json={"kind": "joints", "skeletons": ids}).json()["id"])
    assert joints["state"] == "succeeded", joints["error"]
    union = c.get(joints["result_url"]).json()["union_skeleton"]
    job = _run(c, animation=bvh_id, joints=joints["result"], max_seconds=0.5)
    assert job["state"] == "succeeded", job["error"]
    m = c.get(f"/api/v1/artefacts/{job['result']}").json()["meta"]
    held = sum(n["xyz"] is not None for n in union["nodes"])
    assert m["target_joints"] == joints["result"] and m["target_input_nodes"] + m["dropped_nodes"] == held
    assert m["driven_bones"] > 0


def test_a_cloud_without_normals_gets_estimated_outward_normals(
        service, humanoid, bvh_id, validator, tmp_path):  # noqa: F811
    import open3d as o3d
    c, _ = service
    pcd = o3d.io.read_point_cloud(str(_stored_ply(service, humanoid["cloud"], tmp_path)))
    path = tmp_path / "bare.ply"
    assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(pcd.points))
    bare = c.post("/api/v1/clouds", content=path.read_bytes()).json()
    assert "nx" not in bare["meta"]["properties"]
    job = _run(c, animation=bvh_id, target=humanoid["skeleton"], cloud=bare["id"], format="glb",
               max_seconds=0.2, poisson_depth=7)
    assert job["state"] == "succeeded", job["error"]
    art = c.get(f"/api/v1/artefacts/{job['result']}").json()
    assert art["meta"]["normals"] == "estimated"
    out = tmp_path / "bare.glb"
    out.write_bytes(c.get(art["content_url"]).content)
    assert validate(validator, out)["errors"] == 0
    # Inward normals would give an inside-out or ballooned surface: the vertices must stay on
    # the figure (within its box grown by 8 mm).
    g = pygltflib.GLTF2().load(str(out))
    pos = g.accessors[g.meshes[0].primitives[0].attributes.POSITION]
    lo, hi = humanoid["fig"].vertices.min(0), humanoid["fig"].vertices.max(0)
    file_lo = np.array(pos.min) * 1e3
    assert file_lo[0] > lo[0] - 8 and file_lo[1] > lo[2] - 8 and -file_lo[2] < hi[1] + 8


def _stored_ply(service, ident: str, tmp_path: Path) -> Path:
    c, _ = service
    path = tmp_path / f"{ident[:8]}.ply"
    path.write_bytes(c.get(f"/api/v1/artefacts/{ident}/content").content)
    return path


def test_a_cloud_the_target_was_not_extracted_from_fails_the_glb_transfer(service, humanoid, bvh_id):
    c, _ = service
    doc = skeleton_doc(0.0)
    for n in doc["nodes"]:
        n["xyz"][0] += 2000.0
    far = c.post("/api/v1/skeletons", content=json.dumps(doc)).json()["id"]
    job = _run(c, animation=bvh_id, target=far, cloud=humanoid["cloud"], format="glb", max_seconds=0.2)
    assert job["state"] == "failed" and "lie outside cloud" in job["error"], job["error"]


def test_a_glb_is_bounded_by_joints_times_keys_before_its_clips_are_read(tmp_path):
    from api.animations import check_animation
    from api.errors import InvalidInput
    upload = tmp_path / "upload"  # as in the store's tmp dir: the reader links it there
    upload.write_bytes(FOX.read_bytes())
    with pytest.raises(InvalidInput, match=r"Fox.glb: animation 0: 24 joints × up to \d+ keys exceed the limit of 1000"):
        check_animation(upload, "Fox.glb", settings(tmp_path, max_animation_joint_frames=1000))
    assert check_animation(upload, "Fox.glb", settings(tmp_path, max_animation_joint_frames=6000))["frames"] == 83
