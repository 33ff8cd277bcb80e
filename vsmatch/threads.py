"""Thread counts of OpenCV and torch fixed for the duration of a block, then restored.

Core code (the pipeline's side-by-side SIFT) and the applications' worker pools
(``vsmatch.parallel``) share these; torch is never imported here.
"""
from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

import cv2


@contextlib.contextmanager
def fixed_torch_threads(threads: int) -> Iterator[None]:
    """torch intra-op threads set to ``threads`` inside, restored after; a no-op while torch is
    not imported (classic methods, the onnx backend).  The network's float32 reductions change
    in the last digits with the thread count, enough to change a robust estimator's choice, so
    batch and eval fix it to keep results independent of the number of workers."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    restore = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(restore)


@contextlib.contextmanager
def fixed_opencv_threads(threads: int) -> Iterator[None]:
    """OpenCV's (process-wide) thread count set to ``threads`` inside, restored after."""
    restore = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        yield
    finally:
        cv2.setNumThreads(restore)
