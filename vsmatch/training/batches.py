"""The training data: sources (vsmatch caches, official dumps), the deterministic stream of
pairs (``DataStream``: a function of seed, step and rank, see :mod:`vsmatch.training.train`),
and the batches it becomes (``collate``: subsampling, side inputs, virtual points)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from vsmatch.errors import InputError
from vsmatch.side import side_array
from vsmatch.training.cache import ConcatCache, PairCache, matches_extent, virtual_points
from vsmatch.training.loss import label_threshold
from vsmatch.training.official_dump import OfficialDump, is_official_dump

# Where the essential loss's 20 x 20 virtual correspondences lie: the official grid over
# [-1, 1)^2 in normalised units, or the same grid over the box of the pair's matches
# (``vsmatch.training.cache.matches_extent``: +-0.09 on dino's narrow lens, +-0.56 x 0.36 on Strecha).
VIRTUAL_POINTS = ("official", "matches")


def check_virtual(virtual: str) -> None:
    if virtual not in VIRTUAL_POINTS:
        raise InputError(f"unknown virtual points {virtual!r} (choose from {', '.join(VIRTUAL_POINTS)})")


def _virtual(item: dict, virtual: str) -> np.ndarray:
    check_virtual(virtual)
    if virtual == "official":
        return item["virt"]

    return virtual_points(item["E"], matches_extent(item["xs"]))


def open_source(spec: str, image_root: str | None = None):
    """A training source from ``path`` (a vsmatch cache or an official VSFormer dump)."""
    p = Path(spec)
    if not p.is_file():
        raise InputError(f"training data not found: {p}")
    if is_official_dump(p):
        return OfficialDump(p, image_root)
    return PairCache.open(p)


def _parse_spec(spec: str) -> tuple[str, int]:
    path, _, rep = spec.partition("*")
    try:
        k = int(rep) if rep else 1
    except ValueError:
        raise InputError(f"bad repeat in data spec {spec!r} (use PATH*K)") from None
    if k < 1:
        raise InputError(f"repeat must be >= 1 in {spec!r}")
    return path, k


class DataStream:
    """The deterministic stream of training pairs (see the module docstring)."""

    def __init__(self, specs: Sequence[str], seed: int, image_root: str | None = None) -> None:
        sources, reps = [], []
        for s in specs:
            path, k = _parse_spec(s)
            sources.append(open_source(path, image_root))
            reps.append(k)
        self.data = ConcatCache(sources)  # type: ignore[arg-type]
        # Index list with repeats: source i's pairs appear reps[i] times per epoch.
        idx = []
        for k, (start, src) in enumerate(zip(self.data.starts[:-1], sources)):
            idx.extend([np.arange(start, start + len(src))] * reps[k])
        self.index = np.concatenate(idx).astype(np.int64)
        self.seed = int(seed)
        self._perm: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.index)

    def _permutation(self, epoch: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != epoch:
            self._perm = (epoch, np.random.default_rng([self.seed, epoch]).permutation(len(self)))
        return self._perm[1]

    def batch_indices(self, step: int, batch: int, rank: int = 0, world: int = 1) -> list[int]:
        """Global pair indices of this rank's share of step ``step``."""
        out = []
        for j in range(batch):
            p = (step * world + rank) * batch + j
            e, k = divmod(p, len(self))
            out.append(int(self.index[self._permutation(e)[k]]))
        return out

    def epoch_of(self, step: int, batch: int, world: int = 1) -> float:
        return step * batch * world / len(self)


def collate(items: Sequence[dict], num_points: int | None, rng: np.random.Generator,
            side_inputs: Sequence[str] = (), label_px: float | None = None,
            virtual: str = "official") -> dict[str, Tensor]:
    """Stack pairs into a batch: x (B,1,N,4+k), y (B,N), virt (B,400,4), img0/img1 (B,3,120,160);
    the k columns after the coordinates are ``side_inputs`` (:func:`vsmatch.side.side_array`).
    With ``label_px``, also th (B,): each pair's label threshold on y
    (:func:`vsmatch.training.loss.label_threshold`, from its K0, K1). ``virtual`` (VIRTUAL_POINTS):
    "official" takes each pair's stored virt; "matches" puts the grid over the box of all its
    correspondences (before subsampling) and corrects it onto its E.

    N = the batch's minimum N (official collate_fn), capped at ``num_points``; a pair with more
    points is subsampled without replacement (a batch of one at its own N is left untouched,
    as in the official loader).
    """
    n_min = min(len(it["xs"]) for it in items)
    n = n_min if num_points is None else min(n_min, int(num_points))
    xs, ys = [], []
    for it in items:
        m = len(it["xs"])
        sel = rng.choice(m, n, replace=False) if m > n else slice(None)
        x = it["xs"]
        if side_inputs:
            x = np.concatenate([x, side_array(side_inputs, it.get("ratios"), it.get("mutual"), m)], 1)
        xs.append(x[sel])
        ys.append(it["ys"][sel])
    batch = {
        "x": torch.from_numpy(np.stack(xs).astype(np.float32)).unsqueeze(1),
        "y": torch.from_numpy(np.stack(ys).astype(np.float32)),
        "virt": torch.from_numpy(np.stack([_virtual(it, virtual) for it in items]).astype(np.float32)),
        "img0": torch.from_numpy(np.stack([it["img0"] for it in items]).astype(np.float32)),
        "img1": torch.from_numpy(np.stack([it["img1"] for it in items]).astype(np.float32)),
    }
    if label_px is not None:
        if any("K0" not in it or "K1" not in it for it in items):
            raise InputError("--label-px needs each pair's intrinsics (K0, K1); "
                             "this source has none (an official dump without f1s/cx1s)")
        batch["th"] = torch.tensor([label_threshold(it["K0"], it["K1"], label_px) for it in items],
                                   dtype=torch.float64)
    return batch
