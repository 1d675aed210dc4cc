"""Side by side: the robosuite simulator's ``render_quality: full`` and ``fast`` frames, and their difference.

    MUJOCO_GL=egl python scripts/compare_render_quality.py --out docs/img/robosuite-render-quality.png

For each size (64 and 128 px) and each state (two-arm-lift seed 0 after reset, and after ``--steps``
expert steps, when the grippers hold the handles) one row: full | fast | |full - fast| x 4, every
frame scaled to 256 px (nearest neighbour). Prints the per-pixel differences and how well the fast
frame's geometry() body ids agree with the full frame's.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def frames(quality: str, size: int, steps: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    from cogrobot.plugins.sim_robosuite import RobosuiteSim

    sim = RobosuiteSim({"render_quality": quality, "image_size": size})
    try:
        obs = sim.reset(0)
        expert = sim.expert()
        expert.reset(sim)
        images, bodies = [obs.image], [sim.geometry().cameras[sim.config.camera].body]
        for _ in range(steps):
            obs = sim.step(expert.act(obs))
        images.append(obs.image)
        bodies.append(sim.geometry().cameras[sim.config.camera].body)
        return images, bodies
    finally:
        sim.close()


def main() -> None:
    from PIL import Image

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="docs/img/robosuite-render-quality.png")
    p.add_argument("--steps", type=int, default=70, help="Expert steps before the second state.")
    args = p.parse_args()
    rows = []
    for size in (64, 128):
        (full, full_body), (fast, fast_body) = frames("full", size, args.steps), frames("fast", size, args.steps)
        for state, a, b, ba, bb in zip(("reset", f"step {args.steps}"), full, fast, full_body, fast_body):
            d = np.abs(a.astype(int) - b.astype(int))
            print(f"{size} px, {state}: |full - fast| mean {d.mean():.2f}, max {d.max()}, pixels off by > 16: "
                  f"{(d.max(-1) > 16).mean():.1%}, by > 64: {(d.max(-1) > 64).mean():.1%}; same body id: "
                  f"{(ba == bb).mean():.1%}")  # fmt: skip
            up = 256 // size
            tiles = [a, b, np.clip(d * 4, 0, 255).astype(np.uint8)]
            rows.append(np.concatenate([t.repeat(up, 0).repeat(up, 1) for t in tiles], 1))
    Image.fromarray(np.concatenate(rows, 0)).save(args.out)
    print(
        f"rows: 64 px reset, 64 px step {args.steps}, 128 px reset, 128 px step {args.steps}; "
        f"columns: full, fast, |difference| x 4 -> {args.out}"
    )


if __name__ == "__main__":
    main()
