"""Service settings, from the environment (``SCANRIG_*``) or given directly.

Every knob of the service is here, so the API process and the worker processes are built from
the same description: ``SCANRIG_DATA_DIR=/srv/scanrig SCANRIG_REDIS_URL=redis://redis:6379/0``.
Tokens are a JSON object of client name → secret (``SCANRIG_TOKENS='{"alice": "s3cret"}'``);
they are `SecretStr`, so a settings object printed or logged never shows them.
"""
from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def is_loopback(host: str) -> bool:
    """True for a host name or address that only this machine can reach."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Configuration of the scanrig service (API process and workers alike)."""

    model_config = SettingsConfigDict(env_prefix="SCANRIG_", extra="forbid", env_ignore_empty=True)

    data_dir: Path = Field(Path("scanrig-data"), description="artefacts, job table, SQLite queue")
    redis_url: str | None = Field(None, description="redis://host:port/db; SqliteHuey when unset")
    host: str = Field("127.0.0.1", description="address the API binds to")
    port: int = Field(8000, ge=0, le=65535)
    workers: int = Field(2, ge=0, le=64, description="Huey worker threads inside `serve`")

    auth: Literal["auto", "on", "off"] = Field(
        "auto", description="bearer tokens required: auto = unless bound to loopback")
    tokens: dict[str, SecretStr] = Field(default_factory=dict, description="client name -> token")

    rig_config: Path | None = Field(None, description="rig TOML; an all-simulated rig when unset")
    rig_stop_timeout_s: float = Field(2.0, gt=0, description="longest an emergency stop waits")

    max_upload_bytes: int = Field(256 * 2**20, gt=0)
    max_cloud_points: int = Field(20_000_000, gt=0)
    max_skeleton_nodes: int = Field(1_000_000, gt=0)
    max_animation_bytes: int = Field(32 * 2**20, gt=0, description="largest BVH / glb upload")
    max_animation_frames: int = Field(200_000, gt=0, description="keyframes of an uploaded clip")
    max_animation_joints: int = Field(1024, gt=0, description="joints of an uploaded animation")
    max_animation_joint_frames: int = Field(
        2_000_000, gt=0, description="joints × keyframes of an uploaded clip (bounds a transfer's memory)")

    job_max_attempts: int = Field(3, ge=1, le=20, description="runs of one job before it fails")
    job_timeout_s: float = Field(6 * 3600.0, gt=0, description="a run longer than this fails")
    heartbeat_s: float = Field(1.0, gt=0, description="how often a running job proves its worker lives")
    stale_after_s: float = Field(15.0, gt=0, description="a heartbeat older than this means a dead worker")
    supervise_s: float = Field(1.0, gt=0, description="period of the dead-worker sweep")
    lost_after_s: float = Field(
        30.0, gt=0, description="a job queued this long but in no queue is enqueued again")
    shutdown_timeout_s: float = Field(10.0, ge=0)
    sqlite_journal: Literal["wal", "delete"] = Field(
        "wal", description="'delete' only for a data dir on a network file system")
    job_plugins: list[str] = Field(
        default_factory=list, description="modules imported at start that register more job kinds")

    @field_validator("tokens")
    @classmethod
    def _non_empty(cls, v: dict[str, SecretStr]) -> dict[str, SecretStr]:
        for name, token in v.items():
            if len(token.get_secret_value()) < 8:
                raise ValueError(f"token of {name!r} is shorter than 8 characters")
        return v

    @property
    def auth_enabled(self) -> bool:
        if self.auth == "auto":
            return not is_loopback(self.host)
        return self.auth == "on"

    @property
    def artefact_dir(self) -> Path:
        return self.data_dir / "artefacts"

    @property
    def db_path(self) -> Path:
        return self.data_dir / "scanrig.sqlite3"

    @property
    def queue_path(self) -> Path:
        return self.data_dir / "queue.sqlite3"
