"""Make the decimated visual meshes of the robosuite simulator's ``render_quality: fast``.

    pip install fast-simplification==0.2.0    # only for this script; cogrobot does not need it
    MUJOCO_GL=egl python scripts/make_fast_meshes.py     # writes cogrobot/assets/robosuite_fast/

For every visual mesh of robosuite 1.5.2's two-Panda scenes (the Panda links' visual meshes, the
Panda gripper's hand and fingers, the Rethink pedestal) with more than ``--min-faces`` triangles
it makes candidates, two ways:
- quadric edge collapse (``fast_simplification``, the Fast-Quadric-Mesh-Simplification library)
  of the welded mesh to 5-50% of its triangles: good on the Panda links' closed surfaces, poor on
  triangle soups with open seams (the pedestal: 27% of its edges are boundaries; its column's long
  slivers collapse);
- vertex clustering: vertices snapped to a grid of 0.5-2% of the mesh's diagonal, merged, and the
  triangles that collapse or repeat dropped (orientation kept): works on any soup.
Each candidate is rendered with MuJoCo beside the original from 24 directions, in the grey level
robosuite draws the mesh in (the dark pedestal's shading errors show less than a white link's), the
mesh filling a frame of ``--px-per-m`` (256) pixels per metre of its diagonal, 16 to 512 px: 1.4
times the scale of robosuite's frontview at 256 px (184 px/m where the robots stand), 2.8 times at
128 px, 5.6 times at 64 px. It passes when its silhouette IoU over all views is at least ``--iou``
and at most ``--bad`` of the covered pixels differ by more than 40/255 in grey level. The passing candidate with
the fewest triangles is written as an OBJ of positions and triangles (MuJoCo computes normals,
keeping sharp edges; the originals' texture coordinates are dropped: none of these meshes'
materials has a texture) under the robosuite asset's relative path, with ``manifest.json``
(the robosuite and fast_simplification versions, the thresholds; per mesh the source file and its
sha256, triangles before and after and their ratio, the method, the scores and the written file's
sha256, which the simulator checks before it loads the file). A mesh without a passing candidate is
not written and stays robosuite's; ``--out``'s old OBJ files are removed first.

The simulator swaps a mesh's file for the one here only when every geom that uses the mesh is
visual (contype = conaffinity = 0), so collisions, masses and inertias (explicit in robosuite's
bodies) do not change. Rerunning the script with the same versions (robosuite, fast_simplification,
mujoco, Mesa's llvmpipe) gives the same files, byte for byte (checked).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import struct
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "cogrobot" / "assets" / "robosuite_fast"
#: robosuite asset files (relative to robosuite/models/assets) that are drawn but never collide, and the
#: grey level robosuite draws them in (its rgba; the Panda links' materials: 0.25-1, taken as 0.9)
SOURCES = {
    "robots/panda/obj_meshes/*/*.obj": 0.9,
    "grippers/meshes/panda_gripper/hand_vis.stl": 1.0,
    "grippers/meshes/panda_gripper/finger_vis.stl": 0.5,
    "bases/meshes/rethink_mount/pedestal.stl": 0.2,
}


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    verts, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]  # fan-triangulate
    return np.array(verts, np.float64), np.array(faces, np.int64)


def read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 80)[0]
    if 84 + 50 * n == len(data):  # binary
        rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), count=n,
                            offset=84)  # fmt: skip
        tri = rec["v"].astype(np.float64)
    else:
        vs = [[float(x) for x in line.split()[1:4]] for line in data.decode().splitlines()
              if line.strip().startswith("vertex")]  # fmt: skip
        tri = np.array(vs, np.float64).reshape(-1, 3, 3)
    return tri.reshape(-1, 3), np.arange(len(tri) * 3, dtype=np.int64).reshape(-1, 3)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def weld(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at the same position (the files repeat a vertex per face or per normal)."""
    uniq, inverse = np.unique(np.round(verts, 7), axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return uniq, faces[keep]


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray, header: str) -> None:
    lines = [f"# {header}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def cluster(verts: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: one vertex (the mean) per occupied grid cell; collapsed and repeated triangles dropped."""
    key = np.floor(verts / cell).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    count = np.bincount(inverse)
    mean = np.zeros((len(count), 3))
    np.add.at(mean, inverse, verts)
    mean /= count[:, None]
    tri = inverse[faces]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    _, first = np.unique(np.sort(tri, axis=1), axis=0, return_index=True)
    tri = tri[np.sort(first)]
    used, tri = np.unique(tri, return_inverse=True)
    return mean[used], tri.reshape(-1, 3)


VIEWS = [(az, el) for el in (-60, -20, 20, 60) for az in range(0, 360, 60)]


def views(
    path: Path, center: np.ndarray, distance: float, size: int, grey: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(grey image, covered mask) of the mesh alone in colour ``grey`` from each of :data:`VIEWS`, ``size`` px."""
    import mujoco

    xml = f"""<mujoco><asset><mesh name="m" file="{path}"/></asset>
    <visual><global offwidth="512" offheight="512"/><headlight ambient="0.3 0.3 0.3" diffuse="0.6 0.6 0.6"/></visual>
    <worldbody><geom type="mesh" mesh="m" rgba="{grey} {grey} {grey} 1" contype="0" conaffinity="0"/></worldbody>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = mujoco.MjvCamera()
    cam.lookat[:], cam.distance = center, distance
    out = []
    with mujoco.Renderer(model, size, size) as renderer:
        for cam.azimuth, cam.elevation in VIEWS:
            renderer.update_scene(data, cam)
            grey = renderer.render().mean(-1)
            renderer.enable_segmentation_rendering()
            renderer.update_scene(data, cam)
            covered = renderer.render()[..., 0] >= 0
            renderer.disable_segmentation_rendering()
            out.append((grey, covered))
    return out


def score(ref, cand) -> tuple[float, float]:
    """(silhouette IoU, fraction of covered pixels whose grey level is off by more than 40), pooled over the views."""
    inter = union = bad = 0
    for (ga, ca), (gb, cb) in zip(ref, cand):
        either = ca | cb
        inter, union = inter + int((ca & cb).sum()), union + int(either.sum())
        bad += int((np.abs(ga - gb)[either] > 40).sum())
    return inter / max(union, 1), bad / max(union, 1)


def main() -> None:
    import tempfile

    import fast_simplification
    import robosuite

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--min-faces", type=int, default=300, help="Meshes this small stay as they are.")
    p.add_argument("--iou", type=float, default=0.97, help="Least silhouette IoU, all views.")
    p.add_argument("--bad", type=float, default=0.04, help="Most covered pixels (a fraction) off by more than 40/255.")
    p.add_argument("--px-per-m", type=float, default=256.0, help="Scale of the comparison renders (16-512 px).")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()
    assets = Path(robosuite.__file__).parent / "models" / "assets"
    files = {f: grey for pattern, grey in SOURCES.items() for f in assets.glob(pattern)}
    manifest = {"made_by": "scripts/make_fast_meshes.py", "source": "robosuite/models/assets",
                "robosuite": robosuite.__version__, "fast_simplification": fast_simplification.__version__,
                "iou": args.iou, "bad": args.bad, "px_per_m": args.px_per_m, "meshes": {}}  # fmt: skip
    for old in sorted(args.out.rglob("*.obj")) if args.out.is_dir() else ():  # a mesh that no longer passes
        old.unlink()
    total = [0, 0]
    tmp = Path(tempfile.mkdtemp(prefix="fast-meshes-"))
    for f, grey in sorted(files.items()):
        rel = f.relative_to(assets).as_posix()
        raw_v, raw_f = (read_obj if f.suffix == ".obj" else read_stl)(f)
        n0 = len(raw_f)
        if n0 <= args.min_faces:
            continue
        verts, faces = weld(raw_v, raw_f)
        lo, hi = verts.min(0), verts.max(0)
        center, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
        size = int(np.clip(round(diag * args.px_per_m), 16, 512))
        ref = views(f, center, 1.6 * diag, size, grey)
        cands = []
        for keep in (0.05, 0.08, 0.12, 0.2, 0.3, 0.5):
            v, t = fast_simplification.simplify(verts.astype(np.float32), faces.astype(np.int32), 1 - keep)
            cands.append((f"quadric {keep:.0%}", v, t))
        for frac in (0.005, 0.0075, 0.01, 0.015, 0.02):
            cands.append((f"clustering {frac:.1%} of the diagonal", *cluster(raw_v, raw_f, frac * diag)))
        best = None
        for method, v, t in sorted(cands, key=lambda c: len(c[2])):
            if len(t) >= n0 * 0.6:
                continue
            cand = tmp / f"{len(list(tmp.iterdir()))}.obj"  # a new name each: MuJoCo caches meshes by file name
            write_obj(cand, v, t, "candidate")
            iou, bad = score(ref, views(cand, center, 1.6 * diag, size, grey))
            if iou >= args.iou and bad <= args.bad:
                best = (method, v, t, iou, bad)
                break
        if best is None:
            print(f"{rel}: {n0} triangles, no candidate passes: kept")
            continue
        method, v, t, iou, bad = best
        out = args.out / Path(rel).with_suffix(".obj")
        write_obj(out, v, t, f"robosuite {robosuite.__version__} {rel}: {n0} -> {len(t)} triangles, {method} "
                  f"(scripts/make_fast_meshes.py)")  # fmt: skip
        manifest["meshes"][rel] = {"file": out.relative_to(args.out).as_posix(), "faces": n0, "fast_faces": len(t),
                                   "ratio": round(len(t) / n0, 4), "method": method, "iou": round(iou, 4),
                                   "bad_pixels": round(bad, 4), "source_sha256": sha256(f),
                                   "sha256": sha256(out)}  # fmt: skip
        total[0] += n0
        total[1] += len(t)
        print(f"{rel}: {n0} -> {len(t)} triangles, {method}, IoU {iou:.3f}, bad pixels {bad:.3f}", flush=True)
    shutil.rmtree(tmp)
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"{len(manifest['meshes'])} meshes, {total[0]} -> {total[1]} triangles, in {args.out}")


if __name__ == "__main__":
    main()
