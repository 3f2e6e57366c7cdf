"""The UI's HTTP side, over a real server: static files under /ui/ and the skeleton endpoints."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from kinemetric.io.skeleton import CANONICAL_JOINTS, CANONICAL_PARENTS
from tests.ui.helpers import Seed, Server, truncated_bvh

# ----- static files -----


def test_ui_without_slash_redirects_to_the_page(ui_server: Server) -> None:
    with ui_server.client(follow_redirects=False) as client:
        response = client.get("/ui")
    assert response.status_code == 308
    assert response.headers["location"] == "/ui/"


def test_page_and_modules_have_the_content_types_browsers_need(ui_server: Server) -> None:
    with ui_server.client() as client:
        page = client.get("/ui/")
        script = client.get("/ui/app.js")
        view = client.get("/ui/views/search.js")
        style = client.get("/ui/styles.css")
        icon = client.get("/ui/favicon.svg")
    assert page.status_code == 200
    assert page.headers["content-type"] == "text/html; charset=utf-8"
    assert '<script type="module" src="app.js">' in page.text
    assert "default-src 'self'" in page.headers["content-security-policy"]
    assert script.headers["content-type"] == "text/javascript; charset=utf-8"
    assert view.status_code == 200 and "export function mount" in view.text
    assert style.headers["content-type"] == "text/css; charset=utf-8"
    assert icon.headers["content-type"] == "image/svg+xml"
    for response in (page, script, style):
        assert response.headers["x-content-type-options"] == "nosniff"
        assert response.headers["cache-control"] == "no-cache"


def test_unchanged_file_answers_304_to_its_etag(ui_server: Server) -> None:
    with ui_server.client() as client:
        first = client.get("/ui/app.js")
        again = client.get("/ui/app.js", headers={"If-None-Match": first.headers["etag"]})
    assert again.status_code == 304
    assert again.content == b""


@pytest.mark.parametrize(
    "path",
    [
        "/ui/missing.js",
        "/ui/../pyproject.toml",
        "/ui/%2e%2e/routes/ui.py",
        "/ui/views/../../routes/ui.py",
        "/ui/.hidden.js",
        "/ui/views",
        "/ui/views/",
        "/ui/app.js/",
        "/ui/a%00.js",
        "/ui/%5C..%5Cpyproject.toml",
        "/ui//etc/passwd",
    ],
)
def test_nothing_outside_the_ui_files_is_served(ui_server: Server, path: str) -> None:
    with ui_server.client() as client:
        response = client.get(path)
    assert response.status_code == 404
    assert "detail" in response.json()


# ----- GET /v1/clips/{id}/skeleton -----


def _a_seeded_clip(seed: Seed, label: str) -> dict:
    return seed.clips[seed.ids_with_label(label)[0]]


@pytest.mark.realdata
def test_skeleton_of_a_ready_clip_gives_the_canonical_joints_per_frame(
    ui_server: Server, seeded: Seed
) -> None:
    clip = _a_seeded_clip(seeded, "squat")  # AMC at 120 fps: read back with its ASF
    with ui_server.client() as client:
        response = client.get(f"/v1/clips/{clip['id']}/skeleton", params={"fps": 30})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["clip_id"] == clip["id"]
    assert body["joints"] == list(CANONICAL_JOINTS)
    assert body["parents"] == list(CANONICAL_PARENTS)
    assert body["fps"] == pytest.approx(30.0)
    frames = np.asarray(body["frames"])
    assert frames.shape[1:] == (15, 3)
    # 120 fps resampled to 30 fps: a quarter of the frames, the same duration.
    assert frames.shape[0] == pytest.approx(clip["frames"] / 4, abs=2)
    assert body["duration_s"] == pytest.approx(clip["duration_s"], abs=0.1)
    frames_text = response.text.split('"frames":', 1)[1]
    assert not re.search(r"\d\.\d{4}", frames_text)  # millimetres, nothing longer
    # A person, Y-up, in metres: the head is above the ankles by about a body height.
    head, ankle = CANONICAL_JOINTS.index("head"), CANONICAL_JOINTS.index("lank")
    height = np.median(frames[:, head, 1] - frames[:, ankle, 1])
    assert 1.0 < height < 2.2


@pytest.mark.realdata
def test_long_clip_is_thinned_to_max_frames_at_a_lower_rate(
    ui_server: Server, seeded: Seed
) -> None:
    clip = _a_seeded_clip(seeded, "walk")
    with ui_server.client() as client:
        full = client.get(f"/v1/clips/{clip['id']}/skeleton").json()
        thin = client.get(f"/v1/clips/{clip['id']}/skeleton", params={"max_frames": 20}).json()
    assert len(thin["frames"]) == 20
    assert thin["duration_s"] == pytest.approx(full["duration_s"])
    assert thin["fps"] == pytest.approx(20 / full["duration_s"])
    assert thin["frames"][0] == full["frames"][0]
    assert thin["frames"][-1] == full["frames"][-1]


@pytest.mark.realdata
def test_skeleton_answers_304_when_the_etag_matches(ui_server: Server, seeded: Seed) -> None:
    clip = _a_seeded_clip(seeded, "bow")
    url = f"/v1/clips/{clip['id']}/skeleton"
    with ui_server.client() as client:
        first = client.get(url)
        again = client.get(url, headers={"If-None-Match": first.headers["etag"]})
        other_rate = client.get(
            url, params={"fps": 15}, headers={"If-None-Match": first.headers["etag"]}
        )
    assert again.status_code == 304
    assert other_rate.status_code == 200
    with ui_server.client() as client:  # a new name is a new answer
        client.patch(f"/v1/clips/{clip['id']}", json={"name": "bow renamed"})
        renamed = client.get(url, headers={"If-None-Match": first.headers["etag"]})
        client.patch(f"/v1/clips/{clip['id']}", json={"name": clip["name"]})
    assert renamed.status_code == 200
    assert renamed.json()["name"] == "bow renamed"
    assert renamed.json()["frames"] == first.json()["frames"]


def test_skeleton_of_an_unknown_clip_is_404(ui_server: Server) -> None:
    with ui_server.client() as client:
        response = client.get("/v1/clips/c_doesnotexist/skeleton")
    assert response.status_code == 404
    assert "c_doesnotexist" in response.json()["detail"]


@pytest.mark.realdata
@pytest.mark.parametrize("params", [{"fps": 0}, {"fps": 500}, {"max_frames": 1}, {"fps": "x"}])
def test_skeleton_refuses_bad_parameters_with_422(
    ui_server: Server, seeded: Seed, params: dict
) -> None:
    clip = _a_seeded_clip(seeded, "bow")
    with ui_server.client() as client:
        response = client.get(f"/v1/clips/{clip['id']}/skeleton", params=params)
    assert response.status_code == 422
    assert response.json()["detail"]


@pytest.mark.realdata
def test_skeleton_of_a_clip_that_is_not_ready_is_409(ui_server: Server, failed_clip: dict) -> None:
    with ui_server.client() as client:
        response = client.get(f"/v1/clips/{failed_clip['id']}/skeleton")
    assert response.status_code == 409
    assert "'failed'" in response.json()["detail"]


# ----- POST /v1/skeleton -----


@pytest.mark.realdata
def test_uploaded_amc_with_its_asf_gives_its_skeleton(
    ui_server: Server, dev_manifest: list[dict[str, str]]
) -> None:
    row = next(r for r in dev_manifest if r["label"] == "hop_both_legs")
    amc, asf = Path(row["path"]), Path(row["skeleton"])
    with ui_server.client() as client:
        response = client.post(
            "/v1/skeleton",
            files=[
                ("file", (amc.name, amc.read_bytes())),
                ("skeleton", (asf.name, asf.read_bytes())),
            ],
            data={"fps": "24"},
        )
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["clip_id"] is None
    assert body["name"] == amc.stem
    assert body["fps"] == pytest.approx(24.0)
    frames = np.asarray(body["frames"])
    assert frames.shape[1:] == (15, 3)
    assert frames.shape[0] == pytest.approx(int(row["frames"]) * 24 / 120, abs=2)


@pytest.mark.realdata
def test_uploaded_skeleton_errors_say_what_is_wrong(
    ui_server: Server, dev_manifest: list[dict[str, str]]
) -> None:
    row = next(r for r in dev_manifest if r["format"] == "amc")
    amc, asf = Path(row["path"]), Path(row["skeleton"])
    with ui_server.client() as client:
        alone = client.post("/v1/skeleton", files={"file": (amc.name, amc.read_bytes())})
        junk = client.post("/v1/skeleton", files={"file": ("notes.txt", b"just some words\n")})
        skeleton_only = client.post("/v1/skeleton", files={"file": (asf.name, asf.read_bytes())})
        bad_fps = client.post(
            "/v1/skeleton", files={"file": ("x.bvh", b"HIERARCHY\n")}, data={"fps": "fast"}
        )
    assert alone.status_code == 422 and "skeleton" in alone.json()["detail"]
    assert junk.status_code == 415
    assert skeleton_only.status_code == 422 and "ASF" in skeleton_only.json()["detail"]
    assert bad_fps.status_code == 422 and "fps" in bad_fps.json()["detail"]


@pytest.mark.realdata
def test_uploaded_file_that_does_not_parse_is_422_with_the_parser_message(
    ui_server: Server, dev_manifest: list[dict[str, str]]
) -> None:
    source = Path(next(r["path"] for r in dev_manifest if r["label"] == "bye"))
    with ui_server.client() as client:
        response = client.post(
            "/v1/skeleton", files={"file": ("broken.bvh", truncated_bvh(source))}
        )
    assert response.status_code == 422
    assert re.match(r"broken:\d+: ", response.json()["detail"])  # where: the name and the line


def test_skeleton_routes_need_the_api_key_when_keys_are_set(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.core.db.migrate import upgrade
    from service.core.settings import Settings

    url = f"sqlite:///{tmp_path / 'keys.db'}"
    upgrade(url)
    key = "k-" + "0123456789abcdef" * 2
    settings = Settings(
        database_url=url, data_dir=tmp_path / "data", api_keys=(key,), embedded_worker=False
    )
    with TestClient(create_app(settings)) as client:
        without = client.get("/v1/clips/c_x/skeleton")
        upload_without = client.post("/v1/skeleton", files={"file": ("x.bvh", b"HIERARCHY")})
        with_key = client.get("/v1/clips/c_x/skeleton", headers={"X-API-Key": key})
        page = client.get("/ui/")
    assert without.status_code == 401
    assert upload_without.status_code == 401
    assert with_key.status_code == 404  # past the key check, and no such clip
    assert page.status_code == 200  # the page itself is public: it asks for the key
