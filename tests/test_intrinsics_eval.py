"""vsmatch eval --intrinsics exif|estimated: the ground-truth K withheld from the estimators."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from exif_writer import jpeg_with_exif
from vsmatch import evaluate as ev
from vsmatch.errors import InputError


def first_pair_folder(shared_data: Path, tmp_path: Path, exif: bool) -> Path:
    """A folder with strecha's first pair (EXIF from the GT focal when ``exif``)."""
    src = shared_data / "strecha"
    line = next(ln for ln in (src / "pairs_gt.txt").read_text().splitlines()
                if ln.strip() and not ln.startswith("#"))
    toks = line.split()
    root = tmp_path / ("exif" if exif else "plain")
    for name, f in ((toks[0], float(toks[4])), (toks[1], float(toks[13]))):
        out = root / name
        out.parent.mkdir(parents=True, exist_ok=True)
        data = (src / name).read_bytes()
        out.write_bytes(jpeg_with_exif(data, round(f / 1536 * 36), "Cam", "A") if exif else data)
    (root / "pairs.txt").write_text(line + "\n")
    return root


def _gt_focal(shared_data: Path) -> float:
    line = next(ln for ln in (shared_data / "strecha" / "pairs_gt.txt").read_text().splitlines()
                if ln.strip() and not ln.startswith("#"))
    return float(line.split()[4])


@pytest.mark.parametrize("mode", ["estimated", "exif"])
def test_eval_without_gt_intrinsics(shared_data: Path, tmp_path: Path, mode: str) -> None:
    root = first_pair_folder(shared_data, tmp_path, exif=(mode == "exif"))
    rep = ev.evaluate_file(root / "pairs.txt", root, ["ratio+poselib"], intrinsics=mode,
                           progress=False)
    out = tmp_path / "report.json"
    ev.write_report(rep, out)
    rep = json.loads(out.read_text())
    assert rep["settings"]["intrinsics"] == mode
    row = rep["pairs"][0]["methods"]["ratio+poselib"]
    expected = "exif" if mode == "exif" else "estimated"
    assert row["K0_source"] == expected and row["K1_source"] == expected
    # EXIF is whole millimetres (about +-1.5 %); the estimate is within 3 % on this pair
    assert row["focal_err0_pct"] < 3.0 and row["err_R"] < 1.0
    if mode == "exif":  # refined by the pair, never outside EXIF's rounding interval
        f_gt = _gt_focal(shared_data)
        f35 = round(f_gt / 1536 * 36)
        f_exif = f35 / 36 * 1536
        assert abs(row["focal0"] - f_exif) <= f_exif * 0.5 / f35 + 1e-9
    s = rep["methods"]["ratio+poselib"]
    assert s["median_focal_err_pct"] == pytest.approx(
        float(np.median([row["focal_err0_pct"], row["focal_err1_pct"]])))
    assert s["focal_fallbacks"] == 0
    back = ev.load_report(out)
    assert math.isfinite(back["methods"]["ratio+poselib"]["median_focal_err_pct"])
    headers = [c.header for c in ev.render_table(back).columns]
    assert "med f err%" in headers and "f prior" in headers


def test_cli_eval_intrinsics_option_is_checked(tmp_path: Path) -> None:
    r = run_cli("eval", tmp_path / "pairs.txt", "--root", tmp_path, "--intrinsics", "guess")
    assert r.returncode == 2 and "guess" in r.stderr and "Traceback" not in r.stderr


def test_focal_summary_counts_failures_and_fallbacks() -> None:
    rows = [
        {"methods": {"m": {"err_R": 1.0, "err_t": 1.0, "precision": 1, "recall": 1, "f1": 1,
                           "num_inliers": 9, "time": 0.1, "focal0": 1, "focal_err0_pct": 1.0,
                           "focal_err1_pct": 2.0, "K0_source": "estimated", "K1_source": "estimated"}}},
        {"methods": {"m": {"err_R": 1.0, "err_t": 1.0, "precision": 1, "recall": 1, "f1": 1,
                           "num_inliers": 9, "time": 0.1, "focal0": 1, "focal_err0_pct": 20.0,
                           "focal_err1_pct": 20.0, "K0_source": "prior", "K1_source": "prior"}}},
        {"methods": {"m": {"err_R": None, "err_t": None, "precision": 0, "recall": 0, "f1": 0,
                           "num_inliers": 0, "time": 0.1, "failure": "x"}}},
    ]
    s = ev.summarize_method(rows, "m")
    assert s["focal_fallbacks"] == 1
    assert s["median_focal_err_pct"] == 20.0  # 1, 2, 20, 20, inf, inf
    assert s["focal_within_3pct"] == pytest.approx(2 / 6)


def test_unknown_intrinsics_mode(shared_data: Path) -> None:
    with pytest.raises(InputError, match="intrinsics must be one of"):
        ev.evaluate_file(shared_data / "strecha" / "pairs_gt.txt", shared_data / "strecha",
                         ["ratio+poselib"], intrinsics="guess", progress=False)
