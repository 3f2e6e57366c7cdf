"""Health, readiness, metrics, API keys, OpenAPI docs, CORS and secrets kept out of logs."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.core.settings import Settings
from tests.service.helpers import ADMIN_TOKEN, bvh_bytes, upload


def test_healthz(client):
    from importlib.metadata import version

    assert client.get("/healthz").json() == {"status": "ok", "version": version("kinemetric")}


def test_readyz_when_migrated(client):
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"


def test_readyz_is_503_with_a_reason_when_the_schema_is_missing(tmp_path):
    settings = Settings(
        database_url=f"sqlite:///{tmp_path / 'empty.db'}",
        data_dir=tmp_path / "d",
        admin_token=ADMIN_TOKEN,
        embedded_worker=False,
    )
    with TestClient(create_app(settings)) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and "migrations" in r.json()["detail"]
        assert c.get("/healthz").status_code == 200


def test_readyz_is_503_when_the_database_does_not_answer(tmp_path):
    settings = Settings(
        database_url="postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=1",
        data_dir=tmp_path / "d",
        admin_token=ADMIN_TOKEN,
        embedded_worker=False,
    )
    with TestClient(create_app(settings)) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and "database does not answer" in r.json()["detail"]
        assert c.get("/metrics").status_code == 200  # still answers, with catalog_up 0
        assert "kinemetric_catalog_up 0.0" in c.get("/metrics").text


def test_metrics_exposes_requests_jobs_clips_model_and_index(client, ready_clips):
    ids = ready_clips[0]
    client.post("/v1/search", json={"clip_id": ids[0]})
    client.get("/v1/clips/c_missing")
    text = client.get("/metrics").text
    assert (
        'kinemetric_http_requests_total{method="POST",route="/v1/search",status="200"} 1.0' in text
    )
    assert 'route="/v1/clips/{clip_id}",status="404"' in text
    assert (
        'kinemetric_http_request_duration_seconds_bucket{le="0.005",method="POST",route="/v1/search"}'
        in text
    )
    assert 'kinemetric_jobs{kind="ingest",status="queued"} 6.0' in text
    assert 'kinemetric_clips{status="ready"} 6.0' in text
    assert "kinemetric_active_model_version 0.0" in text
    assert "kinemetric_index_size 6.0" in text


def test_api_keys_guard_every_v1_route_but_not_health(settings):
    keyed = settings.model_copy(update={"api_keys": ("key-one-0123456789", "key-two-0123456789")})
    with TestClient(create_app(keyed)) as c:
        assert c.get("/v1/clips").status_code == 401
        assert c.get("/v1/clips", headers={"X-API-Key": "nope"}).status_code == 401
        assert c.get("/v1/clips", headers={"X-API-Key": "key-two-0123456789"}).status_code == 200
        assert c.get("/v1/models").status_code == 401
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        assert c.post("/v1/admin/retrain", headers=admin).status_code == 401  # key needed too
        r = c.post("/v1/admin/retrain", headers=admin | {"X-API-Key": "key-one-0123456789"})
        assert r.status_code == 422  # past both checks: too few labels


def test_openapi_documents_every_endpoint(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    expected = {
        ("/v1/clips", "post"),
        ("/v1/clips", "get"),
        ("/v1/clips/{clip_id}", "get"),
        ("/v1/clips/{clip_id}", "patch"),
        ("/v1/clips/{clip_id}", "delete"),
        ("/v1/clips/{clip_id}/file", "get"),
        ("/v1/search", "post"),
        ("/v1/search/upload", "post"),
        ("/v1/search/batch", "post"),
        ("/v1/labels", "get"),
        ("/v1/models", "get"),
        ("/v1/models/active", "get"),
        ("/v1/admin/retrain", "post"),
        ("/v1/admin/models/{version}/activate", "post"),
        ("/v1/admin/reindex", "post"),
        ("/v1/jobs/{job_id}", "get"),
        ("/healthz", "get"),
        ("/readyz", "get"),
        ("/metrics", "get"),
    }
    for path, method in expected:
        op = paths[path][method]
        assert op.get("summary") and op.get("description"), (path, method)
    upload_body = paths["/v1/clips"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert upload_body["schema"]["properties"]["file"]["format"] == "binary"
    assert "AdminToken" in spec["components"]["securitySchemes"]
    assert client.get("/docs").status_code == 200


def test_openapi_documents_every_form_field_and_training_parameter(client):
    """The multipart bodies and the retrain params are generated from their models (issue 11)."""
    from kinemetric.learn import SemiSupervisedTraceRatio
    from service.api.schemas import NOT_TRAINING_PARAMS

    spec = client.get("/openapi.json").json()
    paths = spec["paths"]

    def form(path: str) -> dict:
        return paths[path]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]

    forms = {
        "/v1/clips": {"file", "skeleton", "label", "name"},
        "/v1/search/upload": {
            "file",
            "skeleton",
            "k",
            "metric",
            "label",
            "name",
            "filter",
            "offset",
            "cursor",
            "explain",
            "explain_top",
            "target",
            "refine",
            "refine_candidates",
        },
        "/v1/skeleton": {"file", "skeleton", "fps", "max_frames"},
    }
    for path, fields in forms.items():
        schema = form(path)
        assert set(schema["properties"]) == fields and schema["required"] == ["file"], path
        for name in ("file", "skeleton"):
            prop = schema["properties"][name]
            assert (prop["type"], prop["format"]) == ("string", "binary"), (path, name)
        assert all(p.get("description") for p in schema["properties"].values()), path
    k = form("/v1/search/upload")["properties"]["k"]
    assert (k["type"], k["minimum"], k["maximum"], k["default"]) == ("integer", 1, 1000, 10)
    assert form("/v1/search/upload")["properties"]["metric"]["enum"] == ["learned", "euclidean"]
    assert form("/v1/skeleton")["properties"]["fps"]["exclusiveMinimum"] == 0
    params = spec["components"]["schemas"]["TrainingParams"]["properties"]
    assert set(params) == set(SemiSupervisedTraceRatio().get_params()) - NOT_TRAINING_PARAMS
    assert params["max_iter"]["maximum"] == 1000 and params["tol"]["minimum"] == 1e-12
    assert params["norm"]["enum"] == ["global_robust", "theoretical", "none"]


def test_cors_is_off_by_default(client):
    r = client.get("/healthz", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in {k.lower() for k in r.headers}


def test_admin_token_never_reaches_the_log(client, app, admin, caplog):
    caplog.set_level(logging.DEBUG)
    upload(client, bvh_bytes(1))
    client.post("/v1/admin/retrain", json={}, headers=admin)
    client.post("/v1/admin/retrain", json={}, headers={"Authorization": "Bearer guess"})
    client.get("/metrics")
    assert ADMIN_TOKEN not in caplog.text
    assert ADMIN_TOKEN not in repr(app.state.settings)


def test_generated_admin_token_is_written_0600(tmp_path, database_url):
    from service.core.db.migrate import upgrade

    upgrade(database_url)
    settings = Settings(database_url=database_url, data_dir=tmp_path / "d", embedded_worker=False)
    app = create_app(settings)
    path = tmp_path / "d" / "admin_token"
    assert path.stat().st_mode & 0o777 == 0o600
    token = path.read_text().strip()
    assert app.state.admin_token == token and len(token) >= 32
    with TestClient(app) as c:
        headers = {"Authorization": f"Bearer {token}"}
        assert c.post("/v1/admin/retrain", headers=headers).status_code == 422


def test_bad_input_never_gives_500(client, ready_clips):
    ids = ready_clips[0]
    for method, url, kwargs in [
        (
            "post",
            "/v1/search",
            {"content": b"\xff\xfe", "headers": {"Content-Type": "application/json"}},
        ),
        (
            "post",
            "/v1/clips",
            {
                "content": b"--x\r\nbroken",
                "headers": {"Content-Type": "multipart/form-data; boundary=x"},
            },
        ),
        ("patch", f"/v1/clips/{ids[0]}", {"json": ["not", "an", "object"]}),
        ("get", "/v1/clips", {"params": {"limit": "many"}}),
        ("post", "/v1/search", {"json": {"clip_id": ids[0], "k": np.inf.__repr__()}}),
    ]:
        r = getattr(client, method)(url, **kwargs)
        assert 400 <= r.status_code < 500, (url, r.status_code, r.text)
        assert isinstance(r.json()["detail"], str)


def test_module_app_is_built_on_first_access_from_the_environment(tmp_path, monkeypatch):
    import service.api.app as app_module

    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{tmp_path / 'lazy.db'}")
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", str(tmp_path / "lazy"))
    monkeypatch.setenv("KINEMETRIC_ADMIN_TOKEN", ADMIN_TOKEN)
    monkeypatch.setattr(app_module, "_app", None)
    assert not (tmp_path / "lazy").exists()  # importing built nothing
    built = app_module.app
    assert app_module.app is built
    assert built.state.settings.data_dir == tmp_path / "lazy"
    try:
        app_module.no_such_name  # noqa: B018
    except AttributeError:
        pass
    else:
        raise AssertionError("unknown attributes must raise AttributeError")


def test_lifespan_runs_the_embedded_worker_and_stops_it(settings):
    import threading
    import time

    from kinemetric.synth import generate

    embedded = settings.model_copy(update={"embedded_worker": True, "worker_poll_s": 0.05})
    app = create_app(embedded)

    def lanes():
        names = {t.name for t in threading.enumerate()}
        return {n for n in names if n.startswith("kinemetric-embedded-worker-")}

    with TestClient(app) as c:
        assert "kinemetric-embedded-worker-train" in lanes() and len(lanes()) == 2
        clip = upload(c, generate("walk", seed=0, n_frames=30).to_bvh().encode()).json()
        deadline = time.monotonic() + 30
        while c.get(f"/v1/clips/{clip['id']}").json()["status"] != "ready":
            assert time.monotonic() < deadline, "the embedded worker did not ingest the clip"
            time.sleep(0.05)
    assert lanes() == set()


def test_blas_runs_single_threaded_while_the_app_runs(settings, monkeypatch):
    from threadpoolctl import threadpool_info

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)

    def blas_threads():
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    before = blas_threads()
    with TestClient(create_app(settings)):
        assert blas_threads() == {1}
    assert blas_threads() == before


def test_cors_answers_only_configured_origins(settings):
    # Settings has no cors_origins field yet: the app reads it when present (see service.api.app).
    configured = settings.model_copy(
        update={"cors_origins": "https://ui.example, https://b.example"}
    )
    with TestClient(create_app(configured)) as c:
        ok = c.get("/healthz", headers={"Origin": "https://ui.example"})
        assert ok.headers["access-control-allow-origin"] == "https://ui.example"
        other = c.get("/healthz", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in {k.lower() for k in other.headers}


def test_root_redirects_to_the_web_page(client):
    response = client.get("/", follow_redirects=False)
    assert response.status_code == 307 and response.headers["location"] == "/ui/"


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_their_assets_from_this_server(client, page):
    import re

    html = client.get(page).text
    urls = re.findall(r"""(?:src|href)=["']([^"']+)["']""", html)
    urls += re.findall(r"""url: ["']([^"']+)["']""", html)
    assert urls and all(u.startswith("/") for u in urls), urls  # no CDN, no Google fonts
    assert "https://" not in html and "http://" not in html
    for url in urls:
        if url.startswith("/docs-assets/"):
            assert client.get(url).status_code == 200, url
