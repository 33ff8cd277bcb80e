"""``vsmatch adapt``: a place's photos -> pseudo ground truth -> weights fine-tuned for it.

An application (it uses the core, ``vsmatch.colmap``'s public functions, ``vsmatch.evaluate``
and the training package), one module per stage:

    reconstruct.py  the photos -> a COLMAP sparse model (the classic pipeline, ratio+poselib)
    pairs.py        co-visible pairs, held-out images, pseudo ground truth, labelled caches
    finetune.py     the replay set, fine-tuning within a time budget, float16 weights
    report.py       before/after evaluation on the held-out pairs, report.json / report.md
    run.py          the stages chained and resumed (``adapt``)

docs/adapt.md is the user's page.
"""
from .run import AdaptSettings, adapt

__all__ = ["AdaptSettings", "adapt"]
