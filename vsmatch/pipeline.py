"""The one flow: images + intrinsics -> SIFT -> 1-NN matches -> (pruner) -> robust E -> R, t.

Everything that estimates a pose (the CLI, the Python API, batch and evaluation) goes
through :class:`TwoViewEstimator` or :func:`estimate_from_matches`.

Methods (``METHODS``):

* ``ransac``, ``magsac``, ``accurate``, ``poselib``: the classic estimator on all M
  nearest-neighbour matches.
* ``ratio+X``: Lowe's ratio test (d1/d2 < 0.8) on the NN matches, then X on the survivors,
  in increasing ratio order.
* ``vsformer``: the network's own E (weighted eight-point); inliers are the matches whose
  squared symmetric epipolar distance under that E is below (threshold_px / f)² with f the
  mean focal length of both cameras (the pixel threshold converted to normalised units and
  squared, because the distance is squared).
* ``vsformer+X``: robust method X on the matches the network keeps, in score order; the
  inlier mask is mapped back to all M input matches.

R, t always come from E with the cheirality check (``geometry.pose_from_essential``) over the
inliers. ``PoseResult.scores`` are the network's per-match probabilities for vsformer
methods; classic methods have no score and report their inlier mask as 1.0 / 0.0.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vsmatch import robust
from vsmatch.camera import Camera, CameraLike, as_camera, normalize_points
from vsmatch.camera.exif import CameraGuess, guess_camera
from vsmatch.camera.selfcal import refit_focals, unknown_focals
from vsmatch.errors import (
    DegenerateGeometryError,
    EstimationError,
    InputError,
    IntrinsicsError,
    TooFewMatchesError,
    VsmatchError,
)
from vsmatch.features import (
    DEFAULT_MAX_SIZE,
    SIFT_NUM_FEATURES,
    FeatureCache,
    ImageFeatures,
    Matches,
    extract,
    match_nn,
    sift_schedule,
    to_rgb_uint8,
)
from vsmatch.geometry import fundamental_from_essential, pose_from_essential
from vsmatch.side import side_array
from vsmatch.threads import fixed_opencv_threads

# The method used when none is given (CLI, API, batch): the shipped weights' pruning, then
# PoseLib's LO-RANSAC on the kept matches.  Held out (vsmatch/weights/MODEL_CARD.md) it had the
# best AUC@5 of every method on every source; the network's E alone is not yet good enough.
DEFAULT_METHOD = "vsformer+poselib"

CLASSIC_METHODS = robust.METHODS
METHODS = (
    *CLASSIC_METHODS,
    *(f"ratio+{m}" for m in CLASSIC_METHODS),
    "vsformer",
    *(f"vsformer+{m}" for m in CLASSIC_METHODS),
)
LOWE_RATIO = 0.8
MIN_MATCHES = 8
# Identical images: nearly every NN match maps a keypoint onto itself.
_STATIC_PX = 0.5
_STATIC_FRACTION = 0.8


def parse_method(method: str) -> tuple[str, str | None]:
    """'magsac' -> ('', 'magsac'); 'ratio+magsac' -> ('ratio', 'magsac');
    'vsformer' -> ('vsformer', None); 'vsformer+poselib' -> ('vsformer', 'poselib')."""
    m = str(method).strip().lower()
    if m not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if m == "vsformer":
        return "vsformer", None
    if "+" in m:
        pre, rob = m.split("+", 1)
        return pre, rob
    return "", m


def is_vsformer(method: str) -> bool:
    return parse_method(method)[0] == "vsformer"


@dataclass
class PoseResult:
    """The pose of one pair and what led to it.

    R (3, 3), t (3,) unit (x2 = R x1 + t), E (3, 3); inliers (M,) bool and scores (M,) float32
    per input match; keypoints0 (N0, 2), keypoints1 (N1, 2) float32 pixels; matches (M, 2)
    int64; timings: seconds per stage.
    """

    R: np.ndarray
    t: np.ndarray
    E: np.ndarray
    inliers: np.ndarray
    scores: np.ndarray
    keypoints0: np.ndarray
    keypoints1: np.ndarray
    matches: np.ndarray
    method: str
    threshold: float
    timings: dict[str, float] = field(default_factory=dict)
    ratios: np.ndarray | None = None
    mutual: np.ndarray | None = None
    image_size0: tuple[int, int] | None = None
    image_size1: tuple[int, int] | None = None
    # The intrinsics used (see vsmatch/camera/): K (3, 3) of each image, where each came
    # from ('file', 'exif', 'estimated', 'prior'), the warnings of the focal-length estimation,
    # and the matches the robust stage saw (M,) bool (the network's kept set, the ratio test's
    # survivors, or all matches), from which a focal length is estimated.
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    K0_source: str = "file"
    K1_source: str = "file"
    warnings: list[str] = field(default_factory=list)
    candidates: np.ndarray | None = None

    @property
    def F(self) -> np.ndarray | None:
        """Fundamental matrix (3, 3), F = K1⁻ᵀ E K0⁻¹ (x1ᵀ F x0 = 0 in undistorted pixels),
        unit Frobenius norm; None when the K are unknown."""
        if self.K0 is None or self.K1 is None:
            return None
        return fundamental_from_essential(self.E, self.K0, self.K1)

    @property
    def num_matches(self) -> int:
        return int(self.matches.shape[0])

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def T_0to1(self) -> np.ndarray:
        """(4, 4) [R | t] (translation of unit length)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the documented keys (see README "Formats")."""
        d: dict[str, Any] = {
            "method": self.method,
            "R": self.R.tolist(),
            "t": self.t.reshape(3).tolist(),
            "E": self.E.tolist(),
            "threshold": float(self.threshold),
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "timings": {k: float(v) for k, v in self.timings.items()},
            "image_size0": list(self.image_size0) if self.image_size0 else None,
            "image_size1": list(self.image_size1) if self.image_size1 else None,
            "K0": None if self.K0 is None else np.asarray(self.K0).tolist(),
            "K1": None if self.K1 is None else np.asarray(self.K1).tolist(),
            "K0_source": self.K0_source,
            "K1_source": self.K1_source,
            "F": None if self.F is None else self.F.tolist(),
            "warnings": list(self.warnings),
            "keypoints0": np.round(self.keypoints0.astype(np.float64), 3).tolist(),
            "keypoints1": np.round(self.keypoints1.astype(np.float64), 3).tolist(),
            "matches": self.matches.tolist(),
            "scores": [float(s) for s in self.scores],
            "inliers": [bool(b) for b in self.inliers],
        }
        return d

    def arrays(self) -> dict[str, np.ndarray]:
        """The same content as numpy arrays (for .npz)."""
        return {
            "R": self.R, "t": self.t.reshape(3), "E": self.E,
            "keypoints0": self.keypoints0, "keypoints1": self.keypoints1,
            "matches": self.matches, "scores": self.scores.astype(np.float32),
            "inliers": self.inliers.astype(bool),
            "ratios": (self.ratios if self.ratios is not None
                       else np.full(self.num_matches, np.nan, np.float32)),
            "mutual": (self.mutual if self.mutual is not None
                       else np.zeros(self.num_matches, bool)),
            "method": np.array(self.method), "threshold": np.array(float(self.threshold)),
            "num_matches": np.array(self.num_matches), "num_inliers": np.array(self.num_inliers),
            **({} if self.K0 is None or self.K1 is None else {
                "K0": np.asarray(self.K0, np.float64), "K1": np.asarray(self.K1, np.float64),
                "F": self.F}),
            "K0_source": np.array(self.K0_source), "K1_source": np.array(self.K1_source),
        }


class _Timer:
    def __init__(self, timings: dict[str, float], name: str) -> None:
        self.timings, self.name = timings, name

    def __enter__(self) -> "_Timer":
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.timings[self.name] = self.timings.get(self.name, 0.0) + time.perf_counter() - self.t0


_PRUNERS: dict[tuple, Any] = {}


def default_pruner(backend: str = "auto", weights: str = "default", device: str = "cpu",
                   onnx: str | None = None, precision: str = "auto"):
    """One pruner per configuration per process (loading weights is not free).
    precision: "auto", "fp32" or "bf16" (``vsmatch.runtime.precision``)."""
    from vsmatch.runtime import get_pruner

    key = (backend, str(weights), device, onnx, precision)
    if key not in _PRUNERS:
        _PRUNERS[key] = get_pruner(backend=backend, weights=weights, device=device, onnx=onnx,
                                   precision=precision)
    return _PRUNERS[key]


def check_baseline(p0: np.ndarray, p1: np.ndarray) -> None:
    """Raise DegenerateGeometryError when nearly all matches stay put (identical images)."""
    disp = np.linalg.norm(np.asarray(p1, np.float64) - np.asarray(p0, np.float64), axis=1)
    frac = float((disp < _STATIC_PX).mean()) if len(disp) else 0.0
    if frac > _STATIC_FRACTION:
        raise DegenerateGeometryError(
            f"no baseline: {100 * frac:.0f}% of the {len(disp)} matches move less than "
            f"{_STATIC_PX} px (are the two images identical?)"
        )


def estimate_from_matches(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    matches: Matches,
    cam0: Camera,
    cam1: Camera,
    model_img0: np.ndarray | None = None,
    model_img1: np.ndarray | None = None,
    method: str = DEFAULT_METHOD,
    pruner: Any = None,
    threshold: float = 1.0,
    prob: float = 0.999,
    max_iters: int = 10000,
    ratio: float = LOWE_RATIO,
    timings: dict[str, float] | None = None,
) -> PoseResult:
    """Everything after the front end, for one pair.

    kpts0 (N0, 2), kpts1 (N1, 2) pixels; matches: M NN matches; model_img0/1 (3, 120, 160)
    float32 (needed by vsformer methods only); pruner: a runtime Pruner (default: the torch
    backend with the default weights). threshold in pixels. Raises TooFewMatchesError
    (M < 8), DegenerateGeometryError (no baseline / no cheirality) or EstimationError.
    """
    prefix, rob = parse_method(method)
    method = str(method).strip().lower()
    timings = {} if timings is None else timings
    mi = np.asarray(matches.matches, np.int64).reshape(-1, 2)
    M = len(mi)
    if M < MIN_MATCHES:
        raise TooFewMatchesError(f"only {M} matches; at least {MIN_MATCHES} are needed")
    # M nearest-neighbour matches that land on fewer than 8 distinct keypoints (a tiny or nearly
    # blank image) constrain E no more than those few points do; an estimator would still
    # "succeed" on them with a meaningless pose.
    for which in (0, 1):
        distinct = len(np.unique(mi[:, which]))
        if distinct < MIN_MATCHES:
            raise TooFewMatchesError(
                f"the {M} matches use only {distinct} distinct keypoints of image {which}; "
                f"at least {MIN_MATCHES} are needed"
            )
    k0 = np.asarray(kpts0, np.float32).reshape(-1, 2)
    k1 = np.asarray(kpts1, np.float32).reshape(-1, 2)
    p0 = k0[mi[:, 0]].astype(np.float64)
    p1 = k1[mi[:, 1]].astype(np.float64)
    check_baseline(p0, p1)

    with _Timer(timings, "normalize"):
        x0n = normalize_points(p0, cam0)
        x1n = normalize_points(p1, cam1)

    kw = dict(threshold=threshold, prob=prob, max_iters=max_iters)
    inliers = np.zeros(M, bool)
    candidates = np.ones(M, bool)
    scores: np.ndarray | None = None
    if prefix == "vsformer":
        if model_img0 is None or model_img1 is None:
            raise VsmatchError(f"method {method} needs both images (the network's visual input)")
        if pruner is None:
            pruner = default_pruner()
        xn = np.concatenate([x0n, x1n], axis=1).astype(np.float32)
        names = getattr(pruner, "side_inputs", ())
        side = side_array(names, matches.ratios, matches.mutual, M)
        with _Timer(timings, "prune"):
            out = pruner(xn, model_img0, model_img1, side=side) if names else pruner(xn, model_img0, model_img1)
        scores = np.asarray(out.scores, np.float32).reshape(M)
        candidates = np.zeros(M, bool)
        candidates[np.asarray(out.kept, np.int64).reshape(-1)] = True
        if rob is None:
            E = np.asarray(out.E, np.float64).reshape(3, 3)
            thr_n = float(threshold) / robust.mean_focal(cam0, cam1)
            inliers = np.asarray(out.epi, np.float64).reshape(M) < thr_n**2
        else:
            # In input order, not the network's: kept sets equal up to the order of exact score
            # ties (duplicate SIFT keypoints; onnxruntime and PyTorch break ties differently)
            # then give the robust stage the same input.
            idx = np.sort(np.asarray(out.kept, np.int64).reshape(-1))
            if len(idx) < robust.MIN_POINTS:
                raise TooFewMatchesError(f"the network kept only {len(idx)} matches")
            with _Timer(timings, "robust"):
                E, m = robust.estimate_essential(p0[idx], p1[idx], cam0, cam1, rob, **kw)
            inliers[idx[m]] = True
    elif prefix == "ratio":
        r = np.asarray(matches.ratios, np.float64).reshape(M)
        idx = np.flatnonzero(r < ratio)
        idx = idx[np.argsort(r[idx], kind="stable")]
        if len(idx) < MIN_MATCHES:
            raise TooFewMatchesError(
                f"only {len(idx)} matches pass the ratio test; at least {MIN_MATCHES} are needed"
            )
        candidates = np.zeros(M, bool)
        candidates[idx] = True
        with _Timer(timings, "robust"):
            E, m = robust.estimate_essential(p0[idx], p1[idx], cam0, cam1, rob, **kw)
        inliers[idx[m]] = True
    else:
        with _Timer(timings, "robust"):
            E, inliers = robust.estimate_essential(p0, p1, cam0, cam1, rob, **kw)
    if E is None:
        raise EstimationError(f"{method} found no essential matrix for this pair")

    with _Timer(timings, "pose"):
        vote = inliers
        if vote.sum() < robust.MIN_POINTS and prefix == "vsformer":
            # Too few under the threshold: let the most epipolar-consistent tenth vote.
            epi = np.asarray(out.epi, np.float64).reshape(M)
            vote = np.zeros(M, bool)
            vote[np.argsort(epi)[: max(robust.MIN_POINTS, M // 10)]] = True
        R, t, _ = pose_from_essential(E, x0n, x1n, mask=vote)
    if scores is None:
        scores = inliers.astype(np.float32)
    return PoseResult(
        R=R, t=t, E=np.asarray(E, np.float64).reshape(3, 3), inliers=inliers, scores=scores,
        keypoints0=k0, keypoints1=k1, matches=mi, method=method, threshold=float(threshold),
        timings=timings, ratios=np.asarray(matches.ratios, np.float32),
        mutual=np.asarray(matches.mutual, bool), K0=cam0.K.copy(), K1=cam1.K.copy(),
        candidates=candidates,
    )


def estimate_with_guesses(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    matches: Matches,
    guess0,
    guess1,
    model_img0: np.ndarray | None = None,
    model_img1: np.ndarray | None = None,
    method: str = DEFAULT_METHOD,
    pruner: Any = None,
    threshold: float = 1.0,
    prob: float = 0.999,
    max_iters: int = 10000,
    timings: dict[str, float] | None = None,
) -> PoseResult:
    """:func:`estimate_from_matches` when an image's focal length may be unknown.

    guess0/guess1: ``camera.exif.CameraGuess`` (a file or EXIF camera, or the prior). With a
    prior, the first pass (network normalisation included) runs with it, the focal length is
    estimated on the matches the robust stage saw (:func:`camera.selfcal.refit_focals`, one
    focal when ``camera.selfcal.same_camera``), and the calibrated estimation runs again with it.
    When it is not recoverable the prior stays, with a warning in ``PoseResult.warnings``.
    When no image needs a prior, EXIF focal lengths (rounded to whole millimetres of the 35 mm
    equivalent) are refined the same way but kept within their rounding interval
    (``CameraGuess.focal_tolerance``); their source stays ``exif``.
    """
    timings = {} if timings is None else timings
    kw = dict(model_img0=model_img0, model_img1=model_img1, method=method, pruner=pruner,
              threshold=threshold, prob=prob, max_iters=max_iters, timings=timings)
    res = estimate_from_matches(kpts0, kpts1, matches, guess0.camera, guess1.camera, **kw)
    warnings = [w for w in (guess0.warning, guess1.warning) if w]
    sources = [guess0.source, guess1.source]
    free, bounded = unknown_focals(guess0, guess1)
    if any(free) or any(bounded):
        mi = res.matches[_focal_votes(res, matches, method, any(free))]
        p0 = np.asarray(kpts0, np.float64).reshape(-1, 2)[mi[:, 0]]
        p1 = np.asarray(kpts1, np.float64).reshape(-1, 2)[mi[:, 1]]
        with _Timer(timings, "focal"):
            fit = refit_focals(p0, p1, guess0, guess1, threshold)
        if fit.warning:
            warnings.append(fit.warning)
        if fit.cameras is not None:
            try:
                res = estimate_from_matches(kpts0, kpts1, matches, *fit.cameras, **kw)
                sources = list(fit.sources)
            except EstimationError as exc:
                warnings.append(f"the estimated focal length gave no pose ({exc}); using "
                                + ("the prior" if any(free) else "EXIF as it is"))
    res.K0_source, res.K1_source = sources
    res.warnings = warnings
    return res


def _focal_votes(res: PoseResult, matches: Matches, method: str, prior: bool) -> np.ndarray:
    """The matches (M,) bool of a first pass that the focal length is estimated from."""
    prefix, _ = parse_method(method)
    if prefix and res.candidates is not None:
        return res.candidates  # the network's kept set, the ratio test's survivors
    if not prior:
        # Under EXIF's K (about 1 % off) the inliers are not biased and are the better set
        # (strecha, poselib: median pose error 0.78 deg against 0.92 from the survivors).
        return res.inliers
    # A classic method on all NN matches: its inliers under the prior K are biased towards
    # that K (8.8 % median focal error on strecha against 3.5 % from the ratio test's
    # survivors, docs/intrinsics.md), so the focal comes from the survivors.
    sel = np.asarray(matches.ratios, np.float64).reshape(-1) < LOWE_RATIO
    return sel if sel.sum() >= 2 * MIN_MATCHES else res.inliers


ImageLike = "str | os.PathLike | np.ndarray"


class TwoViewEstimator:
    """The whole flow, reusable across pairs (features cached, the pruner loaded once).

    Images are file paths or arrays ((H, W, 3) uint8 **RGB**, or grey); intrinsics are
    Camera objects, (3, 3) arrays or intrinsics files. ``max_size``: SIFT runs on images
    shrunk to this longer side (``features.DEFAULT_MAX_SIZE``; 0 = full size); keypoints and
    intrinsics stay in the original pixels. ``sift_side_by_side``: the two images of a pair
    go through SIFT at once (one OpenCV thread each) or one after the other; None chooses by
    the CPU (``features.sift_schedule``). ``backend``: "auto" (onnxruntime where it fits the
    weights, else PyTorch: ``vsmatch.runtime.choose_backend``), "torch" or "onnx".
    """

    def __init__(
        self,
        method: str = DEFAULT_METHOD,
        weights: str = "default",
        backend: str = "auto",
        device: str = "cpu",
        threshold: float = 1.0,
        prob: float = 0.999,
        max_iters: int = 10000,
        onnx: str | None = None,
        num_features: int = SIFT_NUM_FEATURES,
        cache: FeatureCache | None = None,
        pruner: Any = None,
        max_size: int = DEFAULT_MAX_SIZE,
        precision: str = "auto",
        sift_side_by_side: bool | None = None,
    ) -> None:
        parse_method(method)
        # None: as measured for this CPU (features.sift_schedule); the reason is kept for reports.
        if sift_side_by_side is None:
            self.sift_side_by_side, self.sift_schedule_reason = sift_schedule()
        else:
            self.sift_side_by_side = bool(sift_side_by_side)
            self.sift_schedule_reason = "set by the caller"
        self.precision = precision  # the network's arithmetic (vsmatch.runtime.precision)
        self.method = str(method).strip().lower()
        self.weights, self.backend, self.device, self.onnx = weights, backend, device, onnx
        self.threshold, self.prob, self.max_iters = float(threshold), float(prob), int(max_iters)
        self.num_features = int(num_features)
        self.cache = cache if cache is not None else FeatureCache(num_features=num_features,
                                                                  max_size=max_size)
        self.max_size = self.cache.max_size
        self._pruner = pruner

    @property
    def pruner(self):
        """The network backend, loaded on first use (only vsformer methods need it)."""
        if self._pruner is None:
            self._pruner = default_pruner(self.backend, self.weights, self.device, self.onnx,
                                          self.precision)
        return self._pruner

    def _timed_load(self) -> float:
        """Loads the pruner; returns the seconds it took."""
        t0 = time.perf_counter()
        self.pruner  # noqa: B018 - loads it
        return time.perf_counter() - t0

    def features(self, img: Any, timings: dict[str, float] | None = None) -> ImageFeatures:
        """ImageFeatures of a path (cached) or an RGB array."""
        if isinstance(img, (str, os.PathLike)):
            return self.cache.get(img, timings=timings)
        t = {} if timings is None else timings
        with _Timer(t, "sift"):
            return extract(to_rgb_uint8(img), self.num_features, self.max_size)

    def features_pair(self, img0: Any, img1: Any,
                      timings: dict[str, float] | None = None) -> tuple[ImageFeatures, ImageFeatures]:
        """ImageFeatures of both images; SIFT runs on the two side by side (one OpenCV thread
        each) when both need it and ``self.sift_side_by_side`` says so, else one after the
        other with OpenCV's threads. Which is faster depends on the CPU
        (``features.sift_schedule``; docs/benchmarks.md); the features are the same.
        ``timings`` gets the per-image stages summed ("read", "sift", "resize") and the wall
        time of both images together ("features"). An error of image 0 is raised before one
        of image 1.
        """
        t = {} if timings is None else timings
        t0 = time.perf_counter()
        imgs = (img0, img1)
        done = [self.cache.lookup(img) if isinstance(img, (str, os.PathLike)) else None for img in imgs]
        todo = [i for i, item in enumerate(done) if item is None]
        if len(todo) == 2 and self.sift_side_by_side:
            t1: dict[str, float] = {}
            with fixed_opencv_threads(1), ThreadPoolExecutor(1) as pool:
                later = pool.submit(self.features, img1, t1)
                done[0] = self.features(img0, t)
                done[1] = later.result()
            for k, v in t1.items():
                t[k] = t.get(k, 0.0) + v
        else:
            for i in todo:
                done[i] = self.features(imgs[i], t)
        t["features"] = t.get("features", 0.0) + time.perf_counter() - t0
        return done[0], done[1]

    def estimate(self, img0: Any, img1: Any, K0: CameraLike | None = None,
                 K1: CameraLike | None = None, method: str | None = None,
                 use_exif: bool = True) -> PoseResult:
        """Pose of image 1 relative to image 0 (x1 = R x0 + t).

        K0/K1: intrinsics (K1 defaults to K0). Without K0 (and K1) an image's K comes from its
        EXIF (``use_exif``), else its focal length is estimated from the pair
        (:func:`estimate_with_guesses`); ``PoseResult.K0_source``/``K1_source`` say which.
        """
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        cam0 = as_camera(K0) if K0 is not None else None
        cam1 = as_camera(K1) if K1 is not None else cam0
        method = self.method if method is None else method
        # The first pair loads the network beside SIFT (given a second CPU): importing torch and
        # reading the weights (1-3 s) is mostly Python and SIFT releases the GIL, so the two
        # overlap (bench/pair_stages.py "first pair", docs/benchmarks.md). Errors keep their
        # order: the images' and the intrinsics' first, then the weights'.
        loading = None
        if is_vsformer(method) and self._pruner is None and (os.cpu_count() or 1) >= 2:
            pool = ThreadPoolExecutor(1, thread_name_prefix="vsmatch-load-model")
            loading = pool.submit(self._timed_load)
            pool.shutdown(wait=False)  # no more work: the thread ends with the load
        try:
            f0, f1 = self.features_pair(img0, img1, timings)
            if cam0 is not None:
                _check_size(cam0, f0.image_size, 0)
            if cam1 is not None:
                _check_size(cam1, f1.image_size, 1)
            guesses = [CameraGuess(cam, "file", image_size=f.image_size) if cam is not None
                       else guess_camera(img, f.image_size, use_exif)
                       for cam, img, f in ((cam0, img0, f0), (cam1, img1, f1))]
            with _Timer(timings, "match"):
                matches = match_nn(f0.features, f1.features)
        except BaseException:
            if loading is not None:
                loading.exception()  # waits; the load's own error is not this pair's first problem
            raise
        if loading is not None:
            timings["load model"] = loading.result()  # the first pair pays for it: say so
        elif is_vsformer(method) and self._pruner is None:  # one CPU: nothing to overlap with
            timings["load model"] = self._timed_load()
        pruner = self.pruner if is_vsformer(method) else None
        res = estimate_with_guesses(
            f0.features.keypoints, f1.features.keypoints, matches, guesses[0], guesses[1],
            f0.model_image, f1.model_image, method=method, pruner=pruner,
            threshold=self.threshold, prob=self.prob, max_iters=self.max_iters, timings=timings,
        )
        res.image_size0, res.image_size1 = f0.image_size, f1.image_size
        timings["total"] = time.perf_counter() - t_start
        return res

    def estimate_points(self, pts0: np.ndarray, pts1: np.ndarray, K0: CameraLike,
                        K1: CameraLike | None = None, img0: Any = None, img1: Any = None,
                        method: str | None = None, ratios: np.ndarray | None = None,
                        mutual: np.ndarray | None = None) -> PoseResult:
        """Pose from given pixel correspondences (N, 2) + (N, 2).

        What each method needs besides the points: ``ratio+X`` the ``ratios`` (N,) (Lowe's
        d1/d2 of each match's two nearest descriptor distances); vsformer methods both images
        (the network's visual input) and whatever side inputs the weights read (the shipped
        weights: ``ratios`` and ``mutual`` (N,) bool, the match is also the nearest neighbour
        from image 2 to image 1). A missing one is an InputError that says what to pass.
        """
        a = np.asarray(pts0, np.float64).reshape(-1, 2)
        b = np.asarray(pts1, np.float64).reshape(-1, 2)
        if len(a) != len(b):
            raise VsmatchError(f"points1 and points2 differ in length: {len(a)} vs {len(b)}")
        cam0 = as_camera(K0)
        cam1 = as_camera(K1) if K1 is not None else cam0
        method = self.method if method is None else method
        prefix, _ = parse_method(method)
        n = len(a)
        ratios = _per_match(ratios, "ratios", n, np.float32)
        mutual = _per_match(mutual, "mutual", n, bool)
        classic = "e.g. method=vsmatch.POSELIB, which needs the points alone"
        if prefix == "ratio" and ratios is None:
            raise InputError(f"method {method} on points needs ratios= (Lowe's ratio d1/d2 of "
                             f"each match, as cv2.BFMatcher.knnMatch(k=2) gives); or {classic}")
        m0 = m1 = None
        if prefix == "vsformer":
            if img0 is None or img1 is None:
                raise InputError(f"method {method} needs image1= and image2= (the network also "
                                 f"sees both images); on points alone use a classic method, {classic}")
            names = getattr(self.pruner, "side_inputs", ())
            lacking = [k for k, v in (("ratio", ratios), ("mutual", mutual)) if k in names and v is None]
            if lacking:
                what = {"ratio": "ratios= (Lowe's ratio d1/d2 of each match)",
                        "mutual": "mutual= (True where the match is also the nearest neighbour "
                                  "from image 2 to image 1)"}
                raise InputError(f"these weights read each match's {' and '.join(lacking)} as side "
                                 f"inputs: pass {' and '.join(what[k] for k in lacking)} "
                                 f"(docs/api.md); or {classic}")
            m0 = self.features(img0).model_image
            m1 = self.features(img1).model_image
        nn = Matches.identity(n)
        matches = Matches(nn.matches, nn.distances,
                          nn.ratios if ratios is None else ratios,
                          nn.mutual if mutual is None else mutual)
        return estimate_from_matches(
            a.astype(np.float32), b.astype(np.float32), matches, cam0, cam1,
            m0, m1, method=method, pruner=self.pruner if is_vsformer(method) else None,
            threshold=self.threshold, prob=self.prob, max_iters=self.max_iters,
        )


def _per_match(values: Any, name: str, n: int, dtype) -> np.ndarray | None:
    """An optional per-match array of length n (``ratios``, ``mutual``), checked."""
    if values is None:
        return None
    v = np.asarray(values).reshape(-1)
    if len(v) != n:
        raise InputError(f"{name} has {len(v)} values for {n} matches")
    if dtype is not bool and not np.isfinite(v.astype(np.float64)).all():
        raise InputError(f"{name} must be finite numbers")
    return v.astype(dtype)


def _check_size(cam: Camera, size: tuple[int, int], which: int) -> None:
    if cam.width and cam.height and (cam.width, cam.height) != tuple(size):
        raise IntrinsicsError(
            f"intrinsics of image {which} are for {cam.width}x{cam.height}, "
            f"but the image is {size[0]}x{size[1]}"
        )


def estimate_pose(img0: Any, img1: Any, K0: CameraLike | None = None,
                  K1: CameraLike | None = None, method: str = DEFAULT_METHOD,
                  **kwargs: Any) -> PoseResult:
    """The whole flow for one pair: ``TwoViewEstimator(method, **kwargs).estimate(...)``.

    Without K0 the intrinsics come from EXIF or the pair itself (see ``TwoViewEstimator.estimate``).
    """
    return TwoViewEstimator(method=method, **kwargs).estimate(img0, img1, K0, K1)
