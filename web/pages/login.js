// The key, asked once: checked against the service, then kept in the tab's session storage
// only. The field is emptied and removed as soon as the key is taken.

import { api, session } from "../api.js";
import { errorBox, h, showError } from "../util.js";

export function render(main) {
  const input = h("input", {
    type: "password", id: "key", name: "key", autocomplete: "off", spellcheck: "false",
    required: true, "aria-describedby": "key-hint",
  });
  const error = errorBox();
  const form = h("form", { class: "card login", novalidate: true },
    h("h1", {}, "Log in"),
    h("div", { class: "field" },
      h("label", { for: "key" }, "API key"),
      input,
      h("span", { class: "hint", id: "key-hint" },
        "Made with ", h("code", {}, "lidarmill token create --org NAME"),
        ". It stays in this tab only and is forgotten when the tab closes.")),
    error,
    h("button", { type: "submit" }, "Log in"));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    const key = input.value.trim();
    input.value = "";
    if (!key) return showError(error, { detail: "Enter an API key." });
    try {
      await api("/v1/organisation", { key });
    } catch (err) {
      input.focus();
      return showError(error, err.status === 401 ? { detail: "This key is not known, revoked or expired." } : err);
    }
    session.set(key);
    const after = sessionStorage.getItem("lidarmill.after-login");
    sessionStorage.removeItem("lidarmill.after-login");
    form.remove();
    location.hash = after && after !== "#/login" ? after : "#/flights";
  });
  main.append(form);
  input.focus();
}
