"""``vsmatch batch``: pairing, result files, planted bad inputs, intrinsics sources, errors.

The folders are built in tmp_path from downscaled copies of ../shared/data images (KITTI at
620x188, fox at 270x480), so a run takes seconds.
"""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import read_gt_pair, run_cli
from vsmatch.batch import (
    list_images,
    make_pairs,
    parse_pairing,
    result_stems,
    run_batch,
    superglue_matches,
)
from vsmatch.cli import main
from vsmatch.errors import InputError

KITTI = "kitti/seq01_frames000-050/image_l"
KITTI_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
SMALL = (620, 188)  # KITTI 1241x376 halved


def scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy), with OpenCV's pixel-centre convention."""
    S = K.copy()
    S[0, 0], S[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    S[0, 2], S[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    return S


def write_K(path: Path, K: np.ndarray) -> Path:
    path.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in K))
    return path


def kitti_folder(shared_data: Path, dest: Path, n: int, step: int = 1, names: str = "{i:02d}_good.png"
                 ) -> tuple[list[Path], Path]:
    """``n`` KITTI frames (every ``step``-th) at 620x188 in ``dest`` and their K file."""
    src = sorted((shared_data / KITTI).glob("*.png"))[: n * step: step]
    assert len(src) == n, f"expected {n} KITTI frames in {shared_data / KITTI}"
    dest.mkdir(parents=True, exist_ok=True)
    out = []
    for k, s in enumerate(src):
        img = cv2.imread(str(s))
        p = dest / names.format(i=2 * k)
        cv2.imwrite(str(p), cv2.resize(img, SMALL, interpolation=cv2.INTER_AREA))
        out.append(p)
    sx, sy = SMALL[0] / 1241, SMALL[1] / 376
    return out, write_K(dest.parent / "K.txt", scaled_K(KITTI_K, sx, sy))


# The planted folder: good frames 00, 02, ..., 10 with bad files between them (natural order).
UNREADABLE = {"05_empty.jpg": "image file is empty", "07_text.jpg": "cannot decode image",
              "11_trunc.jpg": "truncated JPEG"}


def planted_folder(shared_data: Path, tmp_path: Path) -> tuple[Path, Path]:
    folder = tmp_path / "images"
    good, K = kitti_folder(shared_data, folder, 6)
    shutil.copy(folder / "02_good.png", folder / "02_same.png")  # two identical images
    cv2.imwrite(str(folder / "03_black.png"), np.zeros((SMALL[1], SMALL[0], 3), np.uint8))
    (folder / "05_empty.jpg").write_bytes(b"")
    (folder / "07_text.jpg").write_text("this is not an image\n")
    tiny = cv2.resize(cv2.imread(str(good[0])), (16, 16), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(folder / "09_tiny.png"), tiny)
    ok, buf = cv2.imencode(".jpg", cv2.imread(str(good[1])))
    (folder / "11_trunc.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    (folder / "notes.txt").write_text("not an image extension: ignored\n")
    return folder, K


def expected_outcome(a: str, b: str) -> tuple[str, str | None]:
    """(status, reason fragment) for a pair of the planted folder."""
    for n in (a, b):
        if n in UNREADABLE:
            return "failed", UNREADABLE[n]
    if "03_black.png" in (a, b):
        return "failed", "only 0 matches"
    if "09_tiny.png" in (a, b):
        return "failed", "at least 8 are needed"
    if {a, b} == {"02_good.png", "02_same.png"}:
        return "failed", "no baseline"
    return "ok", None


# ----------------------------------------------------------------------------- units


def test_pairing_rules() -> None:
    names = ["a", "b", "c", "d"]
    assert make_pairs(names, "sequential:1") == [("a", "b"), ("b", "c"), ("c", "d")]
    assert make_pairs(names, "sequential:2") == [("a", "b"), ("a", "c"), ("b", "c"), ("b", "d"),
                                                  ("c", "d")]
    assert make_pairs(names, "exhaustive") == [("a", "b"), ("a", "c"), ("a", "d"), ("b", "c"),
                                               ("b", "d"), ("c", "d")]
    assert parse_pairing("sequential") == ("sequential", 1)
    for bad in ("sequential:0", "sequential:x", "random", ""):
        with pytest.raises(InputError):
            parse_pairing(bad)


def test_list_images_natural_order_and_filter(tmp_path: Path) -> None:
    for n in ("img10.png", "img2.JPG", "img1.png", ".hidden.png", "notes.txt", "x.tiff"):
        (tmp_path / n).write_bytes(b"x")
    (tmp_path / "sub.png").mkdir()
    assert list_images(tmp_path) == ["img1.png", "img2.JPG", "img10.png", "x.tiff"]


def test_result_stems_are_unique() -> None:
    pairs = [("a/x.jpg", "b.jpg"), ("a-x.png", "b.png"), ("c.jpg", "d.jpg"), ("C.jpg", "d.jpg")]
    stems = result_stems(pairs)
    assert len({s.lower() for s in stems}) == len(pairs)
    assert stems[0].startswith("a-x_b_") and stems[2].startswith("c_d")
    assert result_stems([("dir/0001.jpg", "dir/0002.jpg")]) == ["dir-0001_dir-0002"]


def test_superglue_matches_convention() -> None:
    nn = np.array([[0, 5], [1, 3], [2, 3], [3, 0]])
    inl = np.array([True, False, True, False])
    scores = np.array([0.9, 0.8, 0.7, 0.1], np.float32)
    m, conf = superglue_matches(nn, inl, scores, n0=5)
    assert m.tolist() == [5, -1, 3, -1, -1] and m.dtype == np.int64
    assert conf.tolist() == pytest.approx([0.9, 0.0, 0.7, 0.0, 0.0]) and conf.dtype == np.float32


# ----------------------------------------------------------------------------- end to end


def check_result_file(path: Path) -> None:
    """SuperGlue's per-keypoint convention and our extra keys agree with each other."""
    with np.load(path) as z:
        k0, k1, m, conf = z["keypoints0"], z["keypoints1"], z["matches"], z["match_confidence"]
        assert k0.ndim == 2 and k0.shape[1] == 2 and k0.dtype == np.float32
        assert m.shape == conf.shape == (len(k0),) and m.dtype == np.int64
        assert m.min() >= -1 and m.max() < len(k1)
        assert np.all(conf[m == -1] == 0) and np.all(conf[m > -1] > 0)
        nn, inl = z["nn_matches"], z["inliers"]
        assert inl.shape == (len(nn),) and int(inl.sum()) == int(z["num_inliers"]) == int((m > -1).sum())
        assert np.array_equal(m[nn[inl, 0]], nn[inl, 1])
        R, t, E = z["R"], z["t"], z["E"]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.norm(t) - 1) < 1e-6
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        Et = tx @ R
        cos = abs(np.sum(Et * E)) / (np.linalg.norm(Et) * np.linalg.norm(E))
        assert cos > 0.99  # E = [t]x R up to scale and sign


def test_planted_bad_files(shared_data: Path, tmp_path: Path) -> None:
    folder, K = planted_folder(shared_data, tmp_path)
    out = tmp_path / "out"
    r = run_cli("batch", folder, "--out", out, "--K", K, "--pairing", "sequential:2")
    assert r.returncode == 4, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    assert r.stderr.strip().splitlines()[-1].startswith("error: ") and "pairs failed" in r.stderr
    assert "pairs" in r.stderr and "/s" in r.stderr  # the progress bar with its rate

    names = list_images(folder)
    assert "notes.txt" not in names and len(names) == 12
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [(x["image0"], x["image1"]) for x in rows] == make_pairs(names, "sequential:2")
    doc = json.loads((out / "summary.json").read_text())
    assert doc["num_pairs"] == len(rows) == 21
    n_ok = 0
    for x in rows:
        status, fragment = expected_outcome(x["image0"], x["image1"])
        assert x["status"] == status, x
        result = out / x["result"]
        assert result.is_file(), x
        if status == "ok":
            n_ok += 1
            assert int(x["num_inliers"]) >= 30 and int(x["num_matches"]) >= int(x["num_inliers"]), x
            assert x["reason"] == "" and result.name.endswith("_matches.npz")
            check_result_file(result)
        else:
            assert fragment in x["reason"], x
            assert "Traceback" not in x["reason"] and "\n" not in x["reason"]
            assert json.loads(result.read_text())["reason"] == x["reason"]
    assert n_ok == doc["num_ok"] == 6  # 00-02, 00-02same, 02same-04, 04-06, 06-08, 08-10
    assert doc["num_failed"] == 15 and f"{doc['num_failed']} of 21 pairs failed" in r.stderr
    # Each unreadable file is listed once, with its reason, whatever the number of its pairs.
    assert set(doc["failed_images"]) == set(UNREADABLE)
    for name, fragment in UNREADABLE.items():
        assert fragment in doc["failed_images"][name]
    # The table on stdout names the failures.
    assert "15 failed" in r.stdout and "truncated JPEG" in r.stdout

    # A rerun computes nothing and reports the same.
    r2 = run_cli("batch", folder, "--out", out, "--K", K, "--pairing", "sequential:2", "-q")
    assert r2.returncode == 4 and r2.stdout == "" and "Traceback" not in r2.stderr
    doc2 = json.loads((out / "summary.json").read_text())
    assert doc2["computed"] == 0 and doc2["resumed"] == 21
    strip = [{k: v for k, v in p.items() if k != "resumed"} for p in doc["pairs"]]
    assert [{k: v for k, v in p.items() if k != "resumed"} for p in doc2["pairs"]] == strip

    # Fixing a bad image retries exactly its pairs.
    shutil.copy(folder / "06_good.png", folder / "07_text.jpg")  # now a PNG under a .jpg name
    report = run_batch(folder, out, k_file=K, pairing="sequential:2")
    again = {(x["image0"], x["image1"]) for x in report.records if not x["resumed"]}
    assert again == {p for p in make_pairs(names, "sequential:2") if "07_text.jpg" in p}
    assert "07_text.jpg" not in report.failed_images


def test_pairs_file_with_intrinsics_matches_ground_truth(shared_data: Path, tmp_path: Path) -> None:
    from vsmatch.geometry import rotation_error_deg, translation_error_deg

    root = shared_data / "kitti"
    lines = [ln for ln in (root / "pairs_gt.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")][:3]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("# three KITTI pairs with K and T\n" + "\n".join(lines + lines[:1]) + "\n")
    out = tmp_path / "out"
    report = run_batch(pairs, out, root=root)  # K from the pairs file; a repeated line is dropped
    assert len(report.records) == 3 and report.num_failed == 0
    doc = json.loads((out / "summary.json").read_text())
    assert doc["source"]["duplicates_dropped"] == 1
    for i, rec in enumerate(report.records):
        g = read_gt_pair(root, i)
        with np.load(out / rec["result"]) as z:
            assert np.array_equal(z["K0"], g["K0"]) and str(z["image0"]) == lines[i].split()[0]
            err = max(rotation_error_deg(z["R"], g["T"][:3, :3]),
                      translation_error_deg(z["t"], g["T"][:3, 3]))
        assert err < 5.0, (rec, err)


def test_cameras_per_image_with_distortion(shared_data: Path, tmp_path: Path) -> None:
    """--cameras in ../shared/data's per-image format, on downscaled fox images (distorted)."""
    fox = shared_data / "fox_pseudo_gt"
    text = (fox / "cameras.txt").read_text().splitlines()
    header = [ln for ln in text if ln.startswith("#")]
    rows = [ln.split() for ln in text if ln.strip() and not ln.startswith("#")][:3]
    folder = tmp_path / "images"
    folder.mkdir()
    table = list(header)
    for tok in rows:
        img = cv2.imread(str(fox / tok[0]))
        small = cv2.resize(img, (270, 480), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / Path(tok[0]).name), small)
        K = scaled_K(np.array([[float(tok[3]), 0, float(tok[5])], [0, float(tok[4]), float(tok[6])],
                               [0, 0, 1]]), 0.25, 0.25)
        intr = " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        table.append(f"{tok[0]} 270 480 {intr} " + " ".join(tok[7:]))
    cams = tmp_path / "cameras.txt"
    cams.write_text("\n".join(table) + "\n")
    shutil.copy(folder / Path(rows[0][0]).name, folder / "zz_unknown.jpg")  # not in the table
    out = tmp_path / "out"
    report = run_batch(folder, out, cameras=cams, pairing="sequential:1")
    by_pair = {(r["image0"], r["image1"]): r for r in report.records}
    n0, n1, n2 = (Path(t[0]).name for t in rows)
    assert by_pair[(n0, n1)]["status"] == "ok" and by_pair[(n1, n2)]["status"] == "ok"
    assert "no intrinsics for image zz_unknown.jpg" in by_pair[(n2, "zz_unknown.jpg")]["reason"]
    with np.load(out / by_pair[(n0, n1)]["result"]) as z:
        assert z["K0"][0, 0] == pytest.approx(float(rows[0][3]) / 4)
        assert json.loads(str(z["cameras"]))[0][-4:] == pytest.approx([0.0578421, -0.0805099,
                                                                       -0.000980296, 0.00015575])
    # The original cameras.txt is for the full-size images: the size check names the mismatch.
    report2 = run_batch(folder, tmp_path / "out2", cameras=fox / "cameras.txt", pairing="sequential:1")
    assert "are for 1080x1920, but the image is 270x480" in report2.records[0]["reason"]


def test_input_errors_are_one_line(shared_data: Path, tmp_path: Path) -> None:
    folder = tmp_path / "images"
    _, K = kitti_folder(shared_data, folder, 2)
    runner = CliRunner()

    def run(*args: object) -> tuple[int, str]:
        res = runner.invoke(main, ["batch", *map(str, args)])
        assert res.exception is None or isinstance(res.exception, SystemExit), res.exc_info
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
        return res.exit_code, lines[0]

    out = tmp_path / "out"
    assert run(tmp_path / "nope", "--out", out, "--K", K) == (2, f"error: SOURCE not found: {tmp_path / 'nope'}")
    # Without --K the run calibrates itself (test_batch_selfcal); a pairs file that gives K
    # for some pairs only is ambiguous and refused.
    names = sorted(p.name for p in folder.iterdir())
    k9 = " ".join(["500 0 310 0 500 94 0 0 1"] * 2)
    some_K = tmp_path / "some_K.txt"
    some_K.write_text(f"{names[0]} {names[1]} 0 0 {k9} {' '.join(['1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1'])}\n"
                      f"{names[1]} {names[0]}\n")
    code, msg = run(some_K, "--out", out)
    assert code == 2 and "no intrinsics" in msg and "--K" in msg
    code, msg = run(folder, "--out", out, "--K", K, "--cameras", K)
    assert code == 2 and "not both" in msg
    code, msg = run(folder, "--out", out, "--K", K, "--pairing", "sequential:0")
    assert code == 2 and "--pairing" in msg
    code, msg = run(folder, "--out", out, "--K", tmp_path / "missing.txt")
    assert code == 2 and "intrinsics file not found" in msg
    code, msg = run(folder, "--out", out, "--K", K, "--method", "nonsense")
    assert code == 2 and "unknown method" in msg
    code, msg = run(folder, "--out", K, "--K", K)
    assert code == 2 and "not a folder" in msg
    empty = tmp_path / "empty"
    empty.mkdir()
    code, msg = run(empty, "--out", out, "--K", K)
    assert code == 2 and "at least 2 are needed" in msg
    # A rerun into the same OUT with other settings is refused, not mixed.
    assert run_batch(folder, out, k_file=K).num_failed == 0
    code, msg = run(folder, "--out", out, "--K", K, "--method", "ransac")
    from vsmatch.pipeline import DEFAULT_METHOD

    assert code == 2 and "other settings" in msg and f"method={DEFAULT_METHOD!r}" in msg
    # Another run holding OUT's lock.
    import fcntl

    with open(out / ".lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        code, msg = run(folder, "--out", out, "--K", K)
    assert code == 2 and "another vsmatch batch" in msg
    # An OUT the OS cannot create (a file in the way): one line, exit 2.
    code, msg = run(folder, "--out", K / "sub", "--K", K)
    assert code == 2 and "cannot create" in msg


# ----------------------------------------------------------------------------- the fault edits


def test_truncated_jpeg_detection(tmp_path: Path) -> None:
    from vsmatch.errors import ImageError
    from vsmatch.features import _is_truncated_jpeg, load_image

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), (5, 5), 0)
    base = cv2.imencode(".jpg", img)[1].tobytes()
    prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    thumb = cv2.imencode(".jpg", cv2.resize(img, (40, 30)))[1].tobytes()
    # An APP1 segment that carries a whole JPEG (as EXIF thumbnails do), then the main image.
    app1 = b"\xff\xe1" + (len(thumb) + 2 + 6).to_bytes(2, "big") + b"Exif\0\0" + thumb
    with_thumb = base[:2] + app1 + base[2:]

    def check(name: str, data: bytes) -> bool:
        p = tmp_path / name
        p.write_bytes(data)
        return _is_truncated_jpeg(p.read_bytes())

    for name, data in (("base", base), ("prog", prog), ("thumb", with_thumb),
                       ("trailer", base + b"\0" * 100 + b"more data")):
        assert not check(name + ".jpg", data), name
        assert load_image(tmp_path / (name + ".jpg")).shape == (120, 160, 3)
    for cut in (3, 20, len(base) // 2, len(base) - 2):
        assert check("cut.jpg", base[:cut]), cut
    assert check("prog_cut.jpg", prog[: len(prog) * 2 // 3])
    assert check("thumb_cut.jpg", with_thumb[: len(with_thumb) - 50])  # the thumbnail's EOI is no help
    assert not check("png.jpg", cv2.imencode(".png", img)[1].tobytes())  # not a JPEG: decoder decides
    with pytest.raises(ImageError, match="truncated JPEG"):
        load_image(tmp_path / "thumb_cut.jpg")


def test_matches_onto_few_keypoints_are_too_few() -> None:
    from vsmatch.camera import Camera
    from vsmatch.errors import TooFewMatchesError
    from vsmatch.features import Matches
    from vsmatch.pipeline import estimate_from_matches

    rng = np.random.default_rng(1)
    k0 = rng.uniform(0, 600, (200, 2)).astype(np.float32)
    k1 = rng.uniform(0, 600, (3, 2)).astype(np.float32)  # a 16x16 image's few keypoints
    idx = np.stack([np.arange(200), rng.integers(0, 3, 200)], axis=1)
    m = Matches(idx, np.zeros(200, np.float32), np.full(200, 0.5, np.float32), np.zeros(200, bool))
    cam = Camera(np.array([[500.0, 0, 300], [0, 500, 300], [0, 0, 1]]))
    with pytest.raises(TooFewMatchesError, match="only 3 distinct keypoints of image 2"):
        estimate_from_matches(k0, k1, m, cam, cam, method="magsac")


def test_camera_table_formats(tmp_path: Path) -> None:
    from vsmatch.camera import load_camera_table
    from vsmatch.errors import IntrinsicsError

    one = tmp_path / "one" / "cameras.txt"
    one.parent.mkdir()
    one.write_text("# COLMAP\n1 PINHOLE 640 480 500 510 320.5 240.5\n")
    t = load_camera_table(one)
    assert t.get("anything.png").K[0, 2] == 320.0 and t.get("x/y.jpg").width == 640
    many = tmp_path / "many" / "cameras.txt"
    many.parent.mkdir()
    many.write_text("1 PINHOLE 640 480 500 510 320.5 240.5\n2 SIMPLE_RADIAL 800 600 700 400.5 300.5 0.01\n")
    with pytest.raises(IntrinsicsError, match="images.txt"):
        load_camera_table(many)
    (many.parent / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "1 1 0 0 0 0 0 0 2 sub/b.jpg\n"
        "\n"  # no 2-D points: an empty line, which must not shift the records
        "2 1 0 0 0 0 0 0 1 a.jpg\n"
        "10.0 20.0 -1 30.0 40.0 5\n")
    t = load_camera_table(many)
    assert t.get("a.jpg").width == 640 and t.get("sub/b.jpg").width == 800
    assert t.get("b.jpg").dist is not None  # by unique file name
    with pytest.raises(IntrinsicsError, match="no intrinsics for image c.jpg"):
        t.get("c.jpg")
    plain = tmp_path / "K.txt"
    plain.write_text("500 510 320 240\n")
    assert load_camera_table(plain).default.K[1, 1] == 510
    bad = tmp_path / "bad.txt"
    bad.write_text("img.png 640 480 -5 500 320 240\n")
    with pytest.raises(IntrinsicsError, match="img.png"):
        load_camera_table(bad)


def test_cli_maps_os_errors_and_keeps_bugs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    import vsmatch.batch as batch
    from vsmatch.errors import as_known

    assert as_known(ValueError("x")) is None
    err = as_known(OSError(errno.EACCES, "Permission denied", "/x/y.npz"))
    assert str(err) == "Permission denied: /x/y.npz" and err.exit_code == 2

    def disk_full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "f.npz"))

    monkeypatch.setattr(batch, "run_batch", disk_full)
    res = CliRunner().invoke(main, ["batch", str(tmp_path), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and res.stderr.strip() == (
        f"error: No space left on device: {tmp_path / 'out' / 'f.npz'}")

    def bug(*a, **k):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(batch, "run_batch", bug)
    res = CliRunner().invoke(main, ["batch", str(tmp_path), "--out", str(tmp_path / "out")])
    assert isinstance(res.exception, ZeroDivisionError)  # not swallowed into a one-liner
