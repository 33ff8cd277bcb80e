"""The one flow: images + intrinsics -> SIFT -> 1-NN matches -> (pruner) -> robust E -> R, t.

Everything that estimates a pose (the CLI, the Python API, batch and evaluation) goes
through :class:`TwoViewEstimator` or :func:`estimate_from_matches`.

Methods: :mod:`vsmatch.methods`. R, t always come from E with the cheirality check (``geometry.pose_from_essential``) over the
inliers. ``PoseResult.scores`` are the network's per-match probabilities for vsformer
methods; classic methods have no score and report their inlier mask as 1.0 / 0.0.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from vsmatch import confidence, robust, runtime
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
from vsmatch.geometry import pose_from_essential
from vsmatch.methods import (
    CLASSIC_METHODS,
    DEFAULT_METHOD,
    LOWE_RATIO,
    METHODS,
    REFEREES,
    is_vsformer,
    parse_method,
)
from vsmatch.result import PoseResult
from vsmatch.side import side_array
from vsmatch.threads import fixed_opencv_threads

#: The flow, and the method grammar and result type it re-exports (``vsmatch.methods``,
#: ``vsmatch.result``).
__all__ = ["CLASSIC_METHODS", "DEFAULT_METHOD", "LOWE_RATIO", "METHODS", "MIN_MATCHES", "PoseResult",
           "TwoViewEstimator", "check_baseline", "default_pruner", "estimate_from_matches", "estimate_pose",
           "estimate_with_guesses", "is_vsformer", "parse_method"]

MIN_MATCHES = 8
# Identical images: nearly every NN match maps a keypoint onto itself.
_STATIC_PX = 0.5
_STATIC_FRACTION = 0.8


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
                   onnx: str | None = None, precision: str = "auto", threads: int | None = None):
    """One pruner per configuration per process (loading weights is not free).
    precision: "auto", "fp32" or "bf16" (``vsmatch.runtime.precision``); threads: onnxruntime's
    (``vsmatch.runtime.get_pruner``)."""
    key = (backend, str(weights), device, onnx, precision, threads)
    if key not in _PRUNERS:
        _PRUNERS[key] = runtime.get_pruner(backend=backend, weights=weights, device=device, onnx=onnx,
                                           precision=precision, threads=threads)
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


def _check_matches(mi: np.ndarray) -> None:
    """TooFewMatchesError unless the (M, 2) matches use at least MIN_MATCHES keypoints of each
    image: M nearest-neighbour matches that land on fewer distinct keypoints (a tiny or nearly
    blank image) constrain E no more than those few points do, and an estimator would still
    "succeed" on them with a meaningless pose."""
    M = len(mi)
    if M < MIN_MATCHES:
        raise TooFewMatchesError(f"only {M} matches; at least {MIN_MATCHES} are needed")
    for which in (0, 1):
        distinct = len(np.unique(mi[:, which]))
        if distinct < MIN_MATCHES:
            raise TooFewMatchesError(
                f"the {M} matches use only {distinct} distinct keypoints of image {which + 1}; "
                f"at least {MIN_MATCHES} are needed"
            )


@dataclass
class _Estimate:
    """What a method's stages give for M matches: E (None: no solution), the inliers (M,) bool,
    the candidates the robust stage saw (M,) bool, and for the network its scores (M,) and
    squared epipolar distances (M,) under its own E."""

    E: np.ndarray | None
    inliers: np.ndarray
    candidates: np.ndarray
    scores: np.ndarray | None = None
    epi: np.ndarray | None = None


def _mask(M: int, idx: np.ndarray) -> np.ndarray:
    m = np.zeros(M, bool)
    m[idx] = True
    return m


def _classic(p0, p1, cam0, cam1, rob, kw, timings) -> _Estimate:
    """A classic estimator on all M matches."""
    with _Timer(timings, "robust"):
        E, inliers = robust.estimate_essential(p0, p1, cam0, cam1, rob, **kw)
    return _Estimate(E, inliers, np.ones(len(p0), bool))


def _on_subset(idx, p0, p1, cam0, cam1, rob, kw, timings) -> tuple[np.ndarray | None, np.ndarray]:
    """The robust estimator on the matches ``idx`` -> (E, inliers (M,) bool)."""
    with _Timer(timings, "robust"):
        E, m = robust.estimate_essential(p0[idx], p1[idx], cam0, cam1, rob, **kw)
    return E, _mask(len(p0), idx[m])


def _ratio(p0, p1, matches, cam0, cam1, rob, ratio, kw, timings) -> _Estimate:
    """Lowe's ratio test, then the robust estimator on the survivors in increasing ratio."""
    r = np.asarray(matches.ratios, np.float64).reshape(len(p0))
    idx = np.flatnonzero(r < ratio)
    idx = idx[np.argsort(r[idx], kind="stable")]
    if len(idx) < MIN_MATCHES:
        raise TooFewMatchesError(
            f"only {len(idx)} matches pass the ratio test; at least {MIN_MATCHES} are needed"
        )
    E, inliers = _on_subset(idx, p0, p1, cam0, cam1, rob, kw, timings)
    return _Estimate(E, inliers, _mask(len(p0), idx))


def _network(p0, p1, x0n, x1n, matches, cam0, cam1, model_imgs, pruner, rob, kw, timings) -> _Estimate:
    """The network scores every match and keeps some; its own E (rob None: inliers under the
    threshold), or the robust estimator on what it kept."""
    M = len(p0)
    xn = np.concatenate([x0n, x1n], axis=1).astype(np.float32)
    names = getattr(pruner, "side_inputs", ())
    side = side_array(names, matches.ratios, matches.mutual, M)
    with _Timer(timings, "prune"):
        out = pruner(xn, *model_imgs, side=side) if names else pruner(xn, *model_imgs)
    scores = np.asarray(out.scores, np.float32).reshape(M)
    epi = np.asarray(out.epi, np.float64).reshape(M)
    kept = np.asarray(out.kept, np.int64).reshape(-1)
    if rob is None:
        thr_n = float(kw["threshold"]) / robust.mean_focal(cam0, cam1)
        E = np.asarray(out.E, np.float64).reshape(3, 3)
        return _Estimate(E, epi < thr_n**2, _mask(M, kept), scores, epi)
    # In input order, not the network's: kept sets equal up to the order of exact score ties
    # (duplicate SIFT keypoints; onnxruntime and PyTorch break ties differently) then give the
    # robust stage the same input.
    idx = np.sort(kept)
    if len(idx) < robust.MIN_POINTS:
        raise TooFewMatchesError(f"the network kept only {len(idx)} matches")
    E, inliers = _on_subset(idx, p0, p1, cam0, cam1, rob, kw, timings)
    return _Estimate(E, inliers, _mask(M, kept), scores, epi)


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
    if method in REFEREES:
        return confidence.referee(method, REFEREES[method], lambda m: estimate_from_matches(
            kpts0, kpts1, matches, cam0, cam1, model_img0, model_img1, m, pruner, threshold,
            prob, max_iters, ratio, timings))
    mi = np.asarray(matches.matches, np.int64).reshape(-1, 2)
    _check_matches(mi)
    M = len(mi)
    k0 = np.asarray(kpts0, np.float32).reshape(-1, 2)
    k1 = np.asarray(kpts1, np.float32).reshape(-1, 2)
    p0 = k0[mi[:, 0]].astype(np.float64)
    p1 = k1[mi[:, 1]].astype(np.float64)
    check_baseline(p0, p1)
    with _Timer(timings, "normalize"):
        x0n = normalize_points(p0, cam0)
        x1n = normalize_points(p1, cam1)

    kw = dict(threshold=threshold, prob=prob, max_iters=max_iters)
    if prefix == "vsformer":
        if model_img0 is None or model_img1 is None:
            raise VsmatchError(f"method {method} needs both images (the network's visual input)")
        pruner = default_pruner() if pruner is None else pruner
        est = _network(p0, p1, x0n, x1n, matches, cam0, cam1, (model_img0, model_img1),
                       pruner, rob, kw, timings)
    elif prefix == "ratio":
        est = _ratio(p0, p1, matches, cam0, cam1, rob, ratio, kw, timings)
    else:
        est = _classic(p0, p1, cam0, cam1, rob, kw, timings)
    if est.E is None:
        raise EstimationError(f"{method} found no essential matrix for this pair")

    with _Timer(timings, "pose"):
        vote = est.inliers
        if vote.sum() < robust.MIN_POINTS and est.epi is not None:
            # Too few under the threshold: let the most epipolar-consistent tenth vote.
            vote = _mask(M, np.argsort(est.epi)[: max(robust.MIN_POINTS, M // 10)])
        R, t, _ = pose_from_essential(est.E, x0n, x1n, mask=vote)
    with _Timer(timings, "confidence"):
        alt = confidence.alternative_pose(p0, p1, x0n, x1n, matches.ratios, matches.mutual,
                                          cam0, cam1, prefix, threshold)
        stats = confidence.statistics(
            p0, p1, x0n, x1n, R, t, est.E, est.inliers, est.candidates, est.scores,
            matches.ratios, matches.mutual, robust.mean_focal(cam0, cam1), threshold, prefix,
            rob, alt)
    scores = est.inliers.astype(np.float32) if est.scores is None else est.scores
    res = PoseResult(
        R=R, t=t, E=np.asarray(est.E, np.float64).reshape(3, 3), inliers=est.inliers, scores=scores,
        keypoints1=k0, keypoints2=k1, matches=mi, method=method, threshold=float(threshold),
        timings=timings, ratios=np.asarray(matches.ratios, np.float32),
        mutual=np.asarray(matches.mutual, bool), K1=cam0.K.copy(), K2=cam1.K.copy(),
        candidates=est.candidates, confidence_stats=stats,
        weights_sha256=getattr(pruner, "weights_sha256", None) if prefix == "vsformer" else None,
    )
    res.update_confidence()
    return res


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
    name = str(method).strip().lower()
    if name in REFEREES:  # each hypothesis self-calibrates on its own
        return confidence.referee(name, REFEREES[name], lambda m: estimate_with_guesses(
            kpts0, kpts1, matches, guess0, guess1, model_img0, model_img1, m, pruner,
            threshold, prob, max_iters, timings))
    kw = dict(model_img0=model_img0, model_img1=model_img1, method=method, pruner=pruner,
              threshold=threshold, prob=prob, max_iters=max_iters, timings=timings)
    res = estimate_from_matches(kpts0, kpts1, matches, guess0.camera, guess1.camera, **kw)
    warnings = [w for w in (guess0.warning, guess1.warning) if w]
    sources = [guess0.source, guess1.source]
    free, bounded = unknown_focals(guess0, guess1)
    spread = None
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
                sources, spread = list(fit.sources), fit.spread
            except EstimationError as exc:
                warnings.append(f"the estimated focal length gave no pose ({exc}); using "
                                + ("the prior" if any(free) else "EXIF as it is"))
    res.K1_source, res.K2_source = sources
    res.warnings = warnings
    res.focal_spread = spread
    res.update_confidence()
    return res


def _focal_votes(res: PoseResult, matches: Matches, method: str, prior: bool) -> np.ndarray:
    """The matches (M,) bool of a first pass that the focal length is estimated from."""
    prefix, _ = parse_method(method)
    if prefix and res.candidates is not None:
        return res.candidates  # the network's kept set, the ratio test's survivors
    if not prior:
        # Under EXIF's K (about 1 % off) the inliers are not biased, and they gave the better
        # poses of the two sets (docs/intrinsics.md).
        return res.inliers
    # A classic method on all NN matches: its inliers under the prior K are biased towards that
    # K, so the focal length comes from the ratio test's survivors, which gave the smaller focal
    # errors (docs/intrinsics.md).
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
        time of both images together ("features"). An error of the first image is raised
        before one of the second.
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

    def estimate(self, img1: Any, img2: Any, K1: CameraLike | None = None,
                 K2: CameraLike | None = None, method: str | None = None,
                 use_exif: bool = True) -> PoseResult:
        """Pose of image 2 relative to image 1 (x2 = R x1 + t), as OpenCV's points1, points2.

        K1/K2: intrinsics of image 1 and image 2 (K2 defaults to K1). Without K1 (and K2) an
        image's K comes from its EXIF (``use_exif``), else its focal length is estimated from
        the pair (:func:`estimate_with_guesses`); ``PoseResult.K1_source``/``K2_source`` say which.
        """
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        img0, img1 = img1, img2  # internally the two images are 0 and 1, as their arrays
        cam0 = as_camera(K1) if K1 is not None else None
        cam1 = as_camera(K2) if K2 is not None else cam0
        method = self.method if method is None else method
        # The first pair loads the network beside SIFT (given a second CPU): importing torch and
        # reading the weights is mostly Python and SIFT releases the GIL, so the two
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
                _check_size(cam0, f0.image_size, 1)
            if cam1 is not None:
                _check_size(cam1, f1.image_size, 2)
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
        res.image_size1, res.image_size2 = f0.image_size, f1.image_size
        timings["total"] = time.perf_counter() - t_start
        return res

    def estimate_points(self, points1: np.ndarray, points2: np.ndarray, K1: CameraLike,
                        K2: CameraLike | None = None, img1: Any = None, img2: Any = None,
                        method: str | None = None, ratios: np.ndarray | None = None,
                        mutual: np.ndarray | None = None) -> PoseResult:
        """Pose from given pixel correspondences (N, 2) + (N, 2), image 1 to image 2 (K2 defaults to K1).

        What each method needs besides the points: ``ratio+X`` the ``ratios`` (N,) (Lowe's
        d1/d2 of each match's two nearest descriptor distances); vsformer methods both images
        (the network's visual input) and whatever side inputs the weights read (the shipped
        weights: ``ratios`` and ``mutual`` (N,) bool, the match is also the nearest neighbour
        from image 2 to image 1). A missing one is an InputError that says what to pass.
        """
        a = np.asarray(points1, np.float64).reshape(-1, 2)
        b = np.asarray(points2, np.float64).reshape(-1, 2)
        if len(a) != len(b):
            raise VsmatchError(f"points1 and points2 differ in length: {len(a)} vs {len(b)}")
        cam0 = as_camera(K1)
        cam1 = as_camera(K2) if K2 is not None else cam0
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
            if img1 is None or img2 is None:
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
            m0 = self.features(img1).model_image
            m1 = self.features(img2).model_image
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
    """which: 1 or 2, as the user names the images."""
    if cam.width and cam.height and (cam.width, cam.height) != tuple(size):
        raise IntrinsicsError(
            f"intrinsics of image {which} are for {cam.width}x{cam.height}, "
            f"but the image is {size[0]}x{size[1]}"
        )


def estimate_pose(img1: Any, img2: Any, K1: CameraLike | None = None,
                  K2: CameraLike | None = None, method: str = DEFAULT_METHOD,
                  **kwargs: Any) -> PoseResult:
    """The whole flow for one pair: ``TwoViewEstimator(method, **kwargs).estimate(...)``; the
    pose of image 2 relative to image 1 (x2 = R x1 + t). K2 defaults to K1; without K1 the
    intrinsics come from EXIF or the pair itself (see ``TwoViewEstimator.estimate``).
    """
    return TwoViewEstimator(method=method, **kwargs).estimate(img1, img2, K1, K2)
