"""Replay reference cases of the official model and compare (``python -m weights_tools verify``).

The reference file has the layout of ``../shared/fixtures/official/official_reference_outputs.npz``
(see its FIXTURES.md): inputs ``<case>_x``, ``<case>_img1``, ``<case>_img2`` and the official
model's outputs ``<prefix><case>_<run>_<name>`` with prefix '' (default) or 'light_'.

Runs and tolerances (FIXTURES.md, "Recommended test protocol"):

* ``f64``: the network in float64 with its own decisions.  Every kNN and pruning index must be
  equal; logits, ``w2_full`` and intermediates within ``|d| <= 1e-9 + 1e-7 |ref|``; ``e_hat``
  up to sign within 1e-8; ``y_hat`` within ``1e-9 + 1e-6 |ref|``.
* ``f32inj``: float32 with the float64 reference's indices injected, against the float64
  reference: iteration-1 logits 2e-4, iteration-2 logits and ``w2`` 2e-2, ``e_hat`` 5e-3 (up to
  sign).  ``y_hat`` spans ~1e-9 .. 1e2 and inherits the e_hat error, so (FIXTURES.md: "use an
  absolute tolerance scaled to its range, or recompute it from your e_hat") it is checked twice:
  against the float64 distances recomputed from the run's own e_hat (``y_hat_own``:
  ``|d| <= 1e-5 max|y| + 1e-3 |y|``) and against the reference with ``|d| <= 5e-2 max|ref|``
  (the official float32 code itself drifts up to 3e-2 max|ref| on these fixtures).
* ``f32`` (own decisions): reported for information only; float32 cannot be expected to
  reproduce near-tied decisions (FIXTURES.md).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vsmatch.errors import WeightsError
from vsmatch.geometry import symmetric_epipolar_distance
from vsmatch.model import VSFormer

__all__ = ["CheckResult", "find_cases", "reference_prefix", "run_case", "verify"]

INDEX_KEYS = ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2", "idx_prune2_orig")
LOGIT_KEYS = ("w0_it1", "w1_it1", "w0_it2", "w1_it2", "w2_mask")
INTERMEDIATE_KEYS = ("emb_it1", "visual_cues", "vsfusion_out", "emb_it2")
F64_RTOL, F64_ATOL = 1e-7, 1e-9
F64_EHAT_ATOL = 1e-8
F64_YHAT_RTOL, F64_YHAT_ATOL = 1e-6, 1e-9
F32_ATOL = {"w0_it1": 2e-4, "w1_it1": 2e-4, "w0_it2": 2e-2, "w1_it2": 2e-2, "w2_mask": 2e-2, "w2_full": 2e-2}
F32_EHAT_ATOL = 5e-3
F32_YHAT_SCALE = 5e-2
F32_YHAT_OWN_ATOL, F32_YHAT_OWN_RTOL = 1e-5, 1e-3


@dataclass
class CheckResult:
    """One run of one case: which indices match and how far each float output is."""

    case: str
    run: str  # "f64", "f32inj" or "f32"
    indices: dict[str, bool] = field(default_factory=dict)
    index_agreement: dict[str, float] = field(default_factory=dict)
    maxdiff: dict[str, float] = field(default_factory=dict)
    ok: dict[str, bool] = field(default_factory=dict)
    gating: bool = True

    @property
    def passed(self) -> bool:
        return all(self.indices.values()) and all(self.ok.values())

    def line(self) -> str:
        idx = " ".join(f"{k}={'ok' if v else 'DIFF'}" for k, v in self.indices.items())
        if not self.indices and self.index_agreement:
            idx = " ".join(f"{k}={v:.4f}" for k, v in self.index_agreement.items())
        flt = " ".join(
            f"{k}={v:.1e}{'' if self.ok.get(k, True) else '!'}" for k, v in self.maxdiff.items()
        )
        verdict = ("PASS" if self.passed else "FAIL") if self.gating else "info"
        return f"{self.case:<8} {self.run:<7} {verdict:<4}  indices: {idx or '(injected)'}  |  max|d|: {flt}"


def reference_prefix(variant: str) -> str:
    return "" if variant == "default" else "light_"


def find_cases(z: np.lib.npyio.NpzFile, variant: str) -> list[str]:
    """Case names with inputs and float64 outputs for ``variant``, in file order."""
    pre = reference_prefix(variant)
    pat = re.compile(rf"^{re.escape(pre)}(case\w+?)_f64_w0_it1$")
    cases = [m.group(1) for k in z.files if (m := pat.match(k))]
    return [c for c in cases if f"{c}_x" in z.files]


def _max_excess(ours: np.ndarray, ref: np.ndarray, atol: float, rtol: float = 0.0) -> tuple[float, bool]:
    d = np.abs(ours.astype(np.float64) - ref.astype(np.float64))
    ok = bool(np.all(d <= atol + rtol * np.abs(ref)))
    return float(d.max()) if d.size else 0.0, ok


def _ehat_diff(ours: np.ndarray, ref: np.ndarray) -> float:
    """Per-sample min over the sign of max |a -+ b|, worst sample."""
    d = np.minimum(np.abs(ours - ref).max(1), np.abs(ours + ref).max(1))
    return float(d.max())


def _outputs(out: dict) -> dict[str, np.ndarray]:
    names = dict(zip(LOGIT_KEYS, out["logits"]))
    names["w2_full"] = out["w2"]
    for k in ("e_hat", "y_hat") + INDEX_KEYS:
        names[k] = out[k]
    for k in INTERMEDIATE_KEYS:
        if k in out:
            t = out[k]
            names[k] = t.transpose(1, 2)  # ours (B, n, C) -> official (B, C, n)
    return {k: v.detach().cpu().numpy() for k, v in names.items()}


def run_case(
    net64: VSFormer | None,
    net32: VSFormer | None,
    z: np.lib.npyio.NpzFile,
    case: str,
    variant: str,
    device: str = "cpu",
    info: bool = True,
) -> list[CheckResult]:
    """The f64, f32inj and (``info``) f32 checks of one case; nets already in float64 /
    float32 and eval mode, either may be None to skip its runs."""
    pre = reference_prefix(variant)

    def ref(run: str, name: str) -> np.ndarray | None:
        key = f"{pre}{case}_{run}_{name}"
        return z[key] if key in z.files else None

    x = torch.from_numpy(z[f"{case}_x"])
    img1 = torch.from_numpy(z[f"{case}_img1"])
    img2 = torch.from_numpy(z[f"{case}_img2"])
    results = []
    with torch.no_grad():
        if net64 is not None:
            results.append(_check_f64(net64, x, img1, img2, ref, case, device))
        if net32 is not None:
            results.append(_check_f32inj(net32, x, img1, img2, ref, case, device))
            if info:
                results.append(_check_f32(net32, x, img1, img2, ref, case, device))
    return results


def _check_f64(net64, x, img1, img2, ref, case, device) -> CheckResult:
    """float64, own decisions: exact indices, tight floats."""
    o = _outputs(net64(x.double().to(device), img1.double().to(device), img2.double().to(device), intermediates=True))
    r = CheckResult(case, "f64")
    for k in INDEX_KEYS:
        rk = ref("f64", k)
        if rk is not None:
            r.indices[k] = o[k].shape == rk.shape and bool(np.array_equal(o[k], rk))
    for k in LOGIT_KEYS + ("w2_full",) + INTERMEDIATE_KEYS:
        rk = ref("f64", k)
        if rk is None:
            continue
        if rk.ndim == 4:  # official (B, C, n, 1)
            rk = rk[..., 0]
        if o[k].shape != rk.shape:
            r.maxdiff[k], r.ok[k] = float("inf"), False
            continue
        r.maxdiff[k], r.ok[k] = _max_excess(o[k], rk, F64_ATOL, F64_RTOL)
    e = _ehat_diff(o["e_hat"], ref("f64", "e_hat"))
    r.maxdiff["e_hat"], r.ok["e_hat"] = e, e <= F64_EHAT_ATOL
    r.maxdiff["y_hat"], r.ok["y_hat"] = _max_excess(o["y_hat"], ref("f64", "y_hat"), F64_YHAT_ATOL, F64_YHAT_RTOL)
    return r


def _check_f32inj(net32, x, img1, img2, ref, case, device) -> CheckResult:
    """float32 with the float64 reference's discrete decisions injected."""
    inject = {k: torch.from_numpy(ref("f64", k)).to(device) for k in ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2")}
    o = _outputs(net32(x.float().to(device), img1.float().to(device), img2.float().to(device), inject=inject))
    r = CheckResult(case, "f32inj")
    for k, tol in F32_ATOL.items():
        r.maxdiff[k], r.ok[k] = _max_excess(o[k], ref("f64", k), tol)
    e = _ehat_diff(o["e_hat"].astype(np.float64), ref("f64", "e_hat"))
    r.maxdiff["e_hat"], r.ok["e_hat"] = e, e <= F32_EHAT_ATOL
    y = ref("f64", "y_hat")
    r.maxdiff["y_hat"], r.ok["y_hat"] = _max_excess(o["y_hat"], y, F32_YHAT_SCALE * float(np.abs(y).max()))
    xs = x.double()[:, 0]
    own = symmetric_epipolar_distance(xs[..., :2], xs[..., 2:], torch.from_numpy(o["e_hat"]).double()).numpy()
    r.maxdiff["y_hat_own"], r.ok["y_hat_own"] = _max_excess(
        o["y_hat"], own, F32_YHAT_OWN_ATOL * float(np.abs(own).max()), F32_YHAT_OWN_RTOL
    )
    return r


def _check_f32(net32, x, img1, img2, ref, case, device) -> CheckResult:
    """float32 with its own decisions: agreement, for information only."""
    o = _outputs(net32(x.float().to(device), img1.float().to(device), img2.float().to(device)))
    r = CheckResult(case, "f32", gating=False)
    for k in INDEX_KEYS:
        rk = ref("f64", k)
        r.index_agreement[k] = float((o[k] == rk).mean()) if o[k].shape == rk.shape else 0.0
    for k in ("w0_it1", "w1_it1"):
        r.maxdiff[k] = float(np.abs(o[k] - ref("f64", k)).max())
    r.maxdiff["e_hat"] = _ehat_diff(o["e_hat"].astype(np.float64), ref("f64", "e_hat"))
    return r


def verify(
    checkpoint: str | Path,
    reference: str | Path,
    variant: str | None = None,
    device: str = "cpu",
    fast: bool = True,
    log=print,
) -> list[CheckResult]:
    """Convert ``checkpoint`` (official .pth, or a vsmatch .safetensors) and replay every case of
    ``reference``; returns all results (``passed`` on each gating one)."""
    from vsmatch.model import load

    from .convert import load_official

    ckpt = Path(checkpoint)
    if ckpt.suffix == ".safetensors":
        net = load(ckpt)
        if variant is not None and net.variant != variant:
            raise WeightsError(f"{ckpt} holds the {net.variant!r} VSFormer, not {variant!r}")
    else:
        net = load_official(ckpt, variant)
    variant = net.variant
    net32 = net.set_fast(fast).float().eval().to(device)
    net64 = load_official(ckpt, variant) if ckpt.suffix != ".safetensors" else load(ckpt)
    net64 = net64.set_fast(fast).double().eval().to(device)
    try:
        z = np.load(reference, allow_pickle=False)
    except Exception as exc:
        raise WeightsError(f"cannot read reference file {reference}: {exc}".splitlines()[0]) from None
    cases = find_cases(z, variant)
    if not cases:
        raise WeightsError(f"reference file {reference} has no float64 outputs for the {variant} VSFormer")
    log(f"{ckpt.name}: {variant} VSFormer, {net.num_parameters():,} parameters; {len(cases)} cases from {Path(reference).name}")
    results = []
    for case in cases:
        for r in run_case(net64, net32, z, case, variant, device):
            log(r.line())
            results.append(r)
    return results
