// Tokens page (admin): create a token with a role (shown once, with a copy button),
// list every token (never its secret), revoke.
import * as api from "./api.js";
import { clear, field, fmtTime, h, pill, requireRole, select, toast } from "./util.js";

export async function render(main, { session }) {
  const user = session && session.user;
  const listEl = h("div#tokens-list");
  const created = h("div#token-created", { hidden: true });
  const nameIn = h("input", { name: "name", required: true, maxlength: "100", placeholder: "e.g. alice-laptop", value: "" });
  const roleSel = select("role", [
    { value: "viewer", label: "viewer — watch runs, plots, replays" },
    { value: "operator", label: "operator — start/stop trials, E-STOP, resume, rotate keys" },
    { value: "admin", label: "admin — everything, plus tokens and deleting runs" }], "viewer");
  const createBtn = h("button.btn.btn-primary#token-create", { type: "submit" }, "Create token");
  const form = h("form.trial-form#token-form", { on: { submit: (e) => { e.preventDefault(); create(); } } },
    field("Name", nameIn), field("Role", roleSel), h("div.actions", createBtn));
  main.append(h("div.page-head", h("h1", "API tokens")),
    h("div.detail-grid",
      h("section.card", h("h2", "New token"), form, created),
      h("section.card.span2", h("h2", "Tokens"), listEl)));
  if (!requireRole(createBtn, user, "admin", "Creating tokens")) {
    for (const el of form.elements) el.disabled = true;
  }

  async function create() {
    try {
      const r = await api.post("tokens", { name: nameIn.value.trim(), role: roleSel.value });
      const secret = h("code.token-secret#token-secret", r.token);
      const copy = h("button.btn#token-copy", { type: "button", on: { click: async () => {
        try { await navigator.clipboard.writeText(r.token); toast("token copied", "ok"); }
        catch {
          // no clipboard permission (plain http): select the text for Ctrl+C instead
          const range = document.createRange(); range.selectNodeContents(secret);
          const sel = getSelection(); sel.removeAllRanges(); sel.addRange(range);
          toast("select-all done: press Ctrl+C to copy", "info");
        }
      } } }, "Copy");
      clear(created).append(
        h("p", h("strong", `Token “${r.name}” (${r.role}) created.`), " It is shown only now: copy it and store it safely."),
        h("p", secret, " ", copy),
        h("button.btn.btn-small#token-dismiss", { type: "button", on: { click: () => { clear(created); created.hidden = true; } } }, "I stored it — hide"));
      created.hidden = false;
      nameIn.value = "";
      await load();
    } catch (e) { toast(`could not create the token: ${e.message}`, "error"); }
  }

  async function revoke(t) {
    if (!confirm(`Revoke token ${t.id} “${t.name}” (${t.role})? Its sessions end now.`)) return;
    try { await api.request("DELETE", `tokens/${t.id}`); toast(`token ${t.id} revoked`, "ok"); await load(); }
    catch (e) { toast(`could not revoke: ${e.message}`, "error"); }
  }

  async function load() {
    let items;
    try { items = api.listOf(await api.get("tokens"), "tokens").items; }
    catch (e) { clear(listEl).append(h("p.error#tokens-error", e.status === 403 ? "Only admins can list tokens." : e.message)); return; }
    clear(listEl).append(h("table.data.compact#tokens-table",
      h("thead", h("tr", h("th.num", "id"), h("th", "name"), h("th", "role"), h("th", "created"), h("th", "by"), h("th", "last used"), h("th", "state"), h("th", ""))),
      h("tbody", items.map((t) => h("tr", { dataset: { tokenId: t.id } },
        h("td.num", String(t.id)), h("td", t.name), h("td", t.role), h("td", fmtTime(t.created)), h("td", t.created_by || "—"),
        h("td", fmtTime(t.last_used)), h("td", t.revoked ? pill("stopped", `revoked ${fmtTime(t.revoked)}`) : pill("normal", "active")),
        h("td", t.revoked ? "" : h("button.btn.btn-small.revoke", { type: "button", on: { click: () => revoke(t) } }, "Revoke")))))));
  }
  await load();
}
