"""Benchmark the diffusion policies against a baseline commit: chunk latency and training samples/s.

The baseline (default: the commit before the policy speed work) is checked out with ``git worktree``
into a temporary folder and measured by this same script, in its own processes with ``PYTHONPATH``
pointing at it, alternating with the working tree round by round (A B, B A, A B, ...), so that both
see the same machine load. Each figure is the median over rounds of each round's median, and
``new/base`` is the median of the per-round ratios (min-max beside it). Wall time is the figure;
CPU time of the process (``cpu``) is printed beside it, being less sensitive to other processes on
a shared machine. For ``goal-diffusion`` and ``diffusion-policy`` at the default config (64x64 frames,
To 2, chunk 16, 10 DDIM steps):

- encode:   the ResNet-18 encoders' pass over one prediction's frames (To history + goal), batch 1
- chunk:    ``predict`` of one action chunk, batch 1, after 3 warm-up chunks (a policy traces its denoiser
            at its third); per step: chunk / n_action_steps; ``first chunks`` are those 3, one at a time
- control:  ``RecedingHorizon.act`` steps/s over a stream of 96x96 observations (resize, queue, replanning)
- train:    samples/s of loss + backward + the for-loop AdamW (the baseline Trainer's optimizer) on random
            tensors; ``model`` is loss + backward alone; ``fused AdamW`` the step with ``AdamW(fused=True)``,
            the Trainer's optimizer since 48ab697, so "new with fused AdamW / base" is the Trainer's
            speed-up; ``data`` the step (for-loop AdamW) fed by PolicyDataset + collate
- numerics: max |new - base| of one chunk predicted from the same weights, inputs and noise

Policies the baseline commit does not have (``NEW_POLICIES``, row -> policy: ``act``, ``goal-act`` (given a
random goal frame), ``rdt-small`` with three
camera views as RDT sees them, ``NEW_PARAMS``; ``dp3`` and ``dp3-color``, DP3 with its ``color`` switch off
and on, ``ROW_PARAMS``) are measured in this tree only, each beside ``diffusion-policy`` in the same worker
process (``REFERENCE``), and reported as ratios to it:
``chunk`` (one ``predict``, batch 1), ``control`` (steps/s of its default controller,
``cogrobot.policy.control.controller_for``: act's temporal ensembling predicts every step, diffusion-policy
and dp3 every n_action_steps), ``train`` (samples/s of loss + backward + ``AdamW(fused=True)``, the Trainer's
step) and ``observation prep`` (per control step, what the controller does to one observation before the
policy sees it: the image policies resize the 96x96 frame, and each extra view, with ``resize_frames``;
dp3 makes the step's point cloud with ``cogrobot.data.pointcloud.point_cloud``, the call its controller
makes). Under each table: the observation prep as a share of that policy's control step (1 / control
steps/s) and against its chunk time per control step (chunk x the chunks its controller predicted per step;
``cpu``: the same ratio of process CPU times, the steadier one on a shared machine).

dp3's inputs are made by the project's own code: a camera at the simulators' default image size
(``MujocoArmsConfig.image_size``, 64; --quick 16) looking at ``synthetic_geometry``'s scene (a plane 1.5 m
away, a square 1.2 m away moving across it), a workspace box (``EVERY_PIXEL``) holding every pixel, so
farthest-point sampling picks the default 512 points (--quick: the test config's 32) out of every pixel
(64 x 64 = 4096; --quick 256): the costliest case, as a real scene's crop (ALOHA's table) leaves fewer.
Its chunk and training batches are those steps' clouds from ``point_clouds`` (as the policy dataset makes
them), its control loop gets ``Observation.camera`` every step and random frames of the camera's size (the
colours of dp3-color), so ``control`` includes the cloud of every step, and ``observation prep`` is that
cloud alone.

    nice .venv/bin/python benchmarks/bench_policy.py                 # the reported figures (5 rounds, 1 thread)
    nice .venv/bin/python benchmarks/bench_policy.py --threads 2     # torch's default on a 2-core machine
    .venv/bin/python benchmarks/bench_policy.py --quick --rounds 1   # tiny sizes: checks that it runs
    .venv/bin/python benchmarks/bench_policy.py --baseline none      # this tree only

Run it on an idle machine; on a shared one the ratios are the meaningful part.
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
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: The last commit before the policy speed work (issue 14, item 3): its policy code is "today's".
BASELINE = "74aef6604e19f3890c326c68ee252700eb2c9f9b"
POLICIES = ("goal-diffusion", "diffusion-policy")
#: Measured in this tree only (the baseline has none of them), beside REFERENCE in the same worker: row -> policy.
NEW_POLICIES = {"act": "act", "goal-act": "goal-act", "rdt-small": "rdt-small", "dp3": "dp3", "dp3-color": "dp3"}
#: Their configs beside the defaults: rdt-small sees the main camera and two more (RDT's three views).
NEW_PARAMS = {"rdt-small": {"extra_views": ["top", "left_wrist"]}}
#: A box (world metres) holding every pixel of synthetic_geometry's scene at any image size: all of them are points.
EVERY_PIXEL = [-4.0, -4.0, 1.0, 4.0, 4.0, 2.0]
#: Config of a row in every run (--quick too, over the policy's test_params): dp3 without and with colour.
ROW_PARAMS = {"dp3": {"workspace": EVERY_PIXEL}, "dp3-color": {"workspace": EVERY_PIXEL, "color": True}}
REFERENCE = "diffusion-policy"
#: The instruction a policy that reads one (rdt-small) is given.
INSTRUCTION = "pick up the red cube with the right arm and hand it over to the left arm"
FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile")


# ---------------------------------------------------------------------------------------- one tree
def timed(fn, repeats: int, sync, warmup: int = 1) -> tuple[float, float]:
    """Median (wall, process CPU) seconds of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    sync()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        sync()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def bench_one(name: str, params: dict, args, device) -> dict:
    import numpy as np
    import torch

    from cogrobot.core import Observation, PolicyBatch
    from cogrobot.data.synthetic import synthetic_episode
    from cogrobot.policy.control import RecedingHorizon
    from cogrobot.policy.data import collate, dataset_for
    from cogrobot.registry import get_registry

    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    policy = get_registry().build("policy", name, params, action_dim=14, state_dim=14).to(device)
    to, ta, s = policy.obs_steps, policy.action_steps, policy.image_size
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, to, 3, s, s, generator=g).to(device)
    state = torch.rand(1, to, 14, generator=g).to(device)
    goal = torch.rand(1, 3, s, s, generator=g).to(device) if policy.uses_goal else None
    policy.eval()
    with torch.no_grad():
        encode = timed(lambda: policy.condition(images, state, goal), args.repeats, sync)
    first = []  # the first chunks of a policy: eager, eager, then the one that traces the denoiser
    for _ in range(3):
        t0 = time.perf_counter()
        policy.predict(images, state, goal)
        first.append(time.perf_counter() - t0)
    chunk = timed(lambda: policy.predict(images, state, goal), args.repeats, sync, warmup=0)
    probe = policy.predict(images, state, goal, generator=torch.Generator().manual_seed(1))[0]
    steps_per_chunk = policy.config.n_action_steps

    # closed-loop control without a simulator: fresh observation each step, replanning every n_action_steps
    ctrl = RecedingHorizon(policy, device=device)
    frames = (np.random.default_rng(0).random((args.control_steps, 96, 96, 3)) * 255).astype(np.uint8)
    goal_frame = frames[0] if policy.uses_goal else None
    ctrl.act(Observation(frames[0], np.zeros(14, np.float32)), goal_frame)  # warm-up
    ctrl.reset()
    t0 = time.perf_counter()
    for f in frames:
        ctrl.act(Observation(f, np.zeros(14, np.float32)), goal_frame)
    sync()
    control_rate = len(frames) / (time.perf_counter() - t0)

    # training: the model's step, and with AdamW as the Trainer builds it, on random tensors and through the data
    from cogrobot.train.loop import param_groups

    policy.train()
    opt = torch.optim.AdamW(param_groups(policy, 0.0), lr=1e-4)
    b = args.batch
    rand = PolicyBatch(
        torch.rand(b, to, 3, s, s, device=device),
        torch.rand(b, to, 14, device=device),
        torch.rand(b, ta, 14, device=device),
        torch.rand(b, 3, s, s, device=device) if policy.uses_goal else None,
    )

    def model_step(batch):
        policy.loss(batch).backward()

    def step(batch):
        loss = policy.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    model = timed(lambda: model_step(rand), args.train_repeats, sync)
    opt.zero_grad(set_to_none=True)
    bare = timed(lambda: step(rand), args.train_repeats, sync)
    trainer_opt = opt
    opt = torch.optim.AdamW(param_groups(policy, 0.0), lr=1e-4, fused=True)  # what the Trainer builds since 48ab697
    fused = timed(lambda: step(rand), args.train_repeats, sync)
    opt = trainer_opt
    eps = [synthetic_episode(args.episode_steps, size=96, seed=i, dim=14) for i in range(4)]
    data = dataset_for(policy, eps)
    order = np.random.default_rng(0).permutation(len(data))
    pos = [0]

    def data_step():
        idx = [order[(pos[0] + i) % len(order)] for i in range(b)]
        pos[0] += b
        batch = collate([data[int(i)] for i in idx])
        batch = PolicyBatch(
            *(x.to(device) if x is not None else None for x in (batch.images, batch.state, batch.actions, batch.goal))
        )
        step(batch)

    piped = timed(data_step, args.train_repeats, sync)
    return {
        "params_m": sum(p.numel() for p in policy.parameters()) / 1e6,
        "encode_ms": encode[0] * 1e3,
        "encode_cpu_ms": encode[1] * 1e3,
        "chunk_ms": chunk[0] * 1e3,
        "chunk_cpu_ms": chunk[1] * 1e3,
        "first_chunks_ms": [t * 1e3 for t in first],
        "per_step_ms": chunk[0] * 1e3 / steps_per_chunk,
        "control_steps_per_s": control_rate,
        "train_samples_s": b / bare[0],
        "train_cpu_samples_s": b / bare[1],
        "model_step_samples_s": b / model[0],
        "train_fused_adamw_samples_s": b / fused[0],
        "train_data_samples_s": b / piped[0],
        "probe": probe.cpu().tolist(),
    }


def camera_stream(policy, steps: int, quick: bool):
    """``steps`` random (S, S, 3) frames, their ``CameraGeometry`` (``synthetic_geometry``'s scene, S the
    simulators' default image size) and the (steps, N, C) clouds ``point_clouds`` makes of them for ``policy``."""
    import numpy as np

    from cogrobot.core.types import CameraGeometry
    from cogrobot.data.pointcloud import point_clouds
    from cogrobot.data.synthetic import synthetic_geometry
    from cogrobot.sim.mujoco_arms import MujocoArmsConfig

    size = 16 if quick else MujocoArmsConfig.model_fields["image_size"].default
    geo = synthetic_geometry(steps, size=size)
    (cam,) = geo.depth  # the one camera
    depth, k, ext = geo.depth[cam], geo.intrinsics[cam], geo.extrinsics[cam]
    frames = (np.random.default_rng(0).random((steps, size, size, 3)) * 255).astype(np.uint8)
    cameras = [CameraGeometry(depth[t], geo.body[cam][t], k, ext[t]) for t in range(steps)]
    spec = policy.point_cloud
    return frames, cameras, point_clouds(depth, k, ext, spec, frames if spec.color else None)


def bench_any(name: str, params: dict, args, device) -> dict:
    """Chunk latency, default-controller steps/s, Trainer-step samples/s and per-step observation prep of any
    policy: a goal-conditioned one gets a random goal frame, a multi-view policy gets random frames of its
    ``extra_views`` too, one that reads it
    the instruction, a point-cloud policy the clouds and cameras of :func:`camera_stream`."""
    import numpy as np
    import torch

    from cogrobot.assembler import build_policy
    from cogrobot.config import ComponentSpec
    from cogrobot.core import Observation, PolicyBatch
    from cogrobot.data.pointcloud import point_cloud
    from cogrobot.policy.control import controller_for
    from cogrobot.policy.data import resize_frames
    from cogrobot.registry import get_registry
    from cogrobot.train.loop import param_groups

    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    policy = build_policy(get_registry(), ComponentSpec(type=name, params=params), 14, 14).to(device).eval()
    to, ta, s, nv = policy.obs_steps, policy.action_steps, policy.image_size, len(policy.extra_views)
    n, b = args.control_steps, args.batch
    g = torch.Generator().manual_seed(0)
    state = torch.rand(1, to, 14, generator=g).to(device)
    if policy.uses_point_cloud:
        frames, cameras, clouds = camera_stream(policy, n, args.quick)
        windows = torch.from_numpy(np.stack([clouds[(i + np.arange(to)) % n] for i in range(max(b, 1))]))
        images, extra = None, {"points": windows[:1].to(device)}  # (1, To, N, C): the first To steps
    else:
        frames = (np.random.default_rng(0).random((n, 96, 96, 3)) * 255).astype(np.uint8)
        cameras = [None] * n
        images = torch.rand(1, to, 3, s, s, generator=g).to(device)
        extra = {"views": torch.rand(1, to, nv, 3, s, s, generator=g).to(device)} if nv else {}
    text = [INSTRUCTION] if policy.uses_instruction else None
    if text:
        extra["instruction"] = text
    goal = torch.rand(1, 3, s, s, generator=g).to(device) if policy.uses_goal else None
    if goal is not None:
        extra["goal"] = goal
    goal_frame = frames[-1] if policy.uses_goal else None  # the controller's goal: a (H, W, 3) uint8 frame
    for _ in range(3):  # warm-up (a diffusion policy traces its denoiser at its third chunk)
        policy.predict(images, state, **extra)
    chunk = timed(lambda: policy.predict(images, state, **extra), args.repeats, sync, warmup=0)

    ctrl = controller_for(policy, device=device)

    def observation(i):  # the frame stands in for every extra view too
        views = dict.fromkeys(policy.extra_views, frames[i])
        return Observation(frames[i], np.zeros(14, np.float32), camera=cameras[i], views=views)

    ctrl.reset(0, INSTRUCTION)  # a policy that does not read the instruction ignores it
    ctrl.act(observation(0), goal_frame)  # warm-up
    ctrl.reset(0, INSTRUCTION)
    t0 = time.perf_counter()
    for i in range(n):
        ctrl.act(observation(i), goal_frame)
    sync()
    control_rate = n / (time.perf_counter() - t0)
    chunks_per_step = ctrl.predictions / n

    # what the controller does to one observation before the policy sees it (round-robin over the stream)
    step = [0]

    def prepare():
        i = step[0] % n
        step[0] += 1
        if policy.uses_point_cloud:
            cam, spec = cameras[i], policy.point_cloud
            depth = np.asarray(cam.depth, np.float16)  # as the controller rounds it
            point_cloud(depth, cam.intrinsics, cam.extrinsics, spec, frames[i] if spec.color else None, step=i)
        else:
            for _ in range(1 + nv):  # the frame and each extra view
                resize_frames(frames[i][None], s)

    prep = timed(prepare, max(args.repeats, n), sync)

    policy.train()
    opt = torch.optim.AdamW(param_groups(policy, 0.0), lr=1e-4, fused=True)  # the Trainer's optimizer
    batch = PolicyBatch(
        None if policy.uses_point_cloud else torch.rand(b, to, 3, s, s, device=device),
        torch.rand(b, to, 14, device=device),
        torch.rand(b, ta, 14, device=device),
        views=torch.rand(b, to, nv, 3, s, s, device=device) if nv else None,
        instruction=text * b if text else None,
        points=windows[:b].to(device) if policy.uses_point_cloud else None,
        goal=torch.rand(b, 3, s, s, device=device) if policy.uses_goal else None,
    )

    def train_step():
        loss = policy.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    train = timed(train_step, args.train_repeats, sync)
    return {
        "params_m": sum(p.numel() for p in policy.parameters()) / 1e6,
        "chunk_ms": chunk[0] * 1e3,
        "chunk_cpu_ms": chunk[1] * 1e3,
        "control_steps_per_s": control_rate,
        "chunks_per_step": chunks_per_step,
        "train_fused_adamw_samples_s": b / train[0],
        "train_fused_adamw_cpu_samples_s": b / train[1],
        "obs_prep_ms": prep[0] * 1e3,
        "obs_prep_cpu_ms": prep[1] * 1e3,
    }


def worker(args) -> None:
    """Measure the code on ``sys.path`` (this tree or the baseline's) and write JSON to ``args.worker``."""
    import torch

    import cogrobot
    from cogrobot.policy.model import TINY
    from cogrobot.registry import get_registry

    torch.set_num_threads(args.threads)
    params = dict(TINY) if args.quick else {}
    device = torch.device(args.device)
    rows = {name: bench_one(name, params, args, device) for name in POLICIES}
    registry = get_registry()
    new = [row for row, name in NEW_POLICIES.items() if name in registry.names("policy")]  # none in the baseline
    if new:
        rows["same_run"] = {REFERENCE: bench_any(REFERENCE, params, args, device)}
        for row in new:
            name = NEW_POLICIES[row]
            base = registry.get("policy", name).test_params if args.quick else NEW_PARAMS.get(row, {})
            rows["same_run"][row] = bench_any(name, {**base, **ROW_PARAMS.get(row, {})}, args, device)
    Path(args.worker).write_text(json.dumps({"code": str(Path(cogrobot.__file__).parent.parent), "rows": rows}))


# ---------------------------------------------------------------------------------------- driver
def machine() -> dict:
    """CPU model, the flags that decide the kernels, cores, torch version and the load."""
    model, flags = platform.processor() or "?", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    import torch

    return {
        "cpu": model,
        "flags": [f for f in FLAGS if f in flags],
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "load_avg": os.getloadavg(),
        "nice": os.nice(0),
    }


def run_tree(root: Path, args, tag: str) -> dict:
    out = Path(tempfile.mkstemp(prefix=f"bench-policy-{tag}-", suffix=".json")[1])
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(out), "--threads", str(args.threads)]
    cmd += ["--device", args.device, "--batch", str(args.batch)] + (["--quick"] if args.quick else [])
    env = {**os.environ, "PYTHONPATH": str(root), "HF_HUB_OFFLINE": "1"}
    subprocess.run(cmd, check=True, cwd=root, env=env)
    result = json.loads(out.read_text())
    out.unlink()
    if Path(result["code"]).resolve() != root.resolve():
        raise RuntimeError(f"the {tag} worker imported cogrobot from {result['code']}, not {root}")
    return result["rows"]


def baseline_tree(rev: str) -> tuple[Path, Path]:
    """``git worktree add`` of ``rev`` in a temporary folder; returns (folder, worktree path)."""
    tmp = Path(tempfile.mkdtemp(prefix="pol-base-"))
    tree = tmp / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(tree), rev], cwd=ROOT, check=True, capture_output=True)
    return tmp, tree


METRICS = (  # (key, label, higher is better)
    ("encode_ms", "encode ms", False),
    ("chunk_ms", "chunk ms", False),
    ("chunk_cpu_ms", "chunk cpu ms", False),
    ("per_step_ms", "per step ms", False),
    ("control_steps_per_s", "control steps/s", True),
    ("train_samples_s", "train samples/s", True),
    ("train_cpu_samples_s", "train cpu samples/s", True),
    ("model_step_samples_s", "model step samples/s", True),
    ("train_fused_adamw_samples_s", "train samples/s, fused AdamW", True),
    ("train_data_samples_s", "train+data samples/s", True),
)


SAME_RUN_METRICS = (  # (key, label, higher is better)
    ("chunk_ms", "chunk ms", False),
    ("chunk_cpu_ms", "chunk cpu ms", False),
    ("control_steps_per_s", "control steps/s (default controller)", True),
    ("train_fused_adamw_samples_s", "train samples/s, fused AdamW", True),
    ("train_fused_adamw_cpu_samples_s", "train cpu samples/s, fused AdamW", True),
    ("obs_prep_ms", "observation prep ms per step (resize or point cloud)", False),
    ("obs_prep_cpu_ms", "observation prep cpu ms per step", False),
)


def report_same_run(rounds: list[dict]) -> dict:
    """NEW_POLICIES against REFERENCE, both measured in each round's worker of this tree."""
    summary = {}
    runs = [r["new"]["same_run"] for r in rounds if "same_run" in r["new"]]
    names = [n for n in NEW_POLICIES if runs and n in runs[0]]
    first = names[0] if names else None  # REFERENCE's own prep line goes under the first table only
    for name in names:
        ref = runs[0][REFERENCE]
        print(
            f"\n{name} ({runs[0][name]['params_m']:.1f} M parameters) against {REFERENCE} "
            f"({ref['params_m']:.1f} M) in the same worker, medians of {len(runs)} rounds"
        )
        print(f"| figure | {REFERENCE} | {name} | {name} vs {REFERENCE} (>1: {name} faster) | min-max |")
        print("|---|---|---|---|---|")
        summary[name] = {}
        for key, label, higher in SAME_RUN_METRICS:
            a = statistics.median(r[REFERENCE][key] for r in runs)
            b = statistics.median(r[name][key] for r in runs)
            ups = [(r[name][key] / r[REFERENCE][key]) if higher else (r[REFERENCE][key] / r[name][key]) for r in runs]
            up = statistics.median(ups)
            print(f"| {label} | {a:.3g} | {b:.3g} | x{up:.3g} | {min(ups):.3g}-{max(ups):.3g} |")
            summary[name][key] = {REFERENCE: a, name: b, "ratio": up, "ratios": ups}
        for who in (REFERENCE, name) if name == first else (name,):  # the prep against the policy's own step
            share = [r[who]["obs_prep_ms"] * r[who]["control_steps_per_s"] / 1e3 for r in runs]
            per_chunk = [r[who]["obs_prep_ms"] / (r[who]["chunk_ms"] * r[who]["chunks_per_step"]) for r in runs]
            cpu = [r[who]["obs_prep_cpu_ms"] / (r[who]["chunk_cpu_ms"] * r[who]["chunks_per_step"]) for r in runs]
            print(
                f"{who}: observation prep per step = {statistics.median(share):.1%} of its control step "
                f"({min(share):.1%}-{max(share):.1%}), x{statistics.median(per_chunk):.3g} its chunk time per step "
                f"({min(per_chunk):.3g}-{max(per_chunk):.3g}; cpu x{statistics.median(cpu):.3g}; "
                f"{runs[0][who]['chunks_per_step']:.2g} chunks a step)"
            )
            summary[name].setdefault("obs_prep", {})[who] = {
                "share_of_control_step": statistics.median(share),
                "over_chunk_per_step": statistics.median(per_chunk),
                "cpu_over_chunk_cpu_per_step": statistics.median(cpu),
            }
    return summary


def report(rounds: list[dict], has_base: bool) -> dict:
    summary = {}
    for name in POLICIES:
        print(f"\n{name} ({rounds[0]['new'][name]['params_m']:.1f} M parameters), medians of {len(rounds)} rounds")
        print("| figure | base | new | new/base (speed-up) | min-max |" if has_base else "| figure | new |")
        print("|---|---|---|---|---|" if has_base else "|---|---|")
        summary[name] = {}
        for key, label, higher in METRICS:
            new = statistics.median(r["new"][name][key] for r in rounds)
            if not has_base:
                print(f"| {label} | {new:.3g} |")
                summary[name][key] = {"new": new}
                continue
            base = statistics.median(r["base"][name][key] for r in rounds)
            ups = [
                (r["new"][name][key] / r["base"][name][key]) if higher else (r["base"][name][key] / r["new"][name][key])
                for r in rounds
            ]
            up = statistics.median(ups)
            print(f"| {label} | {base:.3g} | {new:.3g} | x{up:.2f} | {min(ups):.2f}-{max(ups):.2f} |")
            summary[name][key] = {"base": base, "new": new, "speedup": up, "speedups": ups}
        if has_base:
            diff = max(
                abs(a - b)
                for r in rounds
                for ra, rb in zip(r["new"][name]["probe"], r["base"][name]["probe"])
                for a, b in zip(ra, rb)
            )
            print(f"numerics: max |new - base| over one chunk (actions in [-1, 1]): {diff:.2e}")
            fused = [r["new"][name]["train_fused_adamw_samples_s"] / r["base"][name]["train_samples_s"] for r in rounds]
            print(
                f"train samples/s, new with fused AdamW / base as the Trainer runs it: x{statistics.median(fused):.2f}"
            )
            summary[name]["fused_new_over_base"] = statistics.median(fused)
            for tag in ("base", "new"):
                first = [statistics.median(r[tag][name]["first_chunks_ms"][i] for r in rounds) for i in range(3)]
                print(f"first 3 chunks of a fresh {tag} policy, ms: " + ", ".join(f"{t:.0f}" for t in first))
            summary[name]["max_abs_chunk_diff"] = diff
    summary["same_run"] = report_same_run(rounds)
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes and few repeats, to check the script runs")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds of baseline and new (default 5)")
    ap.add_argument("--baseline", default=BASELINE, help="commit to compare with, a folder holding a tree, or 'none'")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--batch", type=int, default=None, help="training batch size (default 8, quick 2)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.batch = args.batch or (2 if args.quick else 8)
    args.repeats, args.train_repeats = (2, 2) if args.quick else (20, 5)
    args.control_steps, args.episode_steps = (8, 12) if args.quick else (64, 60)
    if args.worker:
        return worker(args)

    info = machine()
    print(f"cpu: {info['cpu']}, {info['cores']} cores, flags {' '.join(info['flags'])}; torch {info['torch']}")
    print(f"threads {args.threads}, batch {args.batch}, nice {info['nice']}, load average {info['load_avg']}")
    tmp = None
    if args.baseline == "none":
        base = None
    elif Path(args.baseline).is_dir():
        base = Path(args.baseline)
    else:
        tmp, base = baseline_tree(args.baseline)
        print(f"baseline {args.baseline[:12]} checked out in {base}")
    rounds = []
    try:
        for i in range(args.rounds):
            order = [("base", base), ("new", ROOT)] if i % 2 == 0 else [("new", ROOT), ("base", base)]
            results = {tag: run_tree(root, args, tag) for tag, root in order if root is not None}
            rounds.append(results)
            print(f"round {i + 1}/{args.rounds} done", flush=True)
    finally:
        if tmp is not None:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, check=False)
            subprocess.run(["rm", "-rf", str(tmp)], check=False)
    summary = report(rounds, base is not None)
    info["load_avg_end"] = os.getloadavg()
    print(f"\nload average at the end {info['load_avg_end']}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"machine": info, "args": vars(args), "summary": summary, "rounds": rounds})
        )


if __name__ == "__main__":
    main()
