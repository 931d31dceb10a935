// The service's /v1 routes as the viewer uses them. Every request carries the API key (when one is
// set) as "Authorization: Bearer <key>"; errors are the service's problem+json, raised as ApiError.

import { readEventStream } from "./sse.js";

const KEY_STORAGE = "fite.viewer.apiKey";

export class ApiError extends Error {
  constructor(status, detail, accepted) {
    super(accepted ? `${detail} (accepted: ${accepted})` : detail);
    this.status = status;
    this.detail = detail;
    this.accepted = accepted;
  }
}

export function isAbort(err) {
  return err?.name === "AbortError";
}

async function problem(response) {
  let detail = `${response.status} ${response.statusText}`;
  let accepted = null;
  try {
    const body = await response.json();
    if (body?.detail) detail = `${response.status}: ${body.detail}`;
    accepted = body?.accepted ?? null;
  } catch {
    // not JSON: keep the status line
  }
  if (response.status === 401) detail += " - enter a valid API key";
  return new ApiError(response.status, detail, accepted);
}

export class Api {
  constructor(base = "") {
    this.base = base;
    this.key = sessionStorage.getItem(KEY_STORAGE) || "";
  }

  setKey(key) {
    this.key = key.trim();
    if (this.key) sessionStorage.setItem(KEY_STORAGE, this.key);
    else sessionStorage.removeItem(KEY_STORAGE);
  }

  headers(extra = {}) {
    return this.key ? { ...extra, Authorization: `Bearer ${this.key}` } : { ...extra };
  }

  async request(method, path, { body, signal, accept = "application/json" } = {}) {
    const init = { method, signal, headers: this.headers({ Accept: accept }) };
    if (body !== undefined) {
      init.body = JSON.stringify(body);
      init.headers["Content-Type"] = "application/json";
    }
    const response = await fetch(this.base + path, init);
    if (!response.ok) throw await problem(response);
    return response;
  }

  async json(path, options) {
    return (await this.request("GET", path, options)).json();
  }

  async post(path, body, options = {}) {
    return (await this.request("POST", path, { ...options, body })).json();
  }

  async binary(path, options = {}) {
    return (await this.request("GET", path, { ...options, accept: "application/vnd.fite.points" })).arrayBuffer();
  }

  /** Every item of a paginated list. */
  async list(path, options) {
    const items = [];
    const sep = path.includes("?") ? "&" : "?";
    for (let offset = 0; ; ) {
      const page = await this.json(`${path}${sep}limit=200&offset=${offset}`, options);
      items.push(...page.items);
      if (page.next_offset == null) return items;
      offset = page.next_offset;
    }
  }

  /**
   * Follows a job through GET /v1/jobs/{id}/events until it is terminal; `onJob` gets the job of
   * every event. A stream that closes early is reopened (after the server's retry delay).
   * @returns {Promise<object>} the terminal job
   */
  async followJob(jobId, onJob, signal) {
    const path = `/v1/jobs/${encodeURIComponent(jobId)}/events`;
    for (;;) {
      let last = null;
      const response = await this.request("GET", path, { signal, accept: "text/event-stream" });
      const parser = await readEventStream(response, (ev) => {
        if (ev.event === "progress" || ev.event === "end") {
          last = JSON.parse(ev.data);
          onJob(last, ev.event);
        } else if (ev.event === "gone") {
          throw new ApiError(404, `job ${jobId} no longer exists`);
        }
      });
      if (last && ["succeeded", "failed", "cancelled"].includes(last.state)) return last;
      await new Promise((resolve) => setTimeout(resolve, parser.retryMs ?? 2000));
      if (signal?.aborted) throw new DOMException("aborted", "AbortError");
    }
  }
}
