// The HTTP client of the page: one place that knows the base path, the credentials and the
// error shape of API.md ({"detail": "..."}), so views deal only in objects and ApiError.

const API_KEY_STORE = "kinemetric.apiKey";
const ADMIN_TOKEN_STORE = "kinemetric.adminToken";

/** An answer that was not 2xx, with the server's message for a person. */
export class ApiError extends Error {
  /**
   * @param {number} status HTTP status (0 when the request never got an answer).
   * @param {string} detail The server's `detail`, or a description of the failure.
   * @param {unknown} body The decoded body, when there was one.
   */
  constructor(status, detail, body = null) {
    super(detail);
    this.name = "ApiError";
    this.status = status;
    this.detail = detail;
    this.body = body;
  }
}

/** Credentials live only in sessionStorage: they end with the tab. */
export const credentials = {
  get apiKey() {
    return sessionStorage.getItem(API_KEY_STORE) || "";
  },
  set apiKey(value) {
    if (value) sessionStorage.setItem(API_KEY_STORE, value);
    else sessionStorage.removeItem(API_KEY_STORE);
  },
  get adminToken() {
    return sessionStorage.getItem(ADMIN_TOKEN_STORE) || "";
  },
  set adminToken(value) {
    if (value) sessionStorage.setItem(ADMIN_TOKEN_STORE, value);
    else sessionStorage.removeItem(ADMIN_TOKEN_STORE);
  },
};

function headers({ admin = false, json = false } = {}) {
  const out = { Accept: "application/json" };
  if (json) out["Content-Type"] = "application/json";
  if (credentials.apiKey) out["X-API-Key"] = credentials.apiKey;
  if (admin && credentials.adminToken) out.Authorization = `Bearer ${credentials.adminToken}`;
  return out;
}

/** Turn FastAPI's `detail` (a string, or a list of validation errors) into one sentence. */
export function describeDetail(detail, status) {
  if (typeof detail === "string" && detail) return detail;
  if (Array.isArray(detail) && detail.length) {
    return detail
      .map((item) => {
        const where = Array.isArray(item.loc) ? item.loc.filter((p) => p !== "body").join(".") : "";
        return where ? `${where}: ${item.msg}` : String(item.msg ?? JSON.stringify(item));
      })
      .join("; ");
  }
  return `HTTP ${status}`;
}

async function decode(response) {
  if (response.status === 204) return null;
  const text = await response.text();
  if (!text) return null;
  try {
    return JSON.parse(text);
  } catch {
    return text;
  }
}

/**
 * Call the API and return the decoded JSON body, or throw ApiError.
 * @param {string} method
 * @param {string} path Absolute path, such as "/v1/clips".
 * @param {{query?: object, body?: unknown, form?: FormData, admin?: boolean, signal?: AbortSignal}} options
 */
export async function request(method, path, { query, body, form, admin = false, signal } = {}) {
  const url = new URL(path, window.location.origin);
  for (const [key, value] of Object.entries(query ?? {})) {
    if (value !== undefined && value !== null && value !== "") url.searchParams.set(key, value);
  }
  const init = { method, headers: headers({ admin, json: body !== undefined }), signal };
  if (body !== undefined) init.body = JSON.stringify(body);
  if (form) init.body = form;
  let response;
  try {
    response = await fetch(url, init);
  } catch (err) {
    if (err.name === "AbortError") throw err;
    throw new ApiError(0, `the server did not answer (${err.message})`);
  }
  const data = await decode(response);
  if (!response.ok) {
    const detail = data && typeof data === "object" ? data.detail : data;
    throw new ApiError(response.status, describeDetail(detail, response.status), data);
  }
  return data;
}

/**
 * Send a multipart form with XMLHttpRequest, which (unlike fetch) reports upload progress.
 * Resolves to {status, body} for any 2xx; rejects with ApiError otherwise.
 * @param {string} path
 * @param {FormData} form
 * @param {(fraction: number) => void} onProgress Called with the fraction of bytes sent.
 * @returns {{promise: Promise<{status: number, body: any}>, abort: () => void}}
 */
export function uploadForm(path, form, onProgress) {
  const xhr = new XMLHttpRequest();
  const promise = new Promise((resolve, reject) => {
    xhr.open("POST", path);
    for (const [name, value] of Object.entries(headers())) xhr.setRequestHeader(name, value);
    xhr.responseType = "text";
    xhr.upload.addEventListener("progress", (event) => {
      if (event.lengthComputable && event.total > 0) onProgress(event.loaded / event.total);
    });
    xhr.addEventListener("load", () => {
      let body = null;
      try {
        body = xhr.responseText ? JSON.parse(xhr.responseText) : null;
      } catch {
        body = xhr.responseText;
      }
      if (xhr.status >= 200 && xhr.status < 300) {
        onProgress(1);
        resolve({ status: xhr.status, body });
      } else {
        const detail = body && typeof body === "object" ? body.detail : body;
        reject(new ApiError(xhr.status, describeDetail(detail, xhr.status), body));
      }
    });
    xhr.addEventListener("error", () => reject(new ApiError(0, "the connection failed")));
    xhr.addEventListener("abort", () => reject(new ApiError(0, "cancelled")));
    xhr.send(form);
  });
  return { promise, abort: () => xhr.abort() };
}

/** The file name of a Content-Disposition header (RFC 6266 `filename*` first), or null. */
export function dispositionFilename(header) {
  if (!header) return null;
  const extended = /filename\*\s*=\s*UTF-8''([^;]+)/i.exec(header);
  if (extended) {
    try {
      return decodeURIComponent(extended[1].trim());
    } catch {
      // fall through to the plain parameter
    }
  }
  const plain = /filename\s*=\s*"?([^";]+)"?/i.exec(header);
  return plain ? plain[1].trim() : null;
}

/**
 * GET a file, with the same credentials and errors as `request`.
 * @returns {Promise<{blob: Blob, filename: string|null}>}
 */
async function download(path) {
  let response;
  try {
    response = await fetch(new URL(path, window.location.origin), { headers: headers() });
  } catch (err) {
    throw new ApiError(0, `the server did not answer (${err.message})`);
  }
  if (!response.ok) {
    const data = await decode(response);
    const detail = data && typeof data === "object" ? data.detail : data;
    throw new ApiError(response.status, describeDetail(detail, response.status), data);
  }
  return {
    blob: await response.blob(),
    filename: dispositionFilename(response.headers.get("Content-Disposition")),
  };
}

/** The calls of API.md the page uses, by name. */
export const api = {
  listClips: (query, signal) => request("GET", "/v1/clips", { query, signal }),
  getClip: (id) => request("GET", `/v1/clips/${encodeURIComponent(id)}`),
  patchClip: (id, changes) =>
    request("PATCH", `/v1/clips/${encodeURIComponent(id)}`, { body: changes }),
  clipFile: (id) => download(`/v1/clips/${encodeURIComponent(id)}/file`),
  deleteClip: (id) => request("DELETE", `/v1/clips/${encodeURIComponent(id)}`),
  toLabel: (n) => request("GET", "/v1/clips/to-label", { query: { n } }),
  labelClips: (items) => request("POST", "/v1/clips/labels", { body: { items } }),
  skeleton: (id, fps = 30, signal, range = null) =>
    request("GET", `/v1/clips/${encodeURIComponent(id)}/skeleton`, {
      query: { fps, start_s: range?.start_s, end_s: range?.end_s },
      signal,
    }),
  skeletonUpload: (form) => request("POST", "/v1/skeleton", { form }),
  labels: () => request("GET", "/v1/labels"),
  search: (body) => request("POST", "/v1/search", { body }),
  feedback: (body) => request("POST", "/v1/feedback", { body }),
  listFeedback: (query) => request("GET", "/v1/feedback", { query }),
  deleteFeedback: (id) => request("DELETE", `/v1/feedback/${encodeURIComponent(id)}`),
  searchUpload: (form) => request("POST", "/v1/search/upload", { form }),
  listModels: () => request("GET", "/v1/models"),
  retrain: (body) => request("POST", "/v1/admin/retrain", { body, admin: true }),
  activate: (version) =>
    request("POST", `/v1/admin/models/${encodeURIComponent(version)}/activate`, { admin: true }),
  job: (id) => request("GET", `/v1/jobs/${encodeURIComponent(id)}`),
  listJobs: (query) => request("GET", "/v1/jobs", { query }),
};
