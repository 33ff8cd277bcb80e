"""Side information per correspondence: the extra columns of the first embedding.

The official ``config.py`` has ``use_ratio`` / ``use_mutual`` with a mode 2, "use as side
information", and its data loader prepares Lowe's ratio and the mutual-NN flag, but its model
never reads them. Here they are real: a :class:`~vsmatch.model.VSFormerConfig` with
``side_inputs=("ratio", "mutual")`` widens the first embedding from 4 to 4 + k inputs, and the
network's x gets the k side columns after the four coordinates, (B, N, 4 + k) (as the official
OANet/VSFormer loader concatenates side information to ``xs``). Official checkpoints have
``side_inputs=()`` and stay the official network.

Encoding (one column per name, in the order of ``side_inputs``):

* ``ratio``: Lowe's ratio d1/d2 of the nearest-neighbour match, in [0, 1] (small = distinctive);
* ``mutual``: 1.0 when the match is also the nearest neighbour from image 1 to image 0, else 0.0.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vsmatch.errors import VsmatchError

__all__ = ["SIDE_INPUTS", "check_side_inputs", "side_array"]

SIDE_INPUTS = ("ratio", "mutual")


def check_side_inputs(names: Sequence[str]) -> tuple[str, ...]:
    """The names as a tuple; ValueError for an unknown or repeated name."""
    names = tuple(str(n) for n in names)
    unknown = [n for n in names if n not in SIDE_INPUTS]
    if unknown:
        raise ValueError(f"unknown side inputs {unknown} (known: {', '.join(SIDE_INPUTS)})")
    if len(set(names)) != len(names):
        raise ValueError(f"side inputs repeated: {list(names)}")
    return names


def side_array(names: Sequence[str], ratios: np.ndarray | None, mutual: np.ndarray | None,
               n: int) -> np.ndarray | None:
    """The (n, k) float32 side columns for ``names``; None when ``names`` is empty.

    Raises VsmatchError when a needed column is missing or not finite (correspondences given
    as bare point lists have no descriptor ratio: such weights cannot score them).
    """
    if not names:
        return None
    cols = []
    for name in names:
        v = ratios if name == "ratio" else mutual
        if v is None or len(v) != n:
            raise VsmatchError(f"these weights need the {name!r} of every match as side input, "
                               f"and it is missing (only SIFT matches made by vsmatch have it)")
        v = np.asarray(v, np.float32)
        if not np.isfinite(v).all():
            raise VsmatchError(f"these weights need the {name!r} of every match as side input; "
                               "some values are unknown (NaN), e.g. correspondences given as points")
        cols.append(v)
    return np.stack(cols, axis=1).astype(np.float32)
