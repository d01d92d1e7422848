"""The README's main command, in its quick form: every stage runs and its figures are sane."""
import json

from api.cli import main
import pytest


def test_quick_demo_scans_skeletonises_and_animates(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["demo", "--quick", "--out", str(tmp_path)])
    assert e.value.code == 0
    report = json.loads((tmp_path / "report.json").read_text())
    for pose, p in report["poses"].items():
        assert p["cloud_to_surface_rms_mm"] < 0.3, pose
        assert p["skeleton_ends"] == 5 and p["skeleton_cycles"] == 0, pose
        assert (tmp_path / pose / "session" / "cloud.ply").stat().st_size > 10000
    assert report["transfer"]["driven_bones"] > 10
    assert (tmp_path / "animated.glb").read_bytes()[:4] == b"glTF"
    assert "## Joints" in (tmp_path / "report.md").read_text()
    for png in ("joints.png", "tpose/skeleton.png"):
        assert (tmp_path / png).stat().st_size > 1000
