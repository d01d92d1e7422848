"""How every benchmark prints a figure: one JSON object per line (see ../shared/DESIGN.md)."""
from __future__ import annotations

import json


def emit(figure: str, value, unit: str, peer: str | None = None, peer_value=None, note: str = "") -> None:
    """Print one figure; `ratio` is peer / ours (above 1: ours is smaller, e.g. faster)."""
    ratio = None
    if peer_value is not None and value not in (None, 0):
        ratio = round(float(peer_value) / float(value), 3)
    line = {"figure": figure, "value": value, "unit": unit, "peer": peer, "peer_value": peer_value,
            "ratio": ratio}
    if note:
        line["note"] = note
    print(json.dumps(line), flush=True)
