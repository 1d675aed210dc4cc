"""How prepare hashes: episode files (name and bytes), the big arrays' rows, and parameters as JSON.

- Episode files are hashed with :data:`INPUT_HASH` (XXH3-128) for their shard names and the
  manifest's ``inputs``; manifests written with sha1 or sha256 (before ``inputs_algo`` existed) name
  their algorithm and are compared with it.
- The big per-episode data (shard frames, flow-video rows) are digested with :data:`ROW_HASH`.
- Parameters (the manifest's ``params_hash``, shard names) are sha256 of their sorted JSON.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from cogrobot.core.errors import DataError


def new_hash(algo: str, data=b""):
    """A hash object of ``algo``: ``xxh3_128`` (xxhash), or any hashlib name (sha256, sha1, ...)."""
    if algo == "xxh3_128":
        import xxhash

        return xxhash.xxh3_128(data)
    return hashlib.new(algo, data)


def xxh3_128(data=b""):
    """An XXH3-128 hash object: prepare's digest of file and array bytes (~30 GB/s, 20x sha1).

    Not a cryptographic hash: it detects accidental change (a different file or array), as rsync's
    xxh128 file checksums do, which is all a cache key of one's own data needs; the manifest's
    ``content_hash`` combining these digests is sha256.
    """
    return new_hash("xxh3_128", data)


#: Digest of the big per-episode data (shard frames, flow-video rows): XXH3-128, ~30 GB/s; sha1,
#: the fastest in hashlib, did ~1.6.
ROW_HASH = xxh3_128

#: How episode files are hashed (name and bytes) for shard names and the manifest's ``inputs``
#: (``inputs_algo``; manifests written with sha1 or, without ``inputs_algo``, sha256 are compared so).
INPUT_HASH = "xxh3_128"


def hash_files(paths, algo: str = "sha256") -> str:
    """``algo`` (``xxh3_128`` or a hashlib name) over the names and bytes of ``paths`` in order (streamed)."""
    h = new_hash(algo)
    for p in paths:
        h.update(Path(p).name.encode())
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def input_hash(path: str | Path, algo: str = INPUT_HASH) -> str:
    """The hash of an episode file (its name and bytes); a one-line DataError when it cannot be read."""
    try:
        return hash_files([path], algo)
    except OSError as exc:
        raise DataError(f"{path}: cannot read episode file: {exc}") from None


def json_digest(obj) -> str:
    """sha256 (hex) of ``obj`` as JSON with sorted keys: the hash of a set of parameters."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()
