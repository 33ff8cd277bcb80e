"""``vsmatch batch`` without intrinsics: EXIF per image, else one focal length per camera
estimated from the pairs (``vsmatch.batch.selfcal``), on real strecha castle-P19 photos."""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import run_cli
from exif_writer import jpeg_with_exif
from vsmatch.batch import BatchPair, run_batch
from vsmatch.batch.cameras import ImageInfo
from vsmatch.batch.selfcal import calibration_pairs, combine_focals, group_key

SMALL = (768, 512)  # half of the shared 1536x1024: the GT focal halves too
N_IMAGES = 6


def _gt_focal(shared_data: Path) -> float:
    """castle-P19's focal length (all its images share one camera) at SMALL."""
    line = next(ln for ln in (shared_data / "strecha" / "pairs_gt.txt").read_text().splitlines()
                if ln.startswith("castle-P19/"))
    v = [float(x) for x in line.split()[4:13]]
    return (v[0] + v[4]) / 2 * SMALL[0] / 1536


@pytest.fixture(scope="module")
def castle(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """(folder of N_IMAGES castle-P19 JPEGs at SMALL without EXIF, the true focal there)."""
    folder = tmp_path_factory.mktemp("castle") / "images"
    folder.mkdir()
    src = sorted((shared_data / "strecha" / "castle-P19" / "images").glob("*.jpg"))[:N_IMAGES]
    for s in src:
        img = cv2.resize(cv2.imread(str(s)), SMALL, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / s.name), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return folder, _gt_focal(shared_data)


def _pairs(out: Path) -> dict[str, dict]:
    res = {}
    for f in sorted((out / "pairs").glob("*_matches.npz")):
        with np.load(f) as z:
            res[f.name] = {k: z[k] for k in ("K0", "K1", "K0_source", "K1_source", "R", "t")}
    return res


def test_calibration_pairs_stay_inside_a_camera_and_spread_over_the_run() -> None:
    cam_a = ImageInfo((640, 480), None, "Canon A")
    cam_b = ImageInfo((640, 480), None, "Canon B")
    assert group_key(cam_a) != group_key(cam_b)  # same size, other camera: other focal
    group_of = {f"a{i}": group_key(cam_a) for i in range(30)} | {"b0": group_key(cam_b),
                                                                 "e0": None}
    pairs = [BatchPair(i, f"a{i}", f"a{i + 1}", f"s{i}") for i in range(29)]
    pairs += [BatchPair(29, "a0", "b0", "x"), BatchPair(30, "b0", "e0", "y")]
    chosen = calibration_pairs(pairs, group_of, [group_key(cam_a), group_key(cam_b)], limit=5)
    a = [p.index for p in chosen[group_key(cam_a)]]
    assert a == [0, 7, 14, 21, 28]  # 5 of the 29 pairs inside camera A, first to last
    # camera B has no pair inside itself: it is calibrated against the EXIF image, not camera A
    assert [p.index for p in chosen[group_key(cam_b)]] == [30]
    assert combine_focals([700.0, 720.0, None, float("nan"), 690.0]) == pytest.approx(
        (700.0, 10 / 700))
    assert combine_focals([None]) is None


def test_batch_without_K_estimates_one_focal_per_camera_and_resumes(castle, tmp_path) -> None:
    folder, f_gt = castle
    out = tmp_path / "out"
    rep = run_batch(folder, out, pairing="sequential:1")
    assert rep.num_failed == 0 and rep.num_ok == N_IMAGES - 1
    cams = json.loads((out / "cameras.json").read_text())
    (g, group), = cams["groups"].items()
    assert group["source"] == "estimated" and group["pairs_used"] == N_IMAGES - 1
    assert abs(group["focal"] / f_gt - 1) < 0.03, (group["focal"], f_gt)
    res = _pairs(out)
    assert len(res) == N_IMAGES - 1
    for r in res.values():  # every pair ran calibrated with the one shared camera
        assert str(r["K0_source"]) == str(r["K1_source"]) == "estimated"
        assert r["K0"][0, 0] == pytest.approx(group["focal"]) and np.array_equal(r["K0"], r["K1"])
        assert r["K0"][0, 2] == pytest.approx((SMALL[0] - 1) / 2)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["intrinsics"]["groups"][g]["focal"] == pytest.approx(group["focal"])

    # A rerun redoes nothing: the cameras still hold for the images.
    again = run_batch(folder, out, pairing="sequential:1")
    assert again.resumed == N_IMAGES - 1 and again.computed == 0
    # An image that changed: its camera is calibrated again, and the pairs redone only when
    # their cameras changed (here the estimate is the same up to rounding: same content).
    img = folder / "0002.jpg"
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = run_batch(folder, out, pairing="sequential:1")
    assert third.computed >= 2  # the two pairs of the touched image at least
    assert third.num_failed == 0


def test_batch_uses_exif_per_image_and_calibrates_only_the_rest(castle, tmp_path) -> None:
    """EXIF on half the images (35 mm equivalent from the true focal, whole millimetres):
    those use it as it is; the others form one camera whose focal is estimated."""
    folder, f_gt = castle
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    f35 = round(f_gt / max(SMALL) * 36)
    names = sorted(p.name for p in folder.glob("*.jpg"))
    for i, n in enumerate(names):
        data = (folder / n).read_bytes()
        if i % 2 == 0:
            data = jpeg_with_exif(data, focal_35mm=f35, make="Test", model="Cam")
        (mixed / n).write_bytes(data)
    out = tmp_path / "out"
    rep = run_batch(mixed, out, pairing="sequential:1")
    assert rep.num_failed == 0
    cams = json.loads((out / "cameras.json").read_text())
    for i, n in enumerate(names):
        e = cams["images"][n]
        assert e["source"] == ("exif" if i % 2 == 0 else "estimated"), (n, e)
        if i % 2 == 0:
            assert e["K"][0][0] == pytest.approx(f35 / 36 * max(SMALL))
    (group,) = cams["groups"].values()  # the EXIF-less images: one camera, against EXIF images
    assert abs(group["focal"] / f_gt - 1) < 0.05
    for r in _pairs(out).values():
        assert {str(r["K0_source"]), str(r["K1_source"])} == {"exif", "estimated"}


def test_cli_batch_without_K_reports_the_cameras(castle, tmp_path) -> None:
    folder, f_gt = castle
    bad = tmp_path / "bad"
    bad.mkdir()
    for n in sorted(p.name for p in folder.glob("*.jpg"))[:3]:
        (bad / n).write_bytes((folder / n).read_bytes())
    (bad / "0001.jpg").write_bytes(b"not an image")  # the middle one: both its pairs fail
    (bad / "0003.jpg").write_bytes((folder / "0003.jpg").read_bytes())
    r = run_cli("batch", str(bad), "--out", str(tmp_path / "o"), "--pairing", "exhaustive")
    assert r.returncode == 4, r.stderr  # some pairs failed: the documented exit code
    cams = json.loads((tmp_path / "o" / "cameras.json").read_text())
    assert "cannot decode" in cams["images"]["0001.jpg"]["failed"]
    (group,) = cams["groups"].values()
    # three pairs of 768x512 images only: a coarse estimate (5.7 % off when written)
    assert group["source"] == "estimated" and abs(group["focal"] / f_gt - 1) < 0.1
    assert group["pairs_used"] == 3  # the pairs with the bad image are not among those tried
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["num_ok"] == 3 and summary["num_failed"] == 3
    assert "Traceback" not in r.stderr
    # The run's summary says the estimated focal length and how sure it is.
    (name,) = cams["groups"]
    out = " ".join(r.stdout.split())
    assert "no intrinsics given: cameras calibrated from the pairs" in out, r.stdout
    assert (f"camera {name}, 3 image(s): focal {group['focal']:.1f} px estimated from 3 of 3 pairs "
            f"(median, spread {100 * group['spread']:.1f} %)") in out, r.stdout


def test_summary_names_a_prior_and_exif_images() -> None:
    from vsmatch.batch.summary import camera_lines

    cams = {"exif_images": 4, "groups": {"640x480 (no EXIF camera)": {
        "images": 2, "focal": 768.0, "source": "prior", "spread": None, "pairs_tried": 1,
        "pairs_used": 0, "warning": "focal length of camera X not recoverable: forward motion"}}}
    lines = camera_lines(cams)
    assert lines[0].startswith("camera 640x480 (no EXIF camera), 2 image(s): focal 768.0 px is "
                               "COLMAP's prior") and "forward motion" in lines[0]
    assert lines[1] == "4 image(s) with the focal length of their EXIF"
    assert camera_lines(None) == []
