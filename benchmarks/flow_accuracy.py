"""Flow accuracy against exact flow: end-point error of the flow estimators against f_{0->i} from the scene geometry.

For robosuite two-arm-lift and aloha transfer-cube at each ``--sizes`` (rendered at that size,
compared at that size): ``--demos`` scripted demonstrations recorded with their geometry
(``generate_demos(geometry=True)``, what ``cogrobot sim demos --geometry`` writes), clips of 17
frames at the clips' frame interval (2) starting every ``--stride`` steps, the exact flow of each
clip from the stored geometry (``cogrobot.data.exact_flow.clips_exact_flow``, the function the
prepare stage will call) and, against it:

- the end-point error |f_est - f_exact| of ``dis`` (ultrafast / fast / medium), ``farneback`` and
  ``raft-small`` / ``raft-large`` (only with local weights, ``--raft-small-weights`` /
  ``--raft-large-weights``; otherwise reported unavailable, never a number from random weights),
  and of zero flow for scale; mean over the valid pixels (neither occluded nor out of view), over
  the valid pixels that move (|f_exact| >= 0.5 px), and per target i = 1..16 over moving pixels;
- the photometric error of warping frame i back to frame 0 with each flow (cv2.remap, mean
  absolute uint8 difference) on the same pixels;
- the recording cost (ms per step of ``Simulator.geometry``, file size with and without the
  geometry), the CPU time of each estimator per frame pair and of the exact flow per clip, and a
  check of the resizing (exact flow from the 128 px render resized to 64 px against the 64 px
  exact flow, same trajectories).

    nice .venv/bin/python benchmarks/flow_accuracy.py --out docs/flow-accuracy.json    # the reported run
    .venv/bin/python benchmarks/flow_accuracy.py --quick                               # checks it runs

One torch/OpenCV/BLAS thread throughout; timings are CPU seconds of this process.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# one BLAS thread too (before numpy loads): OpenBLAS's idle threads spin after a call and their CPU
# time lands on whatever is timed next (here DIS ultrafast/fast read 10x their cost without this)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

TASKS = {"two-arm-lift": ("robosuite", "frontview"), "transfer-cube": ("aloha", "front")}
INTERVAL, FRAMES, MOVING_PX = 2, 17, 0.5
DIS_PRESETS = ("ultrafast", "fast", "medium")


def record(sim_name: str, task: str, size: int, demos: int, out: Path) -> dict:
    """Write ``demos`` successful demonstrations with geometry; cost per step and file sizes."""
    from cogrobot.data.episodes import write_episode
    from cogrobot.registry import get_registry
    from cogrobot.sim.demos import generate_demos

    sim = get_registry().build("simulator", sim_name, {"task": task, "image_size": size})
    try:
        c0 = time.process_time()
        summary = generate_demos(sim, demos, out, progress=False, geometry=True)
        cpu = time.process_time() - c0
    finally:
        sim.close()
    from cogrobot.data.episodes import read_episode

    paths = sorted(out.glob("episode_*.hdf5"))
    steps = sum(len(read_episode(p)) for p in paths)
    with_geo = sum(p.stat().st_size for p in paths)
    plain = 0
    with tempfile.TemporaryDirectory() as tmp:
        for p in paths:
            write_episode(Path(tmp) / p.name, read_episode(p))
            plain += (Path(tmp) / p.name).stat().st_size
    return {
        "episodes": len(paths),
        "steps": steps,
        "attempts": summary["attempts"],
        "cpu_seconds": cpu,
        "ms_per_step_total": 1000 * summary["seconds_per_episode"] * summary["attempts"] / max(steps, 1),
        "ms_per_step_geometry": summary["geometry_ms_per_step"],
        "kb_per_step_plain": plain / 1e3 / max(steps, 1),
        "kb_per_step_geometry": with_geo / 1e3 / max(steps, 1),
        "file_ratio": with_geo / max(plain, 1),
        "paths": [str(p) for p in paths],
    }


def estimators(args) -> dict:
    """name -> estimator instance, or the reason it is unavailable."""
    from cogrobot.core.errors import ConfigError
    from cogrobot.registry import get_registry

    reg = get_registry()
    out = {f"dis-{p}": reg.build("flow", "dis", {"preset": p, "threads": 1}) for p in DIS_PRESETS}
    out["farneback"] = reg.build("flow", "farneback", {"threads": 1})
    for name, weights in (("raft-small", args.raft_small_weights), ("raft-large", args.raft_large_weights)):
        if not weights:
            out[name] = "unavailable: no local weights (pass --" + name + "-weights PATH)"
            continue
        try:
            out[name] = reg.build("flow", name, {"weights": weights, "threads": 1})
        except ConfigError as exc:
            out[name] = f"unavailable: {exc}"
    return out


class Tally:
    """Sums of EPE and photometric error per target index, over valid and over moving pixels."""

    def __init__(self, n: int):
        z = lambda: np.zeros(n)  # noqa: E731
        self.epe_valid, self.epe_moving, self.photo_valid, self.photo_moving = z(), z(), z(), z()
        self.n_valid, self.n_moving = z(), z()
        self.cpu = 0.0
        self.pairs = 0

    def add(self, flow, exact, valid, moving, frames) -> None:
        epe = np.linalg.norm(flow - exact, axis=-1)
        photo = photometric(frames, flow)
        self.epe_valid += (epe * valid).sum((1, 2))
        self.epe_moving += (epe * moving).sum((1, 2))
        self.photo_valid += (photo * valid).sum((1, 2))
        self.photo_moving += (photo * moving).sum((1, 2))
        self.n_valid += valid.sum((1, 2))
        self.n_moving += moving.sum((1, 2))

    def summary(self) -> dict:
        nv, nm = self.n_valid.sum(), self.n_moving.sum()
        return {
            "epe_valid": self.epe_valid.sum() / max(nv, 1),
            "epe_moving": self.epe_moving.sum() / max(nm, 1),
            "epe_moving_per_i": _per_i(self.epe_moving, self.n_moving),
            "epe_valid_per_i": _per_i(self.epe_valid, self.n_valid),
            "moving_pixels_per_i": self.n_moving.astype(int).tolist(),
            "photo_valid": self.photo_valid.sum() / max(nv, 1),
            "photo_moving": self.photo_moving.sum() / max(nm, 1),
            "ms_per_pair": 1000 * self.cpu / max(self.pairs, 1),
        }


def _per_i(total: np.ndarray, count: np.ndarray) -> list:
    """Mean per target index; None where no pixel counts."""
    return [round(float(t / c), 4) if c else None for t, c in zip(total, count)]


def _cell(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def photometric(frames: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """(F, H, W, 3) clip and (F-1, H, W, 2) flow -> (F-1, H, W) |frame_i warped back - frame_0|, uint8 levels."""
    import cv2

    h, w = frames.shape[1:3]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    out = np.empty(flow.shape[:3], np.float32)
    for i, f in enumerate(flow):
        back = cv2.remap(
            frames[i + 1], xs + f[..., 0], ys + f[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        out[i] = np.abs(back.astype(np.float32) - frames[0]).mean(-1)
    return out


def evaluate(paths: list[str], camera: str, size: int, ests: dict, stride: int, exact_store: dict) -> dict:
    from cogrobot.data.clips import clip_indices, clip_starts
    from cogrobot.data.episodes import read_episode
    from cogrobot.data.exact_flow import clips_exact_flow

    n = FRAMES - 1
    tallies = {name: Tally(n) for name, e in ests.items() if not isinstance(e, str)}
    tallies["zero"], tallies["exact"] = Tally(n), Tally(n)
    stats = {"clips": 0, "valid": 0.0, "occluded_or_out": 0.0, "moving": 0.0, "exact_cpu": 0.0}
    for path in paths:
        frames = read_episode(path, camera=camera).images[camera]
        clips = [clip_indices(s, FRAMES, INTERVAL) for s in clip_starts(len(frames), FRAMES, INTERVAL, stride)]
        c0 = time.process_time()
        exact = list(clips_exact_flow(path, camera, clips, size))
        stats["exact_cpu"] += time.process_time() - c0
        exact_store[path] = exact
        flows = {}
        for name, est in ests.items():
            if isinstance(est, str):
                continue
            c0 = time.process_time()
            flows[name] = list(est.clips_from_first(frames, clips))
            tallies[name].cpu += time.process_time() - c0
            tallies[name].pairs += len(clips) * n
        for k, idx in enumerate(clips):
            f_exact, valid = exact[k]
            moving = valid & (np.linalg.norm(f_exact, axis=-1) >= MOVING_PX)
            clip = frames[idx]
            stats["clips"] += 1
            stats["valid"] += valid.mean()
            stats["moving"] += moving.mean()
            for name, fl in flows.items():
                tallies[name].add(fl[k], f_exact, valid, moving, clip)
            tallies["zero"].add(np.zeros_like(f_exact), f_exact, valid, moving, clip)
            tallies["exact"].add(f_exact, f_exact, valid, moving, clip)
    c = max(stats["clips"], 1)
    return {
        "clips": stats["clips"],
        "valid_fraction": stats["valid"] / c,
        "moving_fraction": stats["moving"] / c,
        "exact_ms_per_clip": 1000 * stats["exact_cpu"] / c,
        "estimators": {k: t.summary() for k, t in tallies.items()},
        "unavailable": {k: e for k, e in ests.items() if isinstance(e, str)},
    }


def resize_check(small: dict, large: dict, size: int) -> dict:
    """EPE between the exact flow rendered at ``size`` and the one rendered larger and resized to ``size``."""
    from cogrobot.data.exact_flow import resize_flow

    err, n, agree = 0.0, 0, []
    for (fs, vs), (fl, vl) in zip(small, large):
        rf, rv = resize_flow(fl, vl, size, min_valid=1.0)
        both = vs & rv
        err += np.linalg.norm(rf - fs, axis=-1)[both].sum()
        n += both.sum()
        agree.append((vs == rv).mean())
    return {"epe_px": err / max(n, 1), "mask_agreement": float(np.mean(agree)) if agree else None}


def markdown(result: dict) -> str:
    lines = []
    for task, per_size in result["tasks"].items():
        for size, r in per_size.items():
            ev = r["evaluation"]
            lines.append(
                f"\n**{task}, {size} px**: {ev['clips']} clips from {r['recording']['episodes']} demonstrations; "
                f"valid {ev['valid_fraction']:.1%} of pixels, moving {ev['moving_fraction']:.1%}\n"
            )
            lines.append(
                "| flow | EPE valid (px) | EPE moving (px) | / mean motion | moving i=1 | i=4 | i=8 | i=16 "
                "| photometric valid | photometric moving | ms/pair |"
            )
            lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
            motion = ev["estimators"]["zero"]["epe_moving"]  # zero flow's error = the mean |f| of moving pixels
            for name, s in ev["estimators"].items():
                per = s["epe_moving_per_i"]
                lines.append(
                    f"| {name} | {s['epe_valid']:.3f} | {s['epe_moving']:.3f} | {s['epe_moving'] / motion:.0%} "
                    f"| {_cell(per[0])} | {_cell(per[3])} "
                    f"| {_cell(per[7])} | {_cell(per[15])} | {s['photo_valid']:.2f} | {s['photo_moving']:.2f} "
                    f"| {s['ms_per_pair'] if name not in ('zero', 'exact') else 0:.2f} |"
                )
            for name, why in ev["unavailable"].items():
                lines.append(f"| {name} | {why} | | | | | | | | | |")
    lines.append("\n**Recording cost** (geometry per step; files gzip level 4)\n")
    lines.append(
        "| task | px | steps | ms/step total | ms/step geometry | KB/step plain | KB/step with geometry | ratio |"
    )
    lines.append("|---|---|---|---|---|---|---|---|")
    for task, per_size in result["tasks"].items():
        for size, r in per_size.items():
            rec = r["recording"]
            lines.append(
                f"| {task} | {size} | {rec['steps']} | {rec['ms_per_step_total']:.1f} "
                f"| {rec['ms_per_step_geometry']:.1f} | {rec['kb_per_step_plain']:.2f} "
                f"| {rec['kb_per_step_geometry']:.2f} | {rec['file_ratio']:.2f} |"
            )
    for task, chk in result.get("resize_checks", {}).items():
        lines.append(
            f"\nresize check ({task}): exact flow rendered at {chk['from']} px and resized to {chk['to']} px vs "
            f"rendered at {chk['to']} px: EPE {chk['epe_px']:.3f} px on pixels valid in both, masks agree on "
            f"{chk['mask_agreement']:.1%}"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one demonstration, 32 px, wide stride: checks it runs")
    ap.add_argument("--sizes", default="64,128", help="comma-separated render (= comparison) sizes")
    ap.add_argument("--demos", type=int, default=3, help="demonstrations per task and size")
    ap.add_argument("--stride", type=int, default=16, help="steps between clip starts")
    ap.add_argument("--tasks", default=",".join(TASKS), help="comma-separated tasks")
    ap.add_argument("--raft-small-weights", default=None, help="local raft_small weights (.pth or .safetensors)")
    ap.add_argument("--raft-large-weights", default=None, help="local raft_large weights (.pth or .safetensors)")
    ap.add_argument("--work", default=None, help="folder for the demonstrations (default: a temporary one)")
    ap.add_argument("--out", default="", help="also write the results as JSON here")
    args = ap.parse_args()
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    sizes = [32] if args.quick else [int(s) for s in args.sizes.split(",")]
    demos, stride = (1, 64) if args.quick else (args.demos, args.stride)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="flow_accuracy_"))
    result = {"command": "benchmarks/flow_accuracy.py", "args": vars(args), "tasks": {}, "resize_checks": {}}
    c_all = time.process_time()
    for task in args.tasks.split(","):
        sim_name, camera = TASKS[task]
        result["tasks"][task] = {}
        exact_by_size = {}
        for size in sizes:
            out = work / f"{task}-{size}"
            shutil.rmtree(out, ignore_errors=True)
            rec = record(sim_name, task, size, demos, out)
            # fresh estimators per size: an OpenCV DIS object (ultrafast, fast) first used on 64 px frames
            # gives other flow (up to 6 px apart) and is 10x slower on 128 px frames than a fresh one
            ests = estimators(args)
            exact_by_size[size] = {}
            ev = evaluate(rec["paths"], camera, size, ests, stride, exact_by_size[size])
            result["tasks"][task][size] = {"recording": rec, "evaluation": ev}
            print(json.dumps({task: {size: {k: v for k, v in ev.items() if k != "estimators"}}}), flush=True)
        if len(sizes) > 1:
            lo, hi = min(sizes), max(sizes)
            small = [x for p in sorted(exact_by_size[lo]) for x in exact_by_size[lo][p]]
            large = [x for p in sorted(exact_by_size[hi]) for x in exact_by_size[hi][p]]
            if len(small) == len(large):
                result["resize_checks"][task] = {"from": hi, "to": lo, **resize_check(small, large, lo)}
    result["cpu_seconds"] = time.process_time() - c_all
    table = markdown(result)
    print(table)
    print(f"\nCPU time: {result['cpu_seconds']:.0f} s")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2, default=float) + "\n")
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
