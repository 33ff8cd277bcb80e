"""The train / validation split of ``../shared/data`` used for the default weights.

Whole scenes (or disjoint frame ranges of a sequence) stay on one side, so no image is shared
across the split; frames in between are dropped so that consecutive-frame pairs cannot leak:

=================  ===========================================  ================================
source             train                                        validation
=================  ===========================================  ================================
strecha            castle-P19 + castle-P30 (they share images)  entry-P10
kitti (seq 01)     pairs whose both frames are <= 30            pairs whose both frames >= 34
middlebury_dino    pairs whose both views are <= 0030           pairs whose both views >= 0034
fox_pseudo_gt      all 396 pairs (pseudo GT: training only)     -
=================  ===========================================  ================================

Each rule is an (include, exclude) regex pair for :func:`vsmatch.training.build.filter_pairs`
(both names must match ``include``), so the same split is reproducible by hand with
``vsmatch dataset build PAIRS --root DIR --include REGEX ...``; ``vsmatch dataset build-shared``
builds all of them.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SplitRule", "SHARED_SPLIT"]


@dataclass(frozen=True)
class SplitRule:
    """One cache to build: ``source`` folder, ``side`` ('train'/'val'), name regexes."""

    source: str
    side: str
    include: str | None = None
    exclude: str | None = None

    @property
    def cache_name(self) -> str:
        return f"{self.source}_{self.side}.h5"


# Frame/view number patterns: kitti 000000..000050, dino0001..dino0048.
_KITTI_LE30 = r"/0000(?:[0-2]\d|30)\.png$"
_KITTI_GE34 = r"/0000(?:3[4-9]|[4-9]\d)\.png$"
_DINO_LE30 = r"^dino00(?:[0-2]\d|30)\.png$"
_DINO_GE34 = r"^dino00(?:3[4-9]|[4-9]\d)\.png$"

SHARED_SPLIT: tuple[SplitRule, ...] = (
    SplitRule("strecha", "train", include=r"^castle-P(?:19|30)/"),
    SplitRule("strecha", "val", include=r"^entry-P10/"),
    SplitRule("kitti", "train", include=_KITTI_LE30),
    SplitRule("kitti", "val", include=_KITTI_GE34),
    SplitRule("middlebury_dino", "train", include=_DINO_LE30),
    SplitRule("middlebury_dino", "val", include=_DINO_GE34),
    SplitRule("fox_pseudo_gt", "train"),
)
