// Fetch helpers for the Ex-PerAct API (docs/api.md). Errors carry the server's `detail` text.

export class ApiError extends Error {
  constructor(status, message, suggestions = []) {
    super(message);
    this.name = "ApiError";
    this.status = status;
    this.suggestions = suggestions;  // a refusal's "did you mean" phrasings (POST /episodes)
  }
}

// FastAPI's `detail` is a sentence, or (validation errors) a list of {loc, msg, type}.
export function detailText(detail) {
  if (detail == null) return "";
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail.map((item) => {
      if (item && typeof item === "object") {
        const loc = Array.isArray(item.loc) ? item.loc.filter((part) => part !== "body").join(".") : "";
        const msg = item.msg != null ? String(item.msg) : JSON.stringify(item);
        return loc ? `${loc}: ${msg}` : msg;
      }
      return String(item);
    }).join("; ");
  }
  return JSON.stringify(detail);
}

export async function request(method, url, body) {
  const options = { method, headers: { Accept: "application/json" } };
  if (body !== undefined) {
    options.headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(url, options);
  } catch (err) {
    throw new ApiError(0, `cannot reach the server (${err.message})`);
  }
  const text = await response.text();
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch { data = null; }
  }
  if (!response.ok) {
    const detail = data && typeof data === "object" ? detailText(data.detail) : "";
    const suggestions = data && Array.isArray(data.suggestions) ? data.suggestions.filter((s) => typeof s === "string") : [];
    throw new ApiError(response.status, detail || `${response.status} ${response.statusText || "error"}`, suggestions);
  }
  return data;
}

export const getJSON = (url) => request("GET", url);
export const postJSON = (url, body) => request("POST", url, body);

// A query string from an object, leaving out empty values.
export function query(params) {
  const search = new URLSearchParams();
  for (const [key, value] of Object.entries(params)) {
    if (value !== null && value !== undefined && value !== "") search.set(key, String(value));
  }
  const text = search.toString();
  return text ? `?${text}` : "";
}
