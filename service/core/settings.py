"""Service configuration, read from the environment (``KINEMETRIC_*`` and ``DATABASE_URL``).

Nothing here runs at import time: the app and the worker build a :class:`Settings` when they start,
and tests pass their own. API.md lists the public variables; the worker and search knobs below are
operational extras with safe defaults.
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AliasChoices, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.core.fsutil import AtomicFile

__all__ = [
    "ADMIN_TOKEN_FILE",
    "DATABASE_FILE",
    "DEFAULT_FEEDBACK_WEIGHT",
    "MAX_FRAMES_LIMIT",
    "MAX_SEARCH_K",
    "MIN_SECRET_LENGTH",
    "Settings",
    "default_database_url",
    "ensure_admin_token",
]

#: Ceiling of ``k`` in a search: the schema's maximum; ``search_max_k`` may only lower it.
MAX_SEARCH_K = 1000
#: Ceiling of ``max_frames``: 2 hours at 30 fps (a longer take's window blob nears the 2 GiB
#: of its 32-bit size column).
MAX_FRAMES_LIMIT = 216_000
#: Default of ``feedback_weight``: the library's ``FEEDBACK_WEIGHT`` (a test checks), written
#: here so that reading the settings does not import the learners.
DEFAULT_FEEDBACK_WEIGHT = 10.0

log = logging.getLogger(__name__)

ADMIN_TOKEN_FILE = "admin_token"
#: File name of the default SQLite database inside the data folder.
DATABASE_FILE = "kinemetric.db"
MIN_SECRET_LENGTH = 16
_WEAK_SECRETS = frozenset(
    {"admin", "changeme", "change-me", "default", "dev", "password", "secret", "test", "token"}
)


_ON = frozenset({"on", "true", "yes", "1"})
_OFF = frozenset({"off", "false", "no", "0"})


def _is_weak(secret: str) -> bool:
    return len(secret) < MIN_SECRET_LENGTH or secret.strip().lower() in _WEAK_SECRETS


class Settings(BaseSettings):
    """Configuration of the API process and of the worker.

    Every field reads ``KINEMETRIC_<FIELD>`` from the environment, except ``database_url``, which
    reads the conventional unprefixed ``DATABASE_URL``.

    Attributes
    ----------
    env : {"dev", "test", "prod"}
        Deployment kind. Outside ``dev`` a weak or well-known secret is refused at start.
    database_url : str
        SQLAlchemy URL. ``postgresql://`` is served through psycopg 3. When unset, the SQLite
        file ``kinemetric.db`` inside ``data_dir``, so the database moves with the data.
    data_dir : Path
        Folder of the blob store (``blobs/``), model files (``models/``), the generated admin
        token and the ``installation_id`` file.
    adopt_data_dir : bool
        Accept a database and a data folder whose installation ids differ (or of which one has
        none), and write the database's id into the data folder (see
        :mod:`service.core.installation`). Off by default: such a start is refused.
    admin_token : str or None
        Bearer token of ``/v1/admin/*``; when unset, :func:`ensure_admin_token` generates one.
    api_keys : tuple of str
        Keys accepted in ``X-API-Key``; empty means the API is open. Comma-separated in the
        environment.
    max_upload_bytes : int
        Largest upload accepted, in bytes (below 2 GiB: the size is stored as a 32-bit integer).
    max_json_bytes : int
        Largest body of a request that is not a multipart upload (the JSON bodies), in bytes;
        a larger one is refused with 413.
    stale_temp_age_s : float
        Seconds after which a temporary file of the blob or model store (a write that never
        finished: its process was killed) is removed. Another replica may be writing a younger
        one, so this must exceed the longest write (an upload is stored in seconds).
    stale_temp_sweep_s : float
        Seconds between two sweeps of stale temporaries by an API process (one at start-up).
    max_frames : int
        Most frames a clip may have after resampling to 30 fps, for ingestion and search by
        upload (36,000: 20 minutes at 30 fps; a 120 fps file may then hold 144,000 frames).
        Memory and time grow with the frames, not the bytes: a one-channel BVH holds a frame in 2
        bytes. A longer clip is refused (413 on the upload
        routes, a ``failed`` clip for a stored upload) with a message naming the limit. At most
        :data:`MAX_FRAMES_LIMIT` (2 hours): a clip's window blob grows with its length (about
        680 MB an hour under ``motion@1``) and its size is a 32-bit column, and ingesting a
        20-minute take already takes about 1 GB of the worker's memory at its peak.
    max_euclidean_window_bytes : int
        Most bytes the Euclidean window index of segment search may hold in each API process
        (1 GiB). That index, used while no model is active (or with ``"metric": "euclidean"``),
        keeps every window's raw descriptor: about 684 MB per indexed hour of takes under
        ``motion@1``, against 14 MB under a 64-component model. Over the bound a segment search
        under it answers 409 naming the sizes and the fix (train and activate a model), instead
        of filling the process's memory; 0 refuses it always. Clip search is not affected.
    embedded_worker : bool
        Run the job worker inside the API process. Defaults to on with SQLite, off otherwise.
    worker_poll_s : float
        Seconds a worker waits when the queue is empty.
    worker_lease_s : float
        Seconds a claimed job stays leased; the heartbeat renews it every third of that.
    job_max_attempts : int
        Attempts a job gets before it ends ``failed``.
    job_backoff_s, job_backoff_max_s : float
        Retry delay after attempt ``n`` is ``min(job_backoff_s * 2 ** (n - 1), job_backoff_max_s)``.
    ingest_timeout_s, train_timeout_s, job_timeout_s : float
        Seconds one attempt of an ingest job, of a train job, or of a job of any other kind may
        run; a job running longer ends ``failed`` with a message naming the setting.
    worker_kinds : tuple of str
        Job kinds a separate worker process claims (``KINEMETRIC_WORKER_KINDS=ingest``); empty,
        the default, means every kind. The embedded worker ignores it: it always runs two lanes,
        one for training and one for every other kind.
    search_default_k, search_max_k : int
        ``k`` of a search that names none, and the largest ``k`` accepted (a larger one is a 422
        naming this cap); at most ``MAX_SEARCH_K`` (1000), the ceiling the API schema states.
    train_min_labeled : int
        Labeled ready clips needed before a training job is accepted.
    train_min_classes : int
        Distinct labels needed before a training job is accepted.
    feedback_weight : float
        ``KINEMETRIC_FEEDBACK_WEIGHT``: how much one relevance-feedback pair weighs in training
        against one pair of labeled clips (METHOD.md sec 5.7), the learner's
        ``feedback_weight`` whenever a retrain does not send one; 0 ignores the feedback.
    auto_retrain : bool
        Let the worker queue a training by itself (``KINEMETRIC_AUTO_RETRAIN=on``; off by
        default): when labels changed or the library grew since the newest trained model (see
        :mod:`worker.retrain_policy`). The API ignores it; the workers that claim ``train`` jobs
        apply it.
    auto_retrain_growth : float
        Growth of the live ready clips, as a fraction of those the newest model's training saw,
        that queues a training (0.10: 10 % more clips).
    auto_retrain_min_label_changes : int
        Clips whose label changed (relabeled, added or deleted with a label) since the newest
        model's training that queue a training.
    auto_retrain_debounce_s : float
        Seconds the library must have been quiet (no label change, no clip becoming ready)
        before the policy queues a training, so that a labeling session or a bulk upload ends
        first.
    auto_retrain_check_s : float
        Seconds between two looks of an idle worker at the policy (a few counts: about 90 ms
        at 10,000 ready clips on SQLite or Postgres, docs/API.md).
    auto_retrain_min_labeled : int or None
        Labeled ready clips needed before the policy trains at all; ``train_min_labeled`` when
        unset, and never below it.
    cors_origins : tuple of str
        Browser origins allowed to call the API from other sites (CORS); empty, the default,
        sends no ``Access-Control-Allow-Origin`` at all. Comma-separated in the environment.
    max_zip_inflated_bytes : int
        Most bytes the members of one zip upload may unpack to, in total, counted while they
        are read (the sizes a zip header announces are not trusted); over it the upload is
        refused with 413 and nothing is stored.
    max_zip_ratio : float
        Largest compression ratio (unpacked bytes over packed bytes) of a zip member once it
        unpacks past 1 MiB; a member over it is refused with 413 (real ASF/AMC files pack 3-5:1,
        a member of blank lines about 1000:1).
    max_clips_per_upload : int
        Most clips one request may create (the ``.amc`` members of a zip); more is refused
        with 413 before any member is unpacked.
    blob_gc_grace_s : float
        Seconds an unreferenced blob is kept after it was last written before a full blob
        collection (``kinemetric gc``, ``POST /v1/admin/blobs/gc``) removes it. Correctness
        does not depend on it (uploads and the collector share a lock); it spares uploads that
        are still storing their files from writing them again.
    descriptor : str
        The clip descriptor of new ingests, new models and ``POST /v1/admin/reindex``: a name
        (``"vgpd"``) or ``name@version``, stored as the key ``name@version``; by default the
        library's :data:`~kinemetric.features.descriptor.DEFAULT_DESCRIPTOR`. Changing it does not
        change search until a reindex to it finishes (ARCHITECTURE.md, "Service data").
    """

    model_config = SettingsConfigDict(
        env_prefix="KINEMETRIC_", extra="ignore", populate_by_name=True, validate_default=True
    )

    env: Literal["dev", "test", "prod"] = "dev"
    database_url: str = Field(
        default="",
        validation_alias=AliasChoices("DATABASE_URL", "KINEMETRIC_DATABASE_URL", "database_url"),
    )
    data_dir: Path = Path("./var")
    adopt_data_dir: bool = False
    admin_token: str | None = Field(default=None, repr=False)
    api_keys: Annotated[tuple[str, ...], NoDecode] = Field(default=(), repr=False)
    max_upload_bytes: int = Field(default=67_108_864, gt=0, le=2**31 - 1)  # clip.size_bytes
    max_json_bytes: int = Field(default=1 << 20, gt=0)
    stale_temp_age_s: float = Field(default=3600.0, ge=60)
    stale_temp_sweep_s: float = Field(default=900.0, gt=0)
    max_frames: int = Field(default=36_000, ge=2, le=MAX_FRAMES_LIMIT)  # at 30 fps: 20 min
    max_euclidean_window_bytes: int = Field(default=1 << 30, ge=0)
    """Most bytes of the Euclidean window index (``KINEMETRIC_MAX_EUCLIDEAN_WINDOW_BYTES``)."""
    embedded_worker: bool | None = None

    worker_poll_s: float = Field(default=1.0, gt=0)
    worker_lease_s: float = Field(default=60.0, gt=0)
    job_max_attempts: int = Field(default=3, ge=1)
    job_backoff_s: float = Field(default=2.0, ge=0)
    job_backoff_max_s: float = Field(default=300.0, ge=0)
    ingest_timeout_s: float = Field(default=300.0, gt=0)
    train_timeout_s: float = Field(default=7200.0, gt=0)
    job_timeout_s: float = Field(default=3600.0, gt=0)
    worker_kinds: Annotated[tuple[str, ...], NoDecode] = ()

    search_default_k: int = Field(default=10, ge=1, le=MAX_SEARCH_K)
    search_max_k: int = Field(default=MAX_SEARCH_K, ge=1, le=MAX_SEARCH_K)
    train_min_labeled: int = Field(default=8, ge=2)
    train_min_classes: int = Field(default=2, ge=2)
    feedback_weight: float = Field(
        default=DEFAULT_FEEDBACK_WEIGHT, ge=0, le=1e3, allow_inf_nan=False
    )
    auto_retrain: bool = False
    auto_retrain_growth: float = Field(default=0.10, gt=0, le=100, allow_inf_nan=False)
    auto_retrain_min_label_changes: int = Field(default=1, ge=1)
    auto_retrain_debounce_s: float = Field(default=600.0, ge=0, allow_inf_nan=False)
    auto_retrain_check_s: float = Field(default=60.0, gt=0, allow_inf_nan=False)
    auto_retrain_min_labeled: int | None = Field(default=None, ge=2)
    cors_origins: Annotated[tuple[str, ...], NoDecode] = ()
    descriptor: str = Field(default_factory=lambda: _default_descriptor())

    @field_validator("descriptor", mode="after")
    @classmethod
    def _descriptor_key(cls, value: str) -> str:
        from kinemetric.features.descriptor import get_descriptor

        try:
            return get_descriptor(value.strip()).key
        except ValueError as exc:
            raise ValueError(f"descriptor={value!r}: {exc}") from None

    # Zips, blobs and fair ingest (docs/RELIABILITY.md).
    max_zip_inflated_bytes: int = Field(default=256 * 1024 * 1024, gt=0)
    """Most bytes one zip upload may unpack to (``KINEMETRIC_MAX_ZIP_INFLATED_BYTES``)."""
    max_zip_ratio: float = Field(default=50.0, gt=1)
    """Largest compression ratio of a zip member past 1 MiB (``KINEMETRIC_MAX_ZIP_RATIO``)."""
    max_clips_per_upload: int = Field(default=500, ge=1)
    """Most clips one request may create (``KINEMETRIC_MAX_CLIPS_PER_UPLOAD``)."""
    blob_gc_grace_s: float = Field(default=3600.0, ge=0)
    """A full collection keeps younger unreferenced blobs (``KINEMETRIC_BLOB_GC_GRACE_S``)."""

    @field_validator("auto_retrain", mode="before")
    @classmethod
    def _on_or_off(cls, value: object) -> object:
        if isinstance(value, str):
            word = value.strip().lower()
            if word in _ON:
                return True
            if word in _OFF:
                return False
            raise ValueError(
                f"auto_retrain={value!r}: use on or off (KINEMETRIC_AUTO_RETRAIN; also "
                "true/false, yes/no, 1/0)"
            )
        return value

    @field_validator("api_keys", "cors_origins", "worker_kinds", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return tuple(key.strip() for key in value.split(",") if key.strip())
        return value

    @field_validator("admin_token", mode="before")
    @classmethod
    def _empty_token_is_unset(cls, value: object) -> object:
        if isinstance(value, str) and not value.strip():
            return None
        return value

    @model_validator(mode="after")
    def _resolve_and_check(self) -> Settings:
        if self.search_default_k > self.search_max_k:
            raise ValueError(
                f"search_default_k={self.search_default_k} exceeds search_max_k="
                f"{self.search_max_k} (KINEMETRIC_SEARCH_DEFAULT_K / KINEMETRIC_SEARCH_MAX_K)"
            )
        floor = self.auto_retrain_min_labeled
        if floor is not None and floor < self.train_min_labeled:
            raise ValueError(
                f"auto_retrain_min_labeled={floor} is below train_min_labeled="
                f"{self.train_min_labeled}, which every training needs "
                "(KINEMETRIC_AUTO_RETRAIN_MIN_LABELED / KINEMETRIC_TRAIN_MIN_LABELED)"
            )
        if not self.database_url.strip():
            self.database_url = default_database_url(self.data_dir)
        if self.embedded_worker is None:
            self.embedded_worker = self.is_sqlite
        if self.env != "dev":
            if self.admin_token is not None and _is_weak(self.admin_token):
                raise ValueError(
                    f"admin_token is weak or a well-known default; with env={self.env!r} use "
                    f"at least {MIN_SECRET_LENGTH} random characters, or leave it unset so "
                    "one is generated"
                )
            weak = [i for i, key in enumerate(self.api_keys) if _is_weak(key)]
            if weak:
                raise ValueError(
                    f"api_keys at positions {weak} are weak or well-known defaults; with "
                    f"env={self.env!r} each key needs at least {MIN_SECRET_LENGTH} random "
                    "characters"
                )
        return self

    @property
    def is_sqlite(self) -> bool:
        """Whether ``database_url`` names a SQLite database."""
        return self.database_url.split(":", 1)[0].split("+", 1)[0] == "sqlite"

    @property
    def auto_retrain_labeled(self) -> int:
        """Labeled ready clips the auto-retrain policy needs before it trains."""
        floor = self.auto_retrain_min_labeled
        return self.train_min_labeled if floor is None else max(floor, self.train_min_labeled)

    @property
    def blob_dir(self) -> Path:
        """Folder of the content-addressed blob store."""
        return self.data_dir / "blobs"

    @property
    def model_dir(self) -> Path:
        """Folder of the model files (``<version>.npz``)."""
        return self.data_dir / "models"

    def timeout_s(self, kind: str) -> tuple[float, str]:
        """Return how long one attempt of a job of ``kind`` may run, and the setting saying so.

        Parameters
        ----------
        kind : str
            The job kind (``"ingest"``, ``"train"``…).

        Returns
        -------
        seconds : float
            ``ingest_timeout_s``, ``train_timeout_s``, or ``job_timeout_s`` for other kinds.
        variable : str
            The environment variable of that setting, for messages.
        """
        field = {"ingest": "ingest_timeout_s", "train": "train_timeout_s"}.get(
            kind, "job_timeout_s"
        )
        return float(getattr(self, field)), f"KINEMETRIC_{field.upper()}"

    def backoff_s(self, attempts: int) -> float:
        """Delay before retrying a job that has failed ``attempts`` times.

        Parameters
        ----------
        attempts : int
            Attempts made so far (at least 1).

        Returns
        -------
        float
            Seconds: ``job_backoff_s`` doubled per earlier attempt, capped at
            ``job_backoff_max_s``.
        """
        exponent = max(attempts - 1, 0)
        return float(min(self.job_backoff_s * 2.0 ** min(exponent, 60), self.job_backoff_max_s))


def default_database_url(data_dir: Path) -> str:
    """Return the SQLite URL of the database kept inside ``data_dir`` (``kinemetric.db``).

    Parameters
    ----------
    data_dir : Path
        The data folder (relative paths stay relative: SQLite reads them from the working
        directory, as ``data_dir`` is).

    Returns
    -------
    str
        ``sqlite:///<data_dir>/kinemetric.db``.
    """
    return f"sqlite:///{Path(data_dir) / DATABASE_FILE}"


def _default_descriptor() -> str:
    from kinemetric.features.descriptor import DEFAULT_DESCRIPTOR

    return DEFAULT_DESCRIPTOR


def ensure_admin_token(settings: Settings) -> tuple[str, Path | None]:
    """Return the admin token, generating and storing one when the settings have none.

    A generated token is written to ``$data_dir/admin_token`` with mode 0600. The file appears
    whole and only once (written under a temporary name, then hard-linked), so processes starting
    together agree on one token; later starts read it back.

    Parameters
    ----------
    settings : Settings
        The service settings.

    Returns
    -------
    token : str
        The bearer token of the admin endpoints.
    path : Path or None
        The file holding the token, or None when it came from ``KINEMETRIC_ADMIN_TOKEN``.
    """
    if settings.admin_token is not None:
        return settings.admin_token, None
    path = settings.data_dir / ADMIN_TOKEN_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(3):
        if path.exists():
            existing = path.read_text(encoding="utf-8").strip()
            if not existing:
                raise RuntimeError(
                    f"admin token file {path} is empty: delete it to generate a new token, "
                    "or set KINEMETRIC_ADMIN_TOKEN"
                )
            if path.stat().st_mode & 0o077:
                os.chmod(path, 0o600)
                log.warning("admin token file %s was readable by others; set to mode 0600", path)
            return existing, path
        token = secrets.token_urlsafe(32)
        # Written whole under a temporary name, then linked to the final name: link fails when
        # another process got there first, and that process's token is read back instead.
        with AtomicFile(path.parent, prefix=f".{ADMIN_TOKEN_FILE}-") as tmp:
            tmp.file.write(f"{token}\n".encode())
            try:
                tmp.commit(path, mode=0o600, replace=False)
            except FileExistsError:
                continue
        log.warning("generated the admin token; it is stored in %s", path)
        return token, path
    raise RuntimeError(f"could not create or read the admin token file {path}")
