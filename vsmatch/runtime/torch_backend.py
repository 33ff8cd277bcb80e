"""The PyTorch pruner backend: VSFormer on one pair, numpy in, :class:`PrunerOutput` out."""
from __future__ import annotations

import numpy as np
import torch

from vsmatch.errors import VsmatchError
from vsmatch.geometry import symmetric_epipolar_distance
from vsmatch.model import DEFAULT_WEIGHTS, MIN_POINTS, VSFormer, load
from vsmatch.runtime.base import PrunerOutput, checked_input, with_side
from vsmatch.runtime.precision import weights_digest
from vsmatch.runtime.precision import autocast_context, resolve_precision

__all__ = ["TorchPruner", "scores_from_output", "tune_malloc"]

_MALLOC_TUNED: bool | None = None


def tune_malloc() -> bool:
    """Keep freed memory in glibc's heap instead of unmapping it (once per process).

    glibc serves every block above its mmap threshold (128 KiB .. 32 MiB) with a fresh mmap
    and returns it on free, so each of the network's large temporaries (the (n, k, C) graph
    tensors are 9 MB at N = 2000) is page-faulted in again on every use: about half the
    forward time on this machine.  Raising the mmap and trim thresholds (``mallopt``) makes
    freed blocks reusable, the same effect as running under tcmalloc.  The price is that the
    process keeps its peak heap.  Returns False where it does not apply (not glibc).
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED is not None:
        return _MALLOC_TUNED
    _MALLOC_TUNED = False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        for threshold in (1 << 30, 1 << 25):  # newer glibc accepts 1 GiB, older cap at 32 MiB
            if libc.mallopt(M_MMAP_THRESHOLD, threshold):
                _MALLOC_TUNED = bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
                break
    except (OSError, AttributeError):
        pass
    return _MALLOC_TUNED


def scores_from_output(out: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-input probabilities and the final kept indices of one sample (batch index 0).

    The network scores each correspondence at the deepest stage that still sees it:
    sigmoid(w2_mask) for the N2 kept by both prunings, sigmoid(w1_it2) for those dropped by the
    second pruning, sigmoid(w1_it1) for those dropped by the first.  ``kept`` are the N2 final
    correspondences (indices into 0..n-1) ordered by decreasing sigmoid(w2_mask), ties by
    network order (stable).
    """
    w0_1, w1_1, w0_2, w1_2, w2m = (t[0].detach().float().cpu() for t in out["logits"])
    idx1 = out["idx_prune1"][0].cpu()
    idx2o = out["idx_prune2_orig"][0].cpu()
    s = torch.sigmoid(w1_1).clone()
    s[idx1] = torch.sigmoid(w1_2)
    p2 = torch.sigmoid(w2m)
    s[idx2o] = p2
    order = torch.argsort(p2, descending=True, stable=True)
    return s.numpy().astype(np.float32), idx2o[order].numpy().astype(np.int64)


class TorchPruner:
    """``TorchPruner(weights="default", device="cpu")(xn (N,4), img0 (3,120,160), img1)``.

    weights: "default", a ``.safetensors`` / official ``.pth`` path, or a ready VSFormer.
    The network runs in eval mode under ``torch.inference_mode``, in float32 or (``precision``)
    with bfloat16 matrix products.  ``E`` is the
    network's e_hat as a 3x3 float64 matrix; ``epi`` is recomputed in float64 from it for all N
    inputs (the official ``y_hat`` up to float32 rounding).  ``malloc_tuning`` applies
    :func:`tune_malloc` (about 2x faster on CPU; the process keeps its peak heap).
    ``precision``: "auto" (default), "fp32" or "bf16" (``vsmatch.runtime.precision``); the
    chosen one is ``self.precision``, the reason ``self.precision_reason``.  A ready VSFormer
    has no weights file to look up, so "auto" gives float32 for it.
    """

    def __init__(
        self, weights: str | VSFormer = "default", device: str = "cpu", malloc_tuning: bool = True,
        precision: str = "auto",
    ) -> None:
        if malloc_tuning:
            tune_malloc()
        if device == "cuda" and not torch.cuda.is_available():
            raise VsmatchError("device 'cuda' requested but CUDA is not available")
        self.device = torch.device(device)
        net = weights if isinstance(weights, VSFormer) else load(weights, device=self.device)
        self.net = net.to(self.device).float().eval()
        self.side_inputs: tuple[str, ...] = self.net.config.side_inputs
        weights_file = None if isinstance(weights, VSFormer) else (
            DEFAULT_WEIGHTS if str(weights) == "default" else weights)
        choice = resolve_precision(precision, weights_file, self.device.type)
        # Which weights these are: the confidence model's network coefficients belong to one file.
        self.weights_sha256 = None if weights_file is None else weights_digest(weights_file)
        self.precision, self.precision_reason = choice.precision, choice.reason

    def __call__(self, xn: np.ndarray, img0: np.ndarray, img1: np.ndarray,
                 side: np.ndarray | None = None) -> PrunerOutput:
        xn, img0, img1 = checked_input(xn, img0, img1, MIN_POINTS)
        n = xn.shape[0]
        xs = with_side(xn, side, self.side_inputs)
        x = torch.from_numpy(np.ascontiguousarray(xs)).to(self.device).view(1, 1, n, xs.shape[1])
        i0 = torch.as_tensor(np.asarray(img0, np.float32), device=self.device)[None]
        i1 = torch.as_tensor(np.asarray(img1, np.float32), device=self.device)[None]
        with torch.inference_mode(), autocast_context(self.precision, self.device.type):
            out = self.net(x, i0, i1)
        scores, kept = scores_from_output(out, n)
        e = out["e_hat"][0].detach().cpu().double()
        xd = torch.from_numpy(xn).double()[None]
        epi = symmetric_epipolar_distance(xd[..., :2], xd[..., 2:], e[None])[0]
        return PrunerOutput(scores=scores, E=e.reshape(3, 3).numpy(), kept=kept, epi=epi.numpy())
