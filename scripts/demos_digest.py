"""A content digest of a demonstration set: one line per episode, the sha256 of every dataset in its file (names
sorted, raw bytes) and of its attributes, so a set recorded again in a later checkout can be checked to hold the
same episodes bitwise (HDF5's own metadata, such as timestamps, is left out).

Usage: python scripts/demos_digest.py DEMOS_DIR [--check DIGEST_FILE | --out DIGEST_FILE]
  --out: write the digest (to commit under docs/evals/demos/); --check: compare with a committed digest, exit 1
  naming the first episode that differs. Without either, print it.
"""

import argparse
import hashlib
import os
import sys
from pathlib import Path

import h5py
import numpy as np


def episode_digest(path: Path) -> str:
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        for key in sorted(f.attrs):
            h.update(f"{key}={f.attrs[key]!r}".encode())
        names: list[str] = []
        f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
        for name in sorted(names):
            data = f[name][()]
            h.update(name.encode())
            h.update(np.asarray(data).tobytes() if data.dtype != object else repr(data.tolist()).encode())
    return h.hexdigest()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demos", type=Path)
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--check", type=Path)
    group.add_argument("--out", type=Path)
    args = ap.parse_args()
    episodes = sorted(args.demos.glob("episode_*.hdf5"))
    if not episodes:
        print(f"{args.demos}: no episode_*.hdf5 files", file=sys.stderr)
        return 2
    lines = [f"{p.name} {episode_digest(p)}" for p in episodes]
    if args.check:
        if not args.check.is_file():
            print(f"--check {args.check}: no such digest file (write one with --out)", file=sys.stderr)
            return 2
        want = args.check.read_text().splitlines()
        for got, expected in zip(lines, want):
            if got != expected:
                print(f"{args.demos}: {got.split()[0]} differs from {args.check}", file=sys.stderr)
                return 1
        if len(lines) != len(want):
            print(f"{args.demos}: {len(lines)} episodes, {args.check} lists {len(want)}", file=sys.stderr)
            return 1
        print(f"{args.demos}: the {len(lines)} episodes of {args.check}, bitwise")
        return 0
    text = "\n".join(lines) + "\n"
    if args.out:
        tmp = args.out.with_name(f".{args.out.name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, args.out)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
