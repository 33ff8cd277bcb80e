"""Fit the confidence model (vsmatch/confidence.py) on ../shared/data's pairs.

    python -m vsmatch.training.confidence_fit tables DATA OUT --cache-dir DIR   # eval reports
    python -m vsmatch.training.confidence_fit fit OUT --write vsmatch/weights/confidence.json

``tables`` runs ``vsmatch eval``'s runner (the code path users run) on the training and the
held-out side of the split (vsmatch.training.split) with the K of the pairs file (``gt``) and
without K (``estimated``: the focal length from the pair, the pipeline's self-calibration), for the
default method and the classic ones, and writes one eval report per source, side and mode: each
pair's ``confidence_stats`` and its pose error are the fit's rows. Features come from the
shared FeatureCache, so only the network and the estimators run. A report that exists is kept.

``fit`` fits two L2-regularised logistic regressions (Newton's method, numpy) on the training
side: ``network`` (vsformer methods, every feature) and ``agnostic`` (every method, no network
score), chooses the regularisation on the held-out side (lowest log loss), and reports the
calibration (ECE over 10 bins, Brier, AUROC) held out and leave-one-source-out (fitted without
source S on the training side, scored on all of S).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vsmatch import confidence
from vsmatch.calibration import calibration_summary
from vsmatch.evaluate import (EvalSettings, build_report, pose_auc, resolve_distortion, run_eval,
                              write_report)
from vsmatch.features import DEFAULT_MAX_SIZE
from vsmatch.files import write_bytes_atomic
from vsmatch.pairs import read_pairs
from vsmatch.runtime import DEFAULT_WEIGHTS_FILE, weights_digest
from vsmatch.training.build import filter_pairs

# (source, side) -> (folder, include, exclude, every): the split's rules (vsmatch.training.split),
# thinned (every k-th pair) to keep the feature computation within its CPU budget (the network
# runs once per pair with K and twice without). strecha_full is left out: the same images as
# strecha's entry-P10 at twice the size.
TABLES: dict[tuple[str, str], tuple[str, str | None, str | None, int]] = {
    ("strecha", "train"): ("strecha", r"^castle-P(?:19|30)/", None, 6),
    ("kitti", "train"): ("kitti", r"/0000(?:[0-2]\d|30)\.png$", None, 4),
    ("middlebury_dino", "train"): ("middlebury_dino", r"^dino00(?:[0-2]\d|30)\.png$", None, 3),
    ("fox_pseudo_gt", "train"): ("fox_pseudo_gt", None, None, 16),
    ("strecha", "val"): ("strecha", r"^entry-P10/", None, 1),
    ("kitti", "val"): ("kitti", r"/0000(?:3[4-9]|[4-9]\d)\.png$", None, 2),
    ("middlebury_dino", "val"): ("middlebury_dino", r"^dino00(?:3[4-9]|[4-9]\d)\.png$", None, 1),
}
METHODS = ("vsformer+poselib", "ratio+poselib", "ratio+magsac", "ratio+ransac")
MODES = ("gt", "estimated")
L2_GRID = (0.001, 0.01, 0.1, 1.0, 10.0, 100.0)


def report_name(source: str, side: str, mode: str) -> str:
    return f"{source}_{side}_{mode}.json"


def build_tables(data: Path, out: Path, cache_dir: str | None, methods=METHODS, modes=MODES,
                 threads: int = 1, sides: tuple[str, ...] = ("train", "val"),
                 sources: tuple[str, ...] | None = None, max_size: int | None = None) -> list[Path]:
    """One eval report per (source, side, mode) under ``out``; existing ones are kept.
    ``max_size``: SIFT's longer side (default: the pipeline's), e.g. smaller for few matches."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for (source, side), (folder, inc, exc, every) in TABLES.items():
        if side not in sides or (sources is not None and source not in sources):
            continue
        pairs_file, root = data / folder / "pairs_gt.txt", data / folder
        pairs = filter_pairs(read_pairs(pairs_file), inc, exc)[::every]
        for mode in modes:
            path = out / report_name(source, side, mode)
            written.append(path)
            if path.is_file():
                continue
            settings = EvalSettings(methods=list(methods), cache_dir=cache_dir, intrinsics=mode,
                                    threads=threads, dist=resolve_distortion(pairs_file, root, None),
                                    max_size=DEFAULT_MAX_SIZE if max_size is None else int(max_size))
            records = run_eval(pairs, root, settings, progress=False)
            meta = {"pairs_file": str(pairs_file), "root": str(root),
                    "selection": {"include": inc, "exclude": exc, "every": every}}
            write_report(build_report(records, settings, meta), path)
            print(f"{path.name}: {len(records)} pairs", flush=True)
    return written


# ----------------------------------------------------------------------------- rows


@dataclass
class Rows:
    """The fit's data: one row per (pair, method, mode) that produced a pose."""

    stats: list[dict[str, float]]
    label: np.ndarray  # (n,) bool: max(err_R, err_t) < THRESHOLD_DEG
    error: np.ndarray  # (n,) degrees
    source: np.ndarray
    side: np.ndarray
    mode: np.ndarray
    method: np.ndarray
    pair: np.ndarray  # "name0 name1"

    def where(self, mask: np.ndarray) -> "Rows":
        idx = np.flatnonzero(mask)
        return Rows([self.stats[i] for i in idx], self.label[idx], self.error[idx],
                    self.source[idx], self.side[idx], self.mode[idx], self.method[idx], self.pair[idx])

    def __len__(self) -> int:
        return len(self.label)

    def join(self, other: "Rows") -> "Rows":
        return Rows(self.stats + other.stats, *(np.concatenate([getattr(self, k), getattr(other, k)])
                                                for k in ("label", "error", "source", "side", "mode",
                                                          "method", "pair")))


def rows_from_reports(paths: list[Path], source: str | None = None, side: str | None = None,
                      tag_size: bool = False) -> Rows:
    """Rows of eval reports (written by ``tables`` or ``vsmatch eval --json``). A method that
    failed has no pose and no confidence: it is not a row. ``source``/``side`` label reports
    whose name does not say them; ``tag_size`` names the source ``SOURCE@S`` after the SIFT
    size S of the report (the ``--also`` tables: the same pairs at a smaller size)."""
    cols: dict[str, list] = {k: [] for k in ("stats", "label", "error", "source", "side", "mode",
                                              "method", "pair")}
    for p in paths:
        rep = json.loads(Path(p).read_text(encoding="utf-8"))
        stem = Path(p).stem
        parts = stem.rsplit("_", 2)
        src = source or (parts[0] if len(parts) == 3 else stem)
        sd = side or (parts[1] if len(parts) == 3 else "unseen")
        mode = rep["settings"].get("intrinsics", "gt")
        if tag_size:
            src = f"{src}@{rep['settings'].get('max_size')}"
        for rec in rep["pairs"]:
            for m, o in rec["methods"].items():
                if o.get("confidence_stats") is None or o.get("err_R") is None:
                    continue
                e = max(float(o["err_R"]), float(o["err_t"]))
                cols["stats"].append(o["confidence_stats"])
                cols["label"].append(e < confidence.THRESHOLD_DEG)
                cols["error"].append(e)
                cols["source"].append(src)
                cols["side"].append(sd)
                cols["mode"].append(mode)
                cols["method"].append(m)
                cols["pair"].append(f"{rec['name0']} {rec['name1']}")
    return Rows(cols["stats"], np.array(cols["label"], bool), np.array(cols["error"], float),
                *(np.array(cols[k], dtype=object) for k in ("source", "side", "mode", "method", "pair")))


def of_source(rows: Rows, src: str) -> np.ndarray:
    """The rows of ``src`` at any size (``SOURCE`` and ``SOURCE@S``)."""
    return np.array([str(s).split("@")[0] == src for s in rows.source], bool)


def at_smaller_size(rows: Rows) -> np.ndarray:
    """The rows of the ``--also`` tables (sources tagged ``SOURCE@S``)."""
    return np.array(["@" in str(s) for s in rows.source], bool)


def is_network(method: np.ndarray) -> np.ndarray:
    return np.array([str(m).startswith("vsformer") for m in method], bool)


# ----------------------------------------------------------------------------- the fit


def fit_logistic(X: np.ndarray, y: np.ndarray, features: tuple[str, ...], l2: float = 1.0,
                 iters: int = 50) -> confidence.Logistic:
    """L2-regularised logistic regression by Newton's method on standardised features (the
    bias is not penalised): minimises mean(log loss) + l2 / 2 * |w|^2."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0  # a constant column gets a zero weight from the penalty
    Z = np.c_[(X - mean) / scale, np.ones(len(X))]
    w = np.zeros(Z.shape[1])
    pen = np.full(Z.shape[1], float(l2))
    pen[-1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(Z @ w, -50, 50)))
        g = Z.T @ (p - y) / len(X) + pen * w
        H = (Z * (p * (1 - p))[:, None]).T @ Z / len(X) + np.diag(pen + 1e-9)
        step = np.linalg.solve(H, g)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return confidence.Logistic(features, mean, scale, w[:-1], float(w[-1]))


def log_loss(p: np.ndarray, y: np.ndarray) -> float:
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
    y = np.asarray(y, np.float64)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def fit_pair(train: Rows, l2_net: float, l2_agn: float, weights_sha256: str,
             meta: dict[str, Any] | None = None) -> confidence.ConfidenceModel:
    """The two models on the rows of ``train``."""
    net = train.where(is_network(train.method))
    f_net, f_agn = confidence.FEATURES, confidence.AGNOSTIC_FEATURES
    lr_net = fit_logistic(confidence.feature_matrix(net.stats, f_net), net.label, f_net, l2_net)
    lr_agn = fit_logistic(confidence.feature_matrix(train.stats, f_agn), train.label, f_agn, l2_agn)
    return confidence.ConfidenceModel(lr_net, lr_agn, weights_sha256, dict(meta or {}))


def predict_rows(model: confidence.ConfidenceModel, rows: Rows, weights_sha256: str) -> np.ndarray:
    """The confidence of every row as the pipeline computes it (model chosen by method)."""
    out = np.empty(len(rows))
    for i, (s, m) in enumerate(zip(rows.stats, rows.method)):
        prefix = "vsformer" if str(m).startswith("vsformer") else "ratio"
        out[i] = confidence.predict(s, prefix, weights_sha256, model)
    return out


def choose_l2(train: Rows, held: Rows, sha: str) -> tuple[float, float, dict]:
    """The penalties with the lowest held-out log loss, each model on its own rows."""
    scores: dict[str, dict[float, float]] = {"network": {}, "agnostic": {}}
    net_ho = held.where(is_network(held.method))
    for l2 in L2_GRID:
        m = fit_pair(train, l2, l2, sha)
        f = confidence.FEATURES
        scores["network"][l2] = log_loss(m.network.predict(confidence.feature_matrix(net_ho.stats, f)),
                                         net_ho.label)
        f = confidence.AGNOSTIC_FEATURES
        scores["agnostic"][l2] = log_loss(m.agnostic.predict(confidence.feature_matrix(held.stats, f)),
                                          held.label)
    best = {k: min(v, key=v.get) for k, v in scores.items()}
    return best["network"], best["agnostic"], scores


def table(rows: Rows, p: np.ndarray, by: str = "source") -> list[dict[str, Any]]:
    """Calibration per group of rows (and all together), per method family and mode."""
    out = []
    keys = getattr(rows, by)
    for key in [*sorted(set(keys)), "all"]:
        sel = np.ones(len(rows), bool) if key == "all" else keys == key
        for mode in ("gt", "estimated", "both"):
            s = sel & ((rows.mode == mode) if mode != "both" else True)
            for fam, fsel in (("default", rows.method == "vsformer+poselib"),
                              ("every method", np.ones(len(rows), bool))):
                t = s & fsel
                if t.sum() == 0:
                    continue
                out.append({by: key, "mode": mode, "methods": fam,
                            **calibration_summary(p[t], rows.label[t])})
    return out


def referee_auc(paths: list[Path], model: confidence.ConfidenceModel, sha: str,
                pick: tuple[str, str] = ("vsformer+poselib", "ratio+poselib")) -> dict[str, Any]:
    """AUC@5 of ``pick[0]`` (the default) and of the referee that keeps, per pair, the one of
    ``pick`` with the higher confidence under ``model`` (what ``vsformer+ratio+poselib``
    does), per report (source, side, mode); a failed hypothesis leaves the other."""
    out: dict[str, Any] = {}
    for p in paths:
        rep = json.loads(Path(p).read_text(encoding="utf-8"))
        e_def, e_ref = [], []
        for rec in rep["pairs"]:
            hyp = []
            for m in pick:
                o = rec["methods"][m]
                if o.get("err_R") is None or o.get("confidence_stats") is None:
                    continue
                prefix = "vsformer" if m.startswith("vsformer") else "ratio"
                hyp.append((confidence.predict(o["confidence_stats"], prefix, sha, model),
                            max(o["err_R"], o["err_t"]), m))
            d = rec["methods"][pick[0]]
            e_def.append(math.inf if d.get("err_R") is None else max(d["err_R"], d["err_t"]))
            best = max(hyp, key=lambda h: h[0]) if hyp else None
            e_ref.append(math.inf if best is None else best[1])
        out[Path(p).stem] = {"pairs": len(e_def), "default_auc5": pose_auc(e_def, (5,))[0],
                             "referee_auc5": pose_auc(e_ref, (5,))[0]}
    return out


def _fmt(x: Any, spec: str = ".3f") -> str:
    return "–" if x is None else format(x, spec)


def markdown(result: dict[str, Any]) -> str:
    """The fit's calibration and referee tables as Markdown (what docs/confidence.md shows)."""
    out = []

    def cal(title: str, rows: list[dict[str, Any]], key: str) -> None:
        out.extend([f"**{title}**", "", f"| {key} | K | methods | poses | < 5° | mean conf. | ECE | "
                    "Brier | AUROC |", "|---|---|---|---:|---:|---:|---:|---:|---:|"])
        for r in rows:
            if r["methods"] != "default" and r[key] != "all" and key != "left_out":
                continue  # every method together: only over all sources
            k = {"gt": "given", "estimated": "estimated", "both": "both"}[r["mode"]]
            out.append(f"| {r[key]} | {k} | {r['methods']} | {r['n']} | {r['positives']} | "
                       f"{_fmt(r['mean_confidence'])} | {_fmt(r['ece'])} | {_fmt(r['brier'])} | "
                       f"{_fmt(r['auroc'])} |")
        out.append("")

    cal("Held out (fitted on the training side)", result["held_out"], "source")
    if "held_out_smaller" in result:
        cal("Held out, the same pairs at smaller SIFT sizes (SOURCE@max-size)",
            result["held_out_smaller"], "source")
    cal("Leave one source out (fitted on the training side without it, scored on all its "
        "pairs)", result["leave_one_source_out"], "left_out")
    if "unseen" in result:
        cal("Unseen scenes", result["unseen"], "source")
    out.extend(["**Referee `vsformer+ratio+poselib` against the default, AUC@5 (%)**", "",
                "| report | pairs | default | referee | difference |", "|---|---:|---:|---:|---:|"])
    for part in ("referee_held_out", "referee_leave_one_source_out", "referee_unseen"):
        for name, r in result.get(part, {}).items():
            d, f = 100 * r["default_auc5"], 100 * r["referee_auc5"]
            out.append(f"| {name} ({part.split('_', 1)[1].replace('_', ' ')}) | {r['pairs']} | "
                       f"{d:.1f} | {f:.1f} | {f - d:+.1f} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vsmatch.training.confidence_fit")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("tables")
    t.add_argument("data", type=Path)
    t.add_argument("out", type=Path)
    t.add_argument("--cache-dir", default=None)
    t.add_argument("--side", choices=("train", "val"), default=None, help="only this side")
    t.add_argument("--source", default=None, help="only this source")
    t.add_argument("--max-size", type=int, default=None, help="SIFT's longer side (default: the pipeline's)")
    f = sub.add_parser("fit")
    f.add_argument("out", type=Path)
    f.add_argument("--write", type=Path, default=None, help="the coefficients file to write")
    f.add_argument("--unseen", type=Path, nargs="*", default=[],
                   help="eval reports of pairs never used, scored (never fitted on)")
    f.add_argument("--markdown", type=Path, default=None, help="write the tables as Markdown")
    f.add_argument("--also", type=Path, nargs="*", default=[],
                   help="more tables folders (the same pairs at a smaller --max-size): their "
                        "training side joins the fit, their held-out side the choice of the penalty")
    a = ap.parse_args(argv)
    if a.cmd == "tables":
        import torch  # (here: the fit itself needs no torch)

        torch.set_num_threads(1)  # one core: the budget of the feature computation
        cv2.setNumThreads(1)
        build_tables(a.data, a.out, a.cache_dir, sides=(a.side,) if a.side else ("train", "val"),
                     sources=(a.source,) if a.source else None, max_size=a.max_size)
        return 0
    sha = weights_digest(DEFAULT_WEIGHTS_FILE)
    rows = rows_from_reports(sorted(a.out.glob("*_*_*.json")))
    for folder in a.also:
        rows = rows.join(rows_from_reports(sorted(folder.glob("*_*_*.json")), tag_size=True))
    train, held = rows.where(rows.side == "train"), rows.where(rows.side == "val")
    l2n, l2a, scores = choose_l2(train, held, sha)
    meta = {"fitted_on": "the training side of vsmatch.training.split (tables of "
                         "vsmatch.training.confidence_fit), methods " + ", ".join(METHODS)
                         + ", with and without K"
                         + (" (also at SIFT sizes " + ", ".join(sorted({str(s).split("@")[1] for s in
                            train.where(at_smaller_size(train)).source})) + ")" if a.also else ""),
            "l2": {"network": l2n, "agnostic": l2a},
            "rows": len(train)}
    model = fit_pair(train, l2n, l2a, sha, meta)
    result: dict[str, Any] = {"l2_log_loss": {k: {str(l): v for l, v in d.items()} for k, d in scores.items()},
                              "chosen": {"network": l2n, "agnostic": l2a}, "rows": {
                                  "train": len(train), "held_out": len(held)}}
    sized = at_smaller_size(held)
    result["held_out"] = table(held.where(~sized), predict_rows(model, held.where(~sized), sha))
    if sized.any():
        result["held_out_smaller"] = table(held.where(sized), predict_rows(model, held.where(sized), sha))
    loso: list[dict[str, Any]] = []
    sources = [s for s in ("strecha", "kitti", "middlebury_dino", "fox_pseudo_gt")
               if of_source(train, s).any() and (~of_source(train, s)).any()]
    for src in sources:
        m = fit_pair(train.where(~of_source(train, src)), l2n, l2a, sha)
        test = rows.where((rows.source == src) | ((src == "strecha") & (rows.source == "strecha_full")))
        loso += [r for r in table(test, predict_rows(m, test, sha), by="side") if r["side"] == "all"
                 for r in [dict(r, left_out=src)]]
    result["leave_one_source_out"] = loso
    reports = sorted(a.out.glob("*_*_*.json"))
    result["referee_held_out"] = referee_auc([p for p in reports if "_val_" in p.name], model, sha)
    ref_loso: dict[str, Any] = {}
    for src in sources:
        m = fit_pair(train.where(~of_source(train, src)), l2n, l2a, sha)
        ref_loso.update(referee_auc([p for p in reports if p.name.startswith(src + "_")], m, sha))
    result["referee_leave_one_source_out"] = ref_loso
    if a.unseen:
        un = rows_from_reports(a.unseen, side="unseen")
        result["unseen"] = table(un, predict_rows(model, un, sha))
        result["referee_unseen"] = referee_auc(a.unseen, model, sha)
    result["coefficients"] = model.to_dict()
    print(json.dumps(result, indent=1, default=float))
    if a.markdown is not None:
        a.markdown.write_text(markdown(result), encoding="utf-8")
    if a.write is not None:
        write_bytes_atomic(a.write, (json.dumps(model.to_dict(), indent=1) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
