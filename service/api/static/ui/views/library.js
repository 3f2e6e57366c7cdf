// Library: every clip, a page at a time (cursor pagination of GET /v1/clips), filtered by label
// and status, with labels edited in place and a preview of the motion.

import { api, ApiError } from "../api.js";
import { badge, fmtNumber, fmtTime, h, notice, replace, sleep } from "../dom.js";
import { clock, loadSkeleton, StickFigure } from "../figure.js";

const STATUSES = ["queued", "processing", "ready", "failed"];
const PAGE_SIZES = [10, 25, 50, 100];
const POLL_MS = 1500;

/** Mount the library view; returns its cleanup function. */
export function mount(container, params, { navigate }) {
  const state = {
    label: params.get("label") ?? "",
    status: STATUSES.includes(params.get("status")) ? params.get("status") : "",
    limit: PAGE_SIZES.includes(Number(params.get("limit"))) ? Number(params.get("limit")) : 25,
    cursor: null,
    previous: [],
    rows: new Map(), // clip id -> {clip, tr}
    editing: null,
    selected: params.get("clip") ?? null,
    nextCursor: null,
  };
  const stop = new AbortController();

  const labelInput = h("input", {
    type: "search",
    id: "filter-label",
    placeholder: "any label",
    value: state.label,
    list: "known-labels",
    autocomplete: "off",
  });
  const knownLabels = h("datalist", { id: "known-labels" });
  const statusSelect = h(
    "select",
    { id: "filter-status" },
    h("option", { value: "", text: "any status" }),
    STATUSES.map((s) => h("option", { value: s, text: s, selected: s === state.status })),
  );
  const limitSelect = h(
    "select",
    { id: "page-size", "aria-label": "Clips per page" },
    PAGE_SIZES.map((n) => h("option", { value: n, text: `${n} per page`, selected: n === state.limit })),
  );
  const message = h("div.message");
  const tbody = h("tbody");
  const table = h(
    "table.clips",
    { id: "clips-table" },
    h(
      "thead",
      null,
      h(
        "tr",
        null,
        ["Name", "Label", "Status", "Frames", "FPS", "Duration", "Format", "Added", ""].map((t) =>
          h(["Frames", "FPS", "Duration"].includes(t) ? "th.num" : "th", { scope: "col", text: t }),
        ),
      ),
    ),
    tbody,
  );
  const prevButton = h("button", {
    type: "button",
    id: "page-prev",
    text: "← Previous",
    disabled: true,
  });
  const nextButton = h("button", { type: "button", id: "page-next", text: "Next →", disabled: true });
  const pageInfo = h("span.page-info", { id: "page-info" });
  const preview = h("aside.preview", { id: "clip-preview", hidden: true });

  const applyFilters = () => {
    state.label = labelInput.value.trim();
    state.status = statusSelect.value;
    state.limit = Number(limitSelect.value);
    state.cursor = null;
    state.previous = [];
    const query = new URLSearchParams();
    if (state.label) query.set("label", state.label);
    if (state.status) query.set("status", state.status);
    if (state.limit !== 25) query.set("limit", state.limit);
    history.replaceState(null, "", `#/library${query.size ? `?${query}` : ""}`);
    load();
  };
  labelInput.addEventListener("change", applyFilters);
  labelInput.addEventListener("search", applyFilters);
  statusSelect.addEventListener("change", applyFilters);
  limitSelect.addEventListener("change", applyFilters);
  prevButton.addEventListener("click", () => {
    state.cursor = state.previous.pop() ?? null;
    load();
  });
  nextButton.addEventListener("click", () => {
    if (!state.nextCursor) return;
    state.previous.push(state.cursor);
    state.cursor = state.nextCursor;
    load();
  });

  replace(
    container,
    h(
      "section.view.view-library",
      null,
      h(
        "div.view-head",
        null,
        h("h1", { text: "Library" }),
        h(
          "form.filters",
          { onsubmit: (e) => (e.preventDefault(), applyFilters()) },
          h("label", { for: "filter-label", text: "Label" }),
          labelInput,
          knownLabels,
          h("label", { for: "filter-status", text: "Status" }),
          statusSelect,
          limitSelect,
        ),
      ),
      message,
      h(
        "div.library-body",
        null,
        h("div.table-wrap", null, table, h("div.pager", null, prevButton, pageInfo, nextButton)),
        preview,
      ),
    ),
  );

  function rememberLabels(clips) {
    const known = new Set(Array.from(knownLabels.options, (o) => o.value));
    for (const clip of clips) {
      if (clip.label && !known.has(clip.label)) {
        known.add(clip.label);
        knownLabels.append(h("option", { value: clip.label }));
      }
    }
  }

  function labelCell(clip) {
    const td = h("td.label-cell");
    const show = () => {
      replace(
        td,
        h(
          "button.label-edit",
          {
            type: "button",
            title: "Edit the label",
            dataset: { clipId: clip.id },
            onclick: edit,
          },
          clip.label ? h("span.label", { text: clip.label }) : h("span.no-label", { text: "add label" }),
        ),
      );
    };
    const edit = () => {
      state.editing = clip.id;
      const input = h("input.label-input", {
        type: "text",
        value: clip.label ?? "",
        "aria-label": `Label of ${clip.name}`,
        maxlength: 255,
        list: "known-labels",
      });
      const error = h("div.cell-error");
      let done = false;
      const finish = async (save) => {
        if (done) return;
        done = true;
        const value = input.value.trim() || null;
        if (!save || value === (clip.label ?? null)) {
          state.editing = null;
          show();
          return;
        }
        input.disabled = true;
        try {
          const updated = await api.patchClip(clip.id, { label: value });
          Object.assign(clip, updated);
          rememberLabels([clip]);
          state.editing = null;
          const row = state.rows.get(clip.id);
          if (row) row.clip = clip;
          show();
          td.classList.add("saved");
          setTimeout(() => td.classList.remove("saved"), 1200);
        } catch (err) {
          done = false;
          input.disabled = false;
          replace(error, err.message);
          input.focus();
        }
      };
      input.addEventListener("keydown", (event) => {
        if (event.key === "Enter") {
          event.preventDefault();
          finish(true);
        } else if (event.key === "Escape") {
          finish(false);
        }
      });
      input.addEventListener("blur", () => finish(true));
      replace(td, input, error);
      input.focus();
      input.select();
    };
    show();
    return td;
  }

  function renderRow(clip) {
    const ready = clip.status === "ready";
    const nameCell = h(
      "td.name-cell",
      null,
      h("button.link.clip-name", {
        type: "button",
        text: clip.name,
        title: "Show this clip",
        onclick: () => select(clip.id),
      }),
      clip.status === "failed" && clip.error ? h("div.clip-error", { text: clip.error }) : null,
    );
    const tr = h(
      "tr",
      { dataset: { clipId: clip.id, status: clip.status } },
      nameCell,
      labelCell(clip),
      h("td", null, badge(clip.status)),
      h("td.num", { text: fmtNumber(clip.frames, 0) }),
      h("td.num", { text: fmtNumber(clip.fps, 2) }),
      h("td.num", { text: clip.duration_s == null ? "—" : `${fmtNumber(clip.duration_s, 2)} s` }),
      h("td", { text: clip.format ?? "—" }),
      h("td.muted", { text: fmtTime(clip.created_at) }),
      h(
        "td.actions",
        null,
        h("button.small", {
          type: "button",
          text: "Similar",
          disabled: !ready,
          title: ready ? "Search for clips like this one" : "Only ready clips can be searched",
          onclick: () => navigate("search", { clip: clip.id }),
        }),
      ),
    );
    if (clip.id === state.selected) tr.classList.add("selected");
    return tr;
  }

  function render(page) {
    state.rows.clear();
    const rows = page.items.map((clip) => {
      const tr = renderRow(clip);
      state.rows.set(clip.id, { clip, tr });
      return tr;
    });
    if (!rows.length) {
      const what = state.label || state.status ? "No clip matches these filters." : "No clips yet.";
      rows.push(
        h(
          "tr.empty",
          null,
          h(
            "td",
            { colspan: 9 },
            what,
            " ",
            h("a", { href: "#/upload", text: "Upload some motion files" }),
            ".",
          ),
        ),
      );
    }
    replace(tbody, rows);
    const pageNumber = state.previous.length + 1;
    replace(
      pageInfo,
      `Page ${pageNumber} · ${page.items.length} clip${page.items.length === 1 ? "" : "s"}`,
    );
    prevButton.disabled = state.previous.length === 0;
    nextButton.disabled = !page.next_cursor;
  }

  /** Update the rows whose clip changed, keeping a label being edited untouched. */
  function refreshRows(page) {
    const sameIds =
      page.items.length === state.rows.size && page.items.every((c) => state.rows.has(c.id));
    if (!sameIds) {
      if (state.editing === null) render(page);
      return;
    }
    for (const clip of page.items) {
      const row = state.rows.get(clip.id);
      if (row.clip.updated_at === clip.updated_at && row.clip.status === clip.status) continue;
      if (state.editing === clip.id) continue;
      const tr = renderRow(clip);
      row.tr.replaceWith(tr);
      state.rows.set(clip.id, { clip, tr });
      if (clip.id === state.selected) showPreview(clip);
    }
  }

  let generation = 0;
  async function load({ quiet = false } = {}) {
    const mine = ++generation;
    if (!quiet) container.querySelector(".table-wrap")?.classList.add("loading");
    try {
      const page = await api.listClips(
        {
          label: state.label,
          status: state.status,
          limit: state.limit,
          cursor: state.cursor,
        },
        stop.signal,
      );
      if (mine !== generation) return;
      state.nextCursor = page.next_cursor;
      replace(message);
      rememberLabels(page.items);
      if (quiet) refreshRows(page);
      else render(page);
      if (!quiet && state.selected && previewFor !== state.selected) {
        const row = state.rows.get(state.selected);
        if (row) showPreview(row.clip);
        else select(state.selected); // a clip of another page: fetched by itself
      }
    } catch (err) {
      if (err.name === "AbortError") return;
      if (err instanceof ApiError && err.status === 422 && state.cursor) {
        // A cursor from before a restart can be refused: start again from the first page.
        state.cursor = null;
        state.previous = [];
      }
      replace(message, notice("error", `Could not list the clips: ${err.message}`));
    } finally {
      container.querySelector(".table-wrap")?.classList.remove("loading");
    }
  }

  async function select(clipId) {
    state.selected = clipId;
    for (const { clip, tr } of state.rows.values()) tr.classList.toggle("selected", clip.id === clipId);
    const row = state.rows.get(clipId);
    try {
      showPreview(row ? row.clip : await api.getClip(clipId));
    } catch (err) {
      replace(message, notice("error", `Could not show clip ${clipId}: ${err.message}`));
    }
  }

  let previewFor = null;
  function showPreview(clip) {
    const sameClip = previewFor === clip.id && preview.dataset.status === clip.status;
    previewFor = clip.id;
    preview.hidden = false;
    preview.dataset.status = clip.status;
    if (sameClip) return;
    const canvas = h("canvas.figure", { width: 260, height: 300, id: "preview-canvas" });
    const figureBox = h("div.figure-box", null, canvas);
    const mapped = clip.skeleton?.mapped ?? {};
    replace(
      preview,
      h(
        "div.preview-head",
        null,
        h("h2", { text: clip.name }),
        h("button.icon", {
          type: "button",
          title: "Close",
          "aria-label": "Close the preview",
          text: "×",
          onclick: () => {
            preview.hidden = true;
            previewFor = null;
            state.selected = null;
            for (const { tr } of state.rows.values()) tr.classList.remove("selected");
          },
        }),
      ),
      figureBox,
      h(
        "dl.facts",
        null,
        h("dt", { text: "Id" }),
        h("dd", null, h("code", { text: clip.id })),
        h("dt", { text: "Status" }),
        h("dd", null, badge(clip.status)),
        h("dt", { text: "Label" }),
        h("dd", { text: clip.label ?? "—" }),
        h("dt", { text: "Format" }),
        h("dd", { text: clip.format ?? "—" }),
        h("dt", { text: "Frames" }),
        h("dd", {
          text: clip.frames == null ? "—" : `${fmtNumber(clip.frames, 0)} at ${fmtNumber(clip.fps, 2)} fps`,
        }),
        h("dt", { text: "Joints" }),
        h(
          "dd",
          {
            title: Object.entries(mapped)
              .map(([c, s]) => `${c} ← ${s}`)
              .join("\n"),
          },
          clip.skeleton
            ? `${clip.skeleton.source_joints} in the file, ${Object.keys(mapped).length} mapped`
            : "—",
        ),
        h("dt", { text: "SHA-256" }),
        h("dd", null, h("code.hash", { text: clip.sha256 ?? "—" })),
      ),
      clip.error ? notice("error", clip.error) : null,
      h(
        "div.row",
        null,
        h("button.primary", {
          type: "button",
          text: "Find similar",
          disabled: clip.status !== "ready",
          onclick: () => navigate("search", { clip: clip.id }),
        }),
        h("button", {
          type: "button",
          text: "Download",
          title: "The original file, as uploaded",
          onclick: async () => {
            try {
              const { blob, filename } = await api.clipFile(clip.id);
              const link = h("a", {
                href: URL.createObjectURL(blob),
                download: filename ?? `${clip.name}.${clip.format}`,
              });
              link.click();
              setTimeout(() => URL.revokeObjectURL(link.href), 10_000);
            } catch (err) {
              preview.append(notice("error", `Could not download: ${err.message}`));
            }
          },
        }),
        h("button.danger", {
          type: "button",
          text: "Delete",
          onclick: async () => {
            if (!window.confirm(`Delete ${clip.name}? It leaves search results at once.`)) return;
            try {
              await api.deleteClip(clip.id);
              preview.hidden = true;
              previewFor = null;
              state.selected = null;
              load({ quiet: false });
            } catch (err) {
              preview.append(notice("error", `Could not delete: ${err.message}`));
            }
          },
        }),
      ),
    );
    if (clip.status !== "ready") {
      replace(figureBox, h("div.figure-placeholder", { text: `The motion shows once the clip is ready.` }));
      return;
    }
    loadSkeleton(clip.id, (id) => api.skeleton(id))
      .then((motion) => {
        if (!canvas.isConnected) return;
        clock.add(new StickFigure(canvas, motion));
      })
      .catch((err) => replace(figureBox, notice("error", `No motion to show: ${err.message}`)));
  }

  async function poll() {
    while (!stop.signal.aborted) {
      await sleep(POLL_MS, stop.signal);
      if (stop.signal.aborted || document.hidden) continue;
      const pending = Array.from(state.rows.values()).some(({ clip }) =>
        ["queued", "processing"].includes(clip.status),
      );
      if (pending) await load({ quiet: true });
    }
  }

  load();
  poll();
  return () => stop.abort();
}
