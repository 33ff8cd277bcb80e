"""One table from several ``vsmatch eval --json`` runs over the same sources.

    python training/summarize.py DIR [DIR ...] [--markdown] [--paired A,B[,B2,...]]

Each DIR holds one report per source (NAME.json, as ``training/eval_heldout.sh`` writes).
Methods are taken from every DIR (a classic run and a network run on the same matches merge
into one table); a method's row per source: AUC@5 / AUC@10 / AUC@20 in %, then the mean AUC@5
over the held-out sources (strecha, kitti, middlebury_dino; strecha_full is shown beside it,
not in the mean: it is the same scene as strecha entry-P10; any other report in a DIR, e.g.
a scene from training/external_scenes.py, is shown after them, not in the mean either) and the
median s/pair of the method after matching, averaged over the sources.

``--paired A,B`` adds how sure "B beats A" is, on the same pairs: the difference of the mean
AUC@5 over the held-out sources (and on strecha_full alone) with its 95 % paired bootstrap
interval (``vsmatch.evaluate.paired_auc_difference``) and the pairs B wins / loses; then the same
for each held-out source alone. A and B are
method names as the table prints them (with the folder in brackets when a method is in several).
``--paired A,B,B2,...`` takes B as the mean of several runs (the same recipe with other seeds,
each in its own folder): the difference is mean-over-runs AUC minus A's, on the pairs every one
of them has, so one lucky seed cannot carry the claim.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from vsmatch.evaluate import load_report, paired_auc_difference, pose_errors

HELD_OUT = ("strecha", "kitti", "middlebury_dino")
EXTRA = ("strecha_full",)


def ordered(names) -> list[str]:
    """Report names in table order: the held-out sources, strecha_full, then any other scene
    (alphabetically)."""
    known = HELD_OUT + EXTRA
    return sorted(set(names), key=lambda s: (known.index(s) if s in known else len(known), s))


def collect(dirs: list[Path], errors: dict | None = None) -> tuple[dict[str, dict[str, dict]], dict[str, int]]:
    """{method: {source: summary}} and {source: pairs} from the reports in ``dirs``; a method
    found for one source in several folders (the same method, other weights) gets the folder
    name appended. ``errors``, when given, is filled with {method: {source: {(name0, name1):
    pose error}}} (max of the rotation and translation errors, failures inf)."""
    table: dict[str, dict[str, dict]] = {}
    pairs: dict[str, int] = {}
    # Each report read once (they reach megabytes): folder by folder, sources in table order.
    reports = {(d, src): load_report(d / f"{src}.json") for d in dirs
               for src in ordered(f.stem for f in d.glob("*.json") if f.stem != "summary")}
    seen: dict[tuple[str, str], set[Path]] = {}
    for (d, src), rep in reports.items():
        for m in rep["methods"]:
            seen.setdefault((m, src), set()).add(d)
    repeated = {m for (m, _), ds in seen.items() if len(ds) > 1}
    for (d, src), rep in reports.items():
        pairs[src] = rep["num_pairs"]
        for m, s in rep["methods"].items():
            name = f"{m} ({d.name})" if m in repeated else m
            table.setdefault(name, {})[src] = s
            if errors is not None:
                errors.setdefault(name, {})[src] = {
                    (p["name0"], p["name1"]): float(pose_errors([p["methods"][m]["err_R"]],
                                                                [p["methods"][m]["err_t"]])[0])
                    for p in rep["pairs"] if m in p.get("methods", {})}
    return table, pairs


def require_methods(errors: dict, *methods: str) -> None:
    """Stop with a one-line message when a --paired method is in no report."""
    for m in methods:
        if m not in errors:
            raise SystemExit(f"--paired: no method {m!r} in the reports (have: {', '.join(sorted(errors))})")


def paired(errors: dict, a: str, b: str | list[str], sources: tuple[str, ...]) -> dict[str, float]:
    """B against A on the pairs all of them have, per source in ``sources``; a list of B
    methods is several runs of B, compared by their mean (see the module docstring)."""
    bs = [b] if isinstance(b, str) else list(b)
    require_methods(errors, a, *bs)
    ea, ebs = {}, [{} for _ in bs]
    for src in sources:
        common = set(errors[a].get(src, {}))
        for m in bs:
            common &= set(errors[m].get(src, {}))
        if not common:
            raise SystemExit(f"--paired: {a!r} and {', '.join(map(repr, bs))} share no pair of {src}")
        common = sorted(common)
        ea[src] = [errors[a][src][k] for k in common]
        for eb, m in zip(ebs, bs):
            eb[src] = [errors[m][src][k] for k in common]
    return paired_auc_difference(ea, ebs)


def main(argv: list[str]) -> int:
    markdown = "--markdown" in argv
    pair_arg = next((argv[i + 1] for i, a in enumerate(argv) if a == "--paired" and i + 1 < len(argv)), None)
    dirs = [Path(a) for i, a in enumerate(argv)
            if not a.startswith("--") and not (i and argv[i - 1] == "--paired")]
    errors: dict = {}
    table, pairs = collect(dirs, errors)
    srcs = ordered(pairs)
    head = ["method"] + [f"{s} ({pairs[s]})" for s in srcs] + ["mean AUC@5 (held out)", "s/pair"]
    rows, summary = [], {}
    for m, per in table.items():
        cells = [f"{100 * per[s]['auc5']:.1f} / {100 * per[s]['auc10']:.1f} / {100 * per[s]['auc20']:.1f}"
                 if s in per else "—" for s in srcs]
        held = [per[s]["auc5"] for s in HELD_OUT if s in per]
        mean = sum(held) / len(held) if len(held) == len(HELD_OUT) else float("nan")
        times = [per[s]["time_per_pair"] for s in srcs if s in per and per[s].get("time_per_pair") is not None]
        t = sum(times) / len(times) if times else float("nan")
        label = f"`{m}`" if " (" not in m else f"`{m.split(' (')[0]}` ({m.split(' (', 1)[1]}"
        rows.append([label] + cells + ["—" if math.isnan(mean) else f"{100 * mean:.1f}", f"{t:.3f}"])
        summary[m] = {"per_source": {s: per[s] for s in srcs if s in per}, "mean_auc5": mean, "s_per_pair": t}
    if markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" + "---:|" * (len(head) - 1))
        for r in rows:
            print("| " + " | ".join(r) + " |")
    else:
        w = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
        for r in [head] + rows:
            print("  ".join(str(x).ljust(n) for x, n in zip(r, w)))
    if pair_arg:
        a, *bs = (x.strip() for x in pair_arg.split(","))
        if not bs:
            raise SystemExit(f"--paired needs A,B (two or more method names), got {pair_arg!r}")
        require_methods(errors, a, *bs)
        b, b_json = (bs[0], bs[0]) if len(bs) == 1 else (f"mean of {len(bs)} runs of {bs[0].split(' (')[0]}", bs)
        # Each held-out source alone too: a leave-one-source-out run is about one source.
        others = tuple(s for s in srcs if s not in HELD_OUT)  # strecha_full, then any other scene
        for label, srcs in (("held-out mean", HELD_OUT), *((h, (h,)) for h in HELD_OUT + others)):
            # Only where both methods have the source (a leave-one-out run has one source).
            if all(s in errors[m] for s in srcs for m in (a, *bs)):
                d = paired(errors, a, bs, srcs)
                print(f"{b} - {a}, AUC@5 {label}: {100 * d['diff']:+.1f} "
                      f"[{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}] (95 % paired bootstrap), "
                      f"pairs won / lost {d['wins']} / {d['losses']}")
                summary.setdefault("paired", {})[label] = {"a": a, "b": b_json, **d}
    if dirs:
        (dirs[-1] / "summary.json").write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
