"""Render a clip of the Go2 demonstrator walking the paper's forward / turn / backward schedule.

    python scripts/render_demonstrator.py --out runs/demonstrator.mp4 --seconds 9
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dmpc.robots.go2 import Demonstrator, Go2Env
from dmpc.robots.go2.render import render_episode


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/demonstrator.mp4"), help=".mp4 or .gif")
    p.add_argument("--seconds", type=float, default=9.0)
    p.add_argument("--height", type=float, default=0.27, help="demonstrator base height, m")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--pixels-high", type=int, default=360)
    p.add_argument("--fps", type=float, default=25.0)
    args = p.parse_args()
    env = Go2Env(command={"mode": "schedule"})
    demo = Demonstrator(env.config)
    demo.reset(0, base_height=args.height)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = render_episode(env, demo.act, args.seconds, args.out, fps=args.fps, width=args.width,
                            height=args.pixels_high, seed=0)
    print(result)


if __name__ == "__main__":
    main()
