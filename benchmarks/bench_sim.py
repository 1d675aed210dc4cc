"""Benchmark the simulators and closed-loop evaluation; every figure is a ratio to a baseline measured here.

Sections (``--only`` picks some; all by default):
- ``steps``: control steps/s of aloha transfer-cube and robosuite two-arm-lift holding the arms
  still, physics only (``render: false``, the baseline) and with the camera at ``--size``, for
  robosuite in each ``render_quality`` the tree has (``full``, ``fast``); the figure is
  rendered/physics time per step. Measured in this tree and, with ``--baseline REV`` (default: the
  commit before the render work), in that commit checked out with ``git worktree``, each in its
  own process, alternating round by round so both see the same load.
- ``render``: where a robosuite frame's time goes, per render quality: the render call at
  16/64/256 px, the same with MuJoCo's floor-reflection pass toggled (a diagnostic: it changes
  the image), triangles drawn, and the physics step beside it.
- ``closed-loop``: ``cogrobot eval`` of one policy, serial (``--workers 1``, the baseline) and with
  ``--workers N`` on the same seeds: episodes/s end to end (worker start-up included) and in the
  steady state (the first result of each worker excluded), their ratio, and whether the two give
  identical per-episode results. The policy is ``--policy PATH`` or an untrained diffusion policy
  of the default size (its rollouts are arbitrary but cost what a trained one costs).
- ``demos``: seconds per successful scripted demonstration; ``ik``: IK solves/s of the
  embodiments' batched IK (batch 1 and ``--batch``) against the experts' per-step MuJoCo IK.

Figures are medians of ``--rounds`` rounds (min-max of the ratios beside them); wall time is the
figure, CPU time of the process (llvmpipe's threads included) is printed beside it, being less
sensitive to other processes on a shared machine. The CPU model and load are printed first.

    nice .venv/bin/python benchmarks/bench_sim.py                        # everything, 3 rounds
    nice .venv/bin/python benchmarks/bench_sim.py --only closed-loop --workers 2 4 8
    .venv/bin/python benchmarks/bench_sim.py --quick --rounds 1          # checks that it runs
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parent.parent
BASELINE = "74aef66"  # the commit before the render and parallel-evaluation work (issue 14, item 5)
SIMS = {"aloha": "transfer-cube", "robosuite": "two-arm-lift"}
EMBODIMENTS = {"aloha": "aloha", "panda-pair": "robosuite"}
SECTIONS = ("steps", "render", "closed-loop", "demos", "ik")


def machine() -> dict:
    model = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.partition(":")[2].strip()
                break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    return {"cpu": model, "cores": cores, "load_avg": [round(x, 2) for x in os.getloadavg()], "nice": os.nice(0)}


def _spin(seconds: float, out) -> None:
    t, c = time.perf_counter(), time.process_time()
    while time.perf_counter() - t < seconds:
        pass
    out.put((time.process_time() - c) / seconds)


def cores_available(n: int, seconds: float = 1.5) -> float:
    """How many cores' worth of CPU ``n`` busy processes get together (n on an idle machine with n cores)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_spin, args=(seconds, out)) for _ in range(n)]
    for p in procs:
        p.start()
    shares = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(shares)


def med(values) -> float:
    return statistics.median(values)


# ------------------------------------------------------------------------------------- steps
def step_times(sim, steps: int) -> tuple[float, float]:
    """(wall ms, CPU ms) per control step holding the arms still."""
    hold = sim.reset(0).qpos.copy()
    sim.step(hold)
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        sim.step(hold)
    return (time.perf_counter() - t) / steps * 1e3, (time.process_time() - c) / steps * 1e3


def quality_modes(name: str) -> list[str | None]:
    """The ``render_quality`` values simulator ``name`` has in the tree on ``sys.path`` ([None]: it has none)."""
    from cogrobot.registry import get_registry

    field = get_registry().get("simulator", name).Config.model_fields.get("render_quality")
    return list(field.annotation.__args__) if field is not None else [None]


def steps_worker(args) -> None:
    """In the tree on ``sys.path``: physics-only and rendered ms per step of each simulator (each render
    quality it has), one round."""
    import cogrobot
    from cogrobot.registry import get_registry

    out = {"code": str(Path(cogrobot.__file__).parent.parent), "sims": {}}
    for name, task in SIMS.items():
        base = {"task": task, "image_size": args.size}
        variants = {"physics": {**base, "render": False}}
        for q in quality_modes(name):
            quality = {} if q is None else {"render_quality": q}
            variants["rendered" if q is None else f"rendered {q}"] = {**base, "render": True, **quality}
        sims = {k: get_registry().build("simulator", name, cfg) for k, cfg in variants.items()}
        try:
            times = {k: step_times(sim, args.steps) for k, sim in sims.items()}
        finally:
            for sim in sims.values():
                sim.close()
        out["sims"][name] = {k: {"ms": w, "cpu_ms": c} for k, (w, c) in times.items()}
    Path(args.worker).write_text(json.dumps(out))


def run_tree(root: Path, args, tag: str) -> dict:
    out = Path(tempfile.mkstemp(prefix=f"bench-sim-{tag}-", suffix=".json")[1])
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(out)]
    cmd += ["--size", str(args.size), "--steps", str(args.steps)]
    subprocess.run(cmd, check=True, cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    result = json.loads(out.read_text())
    out.unlink()
    if Path(result["code"]).resolve() != root.resolve():
        raise RuntimeError(f"the {tag} worker imported cogrobot from {result['code']}, not {root}")
    return result["sims"]


def bench_steps(args) -> dict:
    base, tmp = None, None
    if args.baseline != "none":
        tmp = Path(tempfile.mkdtemp(prefix="sim-base-"))
        base = tmp / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(base), args.baseline], cwd=ROOT, check=True,
                       capture_output=True)  # fmt: skip
        print(f"baseline {args.baseline} checked out in {base}")
    rounds = []
    try:
        for i in range(args.rounds):
            trees = [("new", ROOT)] + ([("base", base)] if base else [])
            rounds.append({tag: run_tree(root, args, tag) for tag, root in (trees if i % 2 else trees[::-1])})
    finally:
        if tmp is not None:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, check=False)
            subprocess.run(["rm", "-rf", str(tmp)], check=False)
    result = {}
    for name in SIMS:
        print(f"\n{name} at {args.size} px, ms per control step, medians of {len(rounds)} rounds "
              f"(ratio: rendered / physics only, the baseline, measured in the same process)")  # fmt: skip
        print("| tree | rendering | physics ms | rendered ms | rendered/physics | min-max | physics cpu ms | "
              "rendered cpu ms |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|")
        result[name] = {}
        for tag in ("base", "new") if base else ("new",):
            rows = [r[tag][name] for r in rounds]
            for mode in [k for k in rows[0] if k != "physics"]:
                ratios = [r[mode]["ms"] / r["physics"]["ms"] for r in rows]
                cpu_ratios = [r[mode]["cpu_ms"] / r["physics"]["cpu_ms"] for r in rows]
                fig = {"physics_ms": med(r["physics"]["ms"] for r in rows),
                       "physics_cpu_ms": med(r["physics"]["cpu_ms"] for r in rows),
                       "render_ms": med(r[mode]["ms"] for r in rows),
                       "render_cpu_ms": med(r[mode]["cpu_ms"] for r in rows),
                       "ratio": med(ratios), "ratios": ratios,
                       "cpu_ratio": med(cpu_ratios), "cpu_ratios": cpu_ratios}  # fmt: skip
                print(f"| {tag} | {mode} | {fig['physics_ms']:.1f} | {fig['render_ms']:.1f} | {fig['ratio']:.2f} | "
                      f"{min(ratios):.2f}-{max(ratios):.2f} | {fig['physics_cpu_ms']:.1f} | {fig['render_cpu_ms']:.1f} "
                      f"(x{fig['cpu_ratio']:.2f}, {min(cpu_ratios):.2f}-{max(cpu_ratios):.2f}) |")  # fmt: skip
                result[name][f"{tag} {mode}"] = fig
    return result


# ------------------------------------------------------------------------------------ render
def render_ms(sim, reflect: bool, reps: int) -> float:
    """CPU ms of one robosuite render call (draw + read back) of the simulator's camera, reflection on or off
    (left so: the caller restores it)."""
    import mujoco

    flags, size = sim.env.sim._render_context_offscreen.scn.flags, sim.config.image_size
    flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(reflect)
    c = time.process_time()
    for _ in range(reps):
        sim.env.sim.render(camera_name=sim.config.camera, width=size, height=size)
    return (time.process_time() - c) / reps * 1e3


def bench_render(args) -> dict:
    """Where a robosuite frame's time goes (this tree), per render quality: size, the reflection pass,
    triangles, and the physics step beside it."""
    import mujoco

    from cogrobot.registry import get_registry

    reps = 3 if args.quick else 20
    out = {}
    physics = get_registry().build("simulator", "robosuite", {"render": False})
    try:
        out["physics_ms"] = med(step_times(physics, args.steps)[1] for _ in range(args.rounds))
    finally:
        physics.close()
    sizes = (16, args.size, 256)
    for quality in quality_modes("robosuite"):
        for size in sizes:
            cfg = {"image_size": size, **({} if quality is None else {"render_quality": quality})}
            sim = get_registry().build("simulator", "robosuite", cfg)
            try:
                sim.reset(0)
                ctx = sim.env.sim._render_context_offscreen
                own = bool(ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION])  # the quality's own setting
                rounds = [(render_ms(sim, own, reps), render_ms(sim, not own, reps)) for _ in range(args.rounds)]
                ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(own)
                m, mesh, geom = sim.model, mujoco.mjtGeom.mjGEOM_MESH, mujoco.mjtObj.mjOBJ_GEOM
                faces = sum(int(m.mesh_facenum[m.geom_dataid[g.objid]]) for g in ctx.scn.geoms[: ctx.scn.ngeom]
                            if g.type == mesh and g.objtype == geom)  # fmt: skip
                out[f"{quality} {size}"] = {"render_cpu_ms": med(r[0] for r in rounds),
                                            "other_reflection_cpu_ms": med(r[1] for r in rounds), "reflection": own,
                                            "mesh_triangles": faces, "geoms": ctx.scn.ngeom}  # fmt: skip
                del ctx  # robosuite frees its render context when the last reference goes: not after close
            finally:
                sim.close()
    print(f"\nrobosuite two-arm-lift: one render call (CPU ms, medians of {args.rounds} rounds); physics step "
          f"{out['physics_ms']:.1f} ms CPU")  # fmt: skip
    print("| quality | size | render ms | render / physics step | with the floor reflection toggled (changes the "
          "image) | mesh triangles drawn |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for quality in quality_modes("robosuite"):
        for size in sizes:
            r = out[f"{quality} {size}"]
            passes = 2 if r["reflection"] else 1
            print(f"| {quality or 'default'} | {size} | {r['render_cpu_ms']:.1f} | "
                  f"{r['render_cpu_ms'] / out['physics_ms']:.2f} | reflection {'off' if r['reflection'] else 'on'}: "
                  f"{r['other_reflection_cpu_ms']:.1f} ({r['other_reflection_cpu_ms'] / r['render_cpu_ms']:.2f}) | "
                  f"{r['mesh_triangles']} x {passes} pass{'es' if passes > 1 else ''} |")  # fmt: skip
    return out


# ------------------------------------------------------------------------------- closed loop
def untrained_policy(sim_name: str, folder: Path, quick: bool) -> Path:
    from cogrobot import checkpoint
    from cogrobot.policy.model import TINY
    from cogrobot.registry import get_registry

    registry = get_registry()
    sim = registry.build("simulator", sim_name, {"render": False})
    dim = sim.layout.dim
    sim.close()
    params = dict(TINY) if quick else {}
    return checkpoint.save(registry.build("policy", "diffusion-policy", params, action_dim=dim, state_dim=dim), folder)


@contextmanager
def arrival_times():
    """A list that fills with the time each episode's result reaches ``collect`` (wrapped meanwhile: both
    the serial ``evaluate`` and ``evaluate_trained``'s worker path hand their results to it)."""
    from cogrobot.control import closed_loop, trained

    arrivals, collect = [], closed_loop.collect

    def stamped(results, *a, **k):
        def each():
            for item in results:
                arrivals.append(time.perf_counter())
                yield item

        return collect(each(), *a, **k)

    closed_loop.collect = trained.collect = stamped
    try:
        yield arrivals
    finally:
        closed_loop.collect = trained.collect = collect


def one_eval(args, policy: Path, workers: int) -> dict:
    """Wall time, result arrival times and episode details of one ``cogrobot eval``."""
    from cogrobot.config import ClosedLoopConfig
    from cogrobot.control.trained import evaluate_trained
    from cogrobot.registry import get_registry

    cfg = ClosedLoopConfig(seeds=args.seeds, runs=args.runs, max_steps=args.max_steps, animations=0)
    sim = {"task": SIMS[args.eval_sim], "image_size": args.size}
    with arrival_times() as arrivals, tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        summary, _ = evaluate_trained(
            get_registry(), args.eval_sim, sim, policy, args.planner, cfg, out, workers=workers, progress=False
        )
        wall = time.perf_counter() - t
    n = len(arrivals)
    warm = min(workers, n - 1)  # each worker's first result carries its start-up
    steady = (n - warm) / (arrivals[-1] - arrivals[warm - 1]) if n > warm > 0 else float("nan")
    details = summary["episodes_detail"]
    return {"episodes_per_s": n / wall, "steady_episodes_per_s": steady, "wall_s": wall, "details": details,
            "steps": sum(e["steps"] for e in details)}  # fmt: skip


def bench_closed_loop(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        policy = Path(args.policy) if args.policy else untrained_policy(args.eval_sim, Path(tmp) / "policy", args.quick)
        print(f"\nclosed loop: {args.eval_sim} {SIMS[args.eval_sim]} at {args.size} px, {args.seeds} seeds x "
              f"{args.runs} runs x {args.max_steps} steps, policy {args.policy or 'untrained diffusion-policy'}, "
              f"planner {args.planner}; baseline: the serial evaluation (--workers 1), same seeds")  # fmt: skip
        rounds = []
        for i in range(args.rounds):
            modes = [1, *args.workers]
            rounds.append({w: one_eval(args, policy, w) for w in (modes if i % 2 == 0 else modes[::-1])})
            print(f"round {i + 1}/{args.rounds}: " + ", ".join(
                f"{w} workers {r['episodes_per_s']:.3f} ep/s ({r['wall_s']:.0f} s)" for w, r in rounds[-1].items()),
                flush=True)  # fmt: skip
    out = {}
    print("| workers | episodes/s | x serial | min-max | steady-state episodes/s | x serial | identical episodes |")
    print("|---|---|---|---|---|---|---|")
    for w in [1, *args.workers]:
        e2e = [r[w]["episodes_per_s"] / r[1]["episodes_per_s"] for r in rounds]
        steady = [r[w]["steady_episodes_per_s"] / r[1]["steady_episodes_per_s"] for r in rounds]
        same = all(r[w]["details"] == r[1]["details"] for r in rounds)
        out[w] = {"episodes_per_s": med(r[w]["episodes_per_s"] for r in rounds), "ratio": med(e2e), "ratios": e2e,
                  "steady_episodes_per_s": med(r[w]["steady_episodes_per_s"] for r in rounds),
                  "steady_ratio": med(steady), "identical_to_serial": same}  # fmt: skip
        print(f"| {w} | {out[w]['episodes_per_s']:.3f} | {med(e2e):.2f} | {min(e2e):.2f}-{max(e2e):.2f} | "
              f"{out[w]['steady_episodes_per_s']:.3f} | {med(steady):.2f} | {same} |")  # fmt: skip
    return out


# ------------------------------------------------------------------------------- demos and IK
def seconds_per_demo(name: str, task: str, size: int, demos: int) -> dict:
    from cogrobot.registry import get_registry
    from cogrobot.sim.demos import run_expert

    sim = get_registry().build("simulator", name, {"task": task, "image_size": size})
    try:
        t, ok, attempts = time.perf_counter(), 0, 0
        while ok < demos and attempts < 3 * demos:
            ok += run_expert(sim, attempts, record=True).success
            attempts += 1
        return {"seconds_per_success": (time.perf_counter() - t) / max(ok, 1), "successes": ok, "attempts": attempts}
    finally:
        sim.close()


def ik_rates(emb_name: str, sim_name: str, batch: int, reps: int) -> dict:
    import numpy as np
    import torch

    from cogrobot.registry import get_registry

    emb = get_registry().build("embodiment", emb_name)
    lo, hi = emb.limits()
    sl = emb.layout.slices()["right_arm"]
    mid = (lo[sl] + hi[sl]) / 2
    rng = np.random.default_rng(0)
    out = {}
    for b in sorted({1, batch}):
        q = torch.tensor(mid + rng.uniform(-0.4, 0.4, (b, len(mid))), dtype=torch.float32)
        target = emb.fk("right", q)
        seed = q + 0.05
        emb.ik("right", target, seed)
        t = time.perf_counter()
        for _ in range(reps):
            emb.ik("right", target, seed)
        out[f"batch_{b}_solves_per_s"] = reps * b / (time.perf_counter() - t)
    sim = get_registry().build("simulator", sim_name, {"render": False})
    try:
        sim.reset(0)
        ik = sim.arm_ik("right")
        q0 = sim.arm_qpos("right")
        goals = [ik.fk(q0 + rng.uniform(-0.1, 0.1, q0.shape)) for _ in range(reps * 4)]
        t = time.perf_counter()
        for pos, rot in goals:
            ik.solve(q0, pos, rot)
        out["mujoco_dls_solves_per_s"] = len(goals) / (time.perf_counter() - t)
    finally:
        sim.close()
    out["batched_over_mujoco"] = out[f"batch_{batch}_solves_per_s"] / out["mujoco_dls_solves_per_s"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="Few steps, tiny workloads: checks the script runs.")
    p.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="Sections to run.")
    p.add_argument("--rounds", type=int, default=3, help="Rounds per figure (medians over them).")
    p.add_argument("--size", type=int, default=64, help="Camera image size.")
    p.add_argument("--steps", type=int, default=None, help="Control steps per steps/s measurement (default 100).")
    p.add_argument("--baseline", default=BASELINE, help="Commit for the steps section's old-vs-new, or 'none'.")
    p.add_argument("--workers", type=int, nargs="+", default=[2], help="Worker counts to compare with serial.")
    p.add_argument("--eval-sim", default="aloha", choices=list(SIMS), help="Simulator of the closed-loop runs.")
    p.add_argument("--policy", default=None, help="Trained policy for the closed-loop runs (default: untrained).")
    p.add_argument("--planner", default=None, help="Planner for a goal-conditioned --policy (RUN or oracle).")
    p.add_argument("--seeds", type=int, default=None, help="Closed-loop seeds (default 10).")
    p.add_argument("--runs", type=int, default=2, help="Closed-loop runs per seed.")
    p.add_argument("--max-steps", type=int, default=None, help="Closed-loop steps per episode (default 100).")
    p.add_argument("--batch", type=int, default=256, help="Batch size of the batched IK measurement.")
    p.add_argument("--json", default=None, help="Also write the results to this JSON file.")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    args.steps = args.steps or (10 if args.quick else 100)
    args.seeds = args.seeds or (2 if args.quick else 10)
    args.max_steps = args.max_steps or (10 if args.quick else 100)
    if args.worker:
        return steps_worker(args)
    if "closed-loop" in args.only:
        # diffusers imports triton, whose LLVM segfaults on import once Mesa's llvmpipe (another LLVM) is
        # loaded; the other order is fine: the policies' import comes before any simulator renders
        import diffusers  # noqa: F401
    info = machine()
    print(f"cpu: {info['cpu']}, {info['cores']} cores; load average {info['load_avg']}, nice {info['nice']}")
    if "closed-loop" in args.only:  # what the workers can get: on a shared machine, maybe less than their number
        info["cores_for"] = {n: round(cores_available(n), 2) for n in sorted({1, *args.workers})}
        print("cores' worth of CPU that n busy processes get together: "
              + ", ".join(f"n={n}: {c}" for n, c in info["cores_for"].items()))  # fmt: skip
    result = {"machine": info, "size": args.size, "rounds": args.rounds, "quick": args.quick}
    if "steps" in args.only:
        result["steps"] = bench_steps(args)
    if "render" in args.only:
        result["render"] = bench_render(args)
    if "closed-loop" in args.only:
        result["closed_loop"] = bench_closed_loop(args)
    if "demos" in args.only:
        result["demos"] = {n: seconds_per_demo(n, t, args.size, 1 if args.quick else 5) for n, t in SIMS.items()}
        print("\n" + json.dumps({"seconds_per_demo": result["demos"]}), flush=True)
    if "ik" in args.only:
        batch, reps = (min(args.batch, 16), 2) if args.quick else (args.batch, 10)
        result["ik"] = {emb: ik_rates(emb, sim, batch, reps) for emb, sim in EMBODIMENTS.items()}
        print(json.dumps({"ik": result["ik"]}), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=str))


if __name__ == "__main__":
    main()
