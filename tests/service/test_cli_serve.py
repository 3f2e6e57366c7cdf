"""``kinemetric serve``: migrates the embedded SQLite, refuses a Postgres schema that is behind."""

from __future__ import annotations

import pytest

from kinemetric.cli import build_parser
from service.api.cli import _prepare_database, main_serve
from service.core.db.migrate import current_revision, head_revision, upgrade
from service.core.settings import Settings


def test_embedded_sqlite_is_created_and_migrated(tmp_path):
    url = f"sqlite:///{tmp_path / 'new' / 'dir' / 'k.db'}"
    settings = Settings(database_url=url, data_dir=tmp_path / "d")
    assert _prepare_database(settings) is None
    assert current_revision(url) == head_revision()


@pytest.mark.postgres
def test_postgres_behind_is_refused_with_a_clear_message(
    postgres_url, tmp_path, monkeypatch, capsys
):
    monkeypatch.setenv("DATABASE_URL", postgres_url)
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", str(tmp_path / "d"))
    args = build_parser().parse_args(["serve", "--port", "1"])
    assert main_serve(args) == 2
    err = capsys.readouterr().err
    assert "schema is at revision none" in err and "run the migrations" in err
    assert current_revision(postgres_url) is None  # serve did not migrate a server database
    upgrade(postgres_url)
    assert _prepare_database(Settings()) is None


def test_unreachable_database_is_reported(tmp_path):
    settings = Settings(
        database_url="postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=1",
        data_dir=tmp_path / "d",
    )
    problem = _prepare_database(settings)
    assert problem is not None and problem.startswith("cannot reach the database")


def test_serve_prints_where_everything_is_then_runs_uvicorn(tmp_path, monkeypatch, capsys):
    import uvicorn

    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{tmp_path / 'k.db'}")
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", str(tmp_path / "var"))
    monkeypatch.delenv("KINEMETRIC_ADMIN_TOKEN", raising=False)
    ran = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: ran.update(kw, app=app))
    args = build_parser().parse_args(["serve", "--port", "8123"])
    assert main_serve(args) == 0
    out = capsys.readouterr().out
    assert "http://127.0.0.1:8123/docs" in out and "http://127.0.0.1:8123/ui/" in out
    assert str(tmp_path / "var" / "admin_token") in out
    token = (tmp_path / "var" / "admin_token").read_text().strip()
    assert token and token not in out  # the path is shown, never the token
    assert (ran["host"], ran["port"]) == ("127.0.0.1", 8123)
    assert current_revision(f"sqlite:///{tmp_path / 'k.db'}") == head_revision()


def test_a_busy_port_is_one_message_with_a_hint_before_the_banner(tmp_path, monkeypatch, capsys):
    import socket

    import uvicorn

    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{tmp_path / 'k.db'}")
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", str(tmp_path / "var"))
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: pytest.fail("uvicorn must not start"))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        args = build_parser().parse_args(["serve", "--port", str(port)])
        assert main_serve(args) == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # no "Kinemetric API on ..." first
    assert f"port {port} on 127.0.0.1 is already in use" in captured.err
    assert f"--port {port + 1}" in captured.err and f"make serve PORT={port + 1}" in captured.err
