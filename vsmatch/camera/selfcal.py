"""Self-calibration: the focal length(s) of a pair from its matches, when no file gives them.

* :func:`estimate_focals`: the focal length(s) from matched pixels: PoseLib's
  ``estimate_shared_focal_relative_pose`` when both images come from one camera,
  ``estimate_fundamental`` + ``focals_from_fundamental_iterative`` when they do not, and a 1-D
  search on the essential-matrix constraint when one of the two focal lengths is known. It says
  when the focal length is not recoverable (one plane / pure rotation, a flat cost profile as in
  forward motion or optical axes that meet, an implausible value) instead of returning a number.
* :func:`refit_focals`: the cameras a second, calibrated pass of the pipeline uses, from the
  first pass's guesses (:class:`vsmatch.camera.exif.CameraGuess`) and the matches that voted:
  a prior is replaced by the estimate, an EXIF focal length (rounded to whole millimetres of
  the 35 mm equivalent) is refined within its rounding interval.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import poselib

from vsmatch.camera.exif import PRIOR_FOCAL_FACTOR, CameraGuess, centred_camera
from vsmatch.camera.types import Camera, denormalize_points, make_K, normalize_points
from vsmatch.geometry import pose_from_essential, sampson_sq

# An estimate outside this range is a failed estimate (the solvers return such values on
# degenerate input), not a lens: 0.3 ≈ 11 mm, 6 ≈ 216 mm (35 mm equivalent).
ESTIMATED_FOCAL_RANGE = (0.3, 6.0)


@dataclass
class FocalEstimate:
    """The focal lengths of a pair (pixels; None for an image whose focal was given).

    ok: False when the focal length is not recoverable (``reason`` says why); method:
    'shared_focal', 'fundamental' or 'one_focal'; num_inliers: matches that support it;
    spread: the relative standard deviation of the estimate read off the cost profile,
    log(PROFILE_FACTOR) / sqrt(its smallest rise in chi-square units) (None when not measured).
    """

    focal0: float | None
    focal1: float | None
    ok: bool
    reason: str | None
    method: str
    num_inliers: int = 0
    spread: float | None = None


def _pp(size: tuple[int, int]) -> np.ndarray:
    return np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0], dtype=np.float64)


def _K(f: float, size: tuple[int, int]) -> np.ndarray:
    c = _pp(size)
    return make_K(f, f, c[0], c[1])


def _profile_cost(p0, p1, R, t, f0, f1, size0, size1) -> float:
    """Robust calibrated cost (truncated Sampson, px²) of the matches at focal lengths f0, f1,
    the pose refined for them (PoseLib), starting from R, t."""
    def cam(f, size):
        c = _pp(size)
        return {"model": "SIMPLE_PINHOLE", "width": int(size[0]), "height": int(size[1]),
                "params": [float(f), float(c[0]), float(c[1])]}

    pose = poselib.CameraPose()
    pose.R, pose.t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    pose, _ = poselib.refine_relative_pose(p0, p1, pose, cam(f0, size0), cam(f1, size1),
                                           {"max_iterations": 50})
    tx = np.array([[0, -pose.t[2], pose.t[1]], [pose.t[2], 0, -pose.t[0]], [-pose.t[1], pose.t[0], 0]])
    F = np.linalg.inv(_K(f1, size1)).T @ (tx @ pose.R) @ np.linalg.inv(_K(f0, size0))
    return float(np.sum(sampson_sq(F, p0, p1)))


def _homography_explains(p0, p1, threshold: float) -> bool:
    """True when one homography fits (nearly) every match: one plane, or a pure rotation."""
    if len(p0) < 8:
        return True
    H, mask = cv2.findHomography(p0.astype(np.float64), p1.astype(np.float64), cv2.USAC_MAGSAC,
                                 threshold)
    if H is None or mask is None:
        return False
    return float(mask.mean()) > 0.9


# Profile test: the focal length is "recoverable" when the calibrated cost, the pose refined for
# each focal length, rises clearly when the focal length is off by this factor...
PROFILE_FACTOR = 1.5
# ...by more than this many times the per-match noise (chi-square units: 9 = three sigmas).
PROFILE_MIN_RISE = 9.0


def _check_profile(p0, p1, R, t, f0, f1, size0, size1,
                   unknown: tuple[bool, bool]) -> tuple[str | None, float]:
    """(None when the cost curve has a clear minimum at the estimate, else the reason it is
    flat; the smallest rise of the cost at the scaled focal lengths, chi-square units)."""
    base = _profile_cost(p0, p1, R, t, f0, f1, size0, size1)
    sigma2 = max(base / max(len(p0) - 6, 1), 1e-6)
    scalings = []
    if unknown[0] and unknown[1] and f0 == f1:
        scalings = [(s, s) for s in (1 / PROFILE_FACTOR, PROFILE_FACTOR)]
    else:
        for which in (0, 1):
            if unknown[which]:
                scalings += [((s, 1.0) if which == 0 else (1.0, s))
                             for s in (1 / PROFILE_FACTOR, PROFILE_FACTOR)]
    rises = []
    for s0, s1 in scalings:
        rise = (_profile_cost(p0, p1, R, t, f0 * s0, f1 * s1, size0, size1) - base) / sigma2
        rises.append(rise)
        if rise < PROFILE_MIN_RISE:
            return ("the matches fit a focal length {:.0f}% {} as well (flat cost: forward or "
                    "sideways motion with parallel optical axes, or optical axes that meet)").format(
                        100 * abs(max(s0, s1, 1 / min(s0, s1)) - 1),
                        "larger" if max(s0, s1) > 1 else "smaller"), rise
    return None, min(rises)


def _pose_from_F(F, p0, p1, f0, f1, size0, size1):
    K0, K1 = _K(f0, size0), _K(f1, size1)
    E = K1.T @ F @ K0
    x0 = (p0 - _pp(size0)) / f0
    x1 = (p1 - _pp(size1)) / f1
    R, t, _ = pose_from_essential(E, x0, x1)
    return R, t


def _one_focal(F: np.ndarray, known: float, unknown_index: int, size0, size1) -> float:
    """The unknown focal length given F and the other one: the f whose E = K1ᵀ F K0 has two
    equal singular values (log grid over the plausible range, then golden-section refinement)."""
    m = max(size0[0], size0[1]) if unknown_index == 0 else max(size1[0], size1[1])

    def cost(log_f: float) -> float:
        f = math.exp(log_f)
        f0, f1 = (f, known) if unknown_index == 0 else (known, f)
        s = np.linalg.svd(_K(f1, size1).T @ F @ _K(f0, size0), compute_uv=False)
        return float((s[0] - s[1]) / max(s[0] + s[1], 1e-300))

    grid = np.linspace(math.log(0.1 * m), math.log(20 * m), 300)
    vals = [cost(g) for g in grid]
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(60):
        c, d = b - g * (b - a), a + g * (b - a)
        if cost(c) < cost(d):
            b = d
        else:
            a = c
    return math.exp(0.5 * (a + b))


def estimate_focals(
    p0: np.ndarray,
    p1: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    known0: float | None = None,
    known1: float | None = None,
    shared: bool = False,
    threshold: float = 1.0,
) -> FocalEstimate:
    """Focal lengths (pixels) of the images whose focal is unknown, principal points at the centre.

    p0, p1: (N, 2) matched pixels (the matches the pruning kept, outliers allowed: each solver
    runs PoseLib's LO-RANSAC); size0, size1: (w, h); known0/known1: a focal length that is
    given (None: unknown); shared: both unknown and one camera (same size, same EXIF camera),
    solved with one focal. threshold: inlier threshold in pixels. Never raises for geometry:
    returns ok=False with the reason when the focal length is not recoverable.
    """
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    unknown = (known0 is None, known1 is None)
    method = "shared_focal" if shared and all(unknown) else (
        "fundamental" if all(unknown) else "one_focal")

    def fail(reason: str, n: int = 0) -> FocalEstimate:
        return FocalEstimate(None, None, False, reason, method, n)

    if not any(unknown):
        return FocalEstimate(None, None, True, None, "none", len(p0))
    if shared and size0 != size1:
        raise ValueError("a shared focal length needs two images of the same size")
    need = 7 if method != "shared_focal" else 6
    if len(p0) < 2 * need:
        return fail(f"only {len(p0)} matches to estimate the focal length from")
    ransac = {"max_epipolar_error": float(threshold), "max_iterations": 10000}
    if method == "shared_focal":
        pair, info = poselib.estimate_shared_focal_relative_pose(p0, p1, _pp(size0), ransac, {})
        f = float(pair.camera1.focal())
        f0 = f1 = f
        R, t = np.asarray(pair.pose.R), np.asarray(pair.pose.t)
        inl = np.asarray(info.get("inliers", []), bool)
    else:
        F, info = poselib.estimate_fundamental(p0, p1, ransac, {})
        inl = np.asarray(info.get("inliers", []), bool)
        if len(inl) != len(p0) or inl.sum() < 2 * need:
            return fail("too few matches fit one fundamental matrix", int(inl.sum()))
        if method == "fundamental":
            prior0 = PRIOR_FOCAL_FACTOR * max(size0)
            prior1 = PRIOR_FOCAL_FACTOR * max(size1)
            c0 = {"model": "SIMPLE_PINHOLE", "width": size0[0], "height": size0[1],
                  "params": [prior0, *_pp(size0)]}
            c1 = {"model": "SIMPLE_PINHOLE", "width": size1[0], "height": size1[1],
                  "params": [prior1, *_pp(size1)]}
            cam0, cam1, _ = poselib.focals_from_fundamental_iterative(F, c0, c1)
            f0, f1 = float(cam0.focal()), float(cam1.focal())
        elif known0 is None:
            f1 = float(known1)
            f0 = _one_focal(F, f1, 0, size0, size1)
        else:
            f0 = float(known0)
            f1 = _one_focal(F, f0, 1, size0, size1)
        if not (np.isfinite(f0) and np.isfinite(f1) and f0 > 0 and f1 > 0):
            return fail("the fundamental matrix gives no real focal length", int(inl.sum()))
        R, t = _pose_from_F(F, p0[inl], p1[inl], f0, f1, size0, size1)
    n_inl = int(inl.sum()) if len(inl) == len(p0) else 0
    if n_inl < 2 * need:
        return fail(f"only {n_inl} matches support the focal length estimate", n_inl)
    lo, hi = ESTIMATED_FOCAL_RANGE
    for which, f, size in ((0, f0, size0), (1, f1, size1)):
        if unknown[which] and not (np.isfinite(f) and lo <= f / max(size) <= hi):
            return fail(f"implausible focal length {f:.4g} px for image {which + 1} "
                        f"({f / max(size):.3g} x max(w, h), outside {lo:g}-{hi:g})", n_inl)
    q0, q1 = p0[inl], p1[inl]
    if _homography_explains(q0, q1, threshold):
        return fail("the matches fit one homography (one plane, or a rotation without "
                    "translation): the focal length is not determined", n_inl)
    flat, rise = _check_profile(q0, q1, R, t, f0, f1, size0, size1, unknown)
    if flat is not None:
        return fail(flat, n_inl)
    return FocalEstimate(f0 if unknown[0] else None, f1 if unknown[1] else None, True, None,
                         method, n_inl, spread=math.log(PROFILE_FACTOR) / math.sqrt(max(rise, 1e-12)))


def same_camera(g0: CameraGuess, g1: CameraGuess) -> bool:
    """Both images look like one camera, so one focal length is estimated for both: both
    without a focal length, same size and same EXIF camera (or neither has one); or both from
    EXIF with the same camera, size and K."""
    if g0.size != g1.size or g0.camera_id != g1.camera_id or g0.source != g1.source:
        return False
    if g0.source == "prior":
        return True
    return g0.source == "exif" and np.array_equal(g0.camera.K, g1.camera.K)


def unknown_focals(guess0: CameraGuess, guess1: CameraGuess) -> tuple[list[bool], list[bool]]:
    """(free, bounded) per image: free, a prior the pair replaces; bounded, a rounded EXIF focal
    length the pair refines within its rounding interval -- only when no image of the pair needs
    a prior (a focal length is never moved outside what EXIF says)."""
    guesses = (guess0, guess1)
    free = [g.source == "prior" for g in guesses]
    bounded = [not any(free) and g.source == "exif" and g.focal_tolerance > 0 for g in guesses]
    return free, bounded


@dataclass
class FocalRefit:
    """What a pair says about its focal lengths: ``cameras`` to estimate again with (None: keep
    the first pass) and their ``sources``; ``warning`` when a prior stays; ``spread``: the
    estimate's relative spread (``FocalEstimate.spread``; None when nothing was estimated)."""

    cameras: tuple[Camera, Camera] | None
    sources: tuple[str, str]
    warning: str | None = None
    spread: float | None = None


def _as_centred(pts_px: np.ndarray, cam: Camera, size: tuple[int, int]) -> np.ndarray:
    """(N, 2) pixels of ``cam`` -> the same rays in a distortion-free camera with cam's mean focal
    length and the principal point at the image centre."""
    return denormalize_points(normalize_points(pts_px, cam), centred_camera(cam.mean_focal, size))


def refit_focals(p0: np.ndarray, p1: np.ndarray, guess0: CameraGuess, guess1: CameraGuess,
                 threshold: float = 1.0) -> FocalRefit:
    """The cameras of a second pass from the matched pixels (N, 2) that voted in the first.

    A prior becomes the estimated focal length (source ``estimated``); a bounded EXIF focal
    length is clipped to its rounding interval (source stays ``exif``); a focal length that is
    not recoverable leaves the guesses as they are, with a warning where a prior stays.
    """
    guesses = (guess0, guess1)
    sources = (guess0.source, guess1.source)
    free, bounded = unknown_focals(guess0, guess1)
    unknown = [f or b for f, b in zip(free, bounded)]
    known = [None if u else g.camera.mean_focal for u, g in zip(unknown, guesses)]
    # A known camera enters the solver as an ideal centred one with its mean focal length
    # (its points undistorted and re-projected), which is what estimate_focals assumes.
    pts = [p if known[i] is None else _as_centred(p, guesses[i].camera, guesses[i].size)
           for i, p in enumerate((p0, p1))]
    est = estimate_focals(pts[0], pts[1], guess0.size, guess1.size, known[0], known[1],
                          shared=all(unknown) and same_camera(guess0, guess1), threshold=threshold)
    if not est.ok:
        if not any(free):
            return FocalRefit(None, sources)  # EXIF the pair cannot refine stays as it is
        which = " and ".join(f"image {i + 1}" for i, s in enumerate(sources) if s == "prior")
        return FocalRefit(None, sources, f"focal length of {which} not recoverable from this pair: "
                          f"{est.reason}; using the prior 1.2 x max(w, h) (pass --K for a reliable pose)")
    cams, new_sources = [guess0.camera, guess1.camera], list(sources)
    for i, f in enumerate((est.focal0, est.focal1)):
        if f is None:
            continue
        g = guesses[i]
        if bounded[i]:
            f0 = g.camera.mean_focal
            f = float(np.clip(f, f0 * (1 - g.focal_tolerance), f0 * (1 + g.focal_tolerance)))
        else:
            new_sources[i] = "estimated"
        cams[i] = centred_camera(f, g.size)
    return FocalRefit((cams[0], cams[1]), (new_sources[0], new_sources[1]), spread=est.spread)
