// The service's HTTP API as the viewer uses it: JSON calls, binary downloads and job events (server-sent events
// read from fetch, so that an API key header can go with them; EventSource cannot send one).

export class ApiError extends Error {
  constructor(status, error) {
    super(error?.message || `HTTP ${status}`);
    this.status = status;
    this.code = error?.code || "error";
    this.details = error?.details;
  }
}

export class Api {
  constructor(base = "", key = () => "") {
    this.base = base;
    this.key = key;
  }

  headers(extra = {}) {
    const key = this.key().trim();
    return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
  }

  url(path) {
    return `${this.base}${path}`;
  }

  async request(method, path, body) {
    const init = { method, headers: this.headers(body ? { "content-type": "application/json" } : {}) };
    if (body) init.body = JSON.stringify(body);
    const r = await fetch(this.url(path), init);
    const data = await r.json().catch(() => null);
    if (!r.ok) throw new ApiError(r.status, data?.error);
    return data;
  }

  get(path) { return this.request("GET", path); }
  post(path, body) { return this.request("POST", path, body); }
  delete(path) { return this.request("DELETE", path); }

  async blob(path) {
    const r = await fetch(this.url(path), { headers: this.headers() });
    if (!r.ok) throw new ApiError(r.status, (await r.json().catch(() => null))?.error);
    return r.blob();
  }

  // Follow /v1/jobs/{id}/events, calling onEvent(name, data) for each event, until the final `status` event.
  async follow(jobId, onEvent, signal) {
    const r = await fetch(this.url(`/v1/jobs/${jobId}/events`), { headers: this.headers(), signal });
    if (!r.ok) throw new ApiError(r.status, (await r.json().catch(() => null))?.error);
    const reader = r.body.getReader();
    const decoder = new TextDecoder();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buffer += decoder.decode(value, { stream: true }).replace(/\r\n/g, "\n");
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        let name = "message";
        const data = [];
        for (const line of block.split("\n")) {
          if (line.startsWith("event:")) name = line.slice(6).trim();
          else if (line.startsWith("data:")) data.push(line.slice(5).trimStart());
        }
        if (!data.length) continue;  // a ping or comment
        onEvent(name, JSON.parse(data.join("\n")));
        if (name === "status") { reader.cancel().catch(() => {}); return; }
      }
    }
  }
}

// A mesh file as a MeshIn: base64 data and the format its name ends with.
export async function meshFromFile(file) {
  const format = file.name.split(".").pop().toLowerCase();
  if (!["ply", "obj", "stl", "glb", "off"].includes(format)) {
    throw new Error(`${file.name}: the service reads .ply, .obj, .stl, .glb or .off meshes`);
  }
  const bytes = new Uint8Array(await file.arrayBuffer());
  let binary = "";
  for (let i = 0; i < bytes.length; i += 0x8000) binary += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
  return { data: btoa(binary), format };
}
