"""The embedded service: the API and its workers inside the calling process, as the demo uses it."""
import socket

import httpx
import numpy as np
import pytest

from api.client import ScanrigClient
from api.embedded import EmbeddedService
from api.settings import Settings
from sim.figures import make_figure, sample_cloud
from tests.api_fixtures import write_ply


def test_embedded_service_runs_a_job_and_frees_its_port(tmp_path):
    points, _ = sample_cloud(make_figure("humanoid", "tpose"), 4000, seed=1)
    ply = write_ply(tmp_path / "fig.ply", points)
    with EmbeddedService(Settings(data_dir=tmp_path / "data", workers=1)) as url:
        port = int(url.rsplit(":", 1)[1])
        with ScanrigClient(url) as c:
            cloud = c.upload("cloud", ply)
            job = c.wait(c.submit("skeleton", cloud=cloud["id"])["id"], timeout_s=120)
            assert job["state"] == "succeeded", job
            doc = httpx.get(f"{url}/api/v1/artefacts/{job['result']}/content").json()
            # A subsample: the nodes' point ids still index the stored cloud.
            sub = c.wait(c.submit("skeleton", cloud=cloud["id"], max_points=1500, seed=2)["id"], timeout_s=120)
            assert sub["state"] == "succeeded", sub
            sub_doc = httpx.get(f"{url}/api/v1/artefacts/{sub['result']}/content").json()
    assert doc["format"] == "scanrig.skeleton/v1" and len(doc["nodes"]) > 20
    ids = np.concatenate([n["points"] for n in sub_doc["nodes"]]).astype(int)
    assert len(np.unique(ids)) == len(ids) <= 1500 and ids.max() < len(points)
    assert ids.max() > 1500  # indices of the whole cloud, not of the subsample
    for n in sub_doc["nodes"]:  # each node stands for points of the cloud around it
        if n["points"]:
            spread = np.linalg.norm(points[n["points"]] - n["xyz"], axis=1)
            assert np.median(spread) < 40.0, n["id"]
    with socket.socket() as s:  # the port is free again: the server is gone
        s.bind(("127.0.0.1", port))


def test_embedded_service_refuses_settings_that_need_authentication(tmp_path):
    with pytest.raises(ValueError, match="loopback"):
        EmbeddedService(Settings(data_dir=tmp_path, host="0.0.0.0", tokens={"a": "secret-token"}))
