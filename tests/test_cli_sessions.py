"""`scanrig sessions`: an operator's scan session on a running service, from the command line."""
import json

import numpy as np
import open3d as o3d
import pytest

from api.cli import main
from api.embedded import EmbeddedService
from api.settings import Settings
from sim.figures import make_figure


def run(capsys, *argv) -> tuple[int, dict, str]:
    with pytest.raises(SystemExit) as e:
        main(list(argv))
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    return e.value.code, (json.loads(lines[-1]) if lines else {}), err


def test_start_follow_list_show_download(tmp_path, capsys):
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[head]\nresolution_scale = 0.25\n")
    with EmbeddedService(Settings(data_dir=tmp_path / "data", rig_config=cfg, workers=0)) as url:
        code, s, err = run(capsys, "sessions", "start", "--url", url, "--plan", "2@30",
                           "--sim-figure", "humanoid:tpose", "--follow", "--client", "operator")
        assert code == 0 and s["state"] == "done", err
        assert s["figure"] == "humanoid:tpose" and s["owner"] == "operator"
        assert "100%" in err and "done" in err  # progress lines (stderr is not a terminal here)
        code, listed, _ = run(capsys, "sessions", "list", "--url", url)
        assert code == 0 and [x["id"] for x in listed["items"]] == [s["id"]]
        code, shown, _ = run(capsys, "sessions", "show", s["id"], "--url", url)
        assert [v["state"] for v in shown["views"]] == ["done", "done"]
        code, out, _ = run(capsys, "sessions", "download", s["id"], "--url", url, "--out", str(tmp_path / "c.ply"))
        assert code == 0
        pts = np.asarray(o3d.io.read_point_cloud(out["written"]).points)
        fig = make_figure("humanoid", "tpose")
        assert len(pts) > 1000 and pts[:, 2].max() < fig.height_mm + 5  # the figure, nothing above it
        # Errors are one line naming what was wrong, exit 1.
        code, _, err = run(capsys, "sessions", "show", "0" * 32, "--url", url)
        assert code == 1 and "0" * 32 in err
        code, _, err = run(capsys, "sessions", "start", "--url", url, "--plan", "12y2")
        assert code == 1 and "plan" in err
    code, _, err = run(capsys, "sessions", "show", "--url", url)
    assert code == 1 and "needs a session id" in err
