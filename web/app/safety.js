// The top bar's safety pill (shared by main.js and the live page; no side effects).

/** Show a safety state ("normal", "estop", "safe_hold", ...) in the top bar. */
export function setSafetyState(state) {
  const s = state || "unknown";
  const p = document.getElementById("safety-pill");
  if (p) {
    p.dataset.state = s;
    p.textContent = `safety: ${s.replace("_", " ")}`;
  }
  document.body.dataset.safety = s;
}
