"""End to end: ``kinemetric evaluate`` on a tiny manifest of BVH files written here."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from kinemetric.cli import main

# name, parent, offset (cm): a small Biovision-style skeleton the canonical mapping understands.
_JOINTS = [
    ("Hips", None, (0, 0, 0)),
    ("Spine", "Hips", (0, 10, 0)),
    ("Neck", "Spine", (0, 40, 0)),
    ("Head", "Neck", (0, 12, 0)),
    ("LeftArm", "Spine", (18, 35, 0)),
    ("LeftForeArm", "LeftArm", (28, 0, 0)),
    ("LeftHand", "LeftForeArm", (25, 0, 0)),
    ("RightArm", "Spine", (-18, 35, 0)),
    ("RightForeArm", "RightArm", (-28, 0, 0)),
    ("RightHand", "RightForeArm", (-25, 0, 0)),
    ("LeftUpLeg", "Hips", (10, -5, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -42, 0)),
    ("LeftFoot", "LeftLeg", (0, -40, 0)),
    ("RightUpLeg", "Hips", (-10, -5, 0)),
    ("RightLeg", "RightUpLeg", (0, -42, 0)),
    ("RightFoot", "RightLeg", (0, -40, 0)),
]
# Which joint swings (and about which axis) in each motion class.
_CLASSES = {
    "wave_left": ("LeftArm", 2),
    "wave_right": ("RightArm", 2),
    "kick_left": ("LeftUpLeg", 1),
    "kick_right": ("RightUpLeg", 1),
    "nod": ("Neck", 1),
    "twist": ("Spine", 0),
}


def _hierarchy() -> str:
    children: dict[str | None, list[int]] = {}
    for i, (_, parent, _) in enumerate(_JOINTS):
        children.setdefault(parent, []).append(i)
    lines: list[str] = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        name, parent, offset = _JOINTS[i]
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if parent is None else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {offset[0]:.2f} {offset[1]:.2f} {offset[2]:.2f}")
        if parent is None:
            lines.append(
                f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
            )
        else:
            lines.append(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation")
        kids = children.get(name, [])
        for k in kids:
            emit(k, depth + 1)
        if not kids:
            lines.append(f"{pad}  End Site")
            lines.append(pad + "  {")
            lines.append(f"{pad}    OFFSET 0.00 5.00 0.00")
            lines.append(pad + "  }")
        lines.append(pad + "}")

    emit(0, 0)
    return "\n".join(lines)


def _write_bvh(path: Path, label: str, rng: np.random.Generator, n_frames: int = 40) -> None:
    joint, axis = _CLASSES[label]
    j = [n for n, _, _ in _JOINTS].index(joint)
    t = np.arange(n_frames) / 30.0
    values = rng.normal(scale=1.0, size=(n_frames, 6 + 3 * (len(_JOINTS) - 1)))  # jitter, degrees
    values[:, :3] = [0.0, 95.0, 0.0] + np.outer(t, [0.0, 0.0, 20.0])  # walk forward slowly
    amplitude = rng.uniform(30, 60)
    col = 6 + 3 * (j - 1) + axis if j else 3 + axis
    values[:, col] += amplitude * np.sin(2 * np.pi * rng.uniform(0.8, 1.5) * t)
    body = "\n".join(" ".join(f"{v:.4f}" for v in row) for row in values)
    path.write_text(
        f"{_hierarchy()}\nMOTION\nFrames: {n_frames}\nFrame Time: {1 / 30:.6f}\n{body}\n"
    )


def write_tiny_manifest(root: Path, per_class: int = 10) -> Path:
    """Write ``per_class`` BVH clips of each of 6 classes under ``root`` and their manifest."""
    rng = np.random.default_rng(0)
    rows = []
    for c, label in enumerate(_CLASSES):
        source = "studio_a" if c % 2 == 0 else "studio_b"
        folder = root / source / label
        folder.mkdir(parents=True)
        for k in range(per_class):
            path = folder / f"{label}_{k}.bvh"
            _write_bvh(path, label, rng)
            rows.append({"path": f"{source}/{label}/{path.name}", "label": label, "format": "bvh"})
    manifest = root / "manifest.csv"
    with manifest.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["path", "label", "format", "skeleton"])
        writer.writeheader()
        writer.writerows({**r, "skeleton": ""} for r in rows)
    return manifest


@pytest.fixture
def tiny_manifest(tmp_path: Path) -> Path:
    return write_tiny_manifest(tmp_path / "clips")


def test_evaluate_writes_the_three_reports(tiny_manifest: Path, tmp_path: Path):
    out = tmp_path / "eval"
    code = main(
        [
            "evaluate",
            "--manifest",
            str(tiny_manifest),
            "--seeds",
            "2",
            "--methods",
            "euclidean,supervised,semi_supervised,semi_supervised#no_g,selected",
            "--params",
            "semi_supervised#no_g.beta_g=0",
            "--no-progress",
            # The report's mechanics, on the cheaper descriptor (test_jobs_and_descriptor_options
            # covers the default one).
            "--descriptor",
            "vgpd",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["seeds"] == [0, 1]
    assert isinstance(report["n_queries"], int) and report["n_queries"] == 6
    assert list(report["methods"]) == [
        "euclidean",
        "supervised",
        "semi_supervised",
        "semi_supervised#no_g",
        "selected",
    ]
    for entry in report["methods"].values():
        for metric in ("r_precision", "map", "nn1"):
            assert {"mean", "std"} <= set(entry[metric])
            assert 0.0 <= entry[metric]["mean"] <= 1.0
            for group in ("labeled", "unlabeled_only"):
                assert {"mean", "std"} <= set(entry["groups"][group][metric])
        assert set(entry["within_source"]["per_source"]) == {"studio_a", "studio_b"}
    assert report["config"]["methods"]["semi_supervised#no_g"]["params"] == {"beta_g": 0}
    for seed_entry in report["methods"]["selected"]["per_seed"]:
        assert {"chosen", "beats_euclidean"} <= set(seed_entry["details"])
    md = (out / "report.md").read_text()
    assert "| semi_supervised#no_g |" in md
    assert (out / "pr_curves.png").read_bytes()[:4] == b"\x89PNG"
    # The feature cache is reused: a second run does not extract again and gives the same numbers.
    cache = out / "features.npz"
    assert cache.is_file()
    stamp = cache.stat().st_mtime_ns
    code = main(
        ["evaluate", "--manifest", str(tiny_manifest), "--seeds", "2", "--methods", "euclidean",
         "--no-progress", "--descriptor", "vgpd", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    assert cache.stat().st_mtime_ns == stamp
    again = json.loads((out / "report.json").read_text())["methods"]["euclidean"]
    first = report["methods"]["euclidean"]
    for key in ("r_precision", "map", "nn1", "groups", "within_source", "pr_curve"):
        assert again[key] == first[key]


def test_bad_method_name_is_a_usage_error(tiny_manifest: Path, tmp_path: Path, capsys):
    code = main(
        ["evaluate", "--manifest", str(tiny_manifest), "--methods", "euclidean,magic",
         "--out", str(tmp_path / "x")]
    )  # fmt: skip
    assert code == 2
    assert "unknown method 'magic'" in capsys.readouterr().err


def test_learner_refusing_its_parameters_is_a_clean_error(tiny_manifest: Path, tmp_path, capsys):
    code = main(
        ["evaluate", "--manifest", str(tiny_manifest), "--methods", "semi_supervised", "--seeds",
         "1", "--params", "semi_supervised.beta_s=0", "--no-progress", "--out", str(tmp_path / "x")]
    )  # fmt: skip
    assert code == 2
    assert "beta_s=0" in capsys.readouterr().err


def test_params_and_seeds_parsing():
    from kinemetric.commands.evaluate import parse_params, parse_seeds

    assert parse_seeds("3") == [0, 1, 2]
    assert parse_seeds("5, 9") == [5, 9]
    with pytest.raises(ValueError, match="distinct"):
        parse_seeds("1,1")
    with pytest.raises(ValueError, match="at least 1"):
        parse_seeds("0")
    assert parse_params(['{"lda": {"n_components": 3}}', "lda.solver=eigen,nca.max_iter=5"]) == {
        "lda": {"n_components": 3, "solver": "eigen"},
        "nca": {"max_iter": 5},
    }
    assert parse_params(["a#v.x=[1,2],a#v.y=true"]) == {"a#v": {"x": [1, 2], "y": True}}
    with pytest.raises(ValueError, match="METHOD.key=value"):
        parse_params(["beta_g=0.3"])


def test_sources_come_from_details_then_column_then_folder(tmp_path: Path):
    from kinemetric.commands.evaluate import read_sources

    manifest = tmp_path / "manifest.csv"
    manifest.write_text("path,label\n")
    rows = [{"path": "studio_a/x/1.bvh", "label": "x"}, {"path": "studio_b/y/2.bvh", "label": "y"}]
    assert read_sources(manifest, rows).tolist() == ["studio_a", "studio_b"]
    with_column = [{**r, "source": "col"} for r in rows]
    assert read_sources(manifest, with_column).tolist() == ["col", "col"]
    (tmp_path / "clip_details.csv").write_text(
        "path,source\nstudio_a/x/1.bvh,A\nstudio_b/y/2.bvh,B\n"
    )
    assert read_sources(manifest, with_column).tolist() == ["A", "B"]
    assert read_sources(manifest, with_column, source_from="folder").tolist() == [
        "studio_a",
        "studio_b",
    ]


def test_jobs_and_descriptor_options(tiny_manifest: Path, tmp_path: Path):
    reports = {}
    for jobs, descriptor in ((1, "motion"), (2, "motion"), (1, "vgpd")):
        out = tmp_path / f"eval-{jobs}-{descriptor}"
        args = ["evaluate", "--manifest", str(tiny_manifest), "--seeds", "3", "--methods"]
        args += ["euclidean,supervised", "--no-progress", "--out", str(out)]
        args += ["--jobs", str(jobs), "--descriptor", descriptor]
        args += ["--features-cache", str(tmp_path / f"cache-{descriptor}.npz")]
        assert main(args) == 0
        reports[jobs, descriptor] = json.loads((out / "report.json").read_text())
    one, two, vgpd = reports[1, "motion"], reports[2, "motion"], reports[1, "vgpd"]
    assert one["config"]["descriptor"] == "motion@1" and vgpd["config"]["descriptor"] == "vgpd@1"
    for method in ("euclidean", "supervised"):
        assert one["methods"][method]["per_seed"] == [
            {**row, "fit_seconds": a["fit_seconds"]}
            for row, a in zip(
                two["methods"][method]["per_seed"],
                one["methods"][method]["per_seed"],
                strict=True,
            )
        ]
    assert one["methods"]["euclidean"]["embed_dims"]["mean"] == 3655
    assert vgpd["methods"]["euclidean"]["embed_dims"]["mean"] == 1683
