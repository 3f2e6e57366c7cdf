"""The database and the data folder must belong together: the installation id, checked at start."""

from __future__ import annotations

import os

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.core.db.engine import make_engine
from service.core.db.migrate import upgrade
from service.core.installation import INSTALLATION_FILE, InstallationMismatch
from service.core.settings import Settings
from tests.service.helpers import ADMIN_TOKEN, bvh_bytes, upload


def _settings(url, data_dir, **extra) -> Settings:
    return Settings(
        database_url=url,
        data_dir=data_dir,
        admin_token=ADMIN_TOKEN,
        embedded_worker=False,
        env="test",
        **extra,
    )


def _db_id(url):
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return conn.execute(sa.text("SELECT installation_id FROM catalog_state")).scalar()
    finally:
        engine.dispose()


def _start(settings):
    app = create_app(settings)
    app.state.engine.dispose()
    return app


def test_first_start_ties_the_database_to_the_data_folder_and_later_starts_agree(
    database_url, tmp_path
):
    upgrade(database_url)
    settings = _settings(database_url, tmp_path / "data")
    first = _start(settings)
    iid = _db_id(database_url)
    assert iid and len(iid) == 32
    assert (tmp_path / "data" / INSTALLATION_FILE).read_text().strip() == iid
    assert first.state.installation_id == iid
    assert _start(settings).state.installation_id == iid  # the next start agrees


def test_moving_the_data_folder_alone_is_refused_with_the_way_out(database_url, tmp_path):
    upgrade(database_url)
    old = tmp_path / "data"
    _start(_settings(database_url, old))
    iid = _db_id(database_url)
    with pytest.raises(InstallationMismatch) as refused:
        _start(_settings(database_url, tmp_path / "elsewhere"))
    message = str(refused.value)
    assert f"belongs to installation {iid}" in message
    assert f"data folder {tmp_path / 'elsewhere'} has no {INSTALLATION_FILE} file" in message
    assert "KINEMETRIC_ADOPT_DATA_DIR=true" in message
    assert not (tmp_path / "elsewhere" / INSTALLATION_FILE).exists()  # nothing written


def test_a_database_and_a_folder_of_two_installations_are_refused(database_url, tmp_path):
    upgrade(database_url)
    _start(_settings(database_url, tmp_path / "a"))
    other_url = f"sqlite:///{tmp_path / 'other.db'}"
    upgrade(other_url)
    _start(_settings(other_url, tmp_path / "b"))
    with pytest.raises(InstallationMismatch, match="name two different installations"):
        _start(_settings(database_url, tmp_path / "b"))
    with pytest.raises(InstallationMismatch, match="has no installation id"):
        fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
        upgrade(fresh)
        _start(_settings(fresh, tmp_path / "a"))  # a new database with an old folder


def test_adopt_data_dir_ties_the_folder_to_the_database(database_url, tmp_path):
    upgrade(database_url)
    _start(_settings(database_url, tmp_path / "data"))
    iid = _db_id(database_url)
    moved = tmp_path / "copied"
    app = _start(_settings(database_url, moved, adopt_data_dir=True))
    assert app.state.installation_id == iid
    assert (moved / INSTALLATION_FILE).read_text().strip() == iid
    _start(_settings(database_url, moved))  # from now on without the override


def test_an_older_installation_without_ids_is_refused_when_its_blobs_are_elsewhere(
    database_url, tmp_path
):
    upgrade(database_url)
    data = tmp_path / "data"
    app = create_app(_settings(database_url, data))
    with TestClient(app) as client:
        assert upload(client, bvh_bytes(1)).status_code == 202
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:  # as before the installation id existed
            conn.execute(sa.text("UPDATE catalog_state SET installation_id = NULL"))
    finally:
        engine.dispose()
    (data / INSTALLATION_FILE).unlink()
    with pytest.raises(InstallationMismatch, match="holds 1 clip"):
        _start(_settings(database_url, tmp_path / "empty"))
    adopted = _start(_settings(database_url, tmp_path / "adopted", adopt_data_dir=True))
    assert adopted.state.installation_id == _db_id(database_url)  # the override ties them
    assert (tmp_path / "adopted" / INSTALLATION_FILE).read_text().strip() == _db_id(database_url)
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE catalog_state SET installation_id = NULL"))
    finally:
        engine.dispose()
    assert _start(_settings(database_url, data)).state.installation_id == _db_id(database_url)


def test_the_default_database_lives_in_the_data_folder_and_moves_with_it(tmp_path, monkeypatch):
    for name in list(os.environ):
        if name.startswith("KINEMETRIC_") or name == "DATABASE_URL":
            monkeypatch.delenv(name)
    old = tmp_path / "old"
    settings = Settings(data_dir=old, admin_token=ADMIN_TOKEN, embedded_worker=False)
    assert settings.database_url == f"sqlite:///{old / 'kinemetric.db'}"
    old.mkdir()
    upgrade(settings.database_url)
    with TestClient(create_app(settings)) as client:
        clip = upload(client, bvh_bytes(2)).json()
    new = tmp_path / "new"
    os.rename(old, new)  # the operator moves KINEMETRIC_DATA_DIR, and nothing else
    moved = Settings(data_dir=new, admin_token=ADMIN_TOKEN, embedded_worker=False)
    with TestClient(create_app(moved)) as client:
        assert client.get(f"/v1/clips/{clip['id']}").status_code == 200
        assert client.get(f"/v1/clips/{clip['id']}/file").content == bvh_bytes(2)


def test_the_worker_and_serve_commands_refuse_a_mismatch(tmp_path, monkeypatch, caplog, capsys):
    from kinemetric.cli import main as kinemetric_main
    from worker.cli import main as worker_main

    url = f"sqlite:///{tmp_path / 'k.db'}"
    upgrade(url)
    _start(_settings(url, tmp_path / "data"))
    for name in list(os.environ):
        if name.startswith("KINEMETRIC_"):
            monkeypatch.delenv(name)
    monkeypatch.setenv("DATABASE_URL", url)
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", str(tmp_path / "moved"))
    monkeypatch.setenv("KINEMETRIC_ADMIN_TOKEN", ADMIN_TOKEN)
    assert worker_main(["--once"]) == 2
    assert "has no installation_id file" in caplog.text
    capsys.readouterr()
    assert kinemetric_main(["serve"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kinemetric serve: the database") and "KINEMETRIC_ADOPT_DATA_DIR" in err
    monkeypatch.setenv("KINEMETRIC_ADOPT_DATA_DIR", "true")
    assert worker_main(["--once"]) == 0
