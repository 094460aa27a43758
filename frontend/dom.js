// The DOM helpers every page uses. Every piece of server or user text goes in through
// textContent (never innerHTML), and only http(s) URLs are ever followed.

// el("div", {class: "x", text: "y"}, child, ...): a small DOM builder.
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "text") node.textContent = String(value);
    else if (key === "class") node.className = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key.startsWith("on") && typeof value === "function") node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

// Only http(s) URLs (absolute, or relative to this page) go into src attributes.
export function safeUrl(value) {
  if (typeof value !== "string" || !value) return null;
  try {
    const url = new URL(value, window.location.href);
    return url.protocol === "http:" || url.protocol === "https:" ? url.href : null;
  } catch {
    return null;
  }
}

// One step numbering on every page and in the 3D viewer: the API's t, from 0; with the episode's
// length, "step 3 of 25 (0..24)".
export function stepLabel(t, total = null) {
  return total === null ? `step ${t}` : `step ${t} of ${total} (0..${total - 1})`;
}
