"""Leave-one-out Euclidean R-precision of descriptor feature files, overall and per class.

    .venv/bin/python -m bench.descriptor_loo var/feat-a.npz var/feat-b.npz [--names a b]

Each NPZ is what ``kinemetric features --manifest CSV --out FILE.npz`` (or ``kinemetric evaluate
--features-cache``) writes. The descriptor's scale (``fit_descriptor_scale``, ``global_robust``) is
fitted on all the file's clips, then every clip queries the others by Euclidean distance on the
scaled vectors (ties broken by index). No learning and no split: the quick screen for a descriptor
change, a few seconds for the 262 dev clips, before the project protocol (``kinemetric evaluate``,
many seeds) confirms it. Prints markdown: overall and per class, each file's score and, from the
second file on, its difference to the first.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from kinemetric.features.descriptor import fit_descriptor_scale


def loo_scores(x: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Leave-one-out R-precision of every clip, Euclidean distance, ties broken by index.

    Parameters
    ----------
    x : ndarray of shape (n_clips, n_features)
        Scaled vectors.
    labels : ndarray of shape (n_clips,)
        Class of every clip.

    Returns
    -------
    ndarray of shape (n_clips,)
        R-precision of each clip as a query against the others; NaN for the only clip of its
        class.
    """
    sq = (x * x).sum(axis=1)
    d = sq[:, None] + sq[None, :] - 2.0 * (x @ x.T)  # (n_clips, n_clips)
    np.fill_diagonal(d, np.inf)
    scores = np.full(len(x), np.nan)
    for i in range(len(x)):
        n_rel = int((labels == labels[i]).sum()) - 1
        if n_rel == 0:
            continue
        order = np.argsort(d[i], kind="stable")[:n_rel]
        scores[i] = float((labels[order] == labels[i]).mean())
    return scores


def file_scores(path: str | Path) -> tuple[str, np.ndarray, np.ndarray]:
    """Descriptor key, labels and leave-one-out scores of one feature file."""
    with np.load(path, allow_pickle=False) as z:
        key = str(z["descriptor"])
        X, labels = z["vectors"], z["labels"]
        scale = fit_descriptor_scale(key, X, z["sketch"], z["n_frames_used"])
    return key, labels, loo_scores(X * scale, labels)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="feature NPZ files of the same clips")
    parser.add_argument("--names", nargs="+", help="column names (default: the file names)")
    args = parser.parse_args(argv)
    names = args.names or [Path(f).stem for f in args.files]
    if len(names) != len(args.files):
        parser.error(f"{len(args.files)} files but {len(names)} names")
    runs = [file_scores(f) for f in args.files]
    labels = runs[0][1]
    for f, (_, other, _) in zip(args.files[1:], runs[1:], strict=True):
        if not np.array_equal(other, labels):
            parser.error(f"{f} does not hold the clips of {args.files[0]} in the same order")
    header = " | ".join(
        f"{n} ({key})" if i == 0 else f"{n} ({key}) | diff"
        for i, (n, (key, _, _)) in enumerate(zip(names, runs, strict=True))
    )
    print(f"| class | clips | {header} |")
    print("|---|---:|" + "---:|" * (2 * len(runs) - 1))

    def row(name: str, mask: np.ndarray) -> str:
        first = float(np.nanmean(runs[0][2][mask]))
        cells = [f"{first:.3f}"]
        for _, _, s in runs[1:]:
            value = float(np.nanmean(s[mask]))
            cells += [f"{value:.3f}", f"{value - first:+.3f}"]
        return f"| {name} | {int(mask.sum())} | " + " | ".join(cells) + " |"

    print(row("**overall**", np.ones(len(labels), dtype=bool)))
    for c in np.unique(labels):
        if (labels == c).sum() > 1:
            print(row(str(c), labels == c))


if __name__ == "__main__":
    main()
