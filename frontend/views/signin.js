// Sign-in page: paste a bearer token; it is checked with GET /api/me before it is kept.

import { el, showMessage } from "../ui.js";

export function renderSignin(view, { onSignedIn }) {
  const input = el("input", {
    id: "token-input",
    "data-testid": "token-input",
    type: "password",
    autocomplete: "off",
    required: true,
    placeholder: "bearer token",
  });
  const form = el(
    "form",
    { id: "signin-form", "data-testid": "signin-form", class: "card narrow" },
    el("h1", { text: "Sign in" }),
    el("label", { for: "token-input", text: "Token" }),
    input,
    el("button", { id: "signin-submit", "data-testid": "signin-submit", type: "submit", class: "primary", text: "Sign in" }),
  );
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    try {
      await onSignedIn(input.value.trim());
    } catch (err) {
      showMessage(`Sign-in failed: ${err.message}`);
    }
  });
  view.append(form);
  input.focus();
}
