// Entry point: the hash router, the header (active metric, API key) and the views.

import { api, credentials } from "./api.js";
import { h, replace } from "./dom.js";
import * as library from "./views/library.js";
import * as models from "./views/models.js";
import * as search from "./views/search.js";
import * as tolabel from "./views/tolabel.js";
import * as upload from "./views/upload.js";

const VIEWS = { library, upload, search, "to-label": tolabel, models };
const TITLES = {
  library: "Library",
  upload: "Upload",
  search: "Search",
  "to-label": "To label",
  models: "Models",
};

let unmount = null;

/** Parse "#/search?clip=c_1" into ["search", URLSearchParams]. */
function parseHash() {
  const raw = window.location.hash.replace(/^#\/?/, "");
  const [name, query = ""] = raw.split("?");
  return [VIEWS[name] ? name : "library", new URLSearchParams(query)];
}

/** Go to a view, e.g. navigate("search", {clip: "c_1"}). */
export function navigate(name, params = {}) {
  const query = new URLSearchParams(
    Object.entries(params).filter(([, v]) => v !== undefined && v !== null && v !== ""),
  ).toString();
  const hash = `#/${name}${query ? `?${query}` : ""}`;
  if (window.location.hash === hash) route();
  else window.location.hash = hash;
}

function route() {
  const [name, params] = parseHash();
  for (const link of document.querySelectorAll(".tabs a")) {
    if (link.dataset.view === name) link.setAttribute("aria-current", "page");
    else link.removeAttribute("aria-current");
  }
  document.title = `${TITLES[name]} · Kinemetric`;
  if (unmount) unmount();
  const container = document.getElementById("view");
  replace(container);
  container.dataset.view = name;
  unmount = VIEWS[name].mount(container, params, { navigate }) ?? null;
  refreshModelStatus();
}

/** The header's word on which metric a search uses by default. */
export async function refreshModelStatus() {
  const el = document.getElementById("model-status");
  try {
    const { items } = await api.listModels();
    const active = items.find((m) => m.active);
    if (active) {
      replace(el, "Learned metric · ", h("strong", { text: `model v${active.version}` }));
      el.dataset.state = "learned";
    } else {
      replace(el, "Euclidean metric · ", h("strong", { text: "no model yet" }));
      el.dataset.state = "euclidean";
    }
  } catch (err) {
    replace(el, err.status === 401 ? "API key needed" : "API unreachable");
    el.dataset.state = "error";
    if (err.status === 401) {
      // Open the key form so that the person sees where the key goes.
      document.querySelector(".key-menu").open = true;
      document.getElementById("api-key").focus();
    }
  }
}

function setUpApiKeyForm() {
  const form = document.getElementById("api-key-form");
  const input = document.getElementById("api-key");
  input.value = credentials.apiKey;
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    credentials.apiKey = input.value.trim();
    form.closest("details").open = false;
    route();
  });
  document.getElementById("api-key-clear").addEventListener("click", () => {
    input.value = "";
    credentials.apiKey = "";
    route();
  });
}

window.addEventListener("hashchange", route);
window.addEventListener("kinemetric:models-changed", refreshModelStatus);
setUpApiKeyForm();
route();
