// Models: every trained metric with its validation scores beside the Euclidean baseline, which
// one is active, and (with the admin token) retraining, with the job's progress, and activation.
// Every score shown is measured on labeled clips held back from the fits (the model's `report`,
// API.md ModelReport); nothing measured on training clips is shown as quality.

import { api, credentials } from "../api.js";
import { badge, fmtNumber, fmtTime, h, notice, replace, sleep } from "../dom.js";

const JOB_STORE = "kinemetric.trainJob";
const JOB_POLL_MS = 1000;
const TRAIN_JOBS_SHOWN = 100; // the models table names who queued the newest ones
const SCORES = [
  ["r_precision", "R-precision"],
  ["map", "mAP"],
  ["nn1", "1-NN"],
];

/** The step a training job's message names: the text before its first ": ", or all of it. */
export function stepOf(message) {
  const text = String(message ?? "");
  const cut = text.indexOf(": ");
  return cut > 0 ? text.slice(0, cut) : text;
}

/** Who queued a train job, for people: "admin", "auto: 12 labels changed since model 3". */
export function triggerText(job) {
  if (!job?.trigger) return null;
  const names = { admin: "retrained by an admin", reindex: "after a reindex", auto: "auto-retrain" };
  const who = names[job.trigger] ?? job.trigger;
  const reason = String(job.reason ?? "").replace(/^auto:\s*/, "");
  return reason ? `${who}: ${reason}` : who;
}

/** Mount the models view; returns its cleanup function. */
export function mount(container) {
  const stop = new AbortController();
  let triggers = new Map(); // model version -> who queued its training
  let following = null; // the id of the train job the page follows

  const tokenInput = h("input", {
    type: "password",
    id: "admin-token",
    autocomplete: "off",
    spellcheck: false,
    placeholder: "admin token",
    value: credentials.adminToken,
  });
  const tokenState = h("span.token-state", { id: "token-state" });
  const activateSelect = h(
    "select",
    { id: "retrain-activate" },
    h("option", { value: "auto", text: "activate if not worse than the active one" }),
    h("option", { value: "always", text: "always activate" }),
    h("option", { value: "never", text: "never activate (compare first)" }),
  );
  const paramsInput = h("textarea", {
    id: "retrain-params",
    rows: 3,
    spellcheck: false,
    placeholder: '{"n_components": 50}',
  });
  const retrainButton = h("button.primary", { type: "button", id: "retrain", text: "Retrain" });
  const jobBox = h("div.job", { id: "job", "aria-live": "polite" });
  const adminMessage = h("div.message");
  const message = h("div.message");
  const tbody = h("tbody");

  replace(
    container,
    h(
      "section.view.view-models",
      null,
      h("div.view-head", null, h("h1", { text: "Models" })),
      h(
        "div.admin-panel",
        null,
        h(
          "form.token-form",
          {
            id: "token-form",
            onsubmit: (event) => {
              event.preventDefault();
              credentials.adminToken = tokenInput.value.trim();
              showToken();
            },
          },
          h("label", { for: "admin-token", text: "Admin token" }),
          tokenInput,
          h("button.small", { type: "submit", text: "Use" }),
          h("button.small", {
            type: "button",
            text: "Forget",
            onclick: () => {
              tokenInput.value = "";
              credentials.adminToken = "";
              showToken();
            },
          }),
          tokenState,
        ),
        h(
          "div.retrain-form",
          null,
          h("label", { for: "retrain-activate", text: "New model" }),
          activateSelect,
          h(
            "details.params",
            null,
            h("summary", { text: "Training parameters (JSON, optional)" }),
            paramsInput,
          ),
          retrainButton,
        ),
        adminMessage,
        jobBox,
      ),
      message,
      h(
        "table.models",
        { id: "models-table" },
        h(
          "thead",
          null,
          h(
            "tr",
            null,
            h("th", { scope: "col", text: "Version" }),
            h("th", { scope: "col", text: "Status" }),
            h("th", { scope: "col", text: "Clips" }),
            h("th", { scope: "col", text: "Validation on held-back clips (learned vs Euclidean)" }),
            h("th", { scope: "col", text: "Parameters" }),
            h("th", { scope: "col", text: "Trained" }),
            h("th", { scope: "col", text: "" }),
          ),
        ),
        tbody,
      ),
      h(
        "p.muted.footnote",
        null,
        "Scores are measured on labeled clips held back from training, each a query against the " +
          "others; the Euclidean baseline ranks the same clips by the normalised features alone. " +
          "Differences are paired over the same held-back queries, ± two standard errors; a " +
          "difference within that band is a tie. The active model is compared through its " +
          "configuration refitted on the same clips, since the stored model was trained on them.",
      ),
    ),
  );

  function showToken() {
    const has = Boolean(credentials.adminToken);
    replace(tokenState, has ? "kept for this tab" : "needed to retrain or activate");
    tokenState.classList.toggle("ok", has);
    retrainButton.disabled = !has || following !== null || Boolean(sessionStorage.getItem(JOB_STORE));
    for (const button of tbody.querySelectorAll("button.activate")) button.disabled = !has;
  }

  function scoreBars(metrics) {
    const validation = metrics?.validation ?? {};
    const baseline = metrics?.euclidean_baseline ?? {};
    const rows = SCORES.filter(([key]) => key in validation || key in baseline).map(
      ([key, name]) => {
        const learned = validation[key];
        const euclid = baseline[key];
        const better = learned != null && euclid != null ? learned - euclid : null;
        return h(
          "div.score",
          { dataset: { score: key } },
          h("span.score-name", { text: name }),
          h(
            "span.bars",
            null,
            bar("learned", learned),
            bar("euclidean", euclid),
          ),
          h("span.score-values", null, [
            h("strong", { text: fmtNumber(learned, 3) }),
            " vs ",
            h("span", { text: fmtNumber(euclid, 3) }),
            better != null
              ? h(`span.delta${better >= 0 ? ".up" : ".down"}`, {
                  text: ` ${better >= 0 ? "+" : "−"}${fmtNumber(Math.abs(better), 3)}`,
                })
              : null,
          ]),
        );
      },
    );
    return rows.length ? h("div.scores", null, rows) : h("span.muted", { text: "—" });
  }

  function signed(value) {
    return `${value >= 0 ? "+" : "−"}${fmtNumber(Math.abs(value), 3)}`;
  }

  // One paired comparison: "vs Euclidean: +0.112 ± 0.040 on 72 queries · better".
  function pairedLine(name, paired, key) {
    if (!paired) return null;
    const band = paired.se == null ? "" : ` ± ${fmtNumber(paired.tie_se * paired.se, 3)}`;
    return h(
      "div.paired",
      { dataset: { paired: key, verdict: paired.verdict } },
      h("span.score-name", { text: `vs ${name}` }),
      ` ${signed(paired.mean)}${band} on ${paired.n_queries} queries · `,
      h(`span.verdict.verdict-${paired.verdict}`, { text: paired.verdict }),
    );
  }

  function comparison(report) {
    const validation = report?.validation;
    if (!validation) return null;
    const lines = [pairedLine("Euclidean", validation.new_minus_euclidean, "euclidean")];
    if (validation.new_minus_active) {
      lines.push(
        pairedLine(
          `v${validation.active_version} (${fmtNumber(validation.active, 3)})`,
          validation.new_minus_active,
          "active",
        ),
      );
    } else if (validation.active_version != null) {
      lines.push(h("div.paired.muted", { dataset: { paired: "active" }, text: validation.active_basis }));
    }
    return h("div.comparison", null, lines);
  }

  function fittedSummary(report) {
    const fitted = report?.fitted;
    if (!fitted) return null;
    const applied = fitted.applied ?? {};
    const terms = ["beta_s", "beta_g", "beta_sr"]
      .filter((k) => k in applied)
      .map((k) => `${k}=${fmtNumber(applied[k], 4)}`);
    return h(
      "div.fitted",
      null,
      terms.length ? h("div.muted", { text: `applied: ${terms.join(" ")}` }) : null,
      fitted.fallback ? h("div.notice.notice-info.fallback", { text: fitted.fallback }) : null,
      report?.long_takes?.note
        ? h("div.notice.notice-info.long-takes", { text: report.long_takes.note })
        : null,
    );
  }

  function classesDetail(report) {
    if (!report?.classes?.length && !report?.left_out?.length) return null;
    return h(
      "details.classes",
      null,
      h("summary", { text: "per class" }),
      h(
        "table.class-counts",
        null,
        h(
          "tr",
          null,
          h("th", { text: "label" }),
          h("th", { text: "clips" }),
          h("th", { text: "held back" }),
        ),
        (report.classes ?? []).map((c) =>
          h(
            "tr",
            { dataset: { label: c.label } },
            h("td", { text: c.label }),
            h("td", { text: fmtNumber(c.n_clips, 0) }),
            h("td", { text: fmtNumber(c.n_validation, 0) }),
          ),
        ),
      ),
      (report.left_out ?? []).map((c) =>
        h("div.left-out", { dataset: { label: c.label } }, h("strong", { text: c.label }), `: ${c.reason}`),
      ),
    );
  }

  function bar(kind, value) {
    const el = h(`span.bar.bar-${kind}`, { title: `${kind}: ${fmtNumber(value, 3)}` });
    el.style.width = `${Math.max(0, Math.min(1, Number(value) || 0)) * 100}%`;
    return h("span.bar-track", null, el);
  }

  function paramsSummary(params) {
    const entries = Object.entries(params ?? {});
    if (!entries.length) return h("span.muted", { text: "—" });
    const shown = entries
      .filter(([, v]) => typeof v !== "object")
      .map(([k, v]) => `${k}=${typeof v === "number" ? fmtNumber(v, 4) : v}`);
    return h("code.params-text", { title: JSON.stringify(params, null, 2), text: shown.join(" ") });
  }

  function renderModels(items) {
    if (!items.length) {
      replace(
        tbody,
        h(
          "tr.empty",
          null,
          h("td", { colspan: 7 }, "No model yet: search uses the Euclidean metric. Label clips, then retrain."),
        ),
      );
      return;
    }
    const sorted = [...items].sort((a, b) => b.version - a.version);
    replace(
      tbody,
      sorted.map((model) =>
        h(
          `tr${model.active ? ".active" : ""}`,
          { dataset: { version: model.version } },
          h("td", null, h("strong", { text: `v${model.version}` }), model.active ? [" ", badge("active")] : null),
          h(
            "td",
            null,
            badge(model.status),
            model.error ? h("div.clip-error", { text: model.error }) : null,
            model.activation_note
              ? h("div.activation-note.muted", { text: model.activation_note })
              : null,
          ),
          h(
            "td.clips-count",
            null,
            `${fmtNumber(model.n_labeled, 0)} labeled`,
            h("br"),
            `${fmtNumber(model.n_unlabeled, 0)} unlabeled`,
            h("br"),
            `${fmtNumber(model.n_classes, 0)} classes`,
            classesDetail(model.report),
          ),
          h("td", null, scoreBars(model.metrics), comparison(model.report)),
          h("td", null, paramsSummary(model.params), fittedSummary(model.report)),
          h(
            "td.muted.trained",
            null,
            fmtTime(model.finished_at ?? model.created_at),
            triggers.has(model.version)
              ? h("div.model-trigger", { text: triggers.get(model.version) })
              : null,
          ),
          h(
            "td.actions",
            null,
            !model.active && model.status === "ready"
              ? h("button.small.activate", {
                  type: "button",
                  text: "Activate",
                  disabled: !credentials.adminToken,
                  onclick: () => activate(model.version),
                })
              : null,
          ),
        ),
      ),
    );
  }

  // The newest train jobs: who queued each model's training, and one the page did not start
  // (the worker's auto-retrain, the end of a reindex, another tab) to follow.
  async function loadTrainJobs() {
    try {
      const { items } = await api.listJobs({ kind: "train", limit: TRAIN_JOBS_SHOWN });
      triggers = new Map(
        items
          .filter((job) => job.model_version != null && triggerText(job))
          .map((job) => [job.model_version, triggerText(job)]),
      );
      return items.find((job) => job.status === "queued" || job.status === "running") ?? null;
    } catch {
      return null; // the table still shows without the triggers
    }
  }

  async function loadModels() {
    const open = await loadTrainJobs();
    try {
      const { items } = await api.listModels();
      replace(message);
      renderModels(items);
    } catch (err) {
      replace(message, notice("error", `Could not list the models: ${err.message}`));
    }
    window.dispatchEvent(new Event("kinemetric:models-changed"));
    if (open && following === null && !sessionStorage.getItem(JOB_STORE)) {
      followJob({ job_id: open.id, model_version: open.model_version, trigger: triggerText(open) });
    }
  }

  function adminError(err) {
    if (err.status === 401) return "The admin token was refused: check it and press Use again.";
    if (err.status === 409) return `Not now: ${err.message}`;
    return err.message;
  }

  async function activate(version) {
    replace(adminMessage);
    try {
      await api.activate(version);
      replace(adminMessage, notice("ok", `Model v${version} is now active.`));
      await loadModels();
    } catch (err) {
      replace(adminMessage, notice("error", adminError(err)));
    }
  }

  retrainButton.addEventListener("click", async () => {
    replace(adminMessage);
    const body = { activate: activateSelect.value };
    const text = paramsInput.value.trim();
    if (text) {
      try {
        body.params = JSON.parse(text);
      } catch (err) {
        replace(adminMessage, notice("error", `The parameters are not JSON: ${err.message}`));
        return;
      }
      if (typeof body.params !== "object" || Array.isArray(body.params) || body.params === null) {
        replace(adminMessage, notice("error", "The parameters must be a JSON object."));
        return;
      }
    }
    retrainButton.disabled = true;
    try {
      const answer = await api.retrain(body);
      sessionStorage.setItem(JOB_STORE, JSON.stringify(answer));
      await loadModels();
      followJob(answer);
    } catch (err) {
      replace(adminMessage, notice("error", adminError(err)));
      showToken();
    }
  });

  async function followJob({ job_id: jobId, model_version: version, trigger = null }) {
    retrainButton.disabled = true;
    following = jobId;
    const progress = h("progress", { max: 1, value: 0, id: "job-progress" });
    const step = h("span.job-step", { id: "job-step" });
    const status = h("span.job-status", { id: "job-status" });
    const why = h("div.job-trigger.muted", { id: "job-trigger", text: trigger ?? "" });
    replace(
      jobBox,
      h("div.job-title", null, `Training model v${version} `, h("code.muted", { text: jobId })),
      why,
      progress,
      step,
      status,
    );
    while (!stop.signal.aborted) {
      let job;
      try {
        job = await api.job(jobId);
      } catch (err) {
        if (err.status === 404) {
          following = null;
          sessionStorage.removeItem(JOB_STORE);
          replace(jobBox);
          break;
        }
        replace(status, `(${err.message}; trying again)`);
        await sleep(JOB_POLL_MS * 3, stop.signal);
        continue;
      }
      progress.value = job.progress ?? 0;
      replace(why, triggerText(job) ?? "");
      // The job's message starts with its step: "snapshot: …", "configuration 3 of 12: …",
      // "refit: …", "writing model 4" (API.md, GET /v1/jobs/{id}).
      const message = job.message ?? "";
      const current = stepOf(message);
      replace(step, current === message ? "" : current); // a message without a step: once
      jobBox.dataset.step = current;
      const note = message ? ` · ${message}` : "";
      replace(status, badge(job.status), ` ${Math.round((job.progress ?? 0) * 100)} %${note}`);
      jobBox.dataset.status = job.status;
      if (job.status === "done" || job.status === "failed" || job.status === "cancelled") {
        following = null; // loadModels below may follow the next queued one
        sessionStorage.removeItem(JOB_STORE);
        if (job.status === "failed") {
          status.append(h("div.clip-error", { text: job.error ?? "training failed" }));
        }
        await loadModels();
        break;
      }
      await sleep(JOB_POLL_MS, stop.signal);
    }
    showToken();
  }

  showToken();
  loadModels();
  const pending = sessionStorage.getItem(JOB_STORE);
  if (pending) {
    try {
      followJob(JSON.parse(pending));
    } catch {
      sessionStorage.removeItem(JOB_STORE);
    }
  }
  return () => stop.abort();
}
