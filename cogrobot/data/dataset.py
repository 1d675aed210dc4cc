"""A torch Dataset over a prepared dataset split, and a loader whose order is a function of (seed, epoch).

Item (F = 17 frames, S = size)::

    first_frame     (3, S, S) float32 in [-1, 1]
    video           (F, 3, S, S) float32 in [-1, 1]
    flow_video      (F, 3, S, S) float32 in [-1, 1]   (white first frame)
    flow_max_mag    () float32 tensor                 (normaliser of this clip, pixels)
    instruction     str,  instruction_id  int,  episode  str,  start  int

For exact resume, :class:`ResumableBatchSampler` picks the batches of an epoch from a permutation
seeded by (seed, epoch); ``seek(step)`` jumps to any global step without reading data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from cogrobot.core.errors import DataError
from cogrobot.data.store import open_split, read_manifest


def to_unit(x: np.ndarray) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float32 in [-1, 1]."""
    return torch.from_numpy(np.array(x)).movedim(-1, -3).float().div_(127.5).sub_(1.0)


def to_uint8(video: torch.Tensor) -> np.ndarray:
    """(1, F, 3, H, W) in [-1, 1] -> (F, H, W, 3) uint8: the inverse of :func:`to_unit` for one clip."""
    return ((video[0].clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).cpu().numpy()


class PreparedDataset(Dataset):
    """Clips of one split of a prepared dataset, read from memory-mapped arrays (opened lazily per worker)."""

    def __init__(self, root: str | Path, split: str = "train"):
        self.root, self.split = Path(root), split
        manifest = read_manifest(root)
        self.instructions: list[str] = manifest["instructions"]
        self.episodes: list[str] = manifest["splits"].get(split, {}).get("episodes", [])
        self.normalizer = manifest["normalizer"]
        self._arrays = None
        self._len = len(self.arrays["start"])

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            self._arrays = open_split(self.root, self.split)
        return self._arrays

    def __getstate__(self):  # memory maps are reopened in each worker process
        return {**self.__dict__, "_arrays": None}

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i: int) -> dict:
        a = self.arrays
        iid = int(a["instruction_id"][i])
        return {
            "first_frame": to_unit(a["first_frame"][i]),
            "video": to_unit(a["frames"][i]),
            "flow_video": to_unit(a["flow_video"][i]),
            "flow_max_mag": torch.tensor(float(a["max_mag"][i])),
            "instruction": self.instructions[iid],
            "instruction_id": iid,
            "episode": self.episodes[int(a["episode_index"][i])],
            "start": int(a["start"][i]),
        }


class ResumableBatchSampler(Sampler[list[int]]):
    """Batches of indices; the order of epoch ``e`` depends only on (seed, e, rank, world_size).

    Each rank gets a disjoint 1/world_size share (the permutation is padded by wrapping so all ranks
    have the same number of batches). Iterating finishes the current epoch from the current offset
    and then moves on to the next epoch, so ``for batch in loader`` across epochs needs no bookkeeping.
    """

    def __init__(
        self,
        n: int,
        batch_size: int,
        seed: int = 0,
        shuffle: bool = True,
        rank: int = 0,
        world_size: int = 1,
        drop_last: bool = False,
        epoch: int = 0,
        start_step: int = 0,
    ):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, {world_size})")
        self.n, self.batch_size, self.seed, self.shuffle = n, batch_size, seed, shuffle
        self.rank, self.world_size, self.drop_last = rank, world_size, drop_last
        self.epoch, self.offset = epoch, 0
        self.per_rank = -(-n // world_size) if n else 0
        if len(self) == 0 and n:
            raise ValueError(f"{n} samples over {world_size} ranks give no batch of {batch_size} with drop_last")
        self.seek(epoch * len(self) + start_step if len(self) else 0)

    def __len__(self) -> int:
        full, rest = divmod(self.per_rank, self.batch_size)
        return full + (1 if rest and not self.drop_last else 0)

    def set_epoch(self, epoch: int) -> None:
        """Start epoch ``epoch`` from its first batch."""
        self.epoch, self.offset = epoch, 0

    def seek(self, step: int) -> None:
        """Jump to global batch ``step`` (counted from epoch 0, batch 0) without touching the data."""
        per = max(len(self), 1)
        self.epoch, self.offset = divmod(step, per)

    def epoch_indices(self, epoch: int) -> np.ndarray:
        """This rank's sample order in ``epoch``."""
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        else:
            order = np.arange(self.n)
        total = self.per_rank * self.world_size
        order = np.resize(order, total)  # wraps around to pad
        return order[self.rank :: self.world_size]

    def __iter__(self):
        idx = self.epoch_indices(self.epoch)
        for b in range(self.offset, len(self)):
            self.offset = b + 1
            yield idx[b * self.batch_size : (b + 1) * self.batch_size].tolist()
        self.epoch, self.offset = self.epoch + 1, 0


def make_loader(
    root: str | Path,
    split: str,
    batch_size: int,
    seed: int = 0,
    num_workers: int = 0,
    shuffle: bool = True,
    rank: int = 0,
    world_size: int = 1,
    *,
    drop_last: bool | None = None,
    epoch: int = 0,
    start_step: int = 0,
) -> DataLoader:
    """A DataLoader over ``root``/``split``; ``loader.batch_sampler`` is a :class:`ResumableBatchSampler`.

    ``drop_last`` defaults to ``shuffle`` (training drops a ragged last batch, evaluation keeps it).
    ``start_step`` skips that many batches of ``epoch`` (cheap: indices only).
    """
    ds = PreparedDataset(root, split)
    if len(ds) == 0:
        raise DataError(
            f"{root}: split '{split}' has no clips (see 'cogrobot data stats {root}' for what was filtered)"
        )
    sampler = ResumableBatchSampler(
        len(ds),
        batch_size,
        seed,
        shuffle,
        rank,
        world_size,
        drop_last=shuffle if drop_last is None else drop_last,
        epoch=epoch,
        start_step=start_step,
    )
    return DataLoader(
        ds,
        batch_sampler=sampler,
        num_workers=num_workers,
        persistent_workers=False,
        pin_memory=False,
        multiprocessing_context="fork" if num_workers else None,
    )
