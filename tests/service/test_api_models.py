"""/v1/models, /v1/admin/retrain, /v1/admin/models/{v}/activate and /v1/jobs/{id}."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.db.base import utcnow
from service.core.db.repositories import ModelRepository
from tests.service.helpers import bvh_bytes, install_model, make_ready, upload


def _labeled(client, app, labels):
    rng = np.random.default_rng(11)
    ids = []
    for i, lab in enumerate(labels):
        clip = upload(client, bvh_bytes(300 + i), label=lab).json()
        make_ready(app, clip["id"], rng.random(1683))
        ids.append(clip["id"])
    return ids


def test_models_empty_and_no_active(client):
    assert client.get("/v1/models").json() == {"items": []}
    r = client.get("/v1/models/active")
    assert r.status_code == 404 and "Euclidean" in r.json()["detail"]


def test_models_list_and_active(client, app):
    v1 = install_model(app, np.ones((2, 1683)), np.ones(1683))
    v2 = install_model(app, np.ones((3, 1683)), np.ones(1683), activate=False)
    items = client.get("/v1/models").json()["items"]
    assert [m["version"] for m in items] == [v2, v1]
    assert [m["active"] for m in items] == [False, True]
    model = client.get("/v1/models/active").json()
    assert model["version"] == v1 and model["status"] == "ready"
    assert model["params"] == {"n_components": 2}
    assert model["metrics"]["validation"]["r_precision"] == 0.5
    assert {"created_at", "finished_at", "n_labeled", "n_unlabeled", "n_classes", "error"} <= set(
        model
    )


REPORT = {
    "fitted": {
        "params": {"beta_g": 0.03, "beta_sr": 0.1},
        "applied": {"beta_g": 0.0, "beta_sr": 0.0, "semi_supervised": False, "rank": 3},
        "semi_supervised": False,
        "fallback": "beta_g=0.03 and beta_sr=0.1 need unlabeled clips, but y has 0; ...",
    },
    "classes": [
        {"label": "run", "n_clips": 2, "n_fit": 1, "n_validation": 1},
        {"label": "walk", "n_clips": 2, "n_fit": 2, "n_validation": 0},
    ],
    "left_out": [{"label": "walk", "n_clips": 2, "reason": "all kept for fitting"}],
    "validation": {
        "n_queries": 72,
        "new": 0.712,
        "euclidean": 0.6,
        "active": 0.715,
        "active_version": 1,
        "active_basis": "the configuration of model 1 refitted on the same clips",
        "new_minus_euclidean": {
            "mean": 0.112,
            "se": 0.02,
            "n_queries": 72,
            "tie_se": 2.0,
            "verdict": "better",
        },
        "new_minus_active": {
            "mean": -0.003,
            "se": 0.0055,
            "n_queries": 72,
            "tie_se": 2.0,
            "verdict": "tie",
        },
    },
    "training_set": {"sha256": "ab" * 32, "n_labeled": 4, "n_unlabeled": 0, "n_classes": 2},
}


def test_models_carry_the_training_report(client, app):
    """Issue 13 item 3: the report is typed in the API; a model without one says null."""
    legacy = install_model(app, np.ones((2, 1683)), np.ones(1683))
    version = install_model(app, np.ones((2, 1683)), np.ones(1683), activate=False)
    with app.state.session_factory() as s, s.begin():
        ModelRepository(s).get(version).report = REPORT
    by_version = {m["version"]: m for m in client.get("/v1/models").json()["items"]}
    assert by_version[legacy]["report"] is None
    report = by_version[version]["report"]
    assert report == REPORT
    schema = client.get("/openapi.json").json()["components"]["schemas"]
    assert {"ModelReport", "PairedDifference", "ValidationReport"} <= set(schema)
    verdict = schema["PairedDifference"]["properties"]["verdict"]
    assert verdict["enum"] == ["better", "worse", "tie"]


@pytest.mark.parametrize(
    "headers",
    [{}, {"Authorization": "Bearer wrong-token"}, {"Authorization": "Basic abc"}],
)
def test_admin_endpoints_need_the_token(client, app, headers):
    install_model(app, np.ones((2, 1683)), np.ones(1683))
    r = client.post("/v1/admin/retrain", json={}, headers=headers)
    assert r.status_code == 401
    assert "www-authenticate" in {k.lower() for k in r.headers}
    assert client.post("/v1/admin/models/1/activate", headers=headers).status_code == 401


def test_retrain_with_too_few_labels_says_how_many_are_needed(client, app, admin):
    _labeled(client, app, ["walk", "walk", "run", None])
    r = client.post("/v1/admin/retrain", json={}, headers=admin)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "need at least 8 labeled" in detail and "there are 3 labeled" in detail


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"n_compnents": 5}, "unknown training parameter 'n_compnents'"),
        ({"n_components": 0}, "out of range"),
        ({"n_components": 2.5}, "must be an integer"),
        ({"beta_g": -1}, "out of range"),
        ({"beta_g": "lots"}, "finite number"),
        ({"ridge": 0}, "out of range"),
        ({"gamma": 0.01}, "unknown training parameter"),
        ({"progress": None}, "unknown training parameter"),
        ({"norm": "per_clip"}, "is not one of"),
        ({"norm": "minmax"}, "not one of"),
        ({"max_iter": 10_000}, "params.max_iter=10000 is out of range (must be >= 1 and <= 1000)"),
        ({"tol": 1e-300}, "params.tol=1e-300 is out of range (must be >= 1e-12 and <= 1.0)"),
        ({"tol": 0}, "out of range"),
    ],
)
def test_retrain_refuses_bad_params(client, admin, params, message):
    r = client.post("/v1/admin/retrain", json={"params": params}, headers=admin)
    assert r.status_code == 422 and message in r.json()["detail"]


def test_retrain_refuses_bad_activate_and_unknown_fields(client, admin):
    assert (
        client.post("/v1/admin/retrain", json={"activate": "sometimes"}, headers=admin).status_code
        == 422
    )
    assert client.post("/v1/admin/retrain", json={"colour": 1}, headers=admin).status_code == 422


def test_retrain_queues_a_job_then_409_while_it_is_pending(client, app, admin):
    _labeled(client, app, ["walk"] * 5 + ["run"] * 5 + [None] * 2)
    r = client.post(
        "/v1/admin/retrain",
        json={"params": {"n_components": 4, "beta_g": 0.3}, "activate": "never"},
        headers=admin,
    )
    assert r.status_code == 202
    body = r.json()
    assert body["model_version"] == 1 and body["job_id"].startswith("j_")
    job = client.get(f"/v1/jobs/{body['job_id']}").json()
    assert job["kind"] == "train" and job["status"] == "queued" and job["model_version"] == 1
    assert job["progress"] == 0.0 and job["attempts"] == 0
    models = client.get("/v1/models").json()["items"]
    assert [(m["version"], m["status"], m["active"]) for m in models] == [(1, "training", False)]
    again = client.post("/v1/admin/retrain", headers=admin)
    assert again.status_code == 409 and body["job_id"] in again.json()["detail"]


def test_activate_for_rollback(client, app, admin, ready_clips):
    ids = ready_clips[0]
    v1 = install_model(app, np.random.default_rng(1).standard_normal((2, 1683)), np.ones(1683))
    v2 = install_model(app, np.random.default_rng(2).standard_normal((2, 1683)), np.ones(1683))
    assert client.post("/v1/search", json={"clip_id": ids[0]}).json()["model_version"] == v2
    r = client.post(f"/v1/admin/models/{v1}/activate", headers=admin)
    assert r.status_code == 200 and r.json()["version"] == v1 and r.json()["active"] is True
    assert client.get("/v1/models/active").json()["version"] == v1
    assert client.post("/v1/search", json={"clip_id": ids[0]}).json()["model_version"] == v1
    assert client.post("/v1/admin/models/99/activate", headers=admin).status_code == 404
    assert client.post("/v1/admin/models/0/activate", headers=admin).status_code == 422


def test_activating_a_model_that_is_not_ready_is_409(client, app, admin):
    with app.state.session_factory() as session, session.begin():
        version = ModelRepository(session).create(now=utcnow(), descriptor="vgpd@1").version
    r = client.post(f"/v1/admin/models/{version}/activate", headers=admin)
    assert r.status_code == 409 and "training" in r.json()["detail"]


def test_ingest_job_view_and_unknown_job(client, app):
    clip = upload(client, bvh_bytes(700)).json()
    from service.core.db.models import Job

    with app.state.session_factory() as session:
        job_id = session.query(Job).one().public_id
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["kind"] == "ingest" and job["clip_id"] == clip["id"]
    assert set(job) >= {
        "id",
        "kind",
        "status",
        "attempts",
        "error",
        "created_at",
        "started_at",
        "finished_at",
        "progress",
    }
    assert client.get("/v1/jobs/j_unknown").status_code == 404


def test_the_retrain_params_are_the_learners_parameters():
    # A rule for a name the learner does not take would pass validation and then fail the job;
    # a learner parameter without a rule could not be set at all.
    from kinemetric.learn import SemiSupervisedTraceRatio
    from kinemetric.learn.trace_ratio import PARAM_CHOICES
    from service.api.schemas import NOT_TRAINING_PARAMS, TrainingParams

    learner = SemiSupervisedTraceRatio()
    assert set(TrainingParams.model_fields) == set(learner.get_params()) - NOT_TRAINING_PARAMS
    defaults = TrainingParams().model_dump()  # the documented defaults are the learner's
    assert defaults == {name: learner.get_params()[name] for name in defaults}
    rng = np.random.default_rng(0)
    X = rng.random((24, 1683))
    y = np.array([0] * 6 + [1] * 6 + [2] * 6 + [-1] * 6)
    for name, choices in PARAM_CHOICES.items():  # every allowed value is one fit accepts
        schema = TrainingParams.model_json_schema()["properties"][name]
        assert tuple(schema["enum"]) == choices, name
        for value in choices:
            SemiSupervisedTraceRatio(n_components=4, **{name: value}).fit(X, y)


@pytest.mark.parametrize(
    "params",
    [{"rho_g": 1.0}, {"rho_s": 0.0}, {"beta_s": 0.0}, {"max_rank": 1}, {"n_components": None}],
)
def test_what_the_params_accept_the_learner_accepts(params):
    from pydantic import ValidationError

    from kinemetric.learn import SemiSupervisedTraceRatio
    from service.api.schemas import TrainingParams

    try:
        checked = TrainingParams.model_validate(params).model_dump(exclude_unset=True)
    except ValidationError:
        with pytest.raises(ValueError, match=next(iter(params))):
            SemiSupervisedTraceRatio(**params)._validate_params()
    else:
        SemiSupervisedTraceRatio(**checked)._validate_params()


def test_training_parameters_at_their_bounds_are_accepted():
    from service.api.schemas import MAX_ITER, MIN_TOL, TrainingParams

    checked = TrainingParams.model_validate({"max_iter": MAX_ITER, "tol": MIN_TOL})
    assert checked.model_dump(exclude_unset=True) == {"max_iter": 1000, "tol": 1e-12}
