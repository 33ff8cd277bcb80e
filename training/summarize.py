"""One table from several ``vsmatch eval --json`` runs over the same sources.

    python training/summarize.py DIR [DIR ...] [--markdown]

Each DIR holds one report per source (NAME.json, as ``training/eval_heldout.sh`` writes).
Methods are taken from every DIR (a classic run and a network run on the same matches merge
into one table); a method's row per source: AUC@5 / AUC@10 / AUC@20 in %, then the mean AUC@5
over the held-out sources (strecha, kitti, middlebury_dino; strecha_full is shown beside it,
not in the mean: it is the same scene as strecha entry-P10) and the median s/pair of the
method after matching, averaged over the sources.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from vsmatch.evaluate import load_report

HELD_OUT = ("strecha", "kitti", "middlebury_dino")
EXTRA = ("strecha_full",)


def collect(dirs: list[Path]) -> tuple[dict[str, dict[str, dict]], dict[str, int]]:
    """{method: {source: summary}} and {source: pairs} from the reports in ``dirs``; a method
    found for one source in several folders (the same method, other weights) gets the folder
    name appended."""
    table: dict[str, dict[str, dict]] = {}
    pairs: dict[str, int] = {}
    seen: dict[tuple[str, str], set[Path]] = {}
    for d in dirs:
        for f in d.glob("*.json"):
            if f.stem in HELD_OUT + EXTRA:
                for m in load_report(f)["methods"]:
                    seen.setdefault((m, f.stem), set()).add(d)
    repeated = {m for (m, _), ds in seen.items() if len(ds) > 1}
    for d in dirs:
        for src in HELD_OUT + EXTRA:
            f = d / f"{src}.json"
            if not f.is_file():
                continue
            rep = load_report(f)
            pairs[src] = rep["num_pairs"]
            for m, s in rep["methods"].items():
                name = f"{m} ({d.name})" if m in repeated else m
                table.setdefault(name, {})[src] = s
    return table, pairs


def main(argv: list[str]) -> int:
    markdown = "--markdown" in argv
    dirs = [Path(a) for a in argv if not a.startswith("--")]
    table, pairs = collect(dirs)
    srcs = [s for s in HELD_OUT + EXTRA if s in pairs]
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
        rows.append([label] + cells + [f"{100 * mean:.1f}", f"{t:.3f}"])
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
    if dirs:
        (dirs[-1] / "summary.json").write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
