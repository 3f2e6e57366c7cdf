"""The FastAPI application: :func:`create_app` wires settings, database, stores and index.

Nothing is built at import time. ``service.api.app:app`` (what ``uvicorn service.api.app:app``
loads) is created on first attribute access from ``Settings()``, through the module ``__getattr__``;
tests call :func:`create_app` with their own settings.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, FastAPI
from fastapi.middleware.cors import CORSMiddleware

from service.api.bodylimit import BodyLimitMiddleware, multipart_operations
from service.api.deps import refuse_control_characters, require_api_key
from service.api.docs_pages import install_docs
from service.api.errors import install_error_handlers
from service.api.metrics import MetricsMiddleware, ServiceMetrics
from service.api.openapi import document_errors
from service.api.routes import (
    admin,
    clips,
    feedback,
    health,
    jobs,
    labels,
    models,
    search,
    skeleton,
    ui,
)
from service.api.services.ops import read_catalog_stats, remove_stale_temporaries
from service.api.state import AppState, app_state
from service.core.blobstore import BlobStore
from service.core.db.engine import make_engine, make_session_factory
from service.core.db.enums import JOB_KINDS, JobKind
from service.core.index import LoadedModel, SearchIndex
from service.core.installation import InstallationMismatch, bind_installation
from service.core.modelstore import ModelStore
from service.core.settings import Settings, ensure_admin_token

__all__ = ["API_DESCRIPTION", "TRAIN_LANE", "create_app", "embedded_lanes"]

log = logging.getLogger(__name__)

_WORKER_STOP_TIMEOUT_S = 30.0

API_DESCRIPTION = """
Find motion-capture clips by what they mean. Upload BVH, ASF/AMC, C3D or joint-array clips,
label some of them, train a learned distance, and search by a stored clip or an uploaded file.

**Typical session**
1. `POST /v1/clips` (multipart: `file`, optional `label`, `skeleton` for an AMC) → a clip in
   status `queued`; poll `GET /v1/clips/{id}` until `ready` (or `failed` with an `error`).
2. `POST /v1/search` `{"clip_id": "c_…", "k": 10}` → nearest clips. Without a trained model the
   answer uses the Euclidean metric on normalised VGPD vectors (`"metric": "euclidean"`).
3. `POST /v1/admin/retrain` (bearer admin token) → a train job; follow `GET /v1/jobs/{id}`.
   When it finishes the new model becomes active (`activate: auto`) and `learned` searches
   use it.

**Credentials.** When the server sets `KINEMETRIC_API_KEYS`, every `/v1` call needs the
`X-API-Key` header. `/v1/admin/*` needs `Authorization: Bearer <admin token>`: the value of
`KINEMETRIC_ADMIN_TOKEN`, or the `admin_token` file in the data folder when it was generated.
Use **Authorize** above to set both.

Errors are `{"detail": "<message>"}` with the status codes listed per endpoint.
"""

_TAGS = [
    {"name": "clips", "description": "Upload and manage motion clips."},
    {"name": "search", "description": "k-nearest-neighbour search under the learned metric."},
    {"name": "models", "description": "Trained metrics and the active one."},
    {
        "name": "feedback",
        "description": "Relevant / not relevant judgements of search hits, used by training.",
    },
    {"name": "admin", "description": "Training and activation (admin token)."},
    {"name": "jobs", "description": "Background ingest and train jobs."},
    {"name": "operations", "description": "Health, readiness and Prometheus metrics."},
]


def _model_loader(store: ModelStore, data_dir: Path):
    def load(row: Any) -> LoadedModel:
        source: int | Path = row.version
        if row.file_path:
            path = Path(row.file_path)
            source = path if path.is_absolute() else data_dir / path
        stored = store.load(source)
        return LoadedModel(
            version=int(row.version),
            descriptor=stored.descriptor,
            components=stored.components,
            feature_scale=stored.feature_scale,
        )

    return load


def _cors_origins(settings: Settings) -> tuple[str, ...]:
    value = getattr(settings, "cors_origins", None)
    if not value:
        return ()
    if isinstance(value, str):
        return tuple(o.strip() for o in value.split(",") if o.strip())
    return tuple(value)


def _limit_blas_threads() -> Any | None:
    """Run BLAS single-threaded in the API process, unless the environment says otherwise.

    A search is one matrix-vector product, memory-bound: more BLAS threads barely speed it up,
    and under concurrent requests (or on a busy machine) OpenBLAS's thread hand-off made a
    100k-clip search 5-10x slower (15 ms instead of 1.7 ms, measured). Requests already run in
    parallel on the server's thread pool. ``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` in the
    environment win over this default.
    """
    if os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS"):
        return None
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


#: The embedded worker's lanes: training alone, and every other kind (ingest…) beside it.
TRAIN_LANE: tuple[str, ...] = (JobKind.TRAIN,)


def embedded_lanes() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Return the job kinds of the embedded worker's two lanes: training, and the rest.

    Returns
    -------
    train, other : tuple of str
        ``("train",)``, and every other kind of :data:`service.core.db.enums.JOB_KINDS`.
    """
    return TRAIN_LANE, tuple(kind for kind in JOB_KINDS if kind not in TRAIN_LANE)


def _start_worker(
    app: FastAPI, settings: Settings
) -> tuple[list[threading.Thread], threading.Event]:
    from worker.loop import Worker  # lazy: the worker never imports the routes

    stop = threading.Event()
    threads = []
    for lane in embedded_lanes():
        worker = Worker(settings, session_factory=app_state(app).session_factory, kinds=lane)
        thread = threading.Thread(
            target=worker.run,
            args=(stop,),
            name=f"kinemetric-embedded-worker-{'-'.join(lane)}",
            daemon=True,
        )
        thread.start()
        threads.append(thread)
    log.info("embedded worker started: lanes %s", " | ".join(",".join(k) for k in embedded_lanes()))
    return threads, stop


def _start_sweeper(app: FastAPI, settings: Settings) -> tuple[threading.Thread, threading.Event]:
    """Remove stale store temporaries now and every ``stale_temp_sweep_s`` seconds after."""
    stop = threading.Event()

    state = app_state(app)

    def sweep() -> None:
        while True:
            try:
                remove_stale_temporaries(
                    state.blobs, state.models, older_than_s=settings.stale_temp_age_s
                )
            except OSError:  # a store folder gone or unreadable: try again next time
                log.warning("sweeping stale temporaries failed", exc_info=True)
            if stop.wait(settings.stale_temp_sweep_s):
                return

    thread = threading.Thread(target=sweep, name="kinemetric-temp-sweeper", daemon=True)
    thread.start()
    return thread, stop


def create_app(settings: Settings) -> FastAPI:
    """Build the application for ``settings``.

    The database and the data folder are first checked to belong together
    (:func:`service.core.installation.bind_installation`; at first start they are tied). The engine,
    session factory, blob and model stores, search index, metrics registry and the admin token
    go on ``app.state``, a typed :class:`service.api.state.AppState`. The lifespan runs BLAS
    single-threaded (see :func:`_limit_blas_threads`), starts a thread that removes stale store
    temporaries (at start and every ``stale_temp_sweep_s``), starts the embedded worker when
    ``settings.embedded_worker`` is on (two threads: a training lane and a lane for every other
    kind, so that uploads are ingested while a model trains; see :func:`embedded_lanes`), and
    stops them (and disposes of the engine) on shutdown. Every ``/v1`` route refuses control
    characters in its query and path parameters, and every body that is not a multipart upload
    is limited to ``max_json_bytes``.

    Parameters
    ----------
    settings : Settings
        The configuration (tests pass their own).

    Returns
    -------
    FastAPI
        The application.

    Raises
    ------
    service.core.installation.InstallationMismatch
        When the database and the data folder are of different installations.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        blas_limits = _limit_blas_threads()
        sweeper, sweeper_stop = _start_sweeper(app, settings)
        worker = _start_worker(app, settings) if settings.embedded_worker else None
        try:
            yield
        finally:
            sweeper_stop.set()
            sweeper.join(timeout=_WORKER_STOP_TIMEOUT_S)
            if blas_limits is not None:
                blas_limits.restore_original_limits()
            if worker is not None:
                threads, stop = worker
                stop.set()
                for thread in threads:
                    thread.join(timeout=_WORKER_STOP_TIMEOUT_S)
                    if thread.is_alive():
                        log.warning(
                            "embedded worker %s did not stop within %.0f s",
                            thread.name,
                            _WORKER_STOP_TIMEOUT_S,
                        )
            app_state(app).engine.dispose()

    app = FastAPI(
        title="Kinemetric",
        version="1",
        summary="Motion-capture retrieval under a learned semi-supervised distance.",
        description=API_DESCRIPTION,
        openapi_tags=_TAGS,
        lifespan=lifespan,
        docs_url=None,  # /docs and /redoc come from install_docs: no CDN
        redoc_url=None,
    )
    engine = make_engine(settings.database_url)
    try:
        app_installation = bind_installation(settings, engine)
    except InstallationMismatch:
        engine.dispose()
        raise
    session_factory = make_session_factory(engine)
    model_store = ModelStore(settings.model_dir)
    blobs = BlobStore(settings.blob_dir)
    index = SearchIndex(
        session_factory,
        _model_loader(model_store, settings.data_dir),
        settings.descriptor,
        blobs=blobs,  # the window vectors of segment search (issue 16)
        max_euclidean_window_bytes=settings.max_euclidean_window_bytes,
    )
    token, token_path = ensure_admin_token(settings)
    if token_path is not None:
        log.warning("admin token: see %s", token_path)

    state = AppState(
        settings=settings,
        installation_id=app_installation,
        engine=engine,
        session_factory=session_factory,
        blobs=blobs,
        models=model_store,
        index=index,
        admin_token=token,
        admin_token_path=token_path,
        metrics=ServiceMetrics(lambda: read_catalog_stats(session_factory, index)),
    )
    app.state = state

    install_error_handlers(app)
    app.include_router(health.router)
    # After the credential check, every /v1 route refuses control characters in its path and
    # query parameters (422): ids, filters and cursors with NUL were 500s on Postgres.
    text_check = Depends(refuse_control_characters)
    v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_api_key), text_check])
    for module in (clips, labels, search, feedback, models, admin, jobs):
        v1.include_router(module.router)
    app.include_router(v1)
    # /v1/clips/{id}/skeleton and /v1/skeleton (with their own API-key dependency)
    app.include_router(skeleton.router, dependencies=[text_check])
    app.include_router(ui.router)
    install_docs(app)
    document_errors(app)  # 401/400 and the {"detail": str} shape of every error, in /openapi.json

    origins = _cors_origins(settings)
    if origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(origins),
            allow_methods=["GET", "POST", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "X-API-Key"],
            expose_headers=["Location"],
        )
    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=settings.max_json_bytes,
        uploads=lambda: multipart_operations(app.openapi()),
    )
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)  # outermost: counts a 413
    return app


_app: FastAPI | None = None
_app_lock = threading.Lock()


def __getattr__(name: str) -> Any:
    """Build ``app`` from ``Settings()`` on first access (``uvicorn service.api.app:app``)."""
    global _app
    if name != "app":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    with _app_lock:
        if _app is None:
            _app = create_app(Settings())
        return _app
