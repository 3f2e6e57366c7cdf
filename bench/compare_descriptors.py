"""Side-by-side tables of two ``kinemetric evaluate`` runs that differ only in the descriptor.

    .venv/bin/python -m bench.compare_descriptors var/ev-vgpd-20/report.json \\
        var/ev-motion-20/report.json [--out table.md]

Both runs must have the same seeds and methods (the splits then are the same: they depend only on
the labels and the seed). Prints markdown: per method, R-precision under each descriptor overall,
on queries of labeled and of unlabeled-only classes, and within source, with the paired per-seed
difference (second minus first: mean ± std over seeds, wins / ties / losses); then per source and
per class (means over seeds; those are not stored per seed, so they are not paired); then, within
each run, the paired differences the issue's targets name (the selected model against Euclidean
on the same descriptor, and semi-supervised against supervised).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

GROUPS = ("overall", "labeled", "unlabeled_only", "within_source")


def _per_seed(method: dict, group: str) -> dict[int, float]:
    out = {}
    for row in method["per_seed"]:
        if group == "overall":
            value = row["r_precision"]
        elif group == "within_source":
            value = row["within_source"]["r_precision"]
        else:
            value = row["groups"].get(group, {}).get("r_precision", float("nan"))
        out[int(row["seed"])] = float(value)
    return out


def _paired(a: dict[int, float], b: dict[int, float]) -> str:
    seeds = sorted(set(a) & set(b))
    d = np.array([b[s] - a[s] for s in seeds])
    d = d[np.isfinite(d)]
    if d.size == 0:
        return "n/a"
    wins, ties = int((d > 1e-12).sum()), int((np.abs(d) <= 1e-12).sum())
    std = float(d.std(ddof=1)) if d.size > 1 else 0.0
    se = std / np.sqrt(d.size)
    return f"{d.mean():+.3f} ± {std:.3f} (se {se:.3f}; {wins}/{ties}/{d.size - wins - ties})"


def _mean(method: dict, group: str) -> float:
    values = [v for v in _per_seed(method, group).values() if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def render(first: dict, second: dict, names: tuple[str, str]) -> str:
    a_name, b_name = names
    methods = [m for m in first["methods"] if m in second["methods"]]
    lines = [
        f"Seeds: {len(first['methods'][methods[0]]['per_seed'])}. Paired difference: "
        f"{b_name} minus {a_name} on the same split, mean ± std over seeds (se = standard "
        "error; seeds won / tied / lost).",
        "",
    ]
    for group in GROUPS:
        lines += [
            f"### R-precision, {group.replace('_', ' ')}",
            "",
            f"| method | {a_name} | {b_name} | paired difference |",
            "|---|---|---|---|",
        ]
        for m in methods:
            fa, fb = first["methods"][m], second["methods"][m]
            lines.append(
                f"| {m} | {_mean(fa, group):.3f} | {_mean(fb, group):.3f} | "
                f"{_paired(_per_seed(fa, group), _per_seed(fb, group))} |"
            )
        lines.append("")
    sources = sorted(first["methods"][methods[0]].get("per_source", {}))
    lines += [
        "### R-precision per source (queries of a source against the whole database)",
        "",
        "| method | " + " | ".join(f"{s} {n}" for s in sources for n in names) + " |",
        "|---|" + "---|" * (2 * len(sources)),
    ]
    for m in methods:
        cells = []
        for s in sources:
            for run in (first, second):
                cells.append(f"{run['methods'][m]['per_source'][s]['r_precision']['mean']:.3f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines.append("")
    classes = sorted(first["methods"][methods[0]]["per_class"])
    lines += [
        "### R-precision per class (mean over seeds)",
        "",
        "| class | labeled in | " + " | ".join(f"{m} {n}" for m in methods for n in names) + " |",
        "|---|---|" + "---|" * (2 * len(methods)),
    ]
    for c in classes:
        group = first["methods"][methods[0]]["per_class"][c].get("group", "")
        cells = [
            f"{run['methods'][m]['per_class'][c]['r_precision']['mean']:.3f}"
            for m in methods
            for run in (first, second)
        ]
        lines.append(f"| {c} | {group} | " + " | ".join(cells) + " |")
    lines.append("")
    pairs = [("euclidean", "selected"), ("supervised", "semi_supervised")]
    lines += [
        "### Within each descriptor: paired differences of R-precision",
        "",
        "| descriptor | comparison | " + " | ".join(g.replace("_", " ") for g in GROUPS) + " |",
        "|---|---|" + "---|" * len(GROUPS),
    ]
    for run, name in ((first, a_name), (second, b_name)):
        for base, other in pairs:
            if base in run["methods"] and other in run["methods"]:
                cells = [
                    _paired(_per_seed(run["methods"][base], g), _per_seed(run["methods"][other], g))
                    for g in GROUPS
                ]
                lines.append(f"| {name} | {other} − {base} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", type=Path, help="report.json of the first descriptor")
    parser.add_argument("second", type=Path, help="report.json of the second descriptor")
    parser.add_argument("--names", nargs=2, default=None, help="column names (default: keys)")
    parser.add_argument("--out", type=Path, help="write the markdown here too")
    args = parser.parse_args(argv)
    first, second = (json.loads(p.read_text()) for p in (args.first, args.second))
    seeds = [sorted(int(r["seed"]) for r in next(iter(x["methods"].values()))["per_seed"])
             for x in (first, second)]  # fmt: skip
    if seeds[0] != seeds[1]:
        parser.error(f"the runs have different seeds: {seeds[0]} and {seeds[1]}")
    names = tuple(args.names) if args.names else tuple(
        x["config"].get("descriptor", p.parent.name) for x, p in ((first, args.first),
                                                                   (second, args.second))
    )  # fmt: skip
    text = render(first, second, names)
    print(text)  # noqa: T201
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
