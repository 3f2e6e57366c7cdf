"""The web UI in a real browser: Debian's Chromium, driven by Playwright, on a real server.

The tests run in file order on one server: the library and upload views first, then search
(before any model exists, so the learned metric falls back to Euclidean), then training, then a
search under the trained model. Each view is saved as a screenshot in the test's tmp_path. The
page's Content-Security-Policy forbids eval, so every wait_for_function gets a function (which
Playwright runs without eval).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from tests.ui.helpers import API_KEY, Seed, Server, truncated_bvh

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

TRAIN_TIMEOUT_MS = 300_000
INGEST_TIMEOUT_MS = 180_000
UNSEEN_SQUAT = 5  # rank by length of a squat that is not among the five seeded ones


def _open(page, server: Server, hash_: str = "") -> None:
    page.goto(f"{server.url}/ui/{hash_}")


def _row(page, clip_id: str):
    return page.locator(f'#clips-table tbody tr[data-clip-id="{clip_id}"]')


def _row_ids(page) -> list[str]:
    return page.eval_on_selector_all(
        "#clips-table tbody tr[data-clip-id]", "rows => rows.map(r => r.dataset.clipId)"
    )


def _canvas_images(page, selector: str) -> list[str]:
    return page.eval_on_selector_all(selector, "cs => cs.map(c => c.toDataURL())")


def _canvas_frames(page, selector: str) -> list[dict[str, float]]:
    return page.eval_on_selector_all(
        selector,
        "cs => cs.map(c => ({frame: Number(c.dataset.frame), fps: Number(c.dataset.fps),"
        " frames: Number(c.dataset.frames)}))",
    )


def _wait_until_every_figure_moves(page, selector: str, before: list[dict[str, float]]) -> None:
    """Wait (at most 10 s) until each canvas of ``selector`` shows another frame than ``before``."""
    page.wait_for_function(
        "([sel, before]) => { const cs = [...document.querySelectorAll(sel)];"
        " return cs.length === before.length"
        " && cs.every((c, i) => Number(c.dataset.frame) !== before[i]); }",
        arg=[selector, [f["frame"] for f in before]],
        timeout=10_000,
    )


def _let_animation_frames_pass(page, n: int = 20) -> None:
    """Return once the page has drawn ``n`` animation frames (the clock had n chances to move)."""
    page.evaluate(
        "n => new Promise(done => { let k = 0;"
        " const step = () => (++k >= n ? done() : requestAnimationFrame(step));"
        " requestAnimationFrame(step); })",
        n,
    )


def _api_clip(server: Server, clip_id: str) -> dict:
    with server.client() as client:
        return client.get(f"/v1/clips/{clip_id}").json()


def _manifest_row(rows: list[dict[str, str]], label: str, rank: int) -> dict[str, str]:
    return sorted((r for r in rows if r["label"] == label), key=lambda r: int(r["frames"]))[rank]


# ----- library -----


def test_library_lists_pages_and_filters_clips(page, ui_server: Server, seeded: Seed, shots):
    page.goto(f"{ui_server.url}/ui")  # the redirect to /ui/
    assert page.url.endswith("/ui/")
    page.wait_for_selector("#clips-table tbody tr[data-clip-id]")
    assert page.locator(".tabs a[aria-current=page]").inner_text() == "Library"
    assert len(_row_ids(page)) == len(seeded.clips)
    ready = page.locator('#clips-table tbody tr[data-status="ready"]')
    assert ready.count() == len(seeded.clips)
    first = ready.first
    assert first.locator(".badge").inner_text() == "ready"
    shots(page, "library")

    page.select_option("#page-size", "10")
    page.wait_for_function("() => document.querySelectorAll('#clips-table tbody tr').length === 10")
    page_one = _row_ids(page)
    page.click("#page-next")
    page.wait_for_function(
        "() => document.querySelector('#page-info').textContent.startsWith('Page 2')"
    )
    page_two = _row_ids(page)
    assert len(page_two) == 10 and not set(page_one) & set(page_two)
    page.click("#page-prev")
    page.wait_for_function(
        "() => document.querySelector('#page-info').textContent.startsWith('Page 1')"
    )
    assert _row_ids(page) == page_one
    assert page.locator("#page-prev").is_disabled()

    page.fill("#filter-label", "squat")
    page.press("#filter-label", "Enter")
    page.wait_for_function(
        "() => [...document.querySelectorAll('#clips-table tbody tr')].every("
        "r => r.querySelector('.label')?.textContent === 'squat')"
    )
    assert sorted(_row_ids(page)) == seeded.ids_with_label("squat")
    assert "label=squat" in page.url


def test_failed_clip_shows_its_error(page, ui_server: Server, failed_clip: dict, shots):
    _open(page, ui_server, "#/library?status=failed")
    row = _row(page, failed_clip["id"])
    row.wait_for()
    assert row.locator(".badge").inner_text() == "failed"
    assert row.locator(".clip-error").inner_text() == failed_clip["error"]
    assert row.locator("button", has_text="Similar").is_disabled()
    row.locator(".clip-name").click()
    assert failed_clip["error"] in page.locator("#clip-preview .notice-error").inner_text()
    shots(page, "library-failed")


def test_label_is_edited_in_place(page, ui_server: Server, seeded: Seed):
    (clip_id,) = [i for i in seeded.clips if i not in seeded.labels]  # the unlabeled clip
    _open(page, ui_server, "#/library")
    row = _row(page, clip_id)
    row.locator(".label-edit").click()
    page.keyboard.type("sprint")
    page.keyboard.press("Enter")
    row.locator(".label", has_text="sprint").wait_for()
    assert _api_clip(ui_server, clip_id)["label"] == "sprint"

    row.locator(".label-edit").click()  # Escape leaves it as it was
    page.keyboard.type("not this")
    page.keyboard.press("Escape")
    assert row.locator(".label").inner_text() == "sprint"
    assert _api_clip(ui_server, clip_id)["label"] == "sprint"

    page.reload()  # what the page shows came from the server
    row = _row(page, clip_id)
    assert row.locator(".label").inner_text() == "sprint"
    row.locator(".label-edit").click()  # clearing it removes the label
    page.keyboard.press("Control+a")
    page.keyboard.press("Delete")
    page.keyboard.press("Enter")
    row.locator(".no-label").wait_for()
    assert _api_clip(ui_server, clip_id)["label"] is None


def test_preview_animates_the_clip_and_downloads_its_file(
    page, ui_server: Server, seeded: Seed, tmp_path: Path
):
    clip_id = seeded.ids_with_label("kick_front")[0]
    _open(page, ui_server, f"#/library?clip={clip_id}&limit=10")  # a clip of the second page
    page.wait_for_selector("#preview-canvas[data-frame]")
    frames = _canvas_frames(page, "#preview-canvas")
    before = frames[0]["frame"]
    image = _canvas_images(page, "#preview-canvas")[0]
    _wait_until_every_figure_moves(page, "#preview-canvas", frames)
    assert _canvas_frames(page, "#preview-canvas")[0]["frame"] != before
    # The next frame drawn may be the same still pose (a clip that starts standing): wait for a
    # drawing that differs, as the frame number did (10 s at most).
    page.wait_for_function(
        "([sel, first]) => document.querySelector(sel).toDataURL() !== first",
        arg=["#preview-canvas", image],
        timeout=10_000,
    )
    assert _canvas_images(page, "#preview-canvas")[0] != image
    assert clip_id in page.locator("#clip-preview").inner_text()
    assert _row(page, clip_id).count() == 0  # shown though it is not on this page

    with page.expect_download() as info:
        page.click("#clip-preview button:text('Download')")
    saved = tmp_path / "download"
    info.value.save_as(saved)
    with ui_server.client() as client:
        original = client.get(f"/v1/clips/{clip_id}/file").content
    assert saved.read_bytes() == original
    assert info.value.suggested_filename == f"{seeded.clips[clip_id]['name']}.amc"


# ----- upload -----


def test_upload_pairs_amc_with_asf_and_follows_the_clips_until_ready(
    page, ui_server: Server, seeded: Seed, dev_manifest: list[dict[str, str]], mocap_dev, shots
):
    bvh = Path(_manifest_row(dev_manifest, "run", 1)["path"])
    hop = _manifest_row(dev_manifest, "hop_both_legs", 0)
    amc, asf = Path(hop["path"]), Path(hop["skeleton"])
    readme = mocap_dev / "README.md"
    _open(page, ui_server, "#/upload")
    page.fill("#upload-label", "")
    page.set_input_files("#file-input", [str(bvh), str(amc), str(asf), str(readme)])

    rows = page.locator("#uploads-table tbody tr")
    rows.nth(1).wait_for()
    assert rows.count() == 2  # the ASF travels with its AMC; the README is not sent
    amc_row = page.locator(f'#uploads-table tr[data-path="{amc.name}"]')
    assert amc_row.locator("td").nth(1).inner_text() == asf.name
    assert "1 file(s) not sent" in page.locator(".skipped-list summary").inner_text()
    page.wait_for_function(
        "() => document.querySelectorAll('#uploads-table tr[data-state=ready]').length === 2",
        timeout=INGEST_TIMEOUT_MS,
    )
    values = page.eval_on_selector_all("#uploads-table progress", "ps => ps.map(p => p.value)")
    assert values == [1, 1]
    assert "2 new" in page.locator("#upload-summary").inner_text()

    # The same bytes dropped again are a duplicate; bytes of no motion format are refused.
    drop = page.evaluate_handle(
        """([name, text]) => {
            const dt = new DataTransfer();
            dt.items.add(new File([text], name));
            dt.items.add(new File(["these are no motion data\\n"], "junk.bvh"));
            return dt;
        }""",
        [bvh.name, bvh.read_text(encoding="latin-1")],
    )
    page.dispatch_event("#dropzone", "drop", {"dataTransfer": drop})
    page.wait_for_selector("#uploads-table tr[data-state=duplicate]")
    refused = page.locator("#uploads-table tr[data-state=error]")
    refused.wait_for()
    assert refused.locator(".answer-error").inner_text().startswith("415:")
    assert "already stored as" in page.locator("tr[data-state=duplicate]").inner_text()
    shots(page, "upload")

    # The uploads belong to the page, not the view: they are still there after a visit elsewhere.
    page.click(".tabs a[data-view=library]")
    page.wait_for_selector("#clips-table")
    page.click(".tabs a[data-view=upload]")
    assert page.locator("#uploads-table tbody tr").count() == 4

    names = {c["name"] for c in _list_all(ui_server)}
    assert {bvh.stem, amc.stem} <= names


def _list_all(server: Server) -> list[dict]:
    with server.client() as client:
        return client.get("/v1/clips", params={"limit": 1000}).json()["items"]


# ----- search -----


def _wait_for_results(page, k: int) -> None:
    page.wait_for_function(
        f"() => document.querySelectorAll('.result-card canvas[data-frame]').length === {k}"
        " && document.querySelector('#query-canvas[data-frame]') !== null",
        timeout=60_000,
    )


def test_search_shows_k_animated_results_in_sync(page, ui_server: Server, seeded: Seed, shots):
    query = seeded.ids_with_label("walk")[0]
    _open(page, ui_server, f"#/search?clip={query}")
    _wait_for_results(page, 10)
    cards = page.locator(".result-card")
    assert cards.count() == 10
    assert query not in page.eval_on_selector_all(
        ".result-card", "cs => cs.map(c => c.dataset.clipId)"
    )
    distances = [float(t.split("=")[1]) for t in cards.locator(".distance").all_inner_texts()]
    assert distances == sorted(distances)
    assert page.locator(".result-card .chip.match").count() >= 1  # other walks are found

    # Every figure moves...
    selector = "#query-canvas, .result-card canvas"
    frames_before = _canvas_frames(page, selector)
    images_before = _canvas_images(page, selector)
    _wait_until_every_figure_moves(page, selector, frames_before)
    frames_after = _canvas_frames(page, selector)
    images_after = _canvas_images(page, selector)
    assert all(a["frame"] != b["frame"] for a, b in zip(frames_before, frames_after, strict=True))
    changed = sum(a != b for a, b in zip(images_before, images_after, strict=True))
    assert changed >= 0.8 * len(images_before), f"only {changed} canvases changed"
    shots(page, "search")

    # ...on one clock: paused and sent to t = 1 s, each shows its frame of that instant.
    page.click("#play-pause")
    page.click("#restart")
    assert {f["frame"] for f in _canvas_frames(page, selector)} == {0}
    page.eval_on_selector(
        "#scrubber", "s => { s.value = '1'; s.dispatchEvent(new Event('input')); }"
    )
    for figure in _canvas_frames(page, selector):
        assert figure["frame"] == int(1.0 * figure["fps"]) % figure["frames"]
    paused = _canvas_images(page, selector)
    _let_animation_frames_pass(page)
    assert _canvas_images(page, selector) == paused
    page.click("#play-pause")

    # The metric switch shows the other answer, and says how it ranks the same clips.
    assert page.locator("#metric-used").get_attribute("data-metric") == "euclidean"  # no model
    assert "No model is active yet" in page.locator("#results-head").inner_text()
    page.click("#metric-switch [data-metric=euclidean]")
    assert (
        page.locator("#metric-switch [data-metric=euclidean]").get_attribute("aria-checked")
        == "true"
    )
    assert page.locator("#metric-used").get_attribute("data-metric") == "euclidean"
    _wait_for_results(page, 10)

    page.fill("#k", "4")
    page.click("#search-button")
    _wait_for_results(page, 4)


def test_query_clip_can_be_typed_by_name(page, ui_server: Server, seeded: Seed):
    clip_id = seeded.ids_with_label("bow")[0]
    name = str(seeded.clips[clip_id]["name"])
    _open(page, ui_server, "#/search")
    page.wait_for_selector(f'#ready-clips option[data-id="{clip_id}"]', state="attached")
    page.fill("#query-clip", name)
    page.fill("#k", "3")
    page.click("#search-button")
    _wait_for_results(page, 3)
    assert name in page.locator("#query-card").inner_text()
    assert f"clip={clip_id}" in page.url


def test_a_typed_name_is_resolved_by_the_server_and_labels_are_offered(
    page, ui_server: Server, seeded: Seed
):
    clip_id = seeded.ids_with_label("bow")[0]
    name = str(seeded.clips[clip_id]["name"])
    sent: list[dict] = []
    page.on(
        "request",
        lambda r: sent.append(r.post_data_json) if r.url.endswith("/v1/search") else None,
    )
    _open(page, ui_server, "#/search")  # no wait for the clip list: the server finds the name
    page.fill("#query-clip", name)
    page.fill("#k", "2")
    page.click("#search-button")
    _wait_for_results(page, 2)
    assert sent and all(b.get("clip_name") == name and "clip_id" not in b for b in sent)
    assert f"clip={clip_id}" in page.url and clip_id in page.locator("#query-card").inner_text()

    page.fill("#query-clip", "no clip has this name")
    page.click("#search-button")
    error = page.locator(".search-main .notice-error")
    error.wait_for()
    assert "no live clip is named 'no clip has this name'" in error.inner_text()

    options = page.eval_on_selector_all(
        "#label-options option", "os => os.map(o => [o.value, o.textContent])"
    )
    with ui_server.client() as client:  # earlier tests uploaded labeled clips too
        items = client.get("/v1/labels").json()["items"]
    assert options == [[i["label"], f"{i['label']} ({i['n_ready']} ready)"] for i in items]
    assert set(seeded.labels.values()) <= {i["label"] for i in items}


def _feedback_of(server: Server, clip_id: str) -> dict[str, bool]:
    """The stored judgements of one query clip's hits, by hit id, from the API."""
    with server.client() as client:
        items = client.get("/v1/feedback", params={"clip_id": clip_id}).json()["items"]
    return {i["clip_id"]: i["relevant"] for i in items if i["query_clip_id"] == clip_id}


def _pressed(card) -> list[str]:
    return [
        b.get_attribute("data-feedback")
        for b in card.locator(".feedback-button").all()
        if b.get_attribute("aria-pressed") == "true"
    ]


def test_relevant_and_not_relevant_buttons_record_feedback_with_a_visible_state(
    page, ui_server: Server, seeded: Seed, shots
):
    query = seeded.ids_with_label("walk")[1]
    _open(page, ui_server, f"#/search?clip={query}&k=4")
    _wait_for_results(page, 4)
    cards = page.locator(".result-card")
    first, second = cards.nth(0), cards.nth(1)
    hit1, hit2 = first.get_attribute("data-clip-id"), second.get_attribute("data-clip-id")
    assert _pressed(first) == [] and _pressed(second) == []

    first.locator("[data-feedback=relevant]").click()
    page.wait_for_function(
        "() => document.querySelector('.result-card .feedback').dataset.state === 'relevant'"
    )
    second.locator("[data-feedback=not-relevant]").click()
    second.locator(".feedback-status", has_text="saved").wait_for()
    assert _pressed(first) == ["relevant"] and _pressed(second) == ["not-relevant"]
    assert _feedback_of(ui_server, query) == {hit1: True, hit2: False}
    shots(page, "search-feedback")

    page.reload()  # the state shown comes from the server
    _wait_for_results(page, 4)
    assert _pressed(page.locator(f'.result-card[data-clip-id="{hit1}"]')) == ["relevant"]
    card2 = page.locator(f'.result-card[data-clip-id="{hit2}"]')
    assert _pressed(card2) == ["not-relevant"]

    card2.locator("[data-feedback=relevant]").click()  # the newest judgement replaces the older
    card2.locator(".feedback-status", has_text="saved").wait_for()
    assert _pressed(card2) == ["relevant"]
    card2.locator("[data-feedback=relevant]").click()  # the lit button takes it back
    card2.locator(".feedback-status", has_text="removed").wait_for()
    assert _pressed(card2) == []
    assert _feedback_of(ui_server, query) == {hit1: True}
    with ui_server.client() as client:  # leave no judgement for the training tests below
        for item in client.get("/v1/feedback").json()["items"]:
            assert client.delete(f"/v1/feedback/{item['id']}").status_code == 204


def test_search_by_an_uploaded_amc_with_its_asf(
    page, ui_server: Server, seeded: Seed, dev_manifest: list[dict[str, str]], shots
):
    row = _manifest_row(dev_manifest, "squat", UNSEEN_SQUAT)
    amc, asf = Path(row["path"]), Path(row["skeleton"])
    _open(page, ui_server, "#/search?mode=file")
    assert page.locator("#file-field").is_visible()
    page.set_input_files("#query-file", [str(amc), str(asf)])
    assert page.locator("#query-file-name").inner_text() == f"{amc.name} with {asf.name}"
    page.click("#search-button")
    _wait_for_results(page, 10)
    assert amc.stem in page.locator("#query-card").inner_text()
    squats = page.locator(".result-card .chip", has_text="squat").count()
    assert squats >= 3, "an unseen squat finds the stored squats first"
    assert page.locator(".result-card .feedback").count() == 0  # no stored query: no feedback
    frames = _canvas_frames(page, "#query-canvas")
    _wait_until_every_figure_moves(page, "#query-canvas", frames)
    assert _canvas_frames(page, "#query-canvas")[0]["frame"] != frames[0]["frame"]
    shots(page, "search-upload")


def test_search_by_a_file_that_does_not_parse_says_why(
    page, ui_server: Server, seeded: Seed, dev_manifest: list[dict[str, str]], tmp_path: Path
):
    broken = tmp_path / "broken.bvh"
    broken.write_bytes(truncated_bvh(Path(_manifest_row(dev_manifest, "bye", 0)["path"])))
    _open(page, ui_server, "#/search?mode=file")
    page.set_input_files("#query-file", str(broken))
    page.click("#search-button")
    error = page.locator(".search-main .notice-error")
    error.wait_for()
    assert error.inner_text().startswith("The search failed: broken:")
    assert page.locator(".result-card").count() == 0
    assert page.locator(".player").is_hidden()


# ----- models -----


def test_retrain_needs_the_token_and_shows_the_jobs_progress(
    page, ui_server: Server, seeded: Seed, shots
):
    _open(page, ui_server, "#/models")
    page.wait_for_selector("#models-table tbody tr")
    assert "No model yet" in page.locator("#models-table").inner_text()
    assert page.locator("#retrain").is_disabled()

    page.fill("#admin-token", "not-the-token")
    page.click("#token-form button[type=submit]")
    page.click("#retrain")
    page.locator(".admin-panel .notice-error", has_text="refused").wait_for()

    page.fill("#admin-token", ui_server.admin_token)
    page.click("#token-form button[type=submit]")
    assert page.evaluate("sessionStorage.getItem('kinemetric.adminToken')") == ui_server.admin_token
    assert page.evaluate("Object.keys(localStorage).length") == 0
    # "always": whether the grid beats Euclidean on a few synthetic clips is not what this tests
    # (on motion@1, the default descriptor, "auto" kept the Euclidean metric here)
    page.select_option("#retrain-activate", "always")
    page.click("#retrain")
    page.wait_for_selector("#job-progress")
    # No wait for a running step here: this job takes under a second (no poll need see it
    # running); test_a_training_jobs_step_is_read_from_its_message pins the step reading, and
    # the last step shown below is read from the finished job's message.
    shots(page, "models-training")
    page.wait_for_selector("#job[data-status=done]", timeout=TRAIN_TIMEOUT_MS)
    row = page.locator('#models-table tr[data-version="1"]')
    row.wait_for()
    assert row.locator(".badge", has_text="active").count() == 1
    assert row.locator('.score[data-score="r_precision"] strong').inner_text() != "—"
    # issue 13: the held-back comparison, the activation reason and the last step are shown
    assert "queries" in row.locator('.paired[data-paired="euclidean"]').inner_text()
    assert "activate='always'" in row.locator(".activation-note").inner_text()
    assert page.locator("#job").get_attribute("data-step").startswith("model 1 written")
    assert row.locator(".model-trigger").inner_text() == "retrained by an admin"
    page.locator("#model-status", has_text="model v1").wait_for()
    shots(page, "models")

    # A second model, not activated, then activated by hand.
    page.select_option("#retrain-activate", "never")
    page.click("#retrain")
    page.locator('#models-table tr[data-version="2"] .badge', has_text="ready").wait_for(
        timeout=TRAIN_TIMEOUT_MS
    )  # the page follows the training job by itself
    second = page.locator('#models-table tr[data-version="2"]')
    assert second.locator(".badge", has_text="active").count() == 0
    versus = second.locator('.paired[data-paired="active"]')  # v1's configuration, same queries
    assert versus.get_attribute("data-verdict") == "tie" and "vs v1" in versus.inner_text()
    second.locator("button.activate").click()
    page.locator('#models-table tr[data-version="2"] .badge', has_text="active").wait_for()
    page.locator("#model-status", has_text="model v2").wait_for()


def test_search_uses_the_trained_model(page, ui_server: Server, seeded: Seed, shots):
    query = seeded.ids_with_label("squat")[0]
    _open(page, ui_server, f"#/search?clip={query}&metric=learned")
    _wait_for_results(page, 10)
    used = page.locator("#metric-used")
    assert used.get_attribute("data-metric") == "learned"
    assert "model v2" in used.inner_text()
    score = page.locator("#label-score").inner_text()
    assert "learned" in score and score.startswith("Training fit")  # not presented as quality
    page.click("#metric-switch [data-metric=euclidean]")
    assert used.get_attribute("data-metric") == "euclidean"
    page.click("#metric-switch [data-metric=learned]")
    assert page.locator("#metric-used").get_attribute("data-metric") == "learned"
    frames = _canvas_frames(page, "#query-canvas, .result-card canvas")
    _wait_until_every_figure_moves(page, "#query-canvas, .result-card canvas", frames)
    shots(page, "search-learned", full_page=False)


def test_why_shows_the_groups_of_a_hits_distance(page, ui_server: Server, seeded: Seed, shots):
    query = seeded.ids_with_label("walk")[1]
    _open(page, ui_server, f"#/search?clip={query}&metric=learned&k=10")
    _wait_for_results(page, 10)
    metric = page.locator("#metric-used").get_attribute("data-metric")
    with ui_server.client() as client:
        body = {"clip_id": query, "k": 10, "explain": True, "explain_top": 5}
        want = client.post("/v1/search", json=body | {"metric": "learned"}).json()
        other = client.post("/v1/search", json=body | {"metric": "euclidean"}).json()
    assert want["metric"] == metric
    # a hit both metrics return (the other walks are near under either), so the switch below
    # shows its card again
    both = {h["clip_id"] for h in other["results"]}
    hit = next(h for h in want["results"] if h["clip_id"] in both)
    card = page.locator(f'.result-card[data-clip-id="{hit["clip_id"]}"]')
    toggle, panel = card.locator(".why-toggle"), card.locator(".why")
    assert panel.is_hidden() and toggle.get_attribute("aria-expanded") == "false"
    toggle.click()
    assert panel.is_visible() and toggle.get_attribute("aria-expanded") == "true"
    rows = panel.locator(".why-row")
    assert rows.count() == 5
    assert rows.locator(".why-name").all_inner_texts() == [e["group"] for e in hit["explain"]]
    assert [r.get_attribute("data-key") for r in rows.all()] == [e["key"] for e in hit["explain"]]
    widths = rows.locator(".why-bar").evaluate_all("bs => bs.map(b => b.offsetWidth)")
    tracks = rows.locator(".why-track").evaluate_all("ts => ts.map(t => t.offsetWidth)")
    largest = max(abs(e["share"]) for e in hit["explain"])  # the full bar
    for width, track, e in zip(widths, tracks, hit["explain"], strict=True):
        assert width == pytest.approx(abs(e["share"]) / largest * track, abs=1.5)
    assert max(widths) == max(tracks)
    rest = 1 - sum(e["share"] for e in hit["explain"])
    shown = panel.locator(".why-rest").inner_text().replace("\u2212", "-")
    assert float(shown.split()[-2]) == pytest.approx(rest * 100, abs=0.6), shown
    shots(page, "search-why")
    # the metric switch keeps it open on the same clip; the toggle closes it
    page.click("#metric-switch [data-metric=euclidean]")
    assert card.locator(".why").is_visible()
    card.locator(".why-toggle").click()
    assert card.locator(".why").is_hidden()
    assert all(p.is_hidden() for p in page.locator(".result-card .why").all())


# ----- the page's own logic, run in the browser -----


def test_a_training_jobs_step_is_read_from_its_message(page, ui_server: Server):
    _open(page, ui_server, "#/models")
    steps = page.evaluate(
        """async () => {
            const { stepOf } = await import('/ui/views/models.js');
            return [
                'snapshot: 40 labeled clips in 22 classes',
                'configuration 3 of 12: sparse coding: 400/2000',
                'refit: solving the trace ratio',
                'writing model 4',
                null,
            ].map(stepOf);
        }"""
    )
    assert steps == ["snapshot", "configuration 3 of 12", "refit", "writing model 4", ""]


def test_who_queued_a_training_is_read_from_its_job(page, ui_server: Server):
    _open(page, ui_server, "#/models")
    texts = page.evaluate(
        """async () => {
            const { triggerText } = await import('/ui/views/models.js');
            return [
                { trigger: 'auto', reason: 'auto: 12 labels changed since model 3' },
                { trigger: 'admin', reason: null },
                { trigger: 'reindex', reason: '' },
                { trigger: null, reason: 'x' },
                null,
            ].map(triggerText);
        }"""
    )
    assert texts == [
        "auto-retrain: 12 labels changed since model 3",
        "retrained by an admin",
        "after a reindex",
        None,
        None,
    ]


def test_the_page_follows_a_training_it_did_not_start(page, ui_server: Server):
    # The worker's auto-retrain queued this one: the page shows it, and why, without a click.
    job = {
        "id": "job-auto", "kind": "train", "status": "running", "attempts": 1, "error": None,
        "created_at": "2026-12-17T10:00:00Z", "started_at": "2026-12-17T10:00:01Z",
        "finished_at": None, "progress": 0.4, "message": "refit: solving the trace ratio",
        "clip_id": None, "model_version": 7, "descriptor": "motion@1", "trigger": "auto",
        "reason": "auto: 12 labels changed since model 3",
    }  # fmt: skip
    page.route(re.compile(r"/v1/jobs\?"), lambda route: route.fulfill(json={"items": [job]}))
    page.route(re.compile(r"/v1/jobs/job-auto$"), lambda route: route.fulfill(json=job))
    _open(page, ui_server, "#/models")
    why = page.locator("#job-trigger", has_text="auto-retrain: 12 labels changed since model 3")
    why.wait_for()
    assert "Training model v7" in page.locator("#job .job-title").inner_text()
    page.locator("#job[data-step=refit]").wait_for()
    page.fill("#admin-token", ui_server.admin_token)
    page.click("#token-form button[type=submit]")
    assert page.locator("#retrain").is_disabled()  # one training at a time
    job.update(status="done", progress=1.0, message="model 7 written")
    page.locator("#job[data-status=done]").wait_for()
    assert not page.locator("#retrain").is_disabled()


def test_a_models_long_takes_left_out_of_training_are_shown(page, ui_server: Server):
    note = "left out of training: 2 unlabeled clip(s) longer than 20 s: long takes are searched"
    model = {
        "version": 3, "active": True, "status": "ready", "error": None, "activation_note": None,
        "n_labeled": 12, "n_unlabeled": 4, "n_classes": 3, "metrics": {}, "params": {},
        "created_at": "2026-12-17T10:00:00Z", "finished_at": "2026-12-17T10:01:00Z",
        "report": {"fitted": {"applied": {"beta_g": 0.03}, "fallback": None},
                   "long_takes": {"n_clips": 2, "note": note}},
    }  # fmt: skip
    page.route(re.compile(r"/v1/models$"), lambda route: route.fulfill(json={"items": [model]}))
    _open(page, ui_server, "#/models")
    shown = page.locator('#models-table tr[data-version="3"] .long-takes')
    shown.wait_for()
    assert shown.inner_text() == note


def test_amc_files_find_their_asf_by_folder_then_name(page, ui_server: Server):
    _open(page, ui_server, "#/upload")
    plan = page.evaluate(
        """async () => {
            const { planUploads } = await import('/ui/files.js');
            const f = (path) => ({ file: new File(['x'], path.split('/').pop()), path });
            const result = planUploads([
                f('hdm05/squat/HDM_bd_squat_001.amc'),
                f('hdm05/squat/HDM_dg_squat_002.amc'),
                f('hdm05/asf/HDM_bd.asf'),
                f('hdm05/asf/HDM_dg.asf'),
                f('cmu/86/86_01.amc'),
                f('cmu/86/86.asf'),
                f('lone/HDM_xx_walk.amc'),
                f('walks/walk.bvh'),
                f('walks/notes.txt'),
                f('walks/.DS_Store'),
                f('spare/other.asf'),
            ]);
            return {
                uploads: result.uploads.map(u => [u.path, u.skeletonPath, u.problem !== null]),
                skipped: result.skipped.map(s => [s.path, s.reason]),
            };
        }"""
    )
    assert plan["uploads"] == [
        ["cmu/86/86_01.amc", "cmu/86/86.asf", False],  # the .asf of its own folder
        ["hdm05/squat/HDM_bd_squat_001.amc", "hdm05/asf/HDM_bd.asf", False],  # by name prefix
        ["hdm05/squat/HDM_dg_squat_002.amc", "hdm05/asf/HDM_dg.asf", False],
        ["lone/HDM_xx_walk.amc", None, True],  # several .asf, none of them its own
        ["walks/walk.bvh", None, False],
    ]
    assert sorted(plan["skipped"]) == [
        ["spare/other.asf", "skeleton without an AMC"],
        ["walks/.DS_Store", "not a motion file"],
        ["walks/notes.txt", "not a motion file"],
    ]


def test_a_dropped_folder_is_uploaded_with_labels_from_its_subfolders(
    page, ui_server: Server, dev_manifest: list[dict[str, str]], tmp_path: Path
):
    row = _manifest_row(dev_manifest, "elbow_to_knee", 0)
    amc, asf = Path(row["path"]), Path(row["skeleton"])
    folder = tmp_path / "takes"
    (folder / "elbow_to_knee").mkdir(parents=True)
    (folder / "skeletons").mkdir()
    (folder / "elbow_to_knee" / amc.name).write_bytes(amc.read_bytes())
    (folder / "skeletons" / asf.name).write_bytes(asf.read_bytes())
    _open(page, ui_server, "#/upload")
    page.check("#label-from-folder")
    page.set_input_files("#folder-input", str(folder))
    upload = page.locator("#uploads-table tbody tr")
    upload.wait_for()
    assert upload.count() == 1
    assert upload.locator("td").nth(1).inner_text() == f"takes/skeletons/{asf.name}"
    assert upload.locator("td").nth(3).inner_text() == "elbow_to_knee"
    page.wait_for_selector("#uploads-table tr[data-state=ready]", timeout=INGEST_TIMEOUT_MS)
    clip_id = upload.locator(".answer-clip").get_attribute("data-clip-id")
    clip = _api_clip(ui_server, clip_id)
    assert (clip["label"], clip["format"], clip["name"]) == ("elbow_to_knee", "amc", amc.stem)

    # Its link opens it in the library, where it can be deleted (after a confirmation).
    upload.locator(".answer-clip a").click()
    page.wait_for_selector("#preview-canvas[data-frame]")
    questions: list[str] = []

    def confirm(dialog) -> None:
        questions.append(dialog.message)
        dialog.accept()

    page.once("dialog", confirm)
    page.click("#clip-preview button:text('Delete')")
    page.wait_for_selector("#clip-preview", state="hidden")
    assert questions and amc.stem in questions[0]
    with ui_server.client() as client:
        assert client.get(f"/v1/clips/{clip_id}").status_code == 404
    assert _row(page, clip_id).count() == 0


def test_content_disposition_names_are_read_as_the_server_writes_them(page, ui_server: Server):
    _open(page, ui_server, "#/upload")
    names = page.evaluate(
        """async () => {
            const { dispositionFilename } = await import('/ui/api.js');
            return [
                dispositionFilename('attachment; filename="walk_01.bvh"'),
                dispositionFilename("attachment; filename=x.amc; filename*=UTF-8''s%C3%A4tze.amc"),
                dispositionFilename('attachment'),
                dispositionFilename(null),
            ];
        }"""
    )
    assert names == ["walk_01.bvh", "sätze.amc", None, None]


# ----- a server that needs an API key -----


def test_the_page_asks_for_the_api_key_and_sends_it_everywhere(
    page, keyed_server: Server, dev_manifest: list[dict[str, str]], shots
):
    _open(page, keyed_server, "#/library")
    page.locator("#model-status", has_text="API key needed").wait_for()
    page.locator(".view-library .notice-error", has_text="Could not list the clips").wait_for()
    shots(page, "api-key-needed")

    assert page.locator("#api-key").is_visible()  # the key form opens by itself
    assert page.locator("#page-next").is_disabled()
    page.fill("#api-key", API_KEY)
    page.click("#api-key-form button[type=submit]")
    page.locator("#clips-table tr.empty", has_text="No clips yet").wait_for()
    page.locator("#model-status", has_text="no model yet").wait_for()
    assert page.evaluate("sessionStorage.getItem('kinemetric.apiKey')") == API_KEY

    bvh = Path(_manifest_row(dev_manifest, "wave_left_hand", 0)["path"])
    page.click(".tabs a[data-view=upload]")
    page.set_input_files("#file-input", [str(bvh)])  # XMLHttpRequest, with the key
    page.wait_for_selector("#uploads-table tr[data-state=ready]", timeout=INGEST_TIMEOUT_MS)
    clip_id = page.locator(".answer-clip").get_attribute("data-clip-id")

    _open(page, keyed_server, f"#/library?clip={clip_id}")
    page.reload()  # the key is the tab's: a reload keeps it
    page.wait_for_selector("#preview-canvas[data-frame]")  # the skeleton came with the key
    with page.expect_download() as info:
        page.click("#clip-preview button:text('Download')")
    assert info.value.suggested_filename == f"{bvh.stem}.bvh"


# ----- segment search (issue 16) -----


def _segment_take() -> tuple[bytes, bytes]:
    """A 16 s take chained from four synthetic motions, and its second motion (a squat) alone."""
    import numpy as np

    from kinemetric import synth

    pieces = [
        synth.generate(k, seed=11, n_frames=120, proportion_jitter=0.0)
        for k in ("walk", "squat", "wave", "jump")
    ]
    take = synth.SyntheticMotion(
        kind="take",
        skeleton=pieces[0].skeleton,
        rotations=np.concatenate([p.rotations for p in pieces]),
        root_position=np.concatenate([p.root_position for p in pieces]),
        fps=30.0,
    )
    return take.to_bvh().encode(), pieces[1].to_bvh().encode()


def test_segment_hits_show_their_range_and_play_only_it(
    page, ui_server: Server, seeded: Seed, shots
):
    from tests.ui.helpers import wait_until_done

    take_bvh, squat_bvh = _segment_take()
    with ui_server.client() as client:
        ids = []
        for name, data in (("segment-take.bvh", take_bvh), ("segment-squat.bvh", squat_bvh)):
            r = client.post("/v1/clips", files={"file": (name, data, "application/octet-stream")})
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        clips = wait_until_done(client, ids, ui_server)
    assert all(c["status"] == "ready" for c in clips.values()), clips
    take, squat = ids
    _open(page, ui_server, f"#/search?clip={squat}&target=segments&metric=euclidean&k=6")
    page.wait_for_function(
        "() => document.querySelectorAll('.segment-card canvas[data-frame]').length === 6"
        " && document.querySelectorAll('.segment-card .timeline').length === 6"
        " && document.querySelector('#query-canvas[data-frame]') !== null",
        timeout=60_000,
    )
    assert page.locator("#target-switch [data-target=segments]").get_attribute("aria-checked") == (
        "true"
    )
    cards = page.eval_on_selector_all(
        ".segment-card",
        "cs => cs.map(c => ({clip: c.dataset.clipId, start: Number(c.dataset.start),"
        " end: Number(c.dataset.end), frames: Number(c.querySelector('canvas').dataset.frames),"
        " left: c.querySelector('.timeline-hit').style.left,"
        " width: c.querySelector('.timeline-hit').style.width}))",
    )
    assert squat not in {c["clip"] for c in cards}  # exclude_self
    best = next(c for c in cards if c["clip"] == take)
    assert (best["start"], best["end"]) == (4.0, 8.0), cards
    assert best["frames"] == 120  # only the segment's frames are played: 4 s at 30 fps
    assert float(best["left"].rstrip("%")) == 25.0 and float(best["width"].rstrip("%")) == 25.0
    assert "4.00–8.00 s" in page.locator(f'.segment-card[data-clip-id="{take}"]').first.inner_text()
    frames = _canvas_frames(page, "#query-canvas, .segment-card canvas")
    _wait_until_every_figure_moves(page, "#query-canvas, .segment-card canvas", frames)
    shots(page, "search-segments")

    # A range of the take as the query: its timeline on the query card, its own frames played.
    # (the whole take as the query first: only windows about as long as it compete, and its own
    # are left out, so there may be none; the answer is shown either way)
    _open(page, ui_server, f"#/search?clip={take}&target=segments&metric=euclidean&k=3")
    page.wait_for_function("() => document.querySelector('#metric-used') !== null", timeout=60_000)
    page.fill("#range-start", "8")
    page.fill("#range-end", "12")
    page.click("#search-button")
    page.wait_for_function(
        "() => document.querySelector('#query-card .timeline') !== null"
        " && Number(document.querySelector('#query-canvas').dataset.frames) === 120"
        " && document.querySelectorAll('.segment-card canvas[data-frame]').length === 3",
        timeout=60_000,
    )
    assert "start_s=8" in page.url and "end_s=12" in page.url
    hits = page.eval_on_selector_all(
        ".segment-card",
        "cs => cs.map(c => [c.dataset.clipId, Number(c.dataset.start), Number(c.dataset.end)])",
    )
    for clip_id, start, end in hits:  # exclude_self: nothing overlapping the query range
        assert clip_id != take or end <= 8.0 or start >= 12.0, hits

    # Refining the hits (the second stage): the summary says how many were, the URL keeps it,
    # and no refined range reaches into the query range.
    # Only the request of the metric shown refines (one refine stage a search).
    sent: list[dict] = []

    def record(request) -> None:
        if request.method == "POST" and request.url.endswith("/v1/search"):
            sent.append(json.loads(request.post_data or "{}"))

    page.on("request", record)
    assert page.locator("#refine-field").is_visible()
    page.check("#refine-hits")
    page.click("#search-button")
    page.wait_for_function(
        "() => / refined/.test(document.querySelector('#metric-used')?.textContent ?? '')",
        timeout=60_000,
    )
    assert "refine=true" in page.url
    assert sorted((b["metric"], b.get("refine", False)) for b in sent) == [
        ("euclidean", True),
        ("learned", False),
    ], sent
    hits = page.eval_on_selector_all(
        ".segment-card",
        "cs => cs.map(c => [c.dataset.clipId, Number(c.dataset.start), Number(c.dataset.end)])",
    )
    assert hits
    for clip_id, start, end in hits:
        assert clip_id != take or end <= 8.0 + 1e-6 or start >= 12.0 - 1e-6, hits

    # A clip name is sent as typed (segment search resolves it as clip search does).
    with ui_server.client() as client:
        name = client.get(f"/v1/clips/{squat}").json()["name"]
    sent.clear()
    page.uncheck("#refine-hits")
    page.fill("#range-start", "")
    page.fill("#range-end", "")
    page.fill("#query-clip", name)
    page.click("#search-button")
    page.wait_for_function(
        f"() => location.hash.includes('clip={squat}')"
        " && document.querySelectorAll('.segment-card canvas[data-frame]').length > 0",
        timeout=60_000,
    )
    assert sent and all(b.get("clip_name") == name and "clip_id" not in b for b in sent), sent


# ----- to label (runs last: it labels the unlabeled clips) -----


def test_to_label_shows_animated_suggestions_to_accept_or_correct(
    page, ui_server: Server, seeded: Seed, shots
):
    _open(page, ui_server, "#/to-label")
    page.wait_for_selector("#to-label-grid .to-label-card")
    assert page.locator(".tabs a[aria-current=page]").inner_text() == "To label"
    with ui_server.client() as client:
        queue = client.get("/v1/clips/to-label", params={"n": 20}).json()["items"]
    cards = page.locator("#to-label-grid .to-label-card")
    ids = page.eval_on_selector_all(
        "#to-label-grid .to-label-card", "cs => cs.map(c => c.dataset.clipId)"
    )
    assert ids == [c["id"] for c in queue]  # the queue's order
    page.wait_for_function(
        "() => [...document.querySelectorAll('#to-label-grid canvas')].every(c => c.dataset.frames)"
    )
    before = _canvas_frames(page, "#to-label-grid canvas")
    _wait_until_every_figure_moves(page, "#to-label-grid canvas", before)
    overflowing = page.eval_on_selector_all(  # a card wider than its track covers the next one
        "#to-label-grid .to-label-card",
        "cs => cs.filter(c => c.scrollWidth > c.clientWidth + 1).map(c => c.dataset.clipId)",
    )
    assert overflowing == []
    first = queue[0]
    assert first["suggested_label"] is not None
    card = cards.first
    assert first["suggested_label"] in card.locator(".suggestion").inner_text()
    shots(page, "to-label")

    card.locator("button.accept").click()
    page.wait_for_function(
        "id => ![...document.querySelectorAll('#to-label-grid .to-label-card')]"
        ".some(c => c.dataset.clipId === id)",
        arg=first["id"],
    )
    accepted = _api_clip(ui_server, first["id"])
    assert accepted["label"] == first["suggested_label"]
    assert accepted["label_source"] == "accepted_suggestion" and accepted["labeled_at"]
    assert "label(s) changed" in page.locator("#to-label-status").inner_text()

    remaining = page.eval_on_selector_all(
        "#to-label-grid .to-label-card", "cs => cs.map(c => c.dataset.clipId)"
    )
    if remaining:  # correct the next one by typing its label
        other = page.locator(f'#to-label-grid .to-label-card[data-clip-id="{remaining[0]}"]')
        other.locator("input").fill("corrected by hand")
        other.locator("button[type=submit]").click()
        page.wait_for_function(
            "id => ![...document.querySelectorAll('#to-label-grid .to-label-card')]"
            ".some(c => c.dataset.clipId === id)",
            arg=remaining[0],
        )
        fixed = _api_clip(ui_server, remaining[0])
        assert fixed["label"] == "corrected by hand" and fixed["label_source"] == "human"
