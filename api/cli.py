"""The `scanrig` command line.

Every stage can be run alone from here. Heavy imports happen inside each command so that
`scanrig --help` and the rig commands start fast. Errors print one line and exit non-zero.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

EXIT_USAGE, EXIT_FAILURE = 2, 1


# -- rig ------------------------------------------------------------------------------------

def _open_rig(config: str):
    from rig.config import RigDescription
    from rig.rig import Rig
    return Rig.from_description(RigDescription.load(config))


def cmd_rig(args: argparse.Namespace) -> int:
    from dataclasses import asdict
    with _open_rig(args.config) as rig:
        if args.action == "status":
            out = {name: asdict(s) for name, s in rig.status().items()}
        elif args.action == "home":
            out = rig.home()
        else:
            if args.turntable is None and args.elevation is None:
                raise ValueError("rig move needs --turntable DEG and/or --elevation DEG")
            out = rig.move_to(args.turntable, args.elevation)
    print(json.dumps(out, default=str))
    return 0


# -- sim ------------------------------------------------------------------------------------

def cmd_sim_figure(args: argparse.Namespace) -> int:
    from sim.figures import list_bodies, make_figure
    if args.list:
        print(json.dumps(list_bodies(), indent=1))
        return 0
    if not args.out:
        raise ValueError("sim figure needs --out DIR (or --list)")
    fig = make_figure(args.body, args.pose)
    fig.save(Path(args.out))
    print(json.dumps({"out": args.out, "vertices": len(fig.vertices), "faces": len(fig.faces),
                      "joints": len(fig.joint_names), "height_mm": round(fig.height_mm, 2)}))
    return 0


def cmd_sim_render(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np
    from rig.config import HeadConfig
    from sim.render import RenderSettings, cast_view, render
    from sim.scene import Scene

    head = HeadConfig(resolution_scale=args.scale).geometry()
    scene = Scene.from_mesh_file(args.mesh)
    view = cast_view(scene, head, args.turntable, args.elevation)
    if args.pattern:
        pattern = cv2.imread(args.pattern, cv2.IMREAD_GRAYSCALE)
        if pattern is None:
            raise ValueError(f"--pattern {args.pattern}: not a readable image")
        w, h = head.projector.size
        if pattern.shape != (h, w):
            pattern = cv2.resize(pattern, (w, h), interpolation=cv2.INTER_NEAREST)
    else:
        pattern = np.full(head.projector.size[::-1], 255, np.uint8)
    settings = RenderSettings(exposure_ms=args.exposure, noise=not args.no_noise)
    image = render(view, pattern, settings, np.random.default_rng(args.seed))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(args.out, image):
        raise OSError(f"cannot write {args.out}")
    print(json.dumps({"out": args.out, "size": list(image.shape[::-1]),
                      "object_pixels": int(view.mask.sum())}))
    return 0


# -- parser ---------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scanrig", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("rig", help="talk to the rig's devices")
    r.add_argument("action", choices=["status", "home", "move"])
    r.add_argument("--config", required=True, help="rig.toml")
    r.add_argument("--turntable", type=float, help="target, degrees")
    r.add_argument("--elevation", type=float, help="target arm elevation, degrees")
    r.set_defaults(run=cmd_rig)

    s = sub.add_parser("sim", help="the simulator").add_subparsers(dest="sim_command", required=True)
    f = s.add_parser("figure", help="write a procedural figure with its ground truth")
    f.add_argument("--body", default="humanoid")
    f.add_argument("--pose", default="rest")
    f.add_argument("--out")
    f.add_argument("--list", action="store_true", help="name the bodies and their poses")
    f.set_defaults(run=cmd_sim_figure)
    v = s.add_parser("render", help="render what the camera sees while the projector shows an image")
    v.add_argument("--mesh", required=True)
    v.add_argument("--turntable", type=float, default=0.0, help="degrees")
    v.add_argument("--elevation", type=float, default=20.0, help="degrees")
    v.add_argument("--pattern", help="projector image (default: full white)")
    v.add_argument("--exposure", type=float, default=10.0, help="ms")
    v.add_argument("--scale", type=float, default=1.0, help="camera/projector resolution scale")
    v.add_argument("--no-noise", action="store_true")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--out", required=True)
    v.set_defaults(run=cmd_sim_render)
    return p


def _known_errors() -> tuple[type[BaseException], ...]:
    from rig.errors import RigError
    return (RigError, ValueError, OSError)


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        code = run(args)
    except _known_errors() as e:
        print(f"scanrig: {e}", file=sys.stderr)
        code = EXIT_FAILURE
    except KeyboardInterrupt:
        print("scanrig: interrupted", file=sys.stderr)
        code = 130
    raise SystemExit(code)


if __name__ == "__main__":
    main()
