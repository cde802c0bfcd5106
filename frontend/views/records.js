// Records page: the ground motions (catalog and uploads), an upload form (AT2 or two-column
// CSV, multipart `file` + optional `name`) and a preview plot of the acceleration.

import { api } from "../api.js";
import { canOperate } from "../session.js";
import { el, fmt, plot, plotBox, showMessage } from "../ui.js";

// Preview payload → {t, a}: accepts `acceleration` with `dt` (or `t`), as the server sends it.
export function previewSeries(rec) {
  const a = rec.acceleration ?? rec.preview?.acceleration ?? [];
  const dt = rec.preview?.dt ?? rec.dt ?? 0;
  const t = rec.t ?? rec.preview?.t ?? a.map((_, i) => i * dt);
  return { t, a };
}

export async function renderRecords(view) {
  const tbody = el("tbody", { id: "records-body" });
  const table = el(
    "table",
    { id: "records-table", "data-testid": "records-table", class: "list" },
    el("thead", {}, el("tr", {}, ["ID", "Name", "dt (s)", "Samples", "Source", ""].map((h) => el("th", { text: h })))),
    tbody,
  );
  const previewTitle = el("h2", { id: "preview-title", text: "Preview" });
  const previewPlot = plotBox("plot-record-preview", "record preview");
  const previewCard = el("section", { class: "card wide", id: "record-preview", "data-testid": "record-preview", hidden: true }, previewTitle, previewPlot);

  let uploadForm = null;
  if (canOperate()) {
    const fileInput = el("input", { id: "record-file", "data-testid": "record-file", type: "file", accept: ".at2,.AT2,.csv,.txt,.dat", required: true });
    const nameInput = el("input", { id: "record-name", "data-testid": "record-name", placeholder: "optional name" });
    const uploadError = el("div", { id: "record-upload-error", "data-testid": "record-upload-error", class: "field-error" });
    uploadForm = el(
      "form",
      { id: "record-upload-form", "data-testid": "record-upload-form", class: "card" },
      el("h2", { text: "Upload a record (PEER AT2 or two-column CSV: time s, acceleration)" }),
      el("div", { class: "row" },
        el("div", { class: "field" }, el("label", { for: "record-file", text: "File" }), fileInput),
        el("div", { class: "field" }, el("label", { for: "record-name", text: "Name" }), nameInput)),
      uploadError,
      el("button", { id: "record-upload-submit", "data-testid": "record-upload-submit", type: "submit", class: "primary", text: "Upload" }),
    );
    uploadForm.addEventListener("submit", async (event) => {
      event.preventDefault();
      uploadError.replaceChildren();
      const file = fileInput.files[0];
      if (!file) {
        uploadError.textContent = "Pick a file first.";
        return;
      }
      try {
        const rec = await api.uploadRecord(file, nameInput.value.trim());
        showMessage(`Record ${rec.id} uploaded`, "info");
        uploadForm.reset();
        await load();
        await preview(rec.id);
      } catch (err) {
        uploadError.textContent = err.message;
      }
    });
  }

  async function preview(recordId) {
    try {
      const rec = await api.record(recordId);
      const { t, a } = previewSeries(rec);
      previewCard.hidden = false;
      previewTitle.textContent = `Preview: ${rec.name ?? recordId}`;
      previewPlot.dataset.recordId = recordId;
      plot(previewPlot, [{ x: t, y: a, type: "scatter", mode: "lines", name: "acceleration" }], {
        xaxis: { title: { text: "time (s)" } },
        yaxis: { title: { text: "ground acceleration (m/s²)" } },
      });
    } catch (err) {
      showMessage(`Could not load record ${recordId}: ${err.message}`);
    }
  }

  async function load() {
    let records;
    try {
      records = await api.records();
    } catch (err) {
      showMessage(`Could not load records: ${err.message}`);
      return;
    }
    tbody.replaceChildren(
      ...records.map((r) =>
        el("tr", { "data-testid": "record-row", "data-record-id": r.id },
          el("td", { text: r.id }), el("td", { text: r.name }), el("td", { text: fmt(r.dt) }),
          el("td", { text: r.n_samples ?? r.npts ?? "—" }), el("td", { text: r.source ?? "" }),
          el("td", {}, el("button", { type: "button", class: "small", "data-testid": `record-preview-${r.id}`, text: "Preview", onclick: () => preview(r.id) }))),
      ),
    );
  }

  view.append(el("section", { class: "page-head" }, el("h1", { text: "Records" })), uploadForm, previewCard,
    el("section", { class: "card wide" }, el("div", { class: "table-wrap scroll" }, table)));
  await load();
}
