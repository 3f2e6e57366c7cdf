"""Security properties: credentials, secrets out of logs and rows, limits, SQL, headers, CORS.

In-process checks use :func:`tests.reliability.conftest.running_service` (SQLite in tmp_path,
worker run by hand); the log and chunked-body checks run a real ``kinemetric serve`` (uvicorn).
"""

from __future__ import annotations

import ast
import base64
import http.client
import logging
import os
import re
import signal
import subprocess
import sys
import time
from email.message import Message
from pathlib import Path
from urllib.parse import unquote

import httpx
import numpy as np
import pytest

from kinemetric import synth
from service.uploads import ZipLimits, read_amc_zip
from tests.harness import free_port, stop_process, wait_for, wait_for_server
from tests.reliability.corpus import BOUNDARY, kick_asf_amc, multipart, zip_bytes
from tests.reliability.helpers import ADMIN_TOKEN, API_KEY, running_service
from tests.service.helpers import make_ready

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[2]
WRONG = "wrong-token-but-long-enough-0123456789"


def _bvh(seed: int) -> bytes:
    return synth.generate("walk", seed=seed, n_frames=30).to_bvh().encode()


@pytest.fixture
def keyed(tmp_path):
    """A service with an API key and an explicit admin token (worker run by hand)."""
    url = f"sqlite:///{tmp_path / 'k.db'}"
    with running_service(
        url,
        tmp_path / "data",
        api_keys=(API_KEY,),
        train_min_labeled=4,
        descriptor="vgpd",  # the session stores hand-made VGPD vectors (make_ready)
    ) as svc:
        yield svc


@pytest.fixture
def open_service(tmp_path):
    with running_service(f"sqlite:///{tmp_path / 'k.db'}", tmp_path / "data") as svc:
        yield svc


# ------------------------------------------------------------------------------- credentials


ADMIN_CALLS: list[tuple[str, str, dict | None]] = [
    ("POST", "/v1/admin/retrain", {}),
    ("POST", "/v1/admin/models/1/activate", None),
]


@pytest.mark.parametrize(("method", "path", "body"), ADMIN_CALLS)
def test_admin_calls_need_the_right_bearer_token(open_service, method, path, body):
    client = open_service.client
    for headers in (
        {},
        {"Authorization": f"Bearer {WRONG}"},
        {"Authorization": f"Bearer {ADMIN_TOKEN[:-1]}"},  # a prefix is not the token
        {"Authorization": f"Bearer {ADMIN_TOKEN}x"},
        {"Authorization": f"Basic {ADMIN_TOKEN}"},  # right value, wrong scheme
        {"Authorization": "Bearer "},
        {"X-Admin-Token": ADMIN_TOKEN},
    ):
        r = client.request(method, path, json=body, headers=headers)
        assert r.status_code == 401, (headers, r.status_code, r.text)
        assert r.headers["WWW-Authenticate"].startswith("Bearer")
        assert ADMIN_TOKEN not in r.text and WRONG not in r.text  # never echoed
    r = client.request(method, path, json=body, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
    assert r.status_code in (404, 422), r.text  # past the credential check (no model, no clips)


def test_api_keys_guard_every_v1_route_and_admin_needs_both(keyed):
    client = keyed.client
    key = {"X-API-Key": API_KEY}
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    for path in ("/v1/clips", "/v1/models", "/v1/models/active", "/v1/jobs/j_x", "/v1/clips/c_x"):
        for headers in ({}, {"X-API-Key": WRONG}, {"X-API-Key": API_KEY.upper()}, admin):
            r = client.get(path, headers=headers)
            assert r.status_code == 401, (path, headers, r.status_code)
            assert API_KEY not in r.text and WRONG not in r.text
        assert client.get(path, headers=key).status_code in (200, 404)
    r = client.post("/v1/clips", files={"file": ("w.bvh", _bvh(1))})
    assert r.status_code == 401 and keyed.snapshot()["clip"] == []
    assert client.post("/v1/admin/retrain", json={}, headers=admin).status_code == 401  # no key
    assert client.post("/v1/admin/retrain", json={}, headers=key).status_code == 401  # no token
    r = client.post("/v1/admin/retrain", json={}, headers=key | admin)
    assert r.status_code == 422 and "labeled" in r.json()["detail"]  # too few: past both checks
    for path in ("/healthz", "/metrics"):  # operations stay open for probes and scrapers
        assert client.get(path).status_code == 200


# ----------------------------------------------------------------------- secrets stay secret


class _Everything(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = self.format(record)
        if record.exc_info:
            text += logging.Formatter().formatException(record.exc_info)
        self.lines.append(text + repr(record.args) + repr(record.__dict__))


def test_tokens_reach_no_log_no_error_and_no_row(keyed):
    """Every log record (DEBUG and up, all loggers), every answer and every row of the database
    after a session that sends the token and the key many ways, trains, and hits errors."""
    handler = _Everything()
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    answers = []
    try:
        client, key = keyed.client, {"X-API-Key": API_KEY}
        admin = key | {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        rng = np.random.default_rng(1)
        for i in range(6):
            r = client.post(
                "/v1/clips",
                files={"file": (f"c{i}.bvh", _bvh(10 + i))},
                data={"label": ["run", "walk", ""][i % 3]},  # four labeled, two unlabeled
                headers=admin,  # the token travels on calls that do not need it, too
            )
            assert r.status_code == 202
            make_ready(keyed.app, r.json()["id"], rng.random(1683))
        answers.append(client.post("/v1/admin/retrain", json={"params": {"n_components": 2}},
                                   headers=admin))  # fmt: skip
        assert answers[-1].status_code == 202, answers[-1].text
        answers.append(client.post("/v1/admin/retrain", json={}, headers=admin))  # 409
        answers.append(client.post("/v1/admin/retrain", json={"params": {"bogus": 1}},
                                   headers=admin))  # fmt: skip
        keyed.drain()  # the train job runs
        answers.append(client.get(f"/v1/jobs/{answers[0].json()['job_id']}", headers=key))
        assert answers[-1].json()["status"] in ("done", "failed")
        for headers in ({"Authorization": f"Bearer {WRONG}"} | key, {"X-API-Key": WRONG}):
            answers.append(client.post("/v1/admin/retrain", json={}, headers=headers))
        answers.append(client.post("/v1/clips", files={"file": ("x.bvh", b"junk")}, headers=admin))
        answers.append(client.get("/v1/models", headers=admin))
        answers.append(client.get("/metrics"))
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
    assert len(handler.lines) > 10  # the capture did see the service's records
    logs = "\n".join(handler.lines)
    for secret in (ADMIN_TOKEN, API_KEY, WRONG):
        assert secret not in logs
        for answer in answers:
            assert secret not in answer.text and secret not in str(answer.headers)
    rows = repr(keyed.snapshot())
    assert "run" in rows and "n_components" in rows  # the rows were read
    assert ADMIN_TOKEN not in rows and API_KEY not in rows


LIMIT = 200_000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """``kinemetric serve --log-level debug`` with a generated admin token and an API key."""
    tmp = tmp_path_factory.mktemp("serve")
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("KINEMETRIC_")} | {
        "DATABASE_URL": f"sqlite:///{tmp / 'k.db'}",
        "KINEMETRIC_DATA_DIR": str(tmp / "data"),
        "KINEMETRIC_API_KEYS": API_KEY,
        "KINEMETRIC_MAX_UPLOAD_BYTES": str(LIMIT),
        "KINEMETRIC_WORKER_POLL_S": "0.1",
    }
    cmd = [sys.executable, "-m", "kinemetric.cli", "serve", "--port", str(port)]
    log = (tmp / "server.log").open("w+")
    proc = subprocess.Popen(
        cmd + ["--log-level", "debug"], env=env, stdout=log, stderr=subprocess.STDOUT, cwd=tmp
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for_server(base, proc, tmp / "server.log", timeout_s=60)
        token = (tmp / "data" / "admin_token").read_text().strip()
        yield base, tmp, token, port
    finally:
        stop_process(proc, timeout_s=20, sig=signal.SIGINT)
        log.close()


def _files_under(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def test_chunked_body_over_the_limit_gets_413_and_stores_nothing(server):
    base, tmp, _token, port = server
    data = tmp / "data"
    before = _files_under(data)
    key = {"X-API-Key": API_KEY}
    listed = httpx.get(f"{base}/v1/clips", headers=key).json()["items"]

    def body():  # a valid multipart head, then more file bytes than the limit, no length
        yield (
            f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="x.bvh"\r\n\r\n'
        ).encode() + _bvh(3)
        for _ in range(LIMIT // 4096 + 16):
            yield b"0 " * 2048
        yield f"\r\n--{BOUNDARY}--\r\n".encode()

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    status = None
    try:
        conn.request(
            "POST",
            "/v1/clips",
            body=body(),
            headers=key | {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"},
            encode_chunked=True,
        )
        response = conn.getresponse()
        status, text = response.status, response.read().decode()
    except (BrokenPipeError, ConnectionResetError):  # the server may answer and close early
        pass
    finally:
        conn.close()
    if status is not None:
        assert status == 413 and "larger than the limit of 200000 bytes" in text
    assert httpx.get(f"{base}/v1/clips", headers=key).json()["items"] == listed
    assert _files_under(data) == before  # no blob, no temporary file
    # httpx streaming a generator is chunked too, and refused the same way.
    try:
        r = httpx.post(
            f"{base}/v1/clips",
            content=body(),
            headers=key | {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"},
        )
        assert r.status_code == 413
    except httpx.RemoteProtocolError:
        pass
    assert _files_under(data) == before
    ok = httpx.post(f"{base}/v1/clips", files={"file": ("ok.bvh", _bvh(4))}, headers=key)
    assert ok.status_code == 202  # and the server still takes a good upload


def test_tokens_never_reach_the_server_log(server):
    base, tmp, token, _port = server
    key = {"X-API-Key": API_KEY}
    admin = key | {"Authorization": f"Bearer {token}"}
    calls = [
        httpx.post(f"{base}/v1/admin/retrain", json={}, headers=admin),  # 422 too few clips
        httpx.post(f"{base}/v1/admin/retrain", json={}, headers=key | {"Authorization": token}),
        httpx.post(f"{base}/v1/admin/models/1/activate", headers=admin),
        httpx.get(f"{base}/v1/clips", headers=admin),
        httpx.get(f"{base}/v1/clips", headers={"X-API-Key": token}),  # a token in the key slot
        httpx.post(f"{base}/v1/clips", files={"file": ("x.bvh", b"\x00junk")}, headers=admin),
    ]
    assert [c.status_code for c in calls] == [422, 401, 404, 200, 401, 415]
    access_line = '"POST /v1/admin/retrain HTTP/1.1" 422'
    log = tmp / "server.log"
    wait_for(lambda: access_line in log.read_text(), timeout_s=10, what="the access log line")
    text = log.read_text()
    assert '"POST /v1/admin/retrain HTTP/1.1" 422' in text  # the access log is there
    assert token not in text and API_KEY not in text
    assert "admin_token" in text  # the generated token's path is logged, not its value
    for call in calls:
        assert token not in call.text


# ---------------------------------------------------------------------------- multipart limits


def _post_raw(svc, body: bytes):
    headers = svc.headers | {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
    return svc.client.post("/v1/clips", content=body, headers=headers)


def test_multipart_caps_parts_fields_and_headers(open_service):
    svc = open_service
    before = svc.snapshot()
    many_files = multipart([("file", f"f{i}.bvh", b"x") for i in range(17)])
    r = _post_raw(svc, many_files)
    assert r.status_code == 422 and "at most 16 parts" in r.json()["detail"]
    many_fields = multipart([("file", "a.bvh", _bvh(1))] + [("label", None, b"x")] * 5000)
    started = time.perf_counter()
    r = _post_raw(svc, many_fields)
    assert r.status_code == 422 and "at most 16 parts" in r.json()["detail"]
    assert time.perf_counter() - started < 5
    big_field = multipart([("file", "a.bvh", _bvh(1)), ("label", None, b"x" * 16385)])
    r = _post_raw(svc, big_field)
    assert r.status_code == 422 and "at most 16384 bytes" in r.json()["detail"]
    long_header = (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="'
        + "a" * 9000
        + f'"\r\n\r\nxx\r\n--{BOUNDARY}--\r\n'
    ).encode()
    r = _post_raw(svc, long_header)
    assert r.status_code == 422 and re.search(
        "header (is too long|size exceeded)", r.json()["detail"]
    )
    two_files = multipart([("file", "a.bvh", _bvh(1)), ("file", "b.bvh", _bvh(2))])
    r = _post_raw(svc, two_files)
    assert r.status_code == 422 and "exactly one 'file'" in r.json()["detail"]
    assert svc.snapshot() == before


def test_zip_reading_is_capped_and_stays_in_memory(open_service, tmp_path):
    asf, amc = kick_asf_amc()
    limits = ZipLimits(max_entries=3, max_total_bytes=3 * len(amc), max_member_bytes=2 * len(amc))
    ok = read_amc_zip(zip_bytes({"s.asf": asf, "a.amc": amc, "b.amc": amc}), limits)
    assert [m.name for m in ok] == ["a.amc", "b.amc"]
    too_many = zip_bytes({"s.asf": asf} | {f"{i}.amc": amc for i in range(3)})
    with pytest.raises(Exception, match="holds 4 members; at most 3"):
        read_amc_zip(too_many, limits)
    too_big = zip_bytes({"s.asf": asf, "a.amc": amc + b" " * (2 * len(amc))})
    with pytest.raises(Exception, match="unpacks to more than"):
        read_amc_zip(too_big, limits)
    # Names that leave the archive are refused by the service, and nothing is written anywhere.
    svc = open_service
    tmp_before = set(os.listdir("/tmp"))
    for name in ("../evil.amc", "/tmp/kinemetric-evil.amc", "a/../../evil.amc", "C:\\evil.amc",
                 "..\\..\\evil.amc"):  # fmt: skip
        data = zip_bytes({"s.asf": asf, name: amc})
        r = svc.client.post("/v1/clips", files={"file": ("z.zip", data)})
        assert r.status_code == 422, (name, r.text)
        assert "outside the archive" in r.json()["detail"] or "absolute" in r.json()["detail"]
    assert not Path("/tmp/kinemetric-evil.amc").exists()
    data_dir = svc.settings.data_dir
    for base in (Path.cwd(), data_dir, data_dir.parent, data_dir / "blobs", Path("/")):
        assert not list(base.glob("*evil*")) and not (base.parent / "evil.amc").exists()
    assert {n for n in os.listdir("/tmp") if "evil" in n} <= {n for n in tmp_before if "evil" in n}
    assert svc.snapshot()["blobs"] == []


# ------------------------------------------------------------------------------------------ SQL

SQL_SINKS = {"text", "execute", "exec_driver_sql", "executescript", "executemany"}
# Reviewed interpolations of constants only (never of request data), with the reason.
ALLOWED_DYNAMIC_SQL = {
    ("service/db/engine.py", "PRAGMA busy_timeout"),  # a module constant (int)
    ("service/db/engine.py", "BEGIN {mode}"),  # checked against {DEFERRED, IMMEDIATE, EXCLUSIVE}
    ("service/backup/database.py", "PRAGMA busy_timeout"),  # a module constant (int)
    ("service/backup/database.py", "SELECT count(*) FROM"),  # table names from a literal tuple
}


def _dynamic_sql_calls(
    root: Path, folders=("service", "worker")
) -> list[tuple[str, int, str | None]]:
    """``(file, line, source)`` of SQL sinks whose first argument is built from strings."""
    found = []
    for folder in folders:
        for path in sorted((root / folder).rglob("*.py")):
            source = path.read_text()
            for node in ast.walk(ast.parse(source, filename=str(path))):
                if not isinstance(node, ast.Call) or not node.args:
                    continue
                func = node.func
                name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
                if name not in SQL_SINKS:
                    continue
                arg = node.args[0]
                dynamic = (
                    isinstance(arg, ast.JoinedStr)
                    or (isinstance(arg, ast.BinOp) and isinstance(arg.op, ast.Mod | ast.Add))
                    or (
                        isinstance(arg, ast.Call)
                        and isinstance(arg.func, ast.Attribute)
                        and arg.func.attr == "format"
                    )
                )
                if dynamic:
                    rel = str(path.relative_to(root))
                    found.append((rel, node.lineno, ast.get_source_segment(source, arg)))
    return found


def test_the_sql_check_finds_each_way_of_building_sql(tmp_path):
    (tmp_path / "service").mkdir()
    (tmp_path / "service" / "bad.py").write_text(
        "def f(s, conn, x):\n"
        "    s.execute(text(f\"SELECT * FROM clip WHERE label = '{x}'\"))\n"
        '    conn.exec_driver_sql("DELETE FROM clip WHERE id = %s" % x)\n'
        '    s.execute(text("SELECT " + x))\n'
        '    s.execute(text("SELECT {}".format(x)))\n'
        '    s.execute(text("SELECT :x"), {"x": x})\n'  # bound: fine
    )
    found = _dynamic_sql_calls(tmp_path, folders=("service",))
    assert sorted(line for _, line, _ in found) == [2, 3, 4, 5]


def test_no_sql_is_assembled_from_strings():
    found = _dynamic_sql_calls(REPO)
    unexplained = [
        (f, n, src) for f, n, src in found
        if not any(f == af and snippet in src for af, snippet in ALLOWED_DYNAMIC_SQL)
    ]  # fmt: skip
    assert unexplained == [], "SQL built with f-strings/%/+/.format(): use bound parameters"
    # Each allowance is still needed (a stale entry would hide a new one at the same place).
    for allowed_file, snippet in ALLOWED_DYNAMIC_SQL:
        assert any(f == allowed_file and snippet in src for f, _, src in found), snippet


INJECTIONS = [
    "x' OR '1'='1",
    "'; DROP TABLE clip; --",
    'walk" OR 1=1 --',
    "%",
    "_",
    "walk%' UNION SELECT sha256 FROM clip --",
]


def test_injection_through_label_name_and_cursor_comes_back_as_data(open_service):
    svc = open_service
    client = svc.client
    ids = []
    for i, label in enumerate(["walk", *INJECTIONS]):
        r = client.post("/v1/clips", files={"file": (f"c{i}.bvh", _bvh(40 + i))},
                        data={"label": label, "name": f"{label} #{i}"})  # fmt: skip
        assert r.status_code == 202, r.text
        assert r.json()["label"] == label and r.json()["name"] == f"{label} #{i}"
        ids.append(r.json()["id"])
    for i, label in enumerate(["walk", *INJECTIONS]):
        items = client.get("/v1/clips", params={"label": label}).json()["items"]
        assert [c["id"] for c in items] == [ids[i]], label  # exactly that label, verbatim
    patched = client.patch(f"/v1/clips/{ids[0]}", json={"name": INJECTIONS[1]}).json()
    assert patched["name"] == INJECTIONS[1]
    assert len(client.get("/v1/clips").json()["items"]) == len(ids)  # the table is still there
    for cursor in (
        "' OR 1=1 --",
        base64.urlsafe_b64encode(b"k1:1 OR 1=1").decode(),
        base64.urlsafe_b64encode(b"k1:1; DROP TABLE clip").decode(),
        base64.urlsafe_b64encode(b"k1:" + b"9" * 40).decode(),  # beyond any integer column
        base64.urlsafe_b64encode(b"k1:-1").decode(),
    ):
        r = client.get("/v1/clips", params={"cursor": cursor})
        assert r.status_code == 422 and "cursor is not valid" in r.json()["detail"], cursor
    for bad_sha in ("' OR '1'='1", "0" * 63 + "'"):
        r = client.get("/v1/clips", params={"sha256": bad_sha})
        assert r.status_code == 422
    r = client.post("/v1/search", json={"clip_id": "c_x' OR '1'='1", "k": 3})
    assert r.status_code == 404 and "c_x' OR '1'='1" in r.json()["detail"]
    assert client.get("/v1/clips/' OR 1=1 --").status_code == 404
    assert len(client.get("/v1/clips").json()["items"]) == len(ids)


# ---------------------------------------------------------------------- Content-Disposition

HOSTILE_NAMES = [
    'say "hi"; filename=evil.sh',
    "Gehen über die Brücke — 走る",
    "../../etc/passwd",
    "..\\..\\windows\\system32",
    "a/b\\c",
    "semi;colon,comma=equals",
    "   ",
]


def _disposition(value: str) -> Message:
    msg = Message()
    msg["Content-Disposition"] = value
    return msg


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_download_names_are_rfc6266_safe(open_service, name):
    client = open_service.client
    bvh = _bvh(60 + HOSTILE_NAMES.index(name))
    r = client.post("/v1/clips", files={"file": ("w.bvh", bvh)}, data={"name": name})
    if not name.strip():
        assert r.status_code == 202 and r.json()["name"] == "w"  # blank: the file name
    clip = r.json()
    if name.strip():
        assert clip["name"] == name.strip()
    r = client.get(f"/v1/clips/{clip['id']}/file")
    assert r.status_code == 200 and r.content == bvh
    header = r.headers["content-disposition"]
    assert header.isascii() and "\r" not in header and "\n" not in header
    assert _disposition(header).get_content_disposition() == "attachment"
    plain = re.fullmatch(r"attachment; filename=\"([^\"\\]*)\"; filename\*=\S+", header)[1]
    assert re.fullmatch(r"[A-Za-z0-9._-]+", plain), plain  # quoted-string safe, no separators
    assert not plain.startswith(".") and plain.endswith(".bvh")
    star = header.split("filename*=", 1)[1]
    assert star.startswith("UTF-8''")
    decoded = unquote(star[len("UTF-8''") :], encoding="utf-8", errors="strict")
    assert "/" not in decoded and "\\" not in decoded and not decoded.startswith(".")
    assert decoded.endswith(".bvh")
    if name.strip():  # the UTF-8 name keeps what the ASCII fallback cannot say
        kept = [ch for ch in name.strip() if ch.isalnum()]
        assert [ch for ch in decoded[: -len(".bvh")] if ch.isalnum()] == kept, decoded


def test_control_characters_in_names_are_refused(open_service):
    client = open_service.client
    for name in ("a\r\nSet-Cookie: x=1", "tab\there", "nul\x00"):
        r = client.post("/v1/clips", files={"file": ("w.bvh", _bvh(80))}, data={"name": name})
        assert r.status_code == 422 and "control characters" in r.json()["detail"]


# ------------------------------------------------------------------------------------------ CORS


def test_cors_is_off_by_default(open_service):
    client = open_service.client
    origin = {"Origin": "https://evil.example"}
    r = client.get("/v1/clips", headers=origin)
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    pre = client.options("/v1/clips", headers=origin | {"Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in pre.headers


def test_cors_allows_only_the_configured_origins(tmp_path, monkeypatch):
    monkeypatch.setenv("KINEMETRIC_CORS_ORIGINS", "https://app.example, https://b.example")
    from service.settings import Settings

    assert Settings().cors_origins == ("https://app.example", "https://b.example")
    url = f"sqlite:///{tmp_path / 'k.db'}"
    with running_service(url, tmp_path / "data", cors_origins=("https://app.example",)) as svc:
        good = {"Origin": "https://app.example"}
        r = svc.client.get("/v1/clips", headers=good)
        assert r.headers["access-control-allow-origin"] == "https://app.example"
        pre = svc.client.options(
            "/v1/clips",
            headers=good | {"Access-Control-Request-Method": "POST",
                            "Access-Control-Request-Headers": "X-API-Key"},
        )  # fmt: skip
        assert pre.status_code == 200
        assert pre.headers["access-control-allow-origin"] == "https://app.example"
        assert "x-api-key" in pre.headers["access-control-allow-headers"].lower()
        other = svc.client.get("/v1/clips", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in other.headers
        assert "access-control-allow-credentials" not in r.headers  # no cookies: none needed
