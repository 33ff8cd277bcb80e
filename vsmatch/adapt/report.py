"""Stage 4 of ``vsmatch adapt``: before/after evaluation on the held-out images' pairs, and the
report (``report.json``, ``report.md``).

Both evaluations are ``vsmatch eval`` (:func:`vsmatch.evaluate.evaluate_file`) on the
validation pairs file with its pseudo ground truth, the same SIFT features for every method:
*before* runs the default method with the starting weights and every classic method, *after*
the default method with the adapted weights. The differences carry the paired 95 % bootstrap
interval of :func:`vsmatch.evaluate.paired_auc_difference` (the same pairs resampled for both).

The held-out pairs also picked the best training step, so "after" is read as a slightly
optimistic figure; a test on other photos of the place (docs/adapt.md) is the real check.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vsmatch.evaluate import evaluate_file, load_report, paired_auc_difference, pose_errors, write_report
from vsmatch.files import write_bytes_atomic
from vsmatch.pipeline import CLASSIC_METHODS

DEFAULT_METHOD = "vsformer+poselib"
BASELINE = "ratio+poselib"


def classic_methods() -> list[str]:
    """Every classic method of the pipeline, alone and after Lowe's ratio test."""
    return [f"ratio+{m}" for m in CLASSIC_METHODS] + list(CLASSIC_METHODS)


def evaluate(pairs_file: Path, photos: Path, cameras: Path, methods: list[str], weights: str,
             out_json: Path, *, max_size: int, cache_dir: Path, threads: int, progress: bool,
             console=None) -> dict[str, Any]:
    """``vsmatch eval`` of ``methods`` into ``out_json`` (kept: a rerun reads it back)."""
    if out_json.is_file():
        return load_report(out_json)
    report = evaluate_file(pairs_file, photos, methods, weights=weights, cameras=cameras,
                           cache_dir=cache_dir, max_size=max_size, threads=threads,
                           progress=progress, console=console)
    write_report(report, out_json)
    return load_report(out_json)


def pair_errors(report: dict[str, Any], method: str) -> list[float]:
    """Per-pair pose errors (degrees, inf for a failure) of ``method`` in an eval report."""
    rows = [r["methods"][method] for r in report["pairs"]]
    return [float(e) for e in pose_errors([r["err_R"] for r in rows], [r["err_t"] for r in rows])]


def _aucs(summary: dict[str, Any]) -> dict[str, float]:
    return {k: float(summary[k]) for k in ("auc5", "auc10", "auc20")}


def compare(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """AUC@5/10/20 per method (the default method twice: starting and adapted weights) and
    the paired differences new - old and new - ratio+poselib at each threshold."""
    methods = {f"{DEFAULT_METHOD} (start weights)": _aucs(before["methods"][DEFAULT_METHOD]),
               f"{DEFAULT_METHOD} (adapted weights)": _aucs(after["methods"][DEFAULT_METHOD])}
    for m in before["methods"]:
        if m != DEFAULT_METHOD:
            methods[m] = _aucs(before["methods"][m])
    new = {"val": pair_errors(after, DEFAULT_METHOD)}
    diffs: dict[str, Any] = {}
    for name, ref in (("adapted - start", pair_errors(before, DEFAULT_METHOD)),
                      (f"adapted - {BASELINE}", pair_errors(before, BASELINE))):
        diffs[name] = {f"auc{t}": paired_auc_difference({"val": ref}, new, threshold=float(t))
                       for t in (5, 10, 20)}
    ev = {"num_pairs": after["num_pairs"], "auc": methods, "paired": diffs}
    ev["verdict"] = verdict(ev)
    return ev


# Below this many held-out pairs a paired interval says nothing: the verdict says so instead.
MIN_PAIRS_TO_TELL = 10


def verdict(evaluation: dict[str, Any]) -> dict[str, str]:
    """What the held-out pairs say of the adapted weights against the start weights (AUC@5):
    ``better`` (the paired interval above zero), ``not better`` (no gain), ``unclear`` (a gain
    the interval does not confirm) or ``too few pairs``; with one sentence for the user."""
    n = int(evaluation["num_pairs"])
    d = evaluation["paired"]["adapted - start"]["auc5"]
    a = evaluation["auc"]
    new, old = (100 * a[f"{DEFAULT_METHOD} ({w} weights)"]["auc5"] for w in ("adapted", "start"))
    figures = f"AUC@5 {new:.1f} against {old:.1f} on {n} held-out pairs"
    interval = f"({100 * d['diff']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}])"
    if n < MIN_PAIRS_TO_TELL:
        word, says = "too few pairs", ("too few to tell whether the adapted weights are better; test "
                                       "them on pairs of your own, or adapt on more photos (docs/adapt.md)")
    elif d["lo"] > 0:
        word, says = "better", f"the adapted weights are better {interval}"
    elif d["diff"] <= 0:
        word, says = "not better", "the adapted weights are not better; keep the start weights"
    else:
        word, says = "unclear", f"a gain the interval does not confirm {interval}"
    return {"verdict": word, "says": f"{figures}: {says}"}


def render_markdown(doc: dict[str, Any]) -> str:
    """report.md: what was made and the before/after table."""
    ev = doc.get("evaluation")
    rec, pairs, tr = doc["reconstruction"], doc["pairs"], doc["training"]
    lines = [
        f"# vsmatch adapt: {doc['photos']}", "",
        f"- photos: {rec['num_images']}, registered: {rec['num_registered']} "
        f"(classic pipeline {rec['method']}, {rec['intrinsics']})",
        f"- images held out for validation: {len(pairs['held_out'])} ({', '.join(pairs['held_out'])})",
        f"- pairs with pseudo ground truth: {pairs['train_pairs']} training, {pairs['val_pairs']} "
        f"validation (of {pairs['candidates']} with common points)",
        f"- fine-tuning: {tr['steps']} steps of batch {tr['batch']} at N = {tr['num_points']}, "
        f"best validation step {tr['best_step']}, replay {doc['settings']['replay']}",
        "- wall time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in doc["timings_s"].items()),
        "- CPU time (s, all cores): " + ", ".join(f"{k} {v:.0f}" for k, v in doc["cpu_s"].items()),
        f"- weights: {doc['weights']}", "",
    ]
    if ev:
        lines += [f"## Held-out pairs ({ev['num_pairs']}), pose AUC in %", "",
                  "| method | AUC@5 | AUC@10 | AUC@20 |", "|---|---:|---:|---:|"]
        for m, a in ev["auc"].items():
            lines.append(f"| {m} | {100 * a['auc5']:.1f} | {100 * a['auc10']:.1f} | {100 * a['auc20']:.1f} |")
        lines += ["", "Paired differences (AUC points, 95 % bootstrap interval):", ""]
        for name, d in ev["paired"].items():
            lines.append(f"- {name}: " + ", ".join(
                f"@{k[3:]} {100 * v['diff']:+.1f} [{100 * v['lo']:+.1f}, {100 * v['hi']:+.1f}]"
                for k, v in d.items()))
        lines += ["", "The pseudo ground truth is the reconstruction's; the same held-out pairs "
                  "chose the best step, so the adapted figure is slightly optimistic.", "",
                  f"**Verdict: {ev['verdict']['verdict']}.** {ev['verdict']['says']}."]
    return "\n".join(lines) + "\n"


def write_reports(out: Path, doc: dict[str, Any]) -> None:
    write_bytes_atomic(out / "report.json", (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode())
    write_bytes_atomic(out / "report.md", render_markdown(doc).encode())
