// Keys page: per node group, epoch, fingerprint (public keys only); rotation audit.
import * as api from "./api.js";
import { isInsecure } from "./live.js";
import { clear, fmt, fmtTime, h, toast } from "./util.js";

export async function render(main) {
  const current = h("div#keys-current");
  const history = h("div#keys-history");
  const audit = h("div#keys-audit");
  const intervalIn = h("input#rotation-interval", { type: "number", min: "1", step: "any", placeholder: "off", "aria-label": "rotation interval in seconds" });
  main.append(
    h("div.page-head", h("h1", "Keys")),
    h("div.detail-grid",
      h("section.card.span2", h("h2", "Current keys"), current,
        h("div.actions",
          ...["leader", "follower", "both"].map((n) => h("button.btn", { type: "button", on: { click: () => rotate(n) } }, `Rotate ${n}`))),
        h("form.inline", { on: { submit: async (e) => {
          e.preventDefault();
          const v = intervalIn.value ? Number(intervalIn.value) : null;
          try { await api.put("keys/schedule", { interval_s: v }); toast(v ? `periodic rotation every ${v} s` : "periodic rotation off", "ok"); load(); } catch (ex) { toast(ex.message, "error"); }
        } } }, h("label", { for: "rotation-interval" }, "Periodic rotation (s)"), intervalIn, h("button.btn", { type: "submit" }, "Set"))),
      h("section.card", h("h2", "Rotation audit"), h("div.table-wrap", audit))),
    h("section.card", h("h2", "Key epochs (history)"), history));

  const keyTable = (rows, withRun = true) => h("table.data.compact",
    h("thead", h("tr", h("th", "node"), h("th.num", "epoch"), h("th", "group"), h("th", "public-key fingerprint"), h("th", "created"), h("th", "retired"), withRun ? h("th", "run") : null)),
    h("tbody", rows.length ? rows.map((k) => h("tr", { dataset: { node: k.node } }, h("td", k.node), h("td.num", fmt(k.epoch)),
      h("td", k.group ?? "—", isInsecure(k.group) ? h("span.badge.badge-warn", "insecure") : null),
      h("td.mono", k.fingerprint ?? "—"), h("td", fmtTime(k.created)), h("td", fmtTime(k.retired)),
      withRun ? h("td", k.run_id ? h("a", { href: `#/runs/${k.run_id}` }, String(k.run_id)) : "—") : null))
      : h("tr", h("td.muted", { colspan: 7 }, "No keys recorded yet (keys exist while a trial runs)."))));

  async function load() {
    const [cur, hist, rot] = await Promise.all([api.keys(), api.keyHistory().catch(() => []), api.keyRotations().catch(() => [])]);
    const nodes = api.listOf(cur, "nodes").items;
    clear(current).append(
      h("p.muted", cur.active_run ? ["Active real-time run ", h("a", { href: `#/runs/${cur.active_run}` }, String(cur.active_run))] : "No real-time trial is active; rotation needs one."),
      keyTable(nodes, false),
      h("p.muted", `Periodic rotation: ${cur.rotation_interval_s ? `every ${cur.rotation_interval_s} s` : "off"}`));
    if (cur.rotation_interval_s) intervalIn.value = cur.rotation_interval_s;
    clear(history).append(keyTable(api.listOf(hist).items));
    const arows = api.listOf(rot).items;
    clear(audit).append(h("table.data.compact#rotation-audit",
      h("thead", h("tr", h("th", "when"), h("th", "who"), h("th", "action"), h("th", "target"), h("th", "detail"))),
      h("tbody", arows.length ? arows.map((a) => h("tr", h("td", fmtTime(a.at)), h("td", a.actor), h("td", a.action), h("td", a.target || "—"),
        h("td.mono.small", summarize(a.detail)))) : h("tr", h("td.muted", { colspan: 5 }, "No rotations yet.")))));
  }
  async function rotate(node) {
    try { await api.rotateKeys(node); toast(`rotated ${node}`, "ok"); await load(); } catch (e) { toast(`rotate failed: ${e.message}`, "error"); }
  }
  await load();
  return undefined;
}

function summarize(detail) {
  if (!detail) return "";
  if (Array.isArray(detail.new)) return detail.new.map((k) => `${k.node}: epoch ${k.epoch}`).join(", ");
  return JSON.stringify(detail);
}
