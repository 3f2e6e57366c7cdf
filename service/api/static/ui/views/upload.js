// Upload: drop files or folders; each motion file is sent as POST /v1/clips with its upload
// progress, each .amc with its .asf as the `skeleton` part; then the clip's status is followed
// until ingestion ends.

import { api, uploadForm } from "../api.js";
import { badge, fmtBytes, h, notice, replace, sleep } from "../dom.js";
import { filesFromDrop, filesFromInput, folderLabel, planUploads } from "../files.js";

const PARALLEL_UPLOADS = 2;
const STATUS_POLL_MS = 1500;
const STATUS_POLLS_PER_ROUND = 20;

// Uploads go on when another view is shown: the view and its queue live for the whole page,
// and mounting the view again shows them as they are.
let session = null;

/** Mount the upload view; returns its cleanup function. */
export function mount(container, _params, { navigate }) {
  session ??= createSession(navigate);
  replace(container, session);
  // A file dropped outside the zone must not replace the page (and end the uploads).
  const guard = (event) => event.preventDefault();
  window.addEventListener("dragover", guard);
  window.addEventListener("drop", guard);
  return () => {
    window.removeEventListener("dragover", guard);
    window.removeEventListener("drop", guard);
  };
}

/** Build the view, its queue and its status follower; returns the view's element. */
function createSession(navigate) {
  const stop = new AbortController(); // aborted only when the page goes away
  window.addEventListener("pagehide", () => stop.abort());
  const queue = []; // rows waiting to be sent
  const following = new Map(); // clip id -> row, until ready or failed
  let active = 0;
  const counts = { sent: 0, queued: 0, duplicate: 0, error: 0 };

  const fileInput = h("input", { type: "file", multiple: true, id: "file-input", hidden: true });
  const folderInput = h("input", {
    type: "file",
    id: "folder-input",
    hidden: true,
    webkitdirectory: true,
  });
  const labelInput = h("input", {
    type: "text",
    id: "upload-label",
    placeholder: "none",
    maxlength: 255,
    autocomplete: "off",
  });
  const folderLabels = h("input", { type: "checkbox", id: "label-from-folder" });
  const dropZone = h(
    "div.dropzone",
    { id: "dropzone", tabindex: 0, role: "button", "aria-describedby": "drop-help" },
    h("div.drop-title", { text: "Drop motion files or folders here" }),
    h("div.drop-help", {
      id: "drop-help",
      text:
        "BVH, ASF/AMC (drop each .amc with its .asf), C3D, joint arrays (.npz, .json) " +
        "or a zip of one .asf and its .amc files.",
    }),
    h(
      "div.row",
      null,
      h("button", { type: "button", text: "Choose files…", onclick: () => fileInput.click() }),
      h("button", {
        type: "button",
        text: "Choose a folder…",
        onclick: () => folderInput.click(),
      }),
    ),
  );
  const summary = h("div.upload-summary", { id: "upload-summary", "aria-live": "polite" });
  const skippedBox = h("div.skipped");
  const tbody = h("tbody");
  const table = h(
    "table.uploads",
    { id: "uploads-table", hidden: true },
    h(
      "thead",
      null,
      h(
        "tr",
        null,
        ["File", "Skeleton", "Size", "Label", "Progress", "Answer"].map((t) =>
          h(t === "Size" ? "th.num" : "th", { scope: "col", text: t }),
        ),
      ),
    ),
    tbody,
  );

  const view = h(
    "section.view.view-upload",
    null,
    h("div.view-head", null, h("h1", { text: "Upload" })),
    h(
      "div.upload-options",
      null,
      h("label", { for: "upload-label", text: "Label for these files" }),
      labelInput,
      h("label.check", null, folderLabels, " or label each file by its folder’s name"),
    ),
    dropZone,
    fileInput,
    folderInput,
    summary,
    skippedBox,
    table,
  );

  const over = (event) => {
    event.preventDefault();
    dropZone.classList.add("over");
  };
  dropZone.addEventListener("dragenter", over);
  dropZone.addEventListener("dragover", over);
  dropZone.addEventListener("dragleave", () => dropZone.classList.remove("over"));
  dropZone.addEventListener("drop", async (event) => {
    event.preventDefault();
    dropZone.classList.remove("over");
    add(await filesFromDrop(event.dataTransfer));
  });
  dropZone.addEventListener("keydown", (event) => {
    if (event.key === "Enter" || event.key === " ") {
      event.preventDefault();
      fileInput.click();
    }
  });
  for (const input of [fileInput, folderInput]) {
    input.addEventListener("change", () => {
      add(filesFromInput(input));
      input.value = "";
    });
  }

  function labelFor(path) {
    if (folderLabels.checked) return folderLabel(path) || labelInput.value.trim();
    return labelInput.value.trim();
  }

  function add(files) {
    const { uploads, skipped } = planUploads(files);
    if (skipped.length) {
      skippedBox.append(
        h(
          "details.skipped-list",
          null,
          h("summary", { text: `${skipped.length} file(s) not sent` }),
          h(
            "ul",
            null,
            skipped.map((s) => h("li", null, h("code", { text: s.path }), ` — ${s.reason}`)),
          ),
        ),
      );
    }
    if (!uploads.length) {
      if (!skipped.length) summary.append(notice("info", "That drop held no file."));
      return;
    }
    table.hidden = false;
    for (const upload of uploads) {
      const row = makeRow(upload, labelFor(upload.path));
      tbody.append(row.tr);
      if (upload.problem) {
        row.fail(upload.problem);
      } else {
        queue.push(row);
      }
    }
    pump();
  }

  function makeRow(upload, label) {
    const bar = h("progress", { max: 1, value: 0 });
    const percent = h("span.percent", { text: "waiting" });
    const answer = h("td.answer");
    const tr = h(
      "tr",
      { dataset: { path: upload.path, state: "waiting" } },
      h("td", null, h("code", { text: upload.path })),
      h("td", null, upload.skeletonPath ? h("code", { text: upload.skeletonPath }) : "—"),
      h("td.num", { text: fmtBytes(upload.file.size + (upload.skeleton?.size ?? 0)) }),
      h("td", { text: label || "—" }),
      h("td.progress-cell", null, bar, percent),
      answer,
    );
    const setState = (state) => {
      tr.dataset.state = state;
    };
    return {
      upload,
      label,
      tr,
      bar,
      percent,
      answer,
      setState,
      fail(detail, status = null) {
        setState("error");
        counts.error += 1;
        bar.value = 0;
        replace(percent, "—");
        replace(
          answer,
          h("span.answer-error", { text: status ? `${status}: ${detail}` : detail }),
        );
        updateSummary();
      },
    };
  }

  function updateSummary() {
    const parts = [`${counts.sent} sent`, `${counts.queued} new`];
    if (counts.duplicate) parts.push(`${counts.duplicate} duplicate`);
    if (counts.error) parts.push(`${counts.error} refused`);
    const waiting = queue.length + active;
    replace(
      summary,
      parts.join(" · "),
      waiting ? ` · ${waiting} to go` : "",
      following.size ? ` · ${following.size} being processed` : "",
      counts.sent ? [" · ", h("a", { href: "#/library", text: "see the library" })] : "",
    );
  }

  function pump() {
    while (active < PARALLEL_UPLOADS && queue.length && !stop.signal.aborted) {
      const row = queue.shift();
      active += 1;
      send(row).finally(() => {
        active -= 1;
        pump();
      });
    }
    updateSummary();
  }

  async function send(row) {
    const { upload, label } = row;
    const form = new FormData();
    form.append("file", upload.file, upload.file.name);
    if (upload.skeleton) form.append("skeleton", upload.skeleton, upload.skeleton.name);
    if (label) form.append("label", label);
    row.setState("sending");
    replace(row.percent, "0 %");
    const { promise, abort } = uploadForm("/v1/clips", form, (fraction) => {
      row.bar.value = fraction;
      replace(row.percent, `${Math.round(fraction * 100)} %`);
    });
    const onStop = () => abort();
    stop.signal.addEventListener("abort", onStop);
    try {
      const { status, body } = await promise;
      counts.sent += 1;
      const clips = Array.isArray(body?.items) ? body.items : [body];
      const duplicate = status === 200 || clips.some((c) => c.duplicate);
      row.setState(duplicate ? "duplicate" : "queued");
      if (duplicate) counts.duplicate += 1;
      else counts.queued += clips.length;
      replace(
        row.answer,
        clips.map((clip) => answerFor(clip, duplicate)),
      );
      for (const clip of clips) {
        if (["queued", "processing"].includes(clip.status)) following.set(clip.id, row);
      }
    } catch (err) {
      counts.sent += err.status ? 1 : 0;
      row.fail(err.message, err.status || null);
    } finally {
      stop.signal.removeEventListener("abort", onStop);
      updateSummary();
    }
  }

  function answerFor(clip, duplicate) {
    return h(
      "div.answer-clip",
      { dataset: { clipId: clip.id } },
      h("span.answer-kind", { text: duplicate ? "duplicate" : "new clip" }),
      " ",
      badge(clip.status),
      " ",
      h("a", {
        href: `#/library?clip=${encodeURIComponent(clip.id)}`,
        text: duplicate ? `already stored as ${clip.name}` : clip.id,
        onclick: (event) => {
          event.preventDefault();
          navigate("library", { clip: clip.id });
        },
      }),
      clip.status === "failed" && clip.error ? h("div.answer-error", { text: clip.error }) : null,
    );
  }

  async function follow() {
    while (!stop.signal.aborted) {
      await sleep(STATUS_POLL_MS, stop.signal);
      const ids = Array.from(following.keys()).slice(0, STATUS_POLLS_PER_ROUND);
      for (const id of ids) {
        if (stop.signal.aborted) return;
        let clip;
        try {
          clip = await api.getClip(id);
        } catch (err) {
          if (err.status === 404) following.delete(id);
          continue;
        }
        const row = following.get(id);
        following.delete(id);
        if (["queued", "processing"].includes(clip.status)) following.set(id, row); // to the back
        const box = row.answer.querySelector(`[data-clip-id="${CSS.escape(id)}"]`);
        if (box) box.replaceWith(answerFor(clip, row.tr.dataset.state === "duplicate"));
        if (clip.status === "ready" || clip.status === "failed") {
          if (row.tr.dataset.state !== "duplicate") row.setState(clip.status);
        }
      }
      if (ids.length) updateSummary();
    }
  }

  follow();
  return view;
}
