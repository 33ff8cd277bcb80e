"""SuperGlue/LoFTR pairs files: ``name0 name1 [rot0 rot1 K0(9) K1(9) T_0to1(16)]``.

One pair per line, whitespace separated. K is row-major 3x3 in pixels and ``T_0to1`` the
row-major 4x4 with ``x_cam1 = T_0to1 @ x_cam0`` (R = T[:3, :3], t = T[:3, 3], the convention of
``cv2.recoverPose``). A line may carry only the two names (a pairs list without ground truth);
then rot/K/T are None. ``#`` comments (whole-line or trailing) and blank lines are skipped.

The folders of ``../shared/data`` also have a ``cameras.txt`` whose header may note lens
distortion (``# NOTE: images are DISTORTED: OpenCV k1=.. k2=.. p1=.. p2=..``);
:func:`read_distortion_header` reads it, because the K in the pairs file is then the K of the
*distorted* images and keypoints must be undistorted before they are compared with the GT.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsmatch.errors import InputError

# Token counts of the two accepted line shapes.
_NAMES_ONLY = 2
_FULL = 2 + 2 + 9 + 9 + 16


@dataclass(frozen=True)
class PairInfo:
    """One line of a pairs file. K0/K1 (3,3) and T_0to1 (4,4) are float64 or None."""

    name0: str
    name1: str
    rot0: int = 0
    rot1: int = 0
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    T_0to1: np.ndarray | None = None

    @property
    def has_gt(self) -> bool:
        return self.K0 is not None and self.K1 is not None and self.T_0to1 is not None

    @property
    def R(self) -> np.ndarray:
        """Ground-truth rotation (x_cam1 = R x_cam0 + t)."""
        if self.T_0to1 is None:
            raise InputError(f"pair {self.name0} {self.name1} has no ground-truth pose")
        return self.T_0to1[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """Ground-truth translation, not normalised (the pairs file's metric scale)."""
        if self.T_0to1 is None:
            raise InputError(f"pair {self.name0} {self.name1} has no ground-truth pose")
        return self.T_0to1[:3, 3]


def _parse_rot(tok: str, where: str) -> int:
    try:
        rot = int(tok)
    except ValueError:
        raise InputError(f"{where}: rotation {tok!r} is not an integer") from None
    if rot not in (0, 1, 2, 3):
        # SuperGlue's rot is the number of 90-degree turns; anything else is a corrupt line.
        raise InputError(f"{where}: rotation {rot} is not one of 0, 1, 2, 3")
    return rot


def parse_pair_line(line: str, where: str = "pairs line") -> PairInfo | None:
    """One line -> PairInfo, or None for a blank/comment line. ``where`` prefixes errors."""
    text = line.split("#", 1)[0].strip()
    if not text:
        return None
    toks = text.split()
    if len(toks) == _NAMES_ONLY:
        return PairInfo(toks[0], toks[1])
    if len(toks) != _FULL:
        raise InputError(
            f"{where}: expected 2 or {_FULL} fields (name0 name1 rot0 rot1 K0 K1 T_0to1), "
            f"got {len(toks)}"
        )
    rot0, rot1 = _parse_rot(toks[2], where), _parse_rot(toks[3], where)
    try:
        vals = np.array([float(v) for v in toks[4:]], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{where}: non-numeric value ({exc})") from None
    if not np.all(np.isfinite(vals)):
        raise InputError(f"{where}: K or T_0to1 contains NaN or infinity")
    K0, K1, T = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:].reshape(4, 4)
    for name, K in (("K0", K0), ("K1", K1)):
        # A usable pinhole K has positive focal lengths and a [0 0 1] last row.
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
            raise InputError(f"{where}: {name} is not a pinhole camera matrix")
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]) or not np.allclose(
        R @ R.T, np.eye(3), atol=1e-4
    ):
        raise InputError(f"{where}: T_0to1 is not a rigid transform")
    return PairInfo(toks[0], toks[1], rot0, rot1, K0, K1, T)


def read_pairs(path: str | Path) -> list[PairInfo]:
    """Read a SuperGlue-format pairs file; raises InputError with the line number on bad lines."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError(f"pairs file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read pairs file {path}: {exc}") from None
    pairs: list[PairInfo] = []
    for i, line in enumerate(lines, start=1):
        info = parse_pair_line(line, where=f"{path}:{i}")
        if info is not None:
            pairs.append(info)
    return pairs


_DIST_RE = re.compile(r"\b(k1|k2|p1|p2|k3)\s*=\s*([-+0-9.eE]+)")


def read_distortion_header(path: str | Path) -> np.ndarray | None:
    """OpenCV distortion (k1, k2, p1, p2[, k3]) noted in a cameras.txt comment header, else None.

    Only ``#`` lines are read: the data lines of these cameras.txt files hold pinhole K and
    world poses, never distortion. Returns None when no coefficient is noted or all are zero.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read cameras file {path}: {exc}") from None
    coeffs: dict[str, float] = {}
    for line in text.splitlines():
        if not line.lstrip().startswith("#"):
            continue
        for key, val in _DIST_RE.findall(line):
            try:
                coeffs[key] = float(val)
            except ValueError:
                raise InputError(f"{path}: bad distortion value {key}={val}") from None
    if not coeffs:
        return None
    order = ["k1", "k2", "p1", "p2", "k3"] if "k3" in coeffs else ["k1", "k2", "p1", "p2"]
    dist = np.array([coeffs.get(k, 0.0) for k in order], dtype=np.float64)
    return dist if np.any(dist != 0.0) else None
