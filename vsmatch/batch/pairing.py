"""Step 1 of a batch run, pairing: which pairs of which images, and the file stem of each.

SOURCE is a folder (its images paired by a rule, or by a pairs file) or a pairs file (names
relative to a root). The result is a list of ``BatchPair`` in a stable order; every later step
refers to a pair by its ``index`` and names its files by its ``stem``.
"""
from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.errors import InputError
from vsmatch.pairs import read_pairs

IMAGE_EXTENSIONS = frozenset(
    {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm", ".jp2"}
)


@dataclass(frozen=True)
class BatchPair:
    """One pair of the run. K0/K1 (3, 3) come from a pairs file with intrinsics or from
    self-calibration (then source0/source1 say 'exif', 'estimated' or 'prior'), else None."""

    index: int
    name0: str
    name1: str
    stem: str
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    source0: str | None = None
    source1: str | None = None


def _natural_key(name: str) -> list[Any]:
    # img2 before img10; ties broken by the plain name so the order is total.
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)] + [name]


def list_images(folder: str | Path) -> list[str]:
    """Image file names directly in ``folder`` (by extension, hidden files skipped), in
    natural order. A file with an image extension is listed even when it is not an image:
    the run then records why it cannot be used."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"not a folder: {root}")
    try:
        names = [e.name for e in os.scandir(root)
                 if not e.name.startswith(".") and Path(e.name).suffix.lower() in IMAGE_EXTENSIONS
                 and not e.is_dir()]
    except OSError as exc:
        raise InputError(f"cannot list {root}: {exc.strerror or exc}") from None
    return sorted(names, key=_natural_key)


def parse_pairing(spec: str) -> tuple[str, int]:
    """``sequential:W`` (each image with the next W) or ``exhaustive`` (all pairs i < j)."""
    s = str(spec).strip().lower()
    if s == "exhaustive":
        return "exhaustive", 0
    m = re.fullmatch(r"sequential(?::(\d+))?", s)
    if not m:
        raise InputError(f"bad --pairing {spec!r}: use sequential:W (W >= 1) or exhaustive")
    w = int(m.group(1) or 1)
    if w < 1:
        raise InputError(f"bad --pairing {spec!r}: the window W must be >= 1")
    return "sequential", w


def make_pairs(names: Sequence[str], pairing: str) -> list[tuple[str, str]]:
    """Pairs of image names by the pairing rule, in a stable order (image i, then partner j)."""
    kind, w = parse_pairing(pairing)
    n = len(names)
    if kind == "exhaustive":
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)]
    return [(names[i], names[j]) for i in range(n) for j in range(i + 1, min(n, i + 1 + w))]


def _safe(name: str) -> str:
    stem = str(Path(name).with_suffix(""))
    return re.sub(r"[^A-Za-z0-9._+-]+", "-", stem.replace("\\", "/").replace("/", "-")).strip("-")


def result_stems(names: Sequence[tuple[str, str]]) -> list[str]:
    """File-name stem per pair, ``<stem0>_<stem1>`` as SuperGlue names its outputs.

    Pairs whose stems coincide (``a/x.jpg`` and ``a-x.png``; case-insensitive file systems
    count too) or are too long get a short hash of both names, so no two pairs share a file.
    """
    def digest(a: str, b: str) -> str:
        return hashlib.sha1(f"{a}\0{b}".encode()).hexdigest()[:10]

    stems = [f"{_safe(a)}_{_safe(b)}" for a, b in names]
    seen: dict[str, set[tuple[str, str]]] = {}
    for s, pair in zip(stems, names):
        seen.setdefault(s.lower(), set()).add(pair)
    out = []
    for s, (a, b) in zip(stems, names):
        if len(seen[s.lower()]) > 1 or len(s) > 180:
            s = f"{s[:160]}_{digest(a, b)}"
        out.append(s)
    return out


def _folder_pairs(folder: Path, pairing: str) -> tuple[list[tuple[str, str]], dict[str, Any]]:
    """The pairs of a folder's images by the pairing rule, and their description."""
    names = list_images(folder)
    if len(names) < 2:
        raise InputError(f"{folder} has {len(names)} image(s); at least 2 are needed")
    parse_pairing(pairing)
    desc = {"kind": "folder", "folder": str(folder), "pairing": pairing, "num_images": len(names)}
    return make_pairs(names, pairing), desc


def _read_source(src: Path, pairs_file: str | Path | None, root: str | Path | None,
                 pairing: str) -> tuple[list[tuple[str, str]], list | None, Path, dict[str, Any]]:
    """(name pairs, PairInfo list of a pairs file or None, base folder, description)."""
    if src.is_dir():
        if root is not None:
            raise InputError("--root is for a pairs file SOURCE; with a folder the names are "
                             "relative to the folder")
        if pairs_file is None:
            raw, desc = _folder_pairs(src, pairing)
            return raw, None, src, desc
        infos = read_pairs(pairs_file)
        return ([(p.name0, p.name1) for p in infos], infos, src,
                {"kind": "pairs", "pairs_file": str(pairs_file), "root": str(src)})
    if pairs_file is not None:
        raise InputError("SOURCE is a pairs file already; --pairs goes with a folder SOURCE")
    base = Path(root) if root is not None else src.parent
    if not base.is_dir():
        raise InputError(f"--root is not a folder: {base}")
    infos = read_pairs(src)
    return ([(p.name0, p.name1) for p in infos], infos, base,
            {"kind": "pairs", "pairs_file": str(src), "root": str(base)})


def build_pairs(source: str | Path, pairs_file: str | Path | None = None,
                root: str | Path | None = None, pairing: str = "sequential:1"
                ) -> tuple[list[BatchPair], Path, dict[str, Any]]:
    """The run's pairs, the folder image names are relative to, and a description.

    SOURCE a folder: its images paired by ``pairing``, or the pairs of ``pairs_file`` (names
    relative to SOURCE). SOURCE a file: a pairs file, names relative to ``root`` (default: the
    pairs file's folder). Repeated lines are dropped (the first is kept).
    """
    src = Path(source)
    if not src.exists():
        raise InputError(f"SOURCE not found: {src}")
    raw, infos, base, desc = _read_source(src, pairs_file, root, pairing)
    # K of a pairs file with intrinsics; the first line of a repeated pair wins.
    kmap = {} if infos is None else {(p.name0, p.name1): (p.K0, p.K1) for p in reversed(infos)}
    uniq = list(dict.fromkeys(raw))
    if not uniq:
        raise InputError(f"no pairs in {pairs_file or src}")
    stems = result_stems(uniq)
    pairs = [BatchPair(i, a, b, s, *kmap.get((a, b), (None, None)))
             for i, ((a, b), s) in enumerate(zip(uniq, stems))]
    desc["num_pairs"] = len(pairs)
    if len(uniq) < len(raw):
        desc["duplicates_dropped"] = len(raw) - len(uniq)
    return pairs, base, desc
