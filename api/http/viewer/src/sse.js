// Server-sent events read from a fetch() body, so that requests can carry an Authorization header
// (EventSource cannot). The parser follows the WHATWG event-stream rules: lines end with LF, CR or
// CRLF; a blank line dispatches the event; "event:", "data:" (joined with LF), "id:", "retry:";
// lines starting with ":" are comments.

export class SseParser {
  /** @param {(event: {event: string, data: string, id: string}) => void} onEvent */
  constructor(onEvent) {
    this.onEvent = onEvent;
    this.buffer = "";
    this.event = "";
    this.data = [];
    this.lastId = "";
    this.retryMs = null;
  }

  /** Feeds decoded text (any split). */
  push(text) {
    this.buffer += text;
    for (;;) {
      const m = /\r\n|\r|\n/.exec(this.buffer);
      if (!m) return;
      // a lone CR at the buffer's end may be the first half of CRLF: wait for more text
      if (m[0] === "\r" && m.index === this.buffer.length - 1) return;
      const line = this.buffer.slice(0, m.index);
      this.buffer = this.buffer.slice(m.index + m[0].length);
      this.line(line);
    }
  }

  /** At the end of the stream: a last line ended by CR alone counts; an unfinished event does not. */
  end() {
    if (this.buffer.endsWith("\r")) this.line(this.buffer.slice(0, -1));
    this.buffer = "";
  }

  line(line) {
    if (line === "") {
      if (this.data.length) this.onEvent({ event: this.event || "message", data: this.data.join("\n"), id: this.lastId });
      this.event = "";
      this.data = [];
      return;
    }
    if (line.startsWith(":")) return;
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    let value = colon < 0 ? "" : line.slice(colon + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "event") this.event = value;
    else if (field === "data") this.data.push(value);
    else if (field === "id" && !value.includes("\0")) this.lastId = value;
    else if (field === "retry" && /^\d+$/.test(value)) this.retryMs = Number(value);
  }
}

/**
 * Reads an event stream from a fetch Response until it ends (or `signal` aborts).
 * @param {Response} response
 * @param {(event: {event: string, data: string, id: string}) => void} onEvent
 * @returns {Promise<SseParser>} the parser (its retryMs and lastId) once the stream has ended
 */
export async function readEventStream(response, onEvent) {
  const parser = new SseParser(onEvent);
  const reader = response.body.getReader();
  const decoder = new TextDecoder("utf-8");
  try {
    for (;;) {
      const { done, value } = await reader.read();
      if (done) break;
      parser.push(decoder.decode(value, { stream: true }));
    }
    parser.push(decoder.decode());
    parser.end();
  } catch (err) {
    reader.cancel().catch(() => {});
    throw err;
  }
  return parser;
}
