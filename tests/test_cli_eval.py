"""``vsmatch eval`` end to end on a small real subset: the table, the JSON, the errors."""
from __future__ import annotations

import json
import math
from pathlib import Path

from conftest import run_cli

from vsmatch.evaluate import load_report, summarize_method
from vsmatch.features import DEFAULT_MAX_SIZE

SUMMARY_KEYS = {"auc5", "auc10", "auc20", "map5", "map10", "map20", "median_err_R",
                "median_err_t", "failures", "time_per_pair"}


def test_eval_kitti_subset_table_and_json(tmp_path: Path, shared_data: Path) -> None:
    out = tmp_path / "report.json"
    root = shared_data / "kitti"
    proc = run_cli("eval", root / "pairs_gt.txt", "--root", root, "--methods", "magsac,ratio+magsac",
                   "--every", "48", "--json", out)
    assert proc.returncode == 0, proc.stderr
    for word in ("AUC@5", "mAP20", "magsac", "ratio+magsac", "(5 pairs)"):
        assert word in proc.stdout, proc.stdout
    raw = json.loads(out.read_text())  # strict JSON (no Infinity/NaN)
    assert raw["num_pairs"] == 5 and list(raw["methods"]) == ["magsac", "ratio+magsac"]
    assert raw["settings"]["max_size"] == DEFAULT_MAX_SIZE and raw["settings"]["intrinsics"] == "gt"
    names = [p["name0"] for p in raw["pairs"]]
    lines = [ln.split()[0] for ln in (root / "pairs_gt.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert names == lines[::48]  # --every 48 takes pairs 0, 48, 96, ...
    for m, s in raw["methods"].items():
        assert SUMMARY_KEYS <= set(s)
        for k in ("auc5", "auc10", "auc20", "map5", "map10", "map20"):
            assert 0.0 <= s[k] <= 1.0
        # KITTI with SIFT is easy at these gaps: a sane range, not a fixed number.
        assert s["auc20"] > 0.7 and s["map20"] > 0.8, (m, s)
        assert s["median_err_R"] < 1.0 and s["failures"] == 0
        assert s["time_per_pair"] > 0
    for p in raw["pairs"]:
        for row in p["methods"].values():
            assert {"err_R", "err_t", "num_inliers", "time"} <= set(row)
    back = load_report(out)
    for m in back["methods"]:
        assert summarize_method(back["pairs"], m) == back["methods"][m]


def test_eval_pair_filter_and_max_pairs(tmp_path: Path, shared_data: Path) -> None:
    out = tmp_path / "r.json"
    root = shared_data / "middlebury_dino"
    proc = run_cli("eval", root / "pairs_gt.txt", "--root", root, "--methods", "ratio+magsac",
                   "--pair-filter", "^dino0001", "--max-pairs", "2", "--json", out, "-q")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""  # --quiet prints nothing
    rep = load_report(out)
    assert rep["num_pairs"] == 2 and all(p["name0"] == "dino0001.png" for p in rep["pairs"])
    s = rep["methods"]["ratio+magsac"]
    # Dino is hard: failures are allowed but must be counted, with infinite error.
    fails = sum(p["methods"]["ratio+magsac"]["err_R"] is None for p in rep["pairs"])
    assert s["failures"] == fails
    if fails == 2:
        assert math.isinf(s["median_err_R"])


def test_eval_errors_are_one_line(tmp_path: Path, shared_data: Path) -> None:
    root = shared_data / "kitti"
    cases = [
        (["eval", root / "pairs_gt.txt", "--root", root, "--methods", "magsac,nope"], "unknown method"),
        (["eval", tmp_path / "none.txt", "--root", root], "not found"),
        (["eval", root / "pairs_gt.txt", "--root", tmp_path / "nodir"], "not a folder"),
        (["eval", root / "pairs_gt.txt", "--root", root, "--every", "0"], "--every"),
        (["eval", root / "pairs_gt.txt", "--root", root, "--pair-filter", "nomatch$"], "no pairs"),
    ]
    for args, words in cases:
        proc = run_cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        err = proc.stderr.strip()
        assert err.startswith("error: ") and words in err and "\n" not in err, err


def test_cli_default_methods_are_the_evaluate_defaults() -> None:
    from vsmatch.cli import main
    from vsmatch.evaluate import DEFAULT_METHODS

    opt = next(p for p in main.commands["eval"].params if p.name == "methods")
    assert opt.default == ",".join(DEFAULT_METHODS)
