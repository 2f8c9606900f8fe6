// The 2AFC realism study page (paper §V, docs/study.md): instructions, participant id, one trial at a
// time, the answer by click or arrow key, sent to the server and acknowledged before the next trial.
// An answer that cannot be sent is retried until the server takes it (a restarted server included);
// the server's order and placement are the participant's own, so a reopened page resumes.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const KEY = "btfscan-study-participant";
  const RETRY_MS = 1000;
  let participant = null;
  let total = 0;
  let answered = 0;
  let queue = [];       // trials still to answer: {trial, left, right}
  let current = null;
  let shownAt = 0;
  let busy = false;     // an answer is on its way: further input is ignored
  window.studyAcks = []; // the trials whose answers the server acknowledged (for tests and the curious)

  function show(state) {
    document.body.dataset.state = state;
    for (const id of ["intro", "trial", "done"]) $(id).hidden = id !== state;
  }

  async function post(url, body) {
    const r = await fetch(url, {method: "POST", headers: {"content-type": "application/json"},
                                body: JSON.stringify(body), cache: "no-store"});
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    return {status: r.status, data};
  }

  function sleep(ms) { return new Promise((res) => setTimeout(res, ms)); }

  function load(img, src) {
    return new Promise((res, rej) => {
      img.onload = () => res();
      img.onerror = () => rej(new Error("image " + src));
      img.src = src;
    });
  }

  function preload(t) {
    if (!t) return;
    for (const src of [t.left, t.right]) { const i = new Image(); i.src = src; }
  }

  async function next() {
    busy = true;
    current = queue.shift() || null;
    if (!current) {
      $("n-done").textContent = String(total);
      show("done");
      return;
    }
    $("progress").textContent = `Trial ${answered + 1} of ${total}`;
    $("status").textContent = "";
    const tr = $("trial");
    tr.dataset.trial = current.trial;
    tr.classList.add("loading");
    show("trial");
    for (;;) {
      try {
        await Promise.all([load($("left-img"), current.left), load($("right-img"), current.right)]);
        break;
      } catch (e) {
        $("status").textContent = "Waiting for the server…";
        await sleep(RETRY_MS);
      }
    }
    tr.classList.remove("loading");
    $("status").textContent = "";
    preload(queue[0]);
    shownAt = performance.now();
    busy = false;
    document.body.dataset.ready = current.trial;
  }

  async function answer(choice) {
    if (busy || !current || document.body.dataset.state !== "trial") return;
    busy = true;
    delete document.body.dataset.ready;
    const body = {participant, trial: current.trial, choice,
                  response_ms: Math.round(performance.now() - shownAt)};
    $(choice).classList.add("chosen");
    for (let attempt = 0; ; attempt++) {
      let r = null;
      try { r = await post("/api/answers", body); } catch (e) { r = null; }
      if (r && (r.status === 200 || r.status === 409)) break; // 409: stored by an earlier attempt
      if (r && r.status >= 400 && r.status < 500) {              // refused: start again from the server's view
        $(choice).classList.remove("chosen");
        await begin(participant);
        return;
      }
      $("status").textContent = "Saving your answer… (waiting for the server)";
      await sleep(RETRY_MS);
    }
    $(choice).classList.remove("chosen");
    window.studyAcks.push(current.trial);
    answered += 1;
    await next();
  }

  async function begin(id) {
    for (;;) {
      let r = null;
      try { r = await post("/api/participants", {participant: id}); } catch (e) { r = null; }
      if (r && r.status === 200) {
        participant = id;
        try { localStorage.setItem(KEY, id); } catch (e) { /* storage off: the id is typed again */ }
        total = r.data.total;
        answered = r.data.answered;
        queue = r.data.trials;
        $("question").textContent = r.data.question;
        await next();
        return;
      }
      if (r && r.status >= 400 && r.status < 500) {
        show("intro");
        $("start-error").textContent = (r.data && r.data.error) || "That participant id was not accepted.";
        return;
      }
      $("start-error").textContent = "Waiting for the server…";
      await sleep(RETRY_MS);
    }
  }

  document.addEventListener("keydown", (ev) => {
    if (document.body.dataset.state !== "trial" || ev.altKey || ev.ctrlKey || ev.metaKey) return;
    if (ev.key === "ArrowLeft") { ev.preventDefault(); answer("left"); }
    else if (ev.key === "ArrowRight") { ev.preventDefault(); answer("right"); }
  });
  $("left").addEventListener("click", () => answer("left"));
  $("right").addEventListener("click", () => answer("right"));
  $("start-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    $("start-error").textContent = "";
    const id = $("participant").value.trim();
    if (id) begin(id);
  });

  (async () => {
    try {
      const r = await fetch("/api/study", {cache: "no-store"});
      const info = await r.json();
      $("n-trials").textContent = String(info.trials);
      $("question").textContent = info.question;
    } catch (e) { /* the page still works; the count shows once the study starts */ }
    try { $("participant").value = localStorage.getItem(KEY) || ""; } catch (e) { /* no storage */ }
    show("intro");
  })();
})();
