"""Checks of uploaded artefacts, by kind, before they enter the store.

A cloud must pass the strict PLY reader (`api.ply.check_ply`); a skeleton must be strict JSON
(no NaN / Infinity literals, UTF-8) that `skeleton.model.Skeleton.from_json` accepts; an
animation must be a BVH or glTF binary that `api.animations.check_animation` reads completely;
so the store only ever holds what the job kinds can read. Each returns the metadata kept with the
artefact, or raises `InvalidInput` whose message names the problem.
"""
from __future__ import annotations

import json
from pathlib import Path

from api.animations import check_animation
from api.errors import InvalidInput
from api.ply import PlyError, check_ply
from api.settings import Settings


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def check_cloud(path: Path, name: str, settings: Settings) -> dict:
    try:
        info = check_ply(path, settings.max_cloud_points)
    except PlyError as e:
        raise InvalidInput(f"{name}: {e}", "body", "invalid_ply") from None
    return {"format": info.format, "points": info.vertex_count, "properties": info.properties,
            "bbox_min_mm": info.bbox_min, "bbox_max_mm": info.bbox_max}


def check_skeleton(path: Path, name: str, settings: Settings) -> dict:
    from skeleton.errors import FormatError
    from skeleton.model import Skeleton

    try:
        doc = json.loads(path.read_bytes().decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as e:
        raise InvalidInput(f"{name}: not UTF-8 text ({e.reason} at byte {e.start})", "body",
                           "invalid_json") from None
    except ValueError as e:
        raise InvalidInput(f"{name}: not valid JSON: {e}", "body", "invalid_json") from None
    except RecursionError:
        raise InvalidInput(f"{name}: JSON nested too deeply", "body", "invalid_json") from None
    nodes = doc.get("nodes") if isinstance(doc, dict) else None
    if isinstance(nodes, list) and len(nodes) > settings.max_skeleton_nodes:
        raise InvalidInput(f"{name}: {len(nodes)} nodes exceed the limit of "
                           f"{settings.max_skeleton_nodes}", "body.nodes", "invalid_skeleton")
    try:
        sk = Skeleton.from_json(doc, source=name)
    except FormatError as e:
        raise InvalidInput(str(e), "body", "invalid_skeleton") from None
    return {"nodes": len(sk.nodes), "edges": len(sk.edges), "root": int(sk.root),
            "components": int(sk.component_count()) if len(sk.nodes) else 0}


CHECKS = {"cloud": check_cloud, "skeleton": check_skeleton, "animation": check_animation}
