// DAMMRL operator page: shows the session state (/events) and sends the operator's actions
// (POST /operator/<action>) with the session's token, which it reads from the address
// (/operator#token=...; the fragment never reaches the server's logs). Without the token the
// server answers 403 and nothing happens.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const token = new URLSearchParams(location.hash.slice(1)).get("token") || "";

  function render(s) {
    document.body.dataset.status = s.status;
    document.body.dataset.stale = "false";
    $("status-text").textContent = s.status;
    $("cause").textContent = s.cause || "";
    $("session-time").textContent = s.time_s.toFixed(1) + " s";
    $("indicator").textContent = String(s.indicator);
    $("target").textContent = s.target_angle_deg.toFixed(1);
    $("actual").textContent = s.actual_angle_deg.toFixed(1);
  }

  function send(action) {
    fetch("/operator/" + action, { method: "POST", headers: { "X-Operator-Token": token } })
      .then((r) => r.text().then((t) => { $("answer").textContent = r.status === 200 ? action + ": accepted" : t; }))
      .catch((e) => { $("answer").textContent = String(e); });
  }

  for (const action of ["pause", "resume", "end"]) {
    $(action).addEventListener("click", () => send(action));
  }
  const source = new EventSource("/events");
  source.addEventListener("state", (e) => render(JSON.parse(e.data)));
  if (!token) $("answer").textContent = "No token in the address: open the URL the workbench printed.";
})();
