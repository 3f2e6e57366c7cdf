from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from kinemetric import synth
from kinemetric.pipeline import extract_features
from service.core.db.base import utcnow
from service.core.db.models import Clip, Job, Model
from service.core.db.queue import enqueue_training
from service.core.db.repositories import CatalogRepository, ClipRepository, ModelRepository
from service.core.modelstore import ModelStore
from tests.service.poison import write_old_vector
from worker.jobs import FunctionHandler
from worker.jobs.train import TrainHandler, decide_activation
from worker.loop import Worker

FAST = TrainHandler(grid=[{"beta_g": 0.3, "beta_sr": 0.03}])
KINDS = ("walk", "jump", "wave", "squat")


@pytest.fixture(scope="module")
def library():
    motions = synth.generate_dataset(5, kinds=KINDS, seed=0, n_frames=40)
    out = []
    for i, m in enumerate(motions):
        f = extract_features(m.to_bvh().encode(), format="bvh", name=f"{m.kind}_{i}")
        out.append((f"{m.kind}_{i}", m.kind if i % 3 else None, f))
    return out


@pytest.fixture
def ready_library(session_factory, library):
    _add_ready_clips(session_factory, library)
    return library


def _add_ready_clips(session_factory, library):
    now = utcnow()
    with session_factory() as s, s.begin():
        clips = ClipRepository(s)
        for i, (name, label, f) in enumerate(library):
            clip = clips.add(
                name=name, format="bvh", sha256=f"{i:064x}", size_bytes=1, label=label, now=now
            )
            clips.upsert_features(
                clip.id,
                vgpd=f.vgpd,
                sketch=f.sketch,
                n_frames_used=f.n_frames_used,
                body_size_m=f.body_size_m,
                config_version="fc-test",
                now=now,
            )
            clips.mark_ready(
                clip,
                frames=f.frames,
                fps=f.fps,
                duration_s=1.0,
                skeleton={"source_joints": f.source_joints, "mapped": f.mapping},
                now=now,
            )


def _retrain(session_factory, activate="auto", params=None, descriptor="vgpd@1") -> tuple[str, int]:
    with session_factory() as s, s.begin():
        job, model = enqueue_training(
            s, now=utcnow(), descriptor=descriptor, activate=activate, params=params
        )
        return job.public_id, model.version


def _work(settings, session_factory, handler=FAST, stop=None):
    worker = Worker(settings, session_factory, "w1", handlers={"train": handler})
    while worker.run_once(stop):
        pass


def _reporting(on_report) -> TrainHandler:
    """A FAST handler that calls ``on_report(fraction, message)`` before each progress report."""

    class Reporting(TrainHandler):
        def run(self, ctx):
            progress = ctx.progress

            def report(fraction, message=None):
                on_report(fraction, message)
                progress(fraction, message)

            ctx.progress = report
            return super().run(ctx)

    return Reporting(grid=FAST.grid)


def _model(session_factory, version) -> Model:
    with session_factory() as s:
        row = ModelRepository(s).get(version)
        assert row is not None
        return row


def _job(session_factory, public_id) -> Job:
    with session_factory() as s:
        return s.scalars(sa.select(Job).where(Job.public_id == public_id)).one()


def test_first_model_is_trained_stored_and_activated(settings, session_factory, ready_library):
    with session_factory() as s:
        catalog_before = CatalogRepository(s).version()
    job_id, version = _retrain(session_factory)
    _work(settings, session_factory)
    job, model = _job(session_factory, job_id), _model(session_factory, version)
    assert job.status == "done", job.last_error
    assert job.progress == 1.0 and job.progress_message.startswith(f"model {version} written")
    assert (model.status, model.active, model.error) == ("ready", True, None)
    assert (model.n_labeled, model.n_unlabeled, model.n_classes) == (13, 7, 4)
    assert set(model.params) >= {"beta_g", "beta_sr"}
    val = model.metrics["validation"]["r_precision"]
    assert 0.0 <= val <= 1.0 and "r_precision" in model.metrics["euclidean_baseline"]
    assert model.activation_note.startswith("activated")
    assert model.finished_at is not None and model.activated_at is not None
    assert model.file_path == f"models/{version}.npz"  # relative to the data folder
    stored = ModelStore(settings.model_dir).load(settings.data_dir / model.file_path)
    assert stored.components.shape[1] == 1683 and stored.feature_scale.shape == (1683,)
    assert stored.params == model.params
    with session_factory() as s:
        assert CatalogRepository(s).version() == catalog_before + 1


def test_relative_data_dir_model_loads_through_the_app(
    settings, session_factory, ready_library, tmp_path, monkeypatch
):
    # The default KINEMETRIC_DATA_DIR is the relative ./var: the recorded file path must not
    # carry it a second time (it once read var/var/models/1.npz and every search was a 500).
    from service.api.app import _model_loader

    monkeypatch.chdir(tmp_path)
    relative = settings.model_copy(update={"data_dir": Path("var")})
    _, version = _retrain(session_factory)
    _work(relative, session_factory)
    model = _model(session_factory, version)
    assert model.status == "ready", model.error
    assert model.file_path == f"models/{version}.npz"
    loaded = _model_loader(ModelStore(relative.model_dir), relative.data_dir)(model)
    assert loaded.version == version and loaded.components.shape[1] == 1683


def test_never_keeps_the_previous_model_active(settings, session_factory, ready_library):
    _, first = _retrain(session_factory, activate="always")
    _work(settings, session_factory)
    _, second = _retrain(session_factory, activate="never")
    _work(settings, session_factory)
    assert _model(session_factory, first).active is True
    model = _model(session_factory, second)
    assert (model.status, model.active) == ("ready", False)
    assert "activate='never'" in model.activation_note


def _auto_after_always(settings, session_factory, between=None) -> tuple[int, Model, int]:
    """Train model 1 (activated), run ``between(session, model_1)``, then an auto retrain.

    Returns the first version, the second model and the catalog version before the retrain.
    """
    _, first = _retrain(session_factory, activate="always")
    _work(settings, session_factory)
    if between is not None:
        with session_factory() as s, s.begin():
            between(s, ModelRepository(s).get(first))
    with session_factory() as s:
        catalog_before = CatalogRepository(s).version()
    _, second = _retrain(session_factory, activate="auto")
    _work(settings, session_factory)
    return first, _model(session_factory, second), catalog_before


def test_auto_does_not_replace_a_better_active_model(settings, session_factory, ready_library):
    """Without a comparison on the same queries, the recorded figure decides, and says so."""

    def other_descriptor_scoring_higher(s, m):
        m.metrics = {**m.metrics, "validation": {**m.metrics["validation"], "r_precision": 1.5}}
        m.descriptor = "motion@1"

    first, model, catalog_before = _auto_after_always(
        settings, session_factory, other_descriptor_scoring_higher
    )
    assert _model(session_factory, first).active is True
    assert model.status == "ready" and model.active is False
    assert f"below that of the active model {first}" in model.activation_note
    assert "recorded on its own validation clips" in model.activation_note
    assert f"model {first} is on motion@1" in model.activation_note
    validation = model.report["validation"]
    assert validation["active_version"] == first and validation["new_minus_active"] is None
    with session_factory() as s:
        assert CatalogRepository(s).version() == catalog_before  # search did not change


def test_a_tie_on_the_same_clips_keeps_the_active_model(settings, session_factory, ready_library):
    """Issue 13 item 3: a retrain within noise of the active model keeps it, and says so."""
    first, model, catalog_before = _auto_after_always(settings, session_factory)
    assert _model(session_factory, first).active is True
    assert (model.status, model.active) == ("ready", False)
    note = model.activation_note
    assert note.startswith("tie: ") and note.endswith("so kept the active model"), note
    validation = model.report["validation"]
    paired = validation["new_minus_active"]
    assert validation["active_version"] == first and paired["verdict"] == "tie"
    assert paired["n_queries"] == validation["n_queries"] > 1
    assert f"on {paired['n_queries']} queries" in note and "(2 se)" in note
    assert validation["active"] == validation["new"]  # the same configuration on the same clips
    assert "refitted on the same clips" in validation["active_basis"]
    assert model.report["training_set"] == _model(session_factory, first).report["training_set"]
    with session_factory() as s:
        assert CatalogRepository(s).version() == catalog_before


def test_a_tie_after_new_labels_activates_the_model_fitted_on_them(
    settings, session_factory, ready_library
):
    def label_one_more_clip(s, _):
        row = s.scalars(sa.select(Clip).where(Clip.label.is_(None)).order_by(Clip.id)).first()
        ClipRepository(s).update(row, now=utcnow(), label=row.name.split("_")[0])

    first, model, _ = _auto_after_always(settings, session_factory, label_one_more_clip)
    assert model.active is True and _model(session_factory, first).active is False
    assert model.activation_note.startswith("tie: "), model.activation_note
    assert "activated: the clips changed since model" in model.activation_note
    assert model.report["validation"]["new_minus_active"]["verdict"] == "tie"
    before = _model(session_factory, first).report["training_set"]
    assert model.report["training_set"]["n_labeled"] == before["n_labeled"] + 1
    assert model.report["training_set"]["sha256"] != before["sha256"]


def test_the_report_records_what_was_fitted_and_measured(settings, session_factory, ready_library):
    from service.api.schemas import ModelOut

    now = utcnow()
    with session_factory() as s, s.begin():  # a labeled ready clip without the vector trained on
        clips = ClipRepository(s)
        lone = clips.add(
            name="lone", format="bvh", sha256="e" * 64, size_bytes=1, label="cartwheel", now=now
        )
        clips.mark_ready(lone, frames=40, fps=30.0, duration_s=1.0, skeleton={}, now=now)
    _, version = _retrain(session_factory)
    _work(settings, session_factory)
    model = _model(session_factory, version)
    assert model.status == "ready", model.error
    report = model.report
    fitted = report["fitted"]
    assert fitted["params"] == model.params == {"beta_g": 0.3, "beta_sr": 0.03}
    assert fitted["semi_supervised"] is True and fitted["fallback"] is None
    assert fitted["applied"]["beta_g"] == 0.3 and fitted["applied"]["rank"] >= 1
    classes = {c["label"]: c for c in report["classes"]}
    assert set(classes) == set(KINDS)
    assert sum(c["n_clips"] for c in classes.values()) == model.n_labeled
    assert all(c["n_fit"] + c["n_validation"] == c["n_clips"] for c in classes.values())
    assert [c["label"] for c in report["left_out"]] == ["cartwheel"]
    assert "no vgpd@1 vector" in report["left_out"][0]["reason"]
    validation = report["validation"]
    assert validation["new"] == model.metrics["validation"]["r_precision"]
    assert validation["euclidean"] == model.metrics["euclidean_baseline"]["r_precision"]
    assert validation["n_queries"] == sum(c["n_validation"] for c in classes.values())
    assert validation["new_minus_euclidean"]["mean"] == pytest.approx(
        validation["new"] - validation["euclidean"]
    )
    assert validation["active"] is None and validation["new_minus_active"] is None
    assert report["training_set"]["n_unlabeled"] == model.n_unlabeled
    out = ModelOut.model_validate(model)  # the API's typed view reads it
    assert out.report is not None and out.report.validation.n_queries == validation["n_queries"]


def test_too_few_labels_fails_the_model_with_the_reason(settings, session_factory, library):
    now = utcnow()
    with session_factory() as s, s.begin():
        clips = ClipRepository(s)
        for i, (name, _, f) in enumerate(library[:4]):
            clip = clips.add(
                name=name,
                format="bvh",
                sha256=f"{i:064x}",
                size_bytes=1,
                label="walk" if i == 0 else None,
                now=now,
            )
            clips.upsert_features(
                clip.id,
                vgpd=f.vgpd,
                sketch=f.sketch,
                n_frames_used=40,
                body_size_m=1.7,
                config_version="fc-test",
                now=now,
            )
            clips.mark_ready(clip, frames=40, fps=30, duration_s=1.0, skeleton={}, now=now)
    job_id, version = _retrain(session_factory)
    _work(settings, session_factory)
    job, model = _job(session_factory, job_id), _model(session_factory, version)
    assert job.status == "failed" and job.attempts == 1
    assert model.status == "failed" and model.active is False
    assert model.error == job.last_error and "label" in model.error


def test_no_ready_clips_fails_the_model(settings, session_factory):
    _, version = _retrain(session_factory)
    _work(settings, session_factory)
    model = _model(session_factory, version)
    assert model.status == "failed" and "no ready clips" in model.error


def test_stopping_releases_the_training_job(settings, session_factory, ready_library):
    job_id, version = _retrain(session_factory)
    stop = threading.Event()

    class StopDuringFit(TrainHandler):
        def run(self, ctx):
            stop.set()  # SIGTERM while the snapshot is taken
            return super().run(ctx)

    worker = Worker(settings, session_factory, "w1", handlers={"train": StopDuringFit()})
    assert worker.run_once(stop) is True
    job, model = _job(session_factory, job_id), _model(session_factory, version)
    assert (job.status, job.attempts) == ("queued", 0)
    assert model.status == "training"  # the next worker trains it
    assert not ModelStore(settings.model_dir).exists(version)


def test_a_lost_lease_writes_no_model_row(settings, session_factory, ready_library):
    job_id, version = _retrain(session_factory)

    def steal(ctx):
        apply = FAST.run(ctx)
        with session_factory() as s, s.begin():  # another worker took the job meanwhile
            s.execute(sa.update(Job).values(worker_id="w2"))
        return apply

    _work(settings, session_factory, FunctionHandler(steal, failed=FAST.on_failed))
    model = _model(session_factory, version)
    assert (model.status, model.active) == ("training", False)


@pytest.mark.parametrize(
    ("rule", "val", "base", "active_val", "expected"),
    [
        ("auto", 0.6, 0.5, None, True),
        ("auto", 0.6, 0.5, 0.6, True),  # no paired comparison, "not below" the recorded figure
        ("auto", 0.6, 0.5, 0.7, False),
        ("auto", 0.49, 0.5, None, False),  # loses to Euclidean: never
        ("always", 0.1, 0.5, 0.9, True),
        ("never", 0.9, 0.1, None, False),
    ],
)
def test_activation_rules(rule, val, base, active_val, expected):
    metrics = {"validation": {"r_precision": val}, "euclidean_baseline": {"r_precision": base}}
    active = None
    if active_val is not None:
        active = Model(version=1, metrics={"validation": {"r_precision": active_val}})
    activate, note = decide_activation(rule, metrics, active)
    assert activate is expected
    assert note.startswith("activated" if expected else "not activated")
    if rule == "auto" and val < base:
        assert "Euclidean baseline" in note


def _paired(mean, se, verdict, n=72):
    return {"mean": mean, "se": se, "n_queries": n, "tie_se": 2.0, "verdict": verdict}


@pytest.mark.parametrize(
    ("verdict", "same_clips", "expected", "start"),
    [
        ("better", True, True, "activated: "),
        ("worse", False, False, "not activated: "),
        ("tie", True, False, "tie: "),
        ("tie", False, True, "tie: "),
    ],
)
def test_auto_decides_on_the_paired_difference_with_the_active_model(
    verdict, same_clips, expected, start
):
    mean = {"better": 0.05, "worse": -0.05, "tie": -0.003}[verdict]
    metrics = {"validation": {"r_precision": 0.712}, "euclidean_baseline": {"r_precision": 0.6}}
    report = {
        "validation": {
            "active": 0.715,
            "active_version": 3,
            "new_minus_active": _paired(mean, 0.0055, verdict),
            "new_minus_euclidean": _paired(0.112, 0.02, "better"),
        },
        "training_set": {"sha256": "a", "n_labeled": 80, "n_unlabeled": 20, "n_classes": 4},
    }
    fingerprint = "a" if same_clips else "b"
    active = Model(
        version=3,
        metrics={"validation": {"r_precision": 0.1}},  # the recorded figure no longer decides
        report={"training_set": {"sha256": fingerprint}},
        n_labeled=80,
        n_unlabeled=20,
        n_classes=4,
    )
    activate, note = decide_activation("auto", metrics, active, report)
    assert activate is expected and note.startswith(start), note
    assert "new 0.712 vs 0.715" in note and "on 72 queries" in note
    band = f"{mean:+.3f} ± 0.011 (2 se)"
    assert band in note, note
    if verdict == "tie":
        assert note.endswith("kept the active model") if same_clips else "clips changed" in note
    other = Model(version=4, metrics={"validation": {"r_precision": 0.9}})  # not the one compared
    activate, note = decide_activation("auto", metrics, other, report)
    assert activate is False and "recorded on its own validation clips" in note


@pytest.mark.slow
def test_the_default_grid_trains_too(tmp_path, library):
    from kinemetric.evaluate.selection import DEFAULT_GRID
    from service.core.db.engine import make_engine, make_session_factory
    from service.core.db.migrate import upgrade
    from service.core.settings import Settings
    from worker.jobs.train import HANDLER

    url = f"sqlite:///{tmp_path / 'k.db'}"  # one backend is enough for the full grid
    upgrade(url)
    settings = Settings(database_url=url, data_dir=tmp_path / "var")
    engine = make_engine(url)
    try:
        factory = make_session_factory(engine)
        _add_ready_clips(factory, library)
        job_id, version = _retrain(factory)
        _work(settings, factory, HANDLER)
        model = _model(factory, version)
    finally:
        engine.dispose()
    assert model.status == "ready", model.error
    assert len(model.metrics["grid"]) == len(DEFAULT_GRID) == 12
    assert np.isfinite(model.metrics["validation"]["r_precision"])


def test_a_training_cancelled_mid_fit_stops_and_its_model_ends_failed(
    settings, session_factory, ready_library
):
    from service.api.services.jobs import cancel_job

    job_id, version = _retrain(session_factory)
    reports = []

    def cancel_during_fit(fraction, message):
        reports.append(fraction)
        if len(reports) == 2:  # the admin cancels once the fit has begun
            with session_factory() as s:
                cancel_job(s, job_id)

    handler = _reporting(cancel_during_fit)
    Worker(settings, session_factory, "w1", handlers={"train": handler}).run_once()
    job, model = _job(session_factory, job_id), _model(session_factory, version)
    assert (job.status, job.last_error) == ("cancelled", "cancelled by an admin")
    assert (model.status, model.error, model.active) == ("failed", "cancelled by an admin", False)
    assert len(reports) == 2  # it stopped at the report after the cancel
    assert not ModelStore(settings.model_dir).exists(version)


@pytest.mark.parametrize("bad_value", [4.76e43, np.inf])
def test_a_clip_with_unusable_features_is_left_out_of_training(
    settings, session_factory, ready_library, bad_value
):
    """Issue 10 item 1: one row beyond float32 (or inf) made training fail for everyone."""
    _, _, f = ready_library[0]
    vgpd = f.vgpd.copy()
    vgpd[17] = bad_value  # what a root coordinate of 1e25 (or 1e160) in one frame gives
    with session_factory() as s, s.begin():
        clips = ClipRepository(s)
        now = utcnow()
        clip = clips.add(
            name="poisoned", format="bvh", sha256="f" * 64, size_bytes=1, label="walk", now=now
        )
        clips.upsert_features(
            clip.id,
            vgpd=f.vgpd,
            sketch=f.sketch * np.float32(1e30),  # beyond float32 once squared by the scale fit
            n_frames_used=f.n_frames_used,
            body_size_m=f.body_size_m,
            config_version="fc-old",
            now=now,
        )
        write_old_vector(s, clip.id, vgpd)  # as a version without the finite checks stored it
        clips.mark_ready(clip, frames=40, fps=30.0, duration_s=1.0, skeleton={}, now=now)
        bad_id = clip.public_id
    job_id, version = _retrain(session_factory)
    _work(settings, session_factory)
    job, model = _job(session_factory, job_id), _model(session_factory, version)
    assert job.status == "done", job.last_error
    assert model.status == "ready" and model.active
    assert (model.n_labeled, model.n_unlabeled) == (13, 7)  # the poisoned clip is not counted
    assert "left out 1 clip(s)" in job.progress_message and bad_id in job.progress_message


def test_training_progress_names_each_step(settings, session_factory, ready_library):
    """Issue 13 item 5: snapshot, configuration i of n, refit, writing."""
    job_id, version = _retrain(session_factory)
    messages = []
    _work(
        settings,
        session_factory,
        handler=_reporting(lambda fraction, message: messages.append(message or "")),
    )
    assert _job(session_factory, job_id).status == "done"
    n = len(FAST.grid)
    steps = ["snapshot: ", f"configuration 1 of {n}: ", "refit", f"writing model {version}"]
    firsts = [next(i for i, m in enumerate(messages) if m.startswith(s)) for s in steps]
    assert firsts == sorted(firsts), messages


def test_the_snapshot_is_stacked_while_its_clips_are_dropped():
    from service.core.db.repositories import ReadyClip
    from worker.jobs.train import UNLABELED, _snapshot_arrays

    rng = np.random.default_rng(0)
    clips = [
        ReadyClip(
            id=i,
            public_id=f"c_{i}",
            name=f"clip {i}",
            label=None if i % 2 else f"class {i % 3}",
            vector=rng.random(7),
            sketch=np.sort(rng.random((5, 4)), axis=0).astype(np.float32),
            n_frames_used=10 + i,
        )
        for i in range(6)
    ]
    want = list(clips)
    X, sketches, counts, y = _snapshot_arrays(clips)
    assert clips == []  # no clip keeps its arrays alive beside the stacked ones
    np.testing.assert_array_equal(X, np.stack([c.vector for c in want]))
    np.testing.assert_array_equal(sketches, np.stack([c.sketch for c in want]))
    assert sketches.dtype == np.float32 and counts.tolist() == [10, 11, 12, 13, 14, 15]
    assert y.tolist() == [UNLABELED if c.label is None else c.label for c in want]


def _add_take(session_factory, library, *, duration_s, label=None) -> str:
    """A ready clip of ``duration_s`` seconds, unlabeled unless ``label``: a long take."""
    _, _, f = library[1]
    now = utcnow()
    with session_factory() as s, s.begin():
        clips = ClipRepository(s)
        take = clips.add(
            name="take", format="bvh", sha256="a" * 64, size_bytes=1, label=label, now=now
        )
        clips.upsert_features(
            take.id,
            vgpd=f.vgpd * 1.5,  # not a copy of a library clip
            sketch=f.sketch,
            n_frames_used=int(30 * duration_s),
            body_size_m=f.body_size_m,
            config_version="fc-test",
            now=now,
        )
        clips.mark_ready(
            take, frames=int(30 * duration_s), fps=30.0, duration_s=duration_s, skeleton={},
            now=now,
        )  # fmt: skip
        return take.public_id


def test_a_long_unlabeled_take_is_left_out_of_training_and_said_so(
    settings, session_factory, ready_library
):
    """Issue 16: a take among the unlabeled clips became a hub of clip search after a retrain."""
    from service.api.schemas import ModelOut

    take_id = _add_take(session_factory, ready_library, duration_s=120.0)
    job_id, version = _retrain(session_factory)
    _work(settings, session_factory)
    job, model = _job(session_factory, job_id), _model(session_factory, version)
    assert job.status == "done", job.last_error
    assert (model.n_labeled, model.n_unlabeled) == (13, 7)  # the take is not counted
    takes = model.report["long_takes"]
    assert takes["n_clips"] == 1 and takes["clips"] == [take_id]
    assert takes["longest_labeled_s"] == 1.0 and takes["threshold_s"] == 2.5
    assert takes["note"] == (
        "left out of training: 1 unlabeled clip(s) longer than 2.5 s (2.5 x the longest labeled "
        "clip, 1.0 s): long takes are searched by their segments"
    )
    assert takes["note"] in job.progress_message
    out = ModelOut.model_validate(model)
    assert out.report is not None and out.report.long_takes is not None
    assert out.report.long_takes.clips == [take_id]


def _components(settings, session_factory) -> tuple[np.ndarray, dict | None]:
    _, version = _retrain(session_factory, activate="never")
    _work(settings, session_factory)
    model = _model(session_factory, version)
    assert model.status == "ready", model.error
    stored = ModelStore(settings.model_dir).load(settings.data_dir / model.file_path)
    return stored.components, model.report


def test_without_long_clips_the_fit_is_unchanged(
    settings, session_factory, ready_library, monkeypatch
):
    """A clip as long as a labeled one (or a labeled take) is kept: the same model, to the bit."""
    import worker.jobs.train as train

    _add_take(session_factory, ready_library, duration_s=2.5)  # not longer than 2.5 x 1 s
    with_rule, report = _components(settings, session_factory)
    assert report is not None
    assert report["long_takes"]["n_clips"] == 0 and report["long_takes"]["note"] is None
    monkeypatch.setattr(train, "_without_long_takes", lambda clips: (clips, {"n_clips": 0}))
    without_rule, _ = _components(settings, session_factory)
    np.testing.assert_array_equal(without_rule, with_rule)


def test_a_labeled_take_sets_the_bar_and_is_kept(settings, session_factory, ready_library):
    _add_take(session_factory, ready_library, duration_s=120.0, label="walk")
    _, version = _retrain(session_factory)
    _work(settings, session_factory)
    model = _model(session_factory, version)
    assert model.status == "ready", model.error
    assert (model.n_labeled, model.n_unlabeled) == (14, 7)
    assert model.report["long_takes"]["threshold_s"] == 300.0
    assert model.report["long_takes"]["n_clips"] == 0


def test_the_long_take_rule_returns_the_same_snapshot_when_nothing_qualifies():
    from service.core.db.repositories import ReadyClip
    from worker.jobs.train import _without_long_takes

    def clip(i, label, duration_s):
        return ReadyClip(
            id=i, public_id=f"c_{i}", name=f"clip {i}", label=label, vector=np.zeros(3),
            sketch=np.zeros((2, 3), np.float32), n_frames_used=30, duration_s=duration_s,
        )  # fmt: skip

    clips = [clip(1, "a", 4.0), clip(2, None, 10.0), clip(3, None, None), clip(4, "b", 2.0)]
    kept, report = _without_long_takes(clips)
    assert kept is clips and report["n_clips"] == 0 and report["threshold_s"] == 10.0
    kept, report = _without_long_takes([*clips, clip(5, None, 10.5)])
    assert [c.id for c in kept] == [1, 2, 3, 4] and report["clips"] == ["c_5"]


def test_the_log_filter_matches_the_learners_fallback_warning():
    # The train job keeps this warning out of the server's log (the report records it): the
    # filter's pattern must match the text the learner really warns with.
    import re

    from kinemetric.learn import make_learner
    from worker.jobs.train import FALLBACK_WARNING

    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(12, 20)), np.repeat([0, 1, 2], 4)  # no unlabeled clip
    with pytest.warns(UserWarning, match="need unlabeled clips") as seen:
        make_learner("semi_supervised").fit(X, y)
    assert any(re.match(FALLBACK_WARNING, str(w.message)) for w in seen)
