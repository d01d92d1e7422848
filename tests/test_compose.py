"""The scale-out files without Docker (there is no Docker engine on the test machines): the
commands and environment that docker-compose.yml gives its services are run as processes on
loopback, against a real redis-server, and a job goes through them; the Dockerfile ships
every package the project declares."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib

import pytest
import yaml

from api.client import ApiClientError, ScanrigClient
from api.settings import Settings
from api_fixtures import ROOT, free_port, redis_server, skeleton_doc, stop_process, wait_for

COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
TOKEN = "compose-test-token-0123456789abcdef"


def _substitute(value: str, env: dict[str, str]) -> str:
    """Compose's ${VAR}, ${VAR:-default} and ${VAR:?message} against `env`."""
    def one(m: re.Match) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        if env.get(name):
            return env[name]
        if op == ":-":
            return arg
        raise KeyError(f"{name} unset: {arg}")
    return re.sub(r"\$\{(\w+)(?:(:-|:\?)([^}]*))?\}", one, str(value))


def _service(name: str, env: dict[str, str], data_dir, redis_url: str) -> tuple[list[str], dict[str, str]]:
    """The service's command and environment as compose would give them, with the container
    paths and hosts mapped to this machine: /data → `data_dir`, redis:6379 → `redis_url`."""
    svc = COMPOSE["services"][name]
    environment = {k: _substitute(v, env) for k, v in svc["environment"].items()}
    assert environment["SCANRIG_DATA_DIR"] == "/data" and "/data" in " ".join(svc["volumes"])
    assert environment["SCANRIG_REDIS_URL"] == "redis://redis:6379/0"
    environment.update(SCANRIG_DATA_DIR=str(data_dir), SCANRIG_REDIS_URL=redis_url)
    command = [_substitute(a, env) for a in svc["command"]]
    assert command[0] == "python"
    return [sys.executable] + command[1:], environment


def test_the_compose_services_name_settings_the_service_knows():
    known = {"SCANRIG_" + f.upper() for f in Settings.model_fields}
    for name in ("api", "worker"):
        env = COMPOSE["services"][name]["environment"]
        assert set(env) <= known, set(env) - known
    assert COMPOSE["services"]["worker"]["deploy"]["replicas"] == "${SCANRIG_WORKER_REPLICAS:-2}"
    with pytest.raises(KeyError, match="SCANRIG_TOKENS unset"):
        _substitute(COMPOSE["services"]["api"]["environment"]["SCANRIG_TOKENS"], {})


def test_the_dockerfile_ships_every_package_and_installs_the_declared_dependencies():
    docker = (ROOT / "Dockerfile").read_text()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = [p.rstrip("*") for p in project["tool"]["setuptools"]["packages"]["find"]["include"]]
    copied = re.findall(r"^COPY (\w+) \./\1$", docker, re.M)
    assert sorted(copied) == sorted(packages)
    assert re.search(r"^RUN pip install \.$", docker, re.M), "the image installs the package as declared"
    assert '"python", "-m", "api.server"' in docker


def test_the_compose_api_and_two_workers_run_a_job_over_redis(tmp_path):
    env = {"SCANRIG_TOKENS": json.dumps({"lab": TOKEN})}
    port = free_port()
    with redis_server(tmp_path) as redis_url:
        api_cmd, api_env = _service("api", env, tmp_path / "data", redis_url)
        # Loopback only on test machines; the token stays required as on 0.0.0.0.
        api_cmd[api_cmd.index("--host") + 1] = "127.0.0.1"
        api_cmd[api_cmd.index("--port") + 1] = str(port)
        api_env["SCANRIG_AUTH"] = "on"
        worker_cmd, worker_env = _service("worker", env, tmp_path / "data", redis_url)
        base = dict(os.environ, PYTHONPATH=str(ROOT))
        procs = [subprocess.Popen(api_cmd, cwd=ROOT, env={**base, **api_env}, start_new_session=True,
                                  stdout=subprocess.DEVNULL, stderr=open(tmp_path / "api.log", "wb"))]
        procs += [subprocess.Popen(worker_cmd, cwd=ROOT, env={**base, **worker_env}, start_new_session=True,
                                   stdout=subprocess.DEVNULL, stderr=open(tmp_path / f"worker{i}.log", "wb"))
                  for i in range(2)]
        try:
            url = f"http://127.0.0.1:{port}"
            with ScanrigClient(url, token=TOKEN) as c:
                wait_for(lambda: _answers(c), 60)
                a = c._call("POST", "/skeletons", content=json.dumps(skeleton_doc(0.0)))["id"]
                b = c._call("POST", "/skeletons", content=json.dumps(skeleton_doc(40.0)))["id"]
                job = c.submit("match", skeleton_a=a, skeleton_b=b)
                done = c.wait(job["id"], 60)
                assert done["state"] == "succeeded", done
                assert done["worker"].split(":")[1] in {str(p.pid) for p in procs[1:]}
            with ScanrigClient(url, token="") as anonymous:
                with pytest.raises(ApiClientError) as e:
                    anonymous.jobs()
                assert e.value.status == 401
        finally:
            for p in procs:
                stop_process(p)
        assert all(p.returncode is not None for p in procs)


def _answers(c: ScanrigClient) -> bool:
    try:
        c._call("GET", "/health")
        return True
    except Exception:
        return False
