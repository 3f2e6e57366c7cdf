from __future__ import annotations

import os
import stat
import threading

import pytest
from pydantic import ValidationError

from service.core.settings import Settings, ensure_admin_token

STRONG = "k3Yq8v0XgP2mZ7tLw9Rb"


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    for name in list(os.environ):
        if name.startswith("KINEMETRIC_") or name == "DATABASE_URL":
            monkeypatch.delenv(name)


def test_defaults_follow_the_api_contract():
    s = Settings()
    assert s.database_url == "sqlite:///var/kinemetric.db"  # inside the data folder
    assert str(s.data_dir) == "var"
    assert s.admin_token is None and s.api_keys == ()
    assert s.max_upload_bytes == 67_108_864
    assert s.embedded_worker is True  # SQLite: single-command mode


def test_environment_variables_are_read(monkeypatch):
    monkeypatch.setenv("DATABASE_URL", "postgresql+psycopg://u@db/k")
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", "/srv/k")
    monkeypatch.setenv("KINEMETRIC_API_KEYS", f" {STRONG}a, ,{STRONG}b ")
    monkeypatch.setenv("KINEMETRIC_MAX_UPLOAD_BYTES", "1024")
    monkeypatch.setenv("KINEMETRIC_WORKER_LEASE_S", "12.5")
    s = Settings()
    assert s.database_url == "postgresql+psycopg://u@db/k"
    assert str(s.data_dir) == "/srv/k"
    assert s.api_keys == (f"{STRONG}a", f"{STRONG}b")
    assert s.max_upload_bytes == 1024
    assert s.worker_lease_s == 12.5
    assert s.embedded_worker is False  # Postgres: run `kinemetric worker` separately
    assert not s.is_sqlite


def test_embedded_worker_can_be_forced(monkeypatch):
    monkeypatch.setenv("DATABASE_URL", "postgresql://db/k")
    monkeypatch.setenv("KINEMETRIC_EMBEDDED_WORKER", "1")
    assert Settings().embedded_worker is True
    assert Settings(database_url="sqlite://", embedded_worker=False).embedded_worker is False


def test_keyword_arguments_use_field_names(tmp_path):
    s = Settings(database_url="sqlite:///x.db", data_dir=tmp_path, api_keys="a,b")
    assert s.database_url == "sqlite:///x.db" and s.data_dir == tmp_path
    assert s.api_keys == ("a", "b")
    assert s.blob_dir == tmp_path / "blobs" and s.model_dir == tmp_path / "models"


def test_secrets_do_not_appear_in_repr():
    s = Settings(admin_token=STRONG, api_keys=STRONG + "x")
    assert STRONG not in repr(s)


@pytest.mark.parametrize("token", ["changeme", "secret", "short", "TOKEN"])
def test_weak_admin_token_is_refused_outside_dev(token):
    assert Settings(admin_token=token).admin_token == token  # dev allows it
    with pytest.raises(ValidationError, match="admin_token is weak"):
        Settings(env="prod", admin_token=token)


def test_weak_api_key_is_refused_outside_dev():
    with pytest.raises(ValidationError, match=r"api_keys at positions \[1\]"):
        Settings(env="test", api_keys=f"{STRONG},password")
    assert Settings(env="prod", admin_token=STRONG, api_keys=STRONG).api_keys == (STRONG,)


def test_backoff_doubles_and_is_capped():
    s = Settings(job_backoff_s=2, job_backoff_max_s=10)
    assert [s.backoff_s(n) for n in (1, 2, 3, 4, 50)] == [2, 4, 8, 10, 10]


def test_admin_token_from_settings_is_used_as_is(tmp_path):
    token, path = ensure_admin_token(Settings(admin_token=STRONG, data_dir=tmp_path))
    assert (token, path) == (STRONG, None)
    assert not (tmp_path / "admin_token").exists()


def test_admin_token_is_generated_once_with_mode_0600(tmp_path):
    settings = Settings(data_dir=tmp_path / "var")
    token, path = ensure_admin_token(settings)
    assert path == tmp_path / "var" / "admin_token"
    assert len(token) >= 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text().strip() == token
    assert ensure_admin_token(settings) == (token, path)  # a restart reads it back


def test_concurrent_first_starts_agree_on_one_token(tmp_path):
    settings = Settings(data_dir=tmp_path)
    results, barrier = [], threading.Barrier(4)

    def start():
        barrier.wait()
        results.append(ensure_admin_token(settings)[0])

    threads = [threading.Thread(target=start) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(results)) == 1


def test_loose_permissions_on_the_token_file_are_tightened(tmp_path):
    path = tmp_path / "admin_token"
    path.write_text("existing-token-value-123\n")
    path.chmod(0o644)
    token, got = ensure_admin_token(Settings(data_dir=tmp_path))
    assert token == "existing-token-value-123" and got == path
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_an_empty_token_file_is_an_error_that_says_what_to_do(tmp_path):
    (tmp_path / "admin_token").write_text("")
    with pytest.raises(RuntimeError, match="delete it"):
        ensure_admin_token(Settings(data_dir=tmp_path))


def test_upload_limit_must_fit_the_stored_size():
    with pytest.raises(ValidationError, match="max_upload_bytes"):
        Settings(max_upload_bytes=2**31)
    assert Settings(max_upload_bytes=2**31 - 1).max_upload_bytes == 2**31 - 1


def test_the_frame_cap_keeps_a_takes_window_blob_within_its_stored_size(monkeypatch):
    from service.core.settings import MAX_FRAMES_LIMIT
    from service.core.windows import WINDOW_SPEC

    monkeypatch.setenv("KINEMETRIC_MAX_FRAMES", str(MAX_FRAMES_LIMIT + 1))
    with pytest.raises(ValidationError, match="max_frames"):
        Settings()
    monkeypatch.setenv("KINEMETRIC_MAX_FRAMES", str(MAX_FRAMES_LIMIT))
    assert Settings().max_frames == MAX_FRAMES_LIMIT
    # The longest take's windows under motion@1 (3,655 float32) fit the 32-bit size column.
    from kinemetric.features.windows import window_frames

    starts, _, _ = window_frames(MAX_FRAMES_LIMIT, 30.0, WINDOW_SPEC)
    assert starts.size * 3655 * 4 < 2**31 - 1


def test_descriptor_defaults_to_the_librarys_and_is_stored_as_its_key(monkeypatch):
    from kinemetric.features.descriptor import DEFAULT_DESCRIPTOR, get_descriptor

    assert Settings().descriptor == get_descriptor(DEFAULT_DESCRIPTOR).key
    assert Settings(descriptor="vgpd").descriptor == "vgpd@1"
    monkeypatch.setenv("KINEMETRIC_DESCRIPTOR", " vgpd@1 ")
    assert Settings().descriptor == "vgpd@1"


def test_an_unknown_descriptor_is_refused_naming_the_known_ones():
    with pytest.raises(ValidationError, match="descriptor='nosuch'.*vgpd"):
        Settings(descriptor="nosuch")
    with pytest.raises(ValidationError, match="descriptor='vgpd@99'"):
        Settings(descriptor="vgpd@99")


@pytest.mark.parametrize(("value", "expected"), [("3", 3.0), ("0", 0.0), ("1000", 1000.0)])
def test_feedback_weight_is_read_from_the_environment(monkeypatch, value, expected):
    monkeypatch.setenv("KINEMETRIC_FEEDBACK_WEIGHT", value)
    assert Settings().feedback_weight == expected


@pytest.mark.parametrize("value", ["-1", "1001", "nan", "inf", "heavy"])
def test_a_bad_feedback_weight_is_refused_naming_it(monkeypatch, value):
    monkeypatch.setenv("KINEMETRIC_FEEDBACK_WEIGHT", value)
    with pytest.raises(ValidationError, match="feedback_weight"):
        Settings()
