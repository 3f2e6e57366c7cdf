// "To label": the clips whose label would help most (GET /v1/clips/to-label), each playing as a
// stick figure with the label the metric suggests. One click accepts the suggestion, or a typed
// label corrects it; both go through POST /v1/clips/labels, and the queue is then fetched again
// (the labels changed, so the suggestions and the order may have too).

import { api } from "../api.js";
import { fmtNumber, h, notice, replace } from "../dom.js";
import { clock, loadSkeleton, StickFigure } from "../figure.js";

const SIZES = [10, 20, 50];

/** Mount the view; returns its cleanup function. */
export function mount(container, params) {
  const state = { n: SIZES.includes(Number(params.get("n"))) ? Number(params.get("n")) : 20 };
  const stop = new AbortController();
  const status = h("div.to-label-status", { id: "to-label-status", role: "status" });
  const grid = h("div.results", { id: "to-label-grid" });
  const sizeSelect = h(
    "select",
    { id: "to-label-n", onchange: () => ((state.n = Number(sizeSelect.value)), load()) },
    SIZES.map((n) => h("option", { value: n, text: `${n} clips`, selected: n === state.n })),
  );
  const acceptAll = h("button", {
    type: "button",
    id: "accept-confident",
    text: "Accept every suggestion ≥ 0.9",
    title: "Label every shown clip whose suggestion is at least 90 % sure with it",
    onclick: () => {
      const items = shown
        .filter((c) => c.suggested_label && c.suggestion_confidence >= 0.9)
        .map((c) => ({ id: c.id, label: c.suggested_label }));
      if (items.length) send(items, `${items.length} suggestion(s) accepted`);
    },
  });
  let shown = [];

  replace(
    container,
    h(
      "section.panel",
      null,
      h("h1", { text: "To label" }),
      h("p.muted", {
        text:
          "The unlabeled clips whose label would help the metric most: unsure suggestions in " +
          "crowded parts of the library and thinly labeled classes first. Accept a suggestion " +
          "with one click, or type the right label.",
      }),
      h("div.row", null, h("label", { for: "to-label-n", text: "Show" }), sizeSelect, acceptAll),
      status,
    ),
    grid,
  );

  async function load() {
    try {
      const answer = await api.toLabel(state.n);
      if (stop.signal.aborted) return;
      shown = answer.items;
      const metric =
        answer.model_version == null ? "the Euclidean metric" : `model v${answer.model_version}`;
      replace(
        status,
        answer.items.length
          ? `${fmtNumber(answer.n_unlabeled, 0)} unlabeled ready clip(s); suggestions by ${metric}.`
          : "Nothing to label: every ready clip has a label.",
      );
      replace(grid, answer.items.map(card));
    } catch (err) {
      replace(status, notice("error", `Could not load the queue: ${err.message}`));
    }
  }

  async function send(items, done) {
    try {
      const answer = await api.labelClips(items);
      await load();
      status.prepend(`${done} (${answer.n_changed} label(s) changed). `);
    } catch (err) {
      replace(status, notice("error", `Could not save: ${err.message}`));
    }
  }

  function card(clip) {
    const canvas = h("canvas.figure", { width: 170, height: 200 });
    const box = h("div.figure-box", null, canvas);
    const input = h("input", {
      type: "text",
      placeholder: "label",
      autocomplete: "off",
      value: clip.suggested_label ?? "",
      "aria-label": `Label of ${clip.name}`,
    });
    const form = h(
      "form.label-form",
      {
        onsubmit: (event) => {
          event.preventDefault();
          const label = input.value.trim();
          if (label) send([{ id: clip.id, label }], `${clip.name} labeled ${label}`);
        },
      },
      input,
      h("button.small", { type: "submit", text: "Save" }),
    );
    const suggestion = clip.suggested_label
      ? h(
          "div.suggestion",
          null,
          h("span.chip", { text: clip.suggested_label }),
          h("span.muted", {
            text: ` ${Math.round(clip.suggestion_confidence * 100)} % sure`,
            title: "Calibrated probability that the suggestion is right",
          }),
        )
      : h("div.suggestion.muted", { text: "no suggestion yet (no labeled clip)" });
    const el = h(
      "article.card.to-label-card",
      { dataset: { clipId: clip.id } },
      h("div.card-title", null, h("strong", { text: clip.name, title: clip.id })),
      box,
      suggestion,
      h(
        "div.card-foot",
        null,
        clip.suggested_label
          ? h("button.primary.small.accept", {
              type: "button",
              text: `Accept “${clip.suggested_label}”`,
              onclick: () =>
                send([{ id: clip.id, label: clip.suggested_label }], `${clip.name} accepted`),
            })
          : null,
      ),
      form,
    );
    loadSkeleton(clip.id, (id) => api.skeleton(id))
      .then((motion) => {
        if (canvas.isConnected) clock.add(new StickFigure(canvas, motion));
      })
      .catch((err) => replace(box, h("div.figure-placeholder", { text: err.message })));
    return el;
  }

  load();
  return () => stop.abort();
}
