// Search by example: a stored clip (POST /v1/search) or a dropped file (POST /v1/search/upload);
// the k nearest clips as stick figures playing in sync with the query, under the learned or the
// Euclidean metric. Both answers are fetched, so the switch is instant and each result says
// where the other metric ranks it. With "Segments in takes" (issue 16) the answers are time
// ranges inside the clips: each card shows its range on the clip's timeline and plays only it.
// With a stored query clip, each whole-clip result has relevant / not relevant buttons
// (POST /v1/feedback; pressing the lit one again removes the judgement).

import { api } from "../api.js";
import { fmtNumber, h, notice, replace } from "../dom.js";
import { filesFromDrop, filesFromInput, planUploads } from "../files.js";
import { clock, loadSkeleton, StickFigure } from "../figure.js";

const METRICS = ["learned", "euclidean"];
const METRIC_NAMES = { learned: "Learned", euclidean: "Euclidean" };
const SPEEDS = [0.25, 0.5, 1, 2];
const MAX_K = 100; // figures drawn at once; the API itself allows up to 1000
const TARGETS = ["clips", "segments"];
const TARGET_NAMES = { clips: "Whole clips", segments: "Segments in takes" };

/** "12.00–16.00 s" */
function fmtRange(start, end) {
  return `${start.toFixed(2)}–${end.toFixed(2)} s`;
}

/** A clip's timeline with the range [start, end) of it marked (a segment hit, or the query). */
function timeline(start, end, duration) {
  const total = Math.max(duration || end, end, 1e-6);
  const bar = h("div.timeline-hit");
  bar.style.left = `${(100 * start) / total}%`;
  bar.style.width = `${Math.max((100 * (end - start)) / total, 0.5)}%`;
  return h(
    "div.timeline",
    {
      title: `${fmtRange(start, end)} of ${total.toFixed(2)} s`,
      dataset: { start, end, duration: total },
    },
    bar,
  );
}
const CLIP_ID = /^c_[0-9a-z]{16}$/; // the form of a public clip id (service/core/db/base.py)
const WHY_GROUPS = 5; // feature groups listed under a card's "why" (explain_top)

/** Mount the search view; returns its cleanup function. */
export function mount(container, params, { navigate }) {
  const state = {
    mode: params.get("clip") || !params.get("mode") ? "clip" : "file",
    clipId: params.get("clip") ?? "",
    queryClip: null,
    upload: null, // {file, skeleton, path} when searching with a file
    metric: METRICS.includes(params.get("metric")) ? params.get("metric") : "learned",
    target: TARGETS.includes(params.get("target")) ? params.get("target") : "clips",
    range: null, // {start_s, end_s} of the query clip, for a segment search
    answers: null, // {learned, euclidean}
    judged: new Map(), // hit clip id -> {id, relevant}: the stored feedback on this query
    whyOpen: new Set(), // clip ids whose "why" is shown (kept across the metric switch)
  };
  const cleanups = [];

  // ----- the query form -----
  const clipInput = h("input", {
    type: "search",
    id: "query-clip",
    placeholder: "clip name or id",
    list: "ready-clips",
    autocomplete: "off",
    value: state.clipId,
  });
  const readyClips = h("datalist", { id: "ready-clips" });
  const fileInput = h("input", { type: "file", id: "query-file", multiple: true, hidden: true });
  const fileName = h("div.query-file-name", { id: "query-file-name", text: "No file chosen." });
  const fileZone = h(
    "div.dropzone.small",
    { id: "query-dropzone", tabindex: 0, role: "button" },
    h("div", { text: "Drop a motion file (an .amc with its .asf)" }),
    h("button", { type: "button", text: "Choose…", onclick: () => fileInput.click() }),
    fileName,
  );
  const kInput = h("input", {
    type: "number",
    id: "k",
    min: 1,
    max: MAX_K,
    value: params.get("k") || 10,
  });
  const labelInput = h("input", {
    type: "text",
    id: "only-label",
    placeholder: "any",
    autocomplete: "off",
    list: "label-options",
  });
  const labelOptions = h("datalist", { id: "label-options" });
  const excludeSelf = h("input", { type: "checkbox", id: "exclude-self", checked: true });
  const targetButtons = TARGETS.map((t) =>
    h("button.segment", {
      type: "button",
      role: "radio",
      dataset: { target: t },
      "aria-checked": String(t === state.target),
      text: TARGET_NAMES[t],
      onclick: () => setTarget(t),
    }),
  );
  const rangeStart = h("input", {
    type: "number",
    id: "range-start",
    min: 0,
    step: "any",
    placeholder: "start",
    value: params.get("start_s") ?? "",
  });
  const rangeEnd = h("input", {
    type: "number",
    id: "range-end",
    min: 0,
    step: "any",
    placeholder: "end",
    value: params.get("end_s") ?? "",
  });
  const rangeField = h(
    "div.field",
    { id: "range-field" },
    h("span.field-label", { text: "Only this range of the query clip (s, optional)" }),
    h("div.field-row", null, rangeStart, rangeEnd),
  );
  // The second stage of segment search (API.md "Refining segment hits"): slower, off by default.
  const refineHits = h("input", {
    type: "checkbox",
    id: "refine-hits",
    checked: params.get("refine") === "true",
  });
  const refineField = h(
    "label.check",
    { id: "refine-field", title: "Move the best hits' ends off the windows' grid (from the frames)" },
    refineHits,
    " refine the hits' ranges (slower)",
  );
  const metricButtons = METRICS.map((m) =>
    h("button.segment", {
      type: "button",
      role: "radio",
      dataset: { metric: m },
      "aria-checked": String(m === state.metric),
      text: METRIC_NAMES[m],
      onclick: () => setMetric(m),
    }),
  );
  const modeButtons = ["clip", "file"].map((m) =>
    h("button.segment", {
      type: "button",
      role: "radio",
      dataset: { mode: m },
      "aria-checked": String(m === state.mode),
      text: m === "clip" ? "A stored clip" : "A file",
      onclick: () => setMode(m),
    }),
  );
  const clipField = h(
    "div.field",
    { id: "clip-field" },
    h("label", { for: "query-clip", text: "Query clip" }),
    clipInput,
    readyClips,
  );
  const fileField = h("div.field", { id: "file-field" }, fileZone, fileInput);
  const searchButton = h("button.primary", { type: "submit", id: "search-button", text: "Search" });
  const form = h(
    "form.query-form",
    { id: "search-form" },
    h("div.segmented", { role: "radiogroup", "aria-label": "Query" }, modeButtons),
    clipField,
    fileField,
    h(
      "div.field",
      null,
      h("span.field-label", { id: "target-label", text: "Find" }),
      h(
        "div.segmented",
        { role: "radiogroup", "aria-labelledby": "target-label", id: "target-switch" },
        targetButtons,
      ),
    ),
    rangeField,
    refineField,
    h(
      "div.field-row",
      null,
      h("div.field", null, h("label", { for: "k", text: "Results (k)" }), kInput),
      h(
        "div.field",
        null,
        h("label", { for: "only-label", text: "Only label" }),
        labelInput,
        labelOptions,
      ),
    ),
    h("label.check", null, excludeSelf, " leave the query clip out"),
    h(
      "div.field",
      null,
      h("span.field-label", { id: "metric-label", text: "Metric" }),
      h(
        "div.segmented",
        { role: "radiogroup", "aria-labelledby": "metric-label", id: "metric-switch" },
        metricButtons,
      ),
    ),
    searchButton,
  );

  // ----- the player and the results -----
  const playButton = h("button", { type: "button", id: "play-pause" });
  const restartButton = h("button", {
    type: "button",
    title: "Every figure back to its first frame",
    text: "Restart",
    id: "restart",
    onclick: () => clock.restart(),
  });
  const speedSelect = h(
    "select",
    { "aria-label": "Speed", id: "speed" },
    SPEEDS.map((s) => h("option", { value: s, text: `${s}×`, selected: s === clock.speed })),
  );
  const scrubber = h("input", {
    type: "range",
    id: "scrubber",
    min: 0,
    max: 1,
    step: 0.001,
    value: 0,
    "aria-label": "Time",
  });
  const timeLabel = h("span.time", { id: "time-label", text: "0.00 s" });
  const player = h(
    "div.player",
    { hidden: true },
    playButton,
    restartButton,
    speedSelect,
    scrubber,
    timeLabel,
    h(
      "span.legend",
      { title: "Limb colours of the stick figures" },
      h("span.swatch.swatch-left"),
      "left ",
      h("span.swatch.swatch-right"),
      "right",
    ),
  );
  const message = h("div.message");
  const header = h("div.results-head", { id: "results-head" });
  const queryBox = h("div.query-card-box");
  const grid = h("div.results", { id: "results" });

  replace(
    container,
    h(
      "section.view.view-search",
      null,
      h("div.view-head", null, h("h1", { text: "Search by example" })),
      h(
        "div.search-layout",
        null,
        h("div.search-side", null, form, queryBox),
        h("div.search-main", null, message, header, player, grid),
      ),
    ),
  );

  // ----- behaviour -----
  function setMode(mode) {
    state.mode = mode;
    for (const b of modeButtons) b.setAttribute("aria-checked", String(b.dataset.mode === mode));
    clipField.hidden = mode !== "clip";
    fileField.hidden = mode !== "file";
    excludeSelf.closest("label").hidden = mode !== "clip";
    rangeField.hidden = mode !== "clip" || state.target !== "segments";
  }

  function setTarget(target) {
    state.target = target;
    for (const b of targetButtons) b.setAttribute("aria-checked", String(b.dataset.target === target));
    rangeField.hidden = state.mode !== "clip" || target !== "segments";
    refineField.hidden = target !== "segments";
  }

  /** The query range typed (both ends), null when none; throws a message when half given. */
  function typedRange() {
    const a = rangeStart.value.trim();
    const b = rangeEnd.value.trim();
    if (!a && !b) return null;
    if (!a || !b) throw new Error("Give both ends of the range, or neither.");
    return { start_s: Number(a), end_s: Number(b) };
  }

  function setMetric(metric) {
    state.metric = metric;
    for (const b of metricButtons) b.setAttribute("aria-checked", String(b.dataset.metric === metric));
    if (state.mode === "clip" && state.clipId) {
      const query = new URLSearchParams({ clip: state.clipId, metric, k: kInput.value });
      history.replaceState(null, "", `#/search?${query}`);
    }
    if (state.answers) renderResults();
  }

  function chooseFiles(files) {
    const { uploads } = planUploads(files);
    const upload = uploads[0];
    if (!upload) {
      replace(fileName, "That is not a motion file.");
      state.upload = null;
      return;
    }
    if (upload.problem) {
      replace(fileName, upload.problem);
      state.upload = null;
      return;
    }
    state.upload = upload;
    replace(
      fileName,
      h("code", { text: upload.file.name }),
      upload.skeleton ? [" with ", h("code", { text: upload.skeleton.name })] : "",
    );
  }

  fileInput.addEventListener("change", () => {
    chooseFiles(filesFromInput(fileInput));
    fileInput.value = "";
  });
  fileZone.addEventListener("dragover", (e) => (e.preventDefault(), fileZone.classList.add("over")));
  fileZone.addEventListener("dragleave", () => fileZone.classList.remove("over"));
  fileZone.addEventListener("drop", async (event) => {
    event.preventDefault();
    fileZone.classList.remove("over");
    chooseFiles(await filesFromDrop(event.dataTransfer));
  });

  /** The query typed or picked: `{clip_id}` for an id, else `{clip_name}` (the server resolves it). */
  function clipReference() {
    const typed = clipInput.value.trim();
    if (!typed) return null;
    return CLIP_ID.test(typed) ? { clip_id: typed } : { clip_name: typed };
  }

  form.addEventListener("submit", (event) => {
    event.preventDefault();
    run();
  });

  // Whether the request of this metric refines its hits: only the shown one's, for segments.
  const refineFor = (metric) =>
    state.target === "segments" && refineHits.checked && metric === state.metric;

  let generation = 0;
  async function run() {
    const mine = ++generation;
    const k = Math.max(1, Math.min(MAX_K, Math.round(Number(kInput.value)) || 10));
    kInput.value = String(k);
    const label = labelInput.value.trim() || null;
    replace(message);
    let requests;
    let queryMotion;
    let queryClip = Promise.resolve(null);
    if (state.mode === "clip") {
      const ref = clipReference();
      if (!ref) {
        replace(message, notice("error", "Pick a clip to search with, or switch to a file."));
        return;
      }
      try {
        state.range = state.target === "segments" ? typedRange() : null;
      } catch (err) {
        replace(message, notice("error", err.message));
        return;
      }
      const segments = state.target === "segments";
      const body = segments
        ? {
            ...ref,
            k,
            label,
            exclude_self: excludeSelf.checked,
            target: "segments",
            ...(state.range ?? {}),
          }
        : {
            ...ref,
            k,
            label,
            exclude_self: excludeSelf.checked,
            explain: true,
            explain_top: WHY_GROUPS,
          };
      // Only the metric shown is refined: one refine stage a search, the other answer as found.
      requests = METRICS.map((metric) =>
        api.search({ ...body, metric, ...(refineFor(metric) ? { refine: true } : {}) }),
      );
      // The answer names the clip a clip_name found (404 when none, 422 listing several).
      const clipId = requests[0].then((answer) => answer.query.clip_id);
      queryClip = clipId.then((id) => api.getClip(id));
      const range = state.range;
      queryMotion = range
        ? clipId.then((id) =>
            loadSkeleton(`${id}@${range.start_s}-${range.end_s}`, () =>
              api.skeleton(id, 30, undefined, range),
            ),
          )
        : clipId.then((id) => loadSkeleton(id, (i) => api.skeleton(i)));
    } else {
      if (!state.upload) {
        replace(message, notice("error", "Drop or choose a motion file to search with."));
        return;
      }
      state.queryClip = null;
      state.range = null;
      const makeForm = (extra) => {
        const data = new FormData();
        data.append("file", state.upload.file, state.upload.file.name);
        if (state.upload.skeleton) {
          data.append("skeleton", state.upload.skeleton, state.upload.skeleton.name);
        }
        for (const [key, value] of Object.entries(extra)) if (value !== null) data.append(key, value);
        return data;
      };
      const extra =
        state.target === "segments"
          ? { target: "segments" } // no explanation
          : { explain: "true", explain_top: WHY_GROUPS };
      requests = METRICS.map((metric) =>
        api.searchUpload(
          makeForm({ k, metric, label, ...extra, refine: refineFor(metric) ? "true" : null }),
        ),
      );
      queryMotion = api.skeletonUpload(makeForm({ fps: 30 }));
    }
    queryMotion.catch(() => {}); // its failure is shown in the query card, once it is drawn
    queryClip.catch(() => {}); // as is that of the search it waits for
    searchButton.disabled = true;
    container.querySelector(".search-main").classList.add("loading");
    try {
      const [learned, euclidean] = await Promise.all(requests);
      const clip = await queryClip;
      if (mine !== generation) return;
      state.queryClip = clip;
      if (clip) {
        state.clipId = clip.id;
        const query = new URLSearchParams({ clip: clip.id, metric: state.metric, k });
        if (state.target !== "clips") query.set("target", state.target);
        if (state.target === "segments" && refineHits.checked) query.set("refine", "true");
        if (state.range) {
          query.set("start_s", state.range.start_s);
          query.set("end_s", state.range.end_s);
        }
        history.replaceState(null, "", `#/search?${query}`);
      }
      state.judged = state.queryClip ? await loadJudgements(state.queryClip.id) : new Map();
      if (mine !== generation) return;
      state.answers = { learned, euclidean };
      state.whyOpen.clear();
      renderQuery(queryMotion);
      renderResults();
    } catch (err) {
      if (mine !== generation) return;
      state.answers = null;
      replace(header);
      replace(grid);
      player.hidden = true;
      replace(message, notice("error", `The search failed: ${err.message}`));
    } finally {
      searchButton.disabled = false;
      container.querySelector(".search-main").classList.remove("loading");
    }
  }

  let queryFigure = null;
  function renderQuery(motionPromise) {
    const clip = state.queryClip;
    const answer = state.answers.learned;
    const name = clip ? clip.name : (answer.query?.name ?? state.upload.file.name);
    const canvas = h("canvas.figure", { width: 240, height: 280, id: "query-canvas" });
    const box = h("div.figure-box", null, canvas);
    replace(
      queryBox,
      h(
        "div.card.query-card",
        { id: "query-card" },
        h("div.card-title", null, h("span.rank", { text: "Query" }), h("strong", { text: name })),
        h(
          "div.card-meta",
          null,
          clip?.label ? h("span.chip", { text: clip.label }) : h("span.muted", { text: "no label" }),
          clip ? h("code.muted", { text: clip.id }) : h("span.muted", { text: "uploaded file" }),
        ),
        state.range && clip
          ? [
              timeline(state.range.start_s, state.range.end_s, clip.duration_s),
              h("div.segment-range", { text: fmtRange(state.range.start_s, state.range.end_s) }),
            ]
          : null,
        box,
      ),
    );
    queryFigure = null;
    clock.restart();
    player.hidden = false;
    motionPromise
      .then((motion) => {
        if (!canvas.isConnected) return;
        queryFigure = new StickFigure(canvas, motion);
        scrubber.max = String(queryFigure.duration);
        clock.add(queryFigure);
        clock.restart();
      })
      .catch((err) => replace(box, notice("error", `No motion to show: ${err.message}`)));
  }

  /** The stored judgements of a query's hits, by hit clip id (empty when they cannot be read). */
  async function loadJudgements(queryId) {
    const judged = new Map();
    try {
      let cursor = null;
      do {
        const page = await api.listFeedback({ clip_id: queryId, limit: 1000, cursor });
        for (const item of page.items) {
          const other = item.query_clip_id === queryId ? item.clip_id : item.query_clip_id;
          judged.set(other, { id: item.id, relevant: item.relevant });
        }
        cursor = page.next_cursor;
      } while (cursor && judged.size < 10000);
    } catch {
      // Without them the buttons start unlit; pressing one still records the judgement.
    }
    return judged;
  }

  /** Relevant / not relevant buttons of one hit, lit by the stored judgement. */
  function feedbackButtons(result, answer) {
    const status = h("span.feedback-status", { role: "status" });
    const buttons = [true, false].map((relevant) =>
      h("button.small.feedback-button", {
        type: "button",
        dataset: { feedback: relevant ? "relevant" : "not-relevant" },
        title: relevant
          ? "Relevant to the query: the next training pulls the two together"
          : "Not relevant to the query: the next training pushes the two apart",
        text: relevant ? "👍 Relevant" : "👎 Not relevant",
        onclick: () => judge(relevant),
      }),
    );
    const show = () => {
      const mark = state.judged.get(result.clip_id);
      for (const b of buttons) {
        const pressed = mark !== undefined && (b.dataset.feedback === "relevant") === mark.relevant;
        b.setAttribute("aria-pressed", String(pressed));
      }
      group.dataset.state = mark === undefined ? "none" : mark.relevant ? "relevant" : "not-relevant";
    };
    async function judge(relevant) {
      const mark = state.judged.get(result.clip_id);
      for (const b of buttons) b.disabled = true;
      replace(status);
      try {
        if (mark !== undefined && mark.relevant === relevant) {
          await api.deleteFeedback(mark.id); // pressing the lit button takes the judgement back
          state.judged.delete(result.clip_id);
          replace(status, "removed");
        } else {
          const out = await api.feedback({
            query_clip_id: state.queryClip.id,
            model_version: answer.model_version,
            items: [{ clip_id: result.clip_id, relevant }],
          });
          state.judged.set(result.clip_id, { id: out.items[0].id, relevant });
          replace(status, "saved");
        }
      } catch (err) {
        replace(status, h("span.feedback-error", { text: `not saved: ${err.message}` }));
      } finally {
        for (const b of buttons) b.disabled = false;
        show();
      }
    }
    const group = h(
      "div.feedback",
      { role: "group", "aria-label": "Is this result relevant to the query?" },
      buttons,
      status,
    );
    show();
    return group;
  }

  function labelScore(results, label) {
    return results.filter((r) => r.label === label).length;
  }

  /** A segment hit's key (clip and range): the other metric's rank, the motion cache. */
  function hitKey(r) {
    return `${r.clip_id}@${r.start_s}-${r.end_s}`;
  }

  function renderResults() {
    const answer = state.answers[state.metric];
    const other = state.answers[state.metric === "learned" ? "euclidean" : "learned"];
    const keyOf = (r) => (r.start_s !== undefined ? hitKey(r) : r.clip_id);
    const otherRank = new Map(other.results.map((r, i) => [keyOf(r), i + 1]));
    const queryLabel = state.queryClip?.label ?? null;
    const fellBack = state.metric === "learned" && answer.metric !== "learned";

    const summary = [];
    summary.push(
      h("span.metric-used", { id: "metric-used", dataset: { metric: answer.metric } }, [
        `${METRIC_NAMES[answer.metric] ?? answer.metric} metric`,
        answer.model_version != null ? ` · model v${answer.model_version}` : "",
        ` · ${answer.results.length} ${answer.target === "segments" ? "segment" : "result"}${
          answer.results.length === 1 ? "" : "s"
        }`,
        answer.target === "segments" ? ` among ${answer.windows} windows` : "",
        answer.refined ? ` · ${answer.refined} refined` : "",
      ]),
    );
    if (answer.target === "segments" && answer.clips_without_windows) {
      summary.push(
        notice(
          "info",
          `${answer.clips_without_windows} clip(s) have no windows yet (ingested before segment ` +
            "search): an admin's reindex computes them.",
        ),
      );
    }
    if (queryLabel && !fellBack) {
      const l = labelScore(state.answers.learned.results, queryLabel);
      const e = labelScore(state.answers.euclidean.results, queryLabel);
      // A training fit, not a quality figure: a library clip's label, and its neighbours', were
      // used to train the model. Held-back scores are on the Models page.
      summary.push(
        h(
          "span.label-score",
          {
            id: "label-score",
            title:
              "Training fit, not quality: the labels of library clips were used to train the " +
              "model, so agreement among them is expected. The Models page shows scores on " +
              "labeled clips held back from training.",
          },
          [
            "Training fit, same label as the query (",
            h("span.chip", { text: queryLabel }),
            `): learned ${l}/${state.answers.learned.results.length}, `,
            `Euclidean ${e}/${state.answers.euclidean.results.length} · `,
            h("a", { href: "#/models", text: "held-back scores" }),
          ],
        ),
      );
    }
    replace(
      header,
      summary,
      fellBack
        ? notice(
            "info",
            "No model is active yet, so the learned metric is the Euclidean one. ",
            h("a", { href: "#/models", text: "Train a model" }),
            " once enough clips have labels.",
          )
        : null,
    );

    if (!answer.results.length) {
      replace(grid, h("div.empty", { text: "No ready clip to compare with (or none with that label)." }));
      return;
    }
    replace(
      grid,
      answer.results.map((result, i) => resultCard(result, i + 1, otherRank, queryLabel)),
    );
  }

  function resultCard(result, rank, otherRank, queryLabel) {
    const canvas = h("canvas.figure", { width: 170, height: 200 });
    const box = h("div.figure-box", null, canvas);
    const segment = result.start_s !== undefined;
    const other = otherRank.get(segment ? hitKey(result) : result.clip_id);
    const otherName = state.metric === "learned" ? "Euclidean" : "learned";
    let move = null;
    if (state.answers.learned.metric === state.answers.euclidean.metric) {
      move = null; // no model yet: both answers are the Euclidean one
    } else if (other === undefined) {
      move = h("span.rank-move.new", {
        text: `${otherName}: not in top ${otherRank.size}`,
        title: `The ${otherName} metric does not rank this clip among its ${otherRank.size} nearest`,
      });
    } else if (other !== rank) {
      move = h("span.rank-move", {
        text: `${otherName}: #${other}`,
        title: `The ${otherName} metric ranks this clip #${other}`,
      });
    }
    const span = segment ? h("div.segment-range", { text: fmtRange(result.start_s, result.end_s) }) : null;
    const line = segment ? h("div.timeline-slot") : null;
    const card = h(
      `article.card.result-card${segment ? ".segment-card" : ""}`,
      {
        dataset: segment
          ? { clipId: result.clip_id, rank, start: result.start_s, end: result.end_s }
          : { clipId: result.clip_id, rank },
      },
      h(
        "div.card-title",
        null,
        h("span.rank", { text: `#${rank}` }),
        h("strong", { text: result.name ?? result.clip_id, title: result.name ?? "" }),
      ),
      h(
        "div.card-meta",
        null,
        result.label
          ? h(`span.chip${queryLabel && result.label === queryLabel ? ".match" : ""}`, {
              text: result.label,
            })
          : h("span.muted", { text: "no label" }),
        h("span.distance", { title: "Distance to the query", text: `d = ${fmtNumber(result.distance, 3)}` }),
      ),
      line,
      span,
      box,
      h(
        "div.card-foot",
        null,
        move,
        segment ? null : whyButton(result),
        h("button.link.small", {
          type: "button",
          text: "similar →",
          title: "Search with this clip as the query",
          onclick: () =>
            navigate(
              "search",
              segment
                ? { clip: result.clip_id, metric: state.metric, target: "segments", ...range }
                : { clip: result.clip_id, metric: state.metric },
            ),
        }),
      ),
      segment ? null : whyPanel(result),
      state.queryClip && !segment ? feedbackButtons(result, state.answers[state.metric]) : null,
    );
    const range = segment ? { start_s: result.start_s, end_s: result.end_s } : null;
    const motion = segment
      ? loadSkeleton(hitKey(result), () => api.skeleton(result.clip_id, 30, undefined, range))
      : loadSkeleton(result.clip_id, (id) => api.skeleton(id));
    motion
      .then((frames) => {
        if (line && line.isConnected) {
          replace(line, timeline(result.start_s, result.end_s, frames.clip_duration_s));
        }
        if (canvas.isConnected) clock.add(new StickFigure(canvas, frames));
      })
      .catch((err) => replace(box, h("div.figure-placeholder", { text: err.message })));
    return card;
  }

  // ----- why a hit is near: its distance split among feature groups (API.md "explain") -----
  function whyButton(result) {
    const open = state.whyOpen.has(result.clip_id);
    return h("button.link.small.why-toggle", {
      type: "button",
      text: "why",
      title: "Which feature groups make up this distance",
      "aria-expanded": String(open),
      onclick: (event) => {
        const card = event.target.closest(".result-card");
        const panel = card.querySelector(".why");
        const show = panel.hidden;
        panel.hidden = !show;
        event.target.setAttribute("aria-expanded", String(show));
        if (show) state.whyOpen.add(result.clip_id);
        else state.whyOpen.delete(result.clip_id);
      },
    });
  }

  function whyPanel(result) {
    const groups = result.explain ?? [];
    const panel = h("div.why", { hidden: !state.whyOpen.has(result.clip_id) });
    if (!groups.length) {
      replace(panel, h("div.muted", { text: "Distance 0: the same features as the query." }));
      return panel;
    }
    const listed = groups.reduce((sum, g) => sum + g.share, 0);
    const largest = Math.max(...groups.map((g) => Math.abs(g.share))); // the full bar
    const rows = groups.map((g) => {
      const bar = h(`span.why-bar${g.share < 0 ? ".negative" : ""}`);
      bar.style.width = `${(Math.abs(g.share) / largest) * 100}%`;
      return h(
        "li.why-row",
        { dataset: { key: g.key, share: String(g.share) }, title: g.key },
        h("span.why-name", { text: g.group }),
        h("span.why-track", null, bar),
        h("span.why-share", { text: fmtShare(g.share) }),
      );
    });
    replace(
      panel,
      h("div.why-head", {
        text: "Share of the squared distance",
        title:
          "Each group's exact part of d² under this metric; all groups together make 100 %. " +
          "A negative share pulls the clips together (learned metric). Bars are drawn " +
          "relative to the largest share listed.",
      }),
      h("ol.why-list", null, rows),
      h("div.why-rest.muted", { text: `other groups ${fmtShare(1 - listed)}` }),
    );
    return panel;
  }

  function fmtShare(share) {
    const pct = share * 100;
    const text = Math.abs(pct) >= 10 ? pct.toFixed(0) : pct.toFixed(1);
    return `${text.replace("-", "−")} %`;
  }

  // ----- the player -----
  const showPlaying = () => {
    replace(playButton, clock.playing ? "❚❚ Pause" : "▶ Play");
  };
  playButton.addEventListener("click", () => {
    if (clock.playing) clock.pause();
    else clock.play();
    showPlaying();
  });
  speedSelect.addEventListener("change", () => {
    clock.speed = Number(speedSelect.value);
  });
  let scrubbing = false;
  scrubber.addEventListener("input", () => {
    scrubbing = true;
    clock.seek(Number(scrubber.value));
  });
  scrubber.addEventListener("change", () => {
    scrubbing = false;
  });
  cleanups.push(
    clock.onTick((t) => {
      if (!queryFigure) return;
      const local = t % queryFigure.duration;
      if (!scrubbing) scrubber.value = String(local);
      replace(
        timeLabel,
        `${local.toFixed(2)} s / ${queryFigure.duration.toFixed(2)} s · frame ${queryFigure.frameAt(t) + 1}`,
      );
    }),
  );
  showPlaying();

  // ----- start -----
  async function loadReadyClips() {
    try {
      let cursor = null;
      let total = 0;
      do {
        const page = await api.listClips({ status: "ready", limit: 1000, cursor });
        for (const clip of page.items) {
          const text = clip.label ? `${clip.name} — ${clip.label}` : clip.name;
          readyClips.append(h("option", { value: clip.id, text, dataset: { id: clip.id, name: clip.name } }));
        }
        total += page.items.length;
        cursor = page.next_cursor;
      } while (cursor && total < 5000);
    } catch {
      // The list only helps typing; a search by id still works without it.
    }
  }

  /** The label picker: every label with its ready clips (GET /v1/labels). */
  async function loadLabels() {
    try {
      const { items } = await api.labels();
      for (const { label, n_ready: ready } of items) {
        labelOptions.append(h("option", { value: label, text: `${label} (${ready} ready)` }));
      }
    } catch {
      // The picker only helps typing; any label can still be typed.
    }
  }

  setMode(state.mode);
  setTarget(state.target);
  loadReadyClips();
  loadLabels();
  if (state.mode === "clip" && state.clipId) run();
  else if (!state.answers) {
    replace(
      message,
      notice(
        "info",
        "Pick a clip (or drop a file) and press Search: the nearest clips play beside the query.",
      ),
    );
  }
  return () => {
    generation += 1;
    for (const cleanup of cleanups) cleanup();
  };
}
