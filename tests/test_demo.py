"""The README's main command, in its quick form: every stage runs through the embedded service
and its figures are sane."""
import json

import pytest

from api.cli import main


def test_quick_demo_runs_every_stage_through_the_service(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["demo", "--quick", "--out", str(tmp_path)])
    assert e.value.code == 0, capsys.readouterr().err[-2000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert list(report["poses"]) == ["tpose", "walk"]
    for pose, p in report["poses"].items():
        assert p["cloud_to_surface_rms_mm"] < 0.3, pose
        # Four views at quarter resolution leave holes: a hand or foot may end short or split.
        assert 4 <= p["skeleton_ends"] <= 7, pose
        assert p["node_to_bone_mean_pct"] < 1.0, pose
        assert (tmp_path / pose / "cloud.ply").stat().st_size > 10000
        for png in ("cloud.png", "skeleton.png"):
            assert (tmp_path / pose / png).stat().st_size > 1000, (pose, png)
    assert report["match"]["node_pairs"] > 5
    assert report["joints"]["detected"] >= 1
    assert report["transfer"]["frames"] >= 10
    assert (tmp_path / "animated.glb").read_bytes()[:4] == b"glTF"
    assert (tmp_path / "animation.bvh").read_text().startswith("HIERARCHY")
    assert "## Matching and joints" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "joints.png").stat().st_size > 1000
    # Everything went through the service: its store holds the clouds, skeletons and results.
    assert len(list((tmp_path / "service" / "artefacts").rglob("*"))) >= 8
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["out"] == str(tmp_path)
