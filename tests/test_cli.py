"""The `scanrig` command line: each stage runs alone from files, errors are one line."""
import json
from pathlib import Path

import numpy as np
import pytest

from api.cli import main

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def run(capsys, *argv) -> tuple[int, dict | None, str]:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    last = out.strip().splitlines()[-1] if out.strip() else ""
    return e.value.code, (json.loads(last) if last.startswith(("{", "[")) else None), err


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    from sim.figures import make_figure
    root = tmp_path_factory.mktemp("figs")
    for pose in ("rest", "walk"):
        make_figure("humanoid", pose, resolution_mm=4).save(root / pose)
    return root


def test_sim_figure_and_render(capsys, tmp_path):
    code, listing, _ = run(capsys, "sim", "figure", "--list")
    assert code == 0 and "hand_on_hip" in listing["humanoid"]
    code, out, _ = run(capsys, "sim", "figure", "--body", "quadruped", "--pose", "walk", "--out", tmp_path / "dog")
    assert code == 0 and {p.name for p in (tmp_path / "dog").iterdir()} == {"mesh.ply", "skeleton.json", "weights.npz"}
    code, out, _ = run(capsys, "sim", "render", "--mesh", tmp_path / "dog" / "mesh.ply", "--turntable", 30,
                       "--elevation", 20, "--scale", 0.25, "--out", tmp_path / "view.png")
    import cv2
    img = cv2.imread(str(tmp_path / "view.png"), cv2.IMREAD_GRAYSCALE)
    assert code == 0 and img.shape == (270, 480) and out["object_pixels"] > 1000 and img.max() > 100


def test_rig_commands_on_a_simulated_rig(capsys, tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[arm]\ndriver = \"sim\"\nlimits_deg = [0, 80]\n")
    code, pos, _ = run(capsys, "rig", "move", "--config", cfg, "--turntable", 45, "--elevation", 30)
    assert code == 0 and pos == pytest.approx({"turntable": 45.0, "elevation": 30.0}, abs=1e-6)
    code, status, _ = run(capsys, "rig", "status", "--config", cfg)
    assert code == 0 and set(status) == {"projector", "camera", "turntable", "arm"}
    code, _, err = run(capsys, "rig", "move", "--config", cfg, "--elevation", 95)
    assert code == 1 and "soft limits" in err and err.count("\n") == 1


def test_skeleton_match_and_joints(capsys, tmp_path, figures):
    import open3d as o3d
    from sim.figures import make_figure, sample_cloud
    pts, _ = sample_cloud(make_figure("humanoid", "rest", resolution_mm=4), 4000, seed=2)
    o3d.io.write_point_cloud(str(tmp_path / "cloud.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    code, out, _ = run(capsys, "skeleton", tmp_path / "cloud.ply", "--out", tmp_path / "s.json",
                       "--preview", tmp_path / "s.png")
    assert code == 0 and out["ends"] == 5 and out["filled"] == 0 and (tmp_path / "s.png").stat().st_size > 1000
    code, out, _ = run(capsys, "match", figures / "rest" / "skeleton.json", figures / "walk" / "skeleton.json",
                       "--out", tmp_path / "m.json")
    m = json.loads((tmp_path / "m.json").read_text())
    assert code == 0 and m["format"] == "scanrig.match/v1" and len(m["node_pairs"]) == 7
    code, out, _ = run(capsys, "joints", figures / "rest" / "skeleton.json", figures / "walk" / "skeleton.json",
                       "--out", tmp_path / "j.json", "--preview", tmp_path / "j.png")
    j = json.loads((tmp_path / "j.json").read_text())
    assert code == 0 and j["format"] == "scanrig.joints/v1" and len(j["joints"]) >= 4
    assert (tmp_path / "j.png").stat().st_size > 1000


def test_skeleton_fills_the_holes_of_a_scan_on_request(capsys, tmp_path):
    import open3d as o3d
    from sim.figures import make_figure, sample_cloud
    pts, _ = sample_cloud(make_figure("humanoid", "rest", resolution_mm=4), 4000, missing_fraction=0.1, seed=2)
    o3d.io.write_point_cloud(str(tmp_path / "holes.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    code, out, _ = run(capsys, "skeleton", tmp_path / "holes.ply", "--out", tmp_path / "s.json", "--fill-holes")
    assert code == 0 and out["filled"] > 100 and out["ends"] == 5
    nodes = json.loads((tmp_path / "s.json").read_text())["nodes"]
    ids = np.concatenate([n["points"] for n in nodes])
    assert len(np.unique(ids)) == len(ids) and ids.max() < 4000


def test_transfer_to_bvh_and_glb(capsys, tmp_path, figures):
    target = figures / "rest" / "skeleton.json"
    code, out, _ = run(capsys, "transfer", "--animation", DATA / "bvh" / "131_03.bvh", "--target", target,
                       "--out", tmp_path / "o.bvh")
    assert code == 0 and out["frames"] > 100 and out["driven_bones"] >= 20
    code, out, _ = run(capsys, "transfer", "--animation", DATA / "bvh" / "131_03.bvh", "--target", target,
                       "--mesh", figures / "rest" / "mesh.ply", "--out", tmp_path / "o.glb")
    assert code == 0 and (tmp_path / "o.glb").read_bytes()[:4] == b"glTF"
    code, _, err = run(capsys, "transfer", "--animation", DATA / "bvh" / "131_03.bvh", "--target", target,
                       "--out", tmp_path / "o.glb")
    assert code == 1 and "--mesh" in err


def test_decode_a_real_opencv_gray_code_capture(capsys, tmp_path):
    code, out, _ = run(capsys, "decode", DATA / "procam-chessboard" / "capture_0", "--layout", "opencv-graycode",
                       "--projector", "1024x768", "--out", tmp_path / "dec")
    assert code == 0 and 0.2 < out["decoded_fraction"] <= 1.0
    corr = np.load(tmp_path / "dec" / "correspondence.npz")
    assert corr["u"].shape == (1024, 1280)
    assert np.nanmax(corr["u"]) < 1024 and np.nanmax(corr["v"]) < 768
    code, _, err = run(capsys, "decode", DATA / "procam-chessboard" / "capture_0", "--out", tmp_path / "x")
    assert code == 1 and "opencv-graycode" in err


def test_calibrate_the_real_captures(capsys, tmp_path):
    dirs = sorted((DATA / "procam-chessboard").glob("capture_*"))
    code, out, _ = run(capsys, "calibrate", *dirs, "--layout", "opencv-graycode", "--projector", "1024x768",
                       "--board", "chessboard:9x7:75", "--out", tmp_path / "calib.yml")
    assert code == 0 and out["stereo_rms"] < 0.857  # the reference tool's figure on these captures
    assert (tmp_path / "calib.yml").read_text().startswith("%YAML")


def test_reconstruct_a_simulated_stack(capsys, tmp_path):
    import open3d as o3d
    from reconstruction.acquisition import acquire_view
    from reconstruction.calibration import Calibration
    from reconstruction.patterns import PatternSet
    from rig.config import HeadConfig, RigDescription, SimSceneConfig
    from rig.rig import Rig
    from sim.figures import make_figure

    fig = make_figure("humanoid", "rest", resolution_mm=4)
    fig.save(tmp_path / "fig")
    desc = RigDescription(head=HeadConfig(resolution_scale=0.25),
                          sim=SimSceneConfig(mesh=str(tmp_path / "fig" / "mesh.ply"), noise=False))
    head = desc.head.geometry()
    with Rig.from_description(desc) as rig:
        rig.move_to(0.0, 20.0)
        w, h = head.projector.size
        acquire_view(rig, PatternSet(width=w, height=h, period_px=4), tmp_path / "stack")
    calib = Calibration(camera_K=head.camera.K, camera_dist=np.zeros(5), camera_size=head.camera.size,
                        projector_K=head.projector.K, projector_dist=np.zeros(5),
                        projector_size=head.projector.size, R=head.proj_from_cam[:3, :3],
                        T=head.proj_from_cam[:3, 3])
    calib.save(tmp_path / "calib.yml")
    code, out, _ = run(capsys, "reconstruct", tmp_path / "stack", "--calib", tmp_path / "calib.yml",
                       "--out", tmp_path / "cloud.ply")
    assert code == 0 and out["points"] > 3000
    cloud = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "cloud.ply")).points)
    world = cloud @ head.world_from_camera(0.0, 20.0)[:3, :3].T + head.world_from_camera(0.0, 20.0)[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(fig.vertices.astype(np.float32)), o3d.core.Tensor(fig.faces.astype(np.uint32)))
    on_figure = world[world[:, 2] > 2.0]
    d = scene.compute_distance(o3d.core.Tensor(on_figure.astype(np.float32))).numpy()
    assert np.sqrt(np.mean(d ** 2)) < 0.3


def test_serve_and_jobs_commands(capsys, tmp_path):
    """`scanrig serve` in a subprocess; `scanrig jobs` lists, shows and cancels through it."""
    import socket
    import subprocess
    import sys
    import time

    from api.client import ScanrigClient
    from sim.figures import make_figure

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-c", "from api.cli import main; main()", "serve", "--port", str(port),
                             "--data", str(tmp_path / "data"), "--workers", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client = ScanrigClient(url)
        deadline = time.monotonic() + 60
        while True:
            try:
                client.kinds()
                break
            except Exception:
                assert proc.poll() is None and time.monotonic() < deadline, "service did not come up"
                time.sleep(0.3)
        fig = make_figure("humanoid", "rest", resolution_mm=5)
        (tmp_path / "s.json").write_text(json.dumps(fig.skeleton_json()))
        art = client.upload("skeleton", tmp_path / "s.json")
        job = client.submit("match", skeleton_a=art["id"], skeleton_b=art["id"])
        client.wait(job["id"])
        code, listing, _ = run(capsys, "jobs", "list", "--url", url, "--kind", "match")
        assert code == 0 and listing["total"] == 1 and listing["items"][0]["id"] == job["id"]
        code, shown, _ = run(capsys, "jobs", "show", job["id"], "--url", url)
        assert code == 0 and shown["state"] == "succeeded"
        code, _, err = run(capsys, "jobs", "cancel", "--url", url)
        assert code == 1 and "needs a job id" in err
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    code, _, err = run(capsys, "jobs", "list", "--url", url)
    assert code == 1 and "cannot reach the service" in err


def test_scan_resume_and_markers(capsys, tmp_path):
    code, out, _ = run(capsys, "scan", "--rig", "sim", "--figure", "humanoid:rest", "--plan", "4x1",
                       "--scale", "0.25", "--markers", "--out", tmp_path / "scan")
    assert code == 0 and out["state"] == "merged" and out["views_done"] == 4
    session = json.loads((tmp_path / "scan" / "session.json").read_text())
    assert all(v["state"] == "done" for v in session["views"])
    assert (tmp_path / "scan" / "cloud.ply").stat().st_size > 10000
    code, out, _ = run(capsys, "scan", "resume", tmp_path / "scan")
    assert code == 0 and out["views_done"] == 4
    code, _, err = run(capsys, "scan", "--rig", "sim", "--out", tmp_path / "x")
    assert code == 1 and "--mesh PATH or --figure" in err
    code, out, _ = run(capsys, "markers", "--out", tmp_path / "field.svg")
    svg = (tmp_path / "field.svg").read_text()
    assert code == 0 and svg.startswith("<svg") and 'width="402mm"' in svg and out["circles"] > 50
