"""Label preference queries in a browser: compare two clips, or rank k clips from the same start.

    python -m experiments.label --queries runs/pref-human/queries/round_000.h5
    # then open http://127.0.0.1:8765 and answer; quit at any time, rerun to go on where you stopped

Answers go to the append-only answer log (`--answers`, default `<queries>.answers.jsonl`; format in
`rl_core.preference_queries`) as they are given, each flushed and fsynced before the page moves
on. After every answer the usable ones are also exported to an `rl-preferences-v1` file
(`--export`, default `<queries>.preferences.h5`, written atomically). Training loads that file.
Until one answer is usable (not "can't tell") no file is written; a restart writes one the log
has answers for but a crash left unwritten.

Pairs: buttons or keys ← / A (left), → / D (right), ↓ / S (equal), X (can't tell).
Rankings: click the clips from best to worst (or press 1..k), Backspace undoes, Enter submits, X
means can't tell.

Security: the server binds to 127.0.0.1 unless `--host` says otherwise. Every submitted answer is
validated (the query id exists, the label is one of the allowed values, a ranking is a permutation)
and rejected with a 400 and a message otherwise; a rejected answer does not touch the log. Clips are
served from memory by query index and slot number, so nothing a client sends becomes a file path.
"""
from __future__ import annotations

import argparse
import os
import sys

from rl_core import preference_queries as pq

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Preference labelling</title>
<style>
 body { font-family: system-ui, sans-serif; margin: 1.5rem; background: #fafafa; color: #222; }
 #clips { display: flex; gap: 1rem; flex-wrap: wrap; margin: 1rem 0; }
 .clip { border: 3px solid #ccc; border-radius: 6px; padding: 4px; background: #fff; cursor: pointer;
         position: relative; }
 .clip.ranked { border-color: #2a7; }
 .clip img { display: block; }
 .badge { position: absolute; top: 6px; left: 8px; background: #2a7; color: #fff; border-radius: 50%;
          width: 1.6em; height: 1.6em; text-align: center; line-height: 1.6em; font-weight: bold; }
 .slot { text-align: center; font-size: .9rem; color: #555; }
 button { font-size: 1rem; padding: .5rem 1rem; margin-right: .5rem; }
 #error { color: #b00; min-height: 1.2em; }
 #progress { font-weight: bold; }
</style></head>
<body>
<h1>Which clip is better?</h1>
<div id="progress"></div>
<div id="instructions"></div>
<div id="clips"></div>
<div id="buttons"></div>
<div id="error" role="alert"></div>
<script>
let state = null, ranking = [];
function el(tag, attrs, text) { const e = document.createElement(tag); Object.assign(e, attrs || {});
  if (text) e.textContent = text; return e; }
async function load() { const r = await fetch('/api/state'); state = await r.json(); ranking = []; render(); }
function render() {
  document.getElementById('progress').textContent = `Answered ${state.answered} of ${state.total} (${state.exported} usable, exported)`;
  const clips = document.getElementById('clips'), buttons = document.getElementById('buttons');
  clips.innerHTML = ''; buttons.innerHTML = '';
  const q = state.query;
  if (!q) { document.getElementById('instructions').textContent = 'All queries are answered. You can close this page.';
            document.body.dataset.done = '1'; return; }
  document.body.dataset.done = '0';
  document.getElementById('instructions').textContent = state.kind === 'pairs'
    ? 'Keys: \\u2190/A left, \\u2192/D right, \\u2193/S equal, X can\\'t tell.'
    : `Click the clips from best to worst (or press 1-${q.clips.length}); Backspace undoes, Enter submits, X can't tell.`;
  q.clips.forEach((url, i) => {
    const box = el('div', {className: 'clip', id: `clip-${i}`});
    box.appendChild(el('img', {src: url, alt: `clip ${i + 1}`, width: state.width, height: state.height}));
    box.appendChild(el('div', {className: 'slot'}, state.kind === 'pairs' ? (i ? 'right' : 'left') : `clip ${i + 1}`));
    const rank = ranking.indexOf(i);
    if (rank >= 0) { box.classList.add('ranked'); box.appendChild(el('span', {className: 'badge'}, String(rank + 1))); }
    if (state.kind === 'rankings') box.onclick = () => pick(i);
    clips.appendChild(box);
  });
  const add = (id, label, fn) => { const b = el('button', {id: id}, label); b.onclick = fn; buttons.appendChild(b); };
  if (state.kind === 'pairs') {
    add('btn-left', 'Left is better', () => send({answer: 'left'}));
    add('btn-right', 'Right is better', () => send({answer: 'right'}));
    add('btn-equal', 'Equal', () => send({answer: 'equal'}));
    add('btn-cant-tell', "Can't tell", () => send({answer: 'cant_tell'}));
  } else {
    add('btn-submit', 'Submit ranking', submitRanking);
    add('btn-undo', 'Undo', () => { ranking.pop(); render(); });
    add('btn-cant-tell', "Can't tell", () => send({answer: 'cant_tell'}));
  }
}
function pick(i) { if (!ranking.includes(i)) { ranking.push(i); render(); } }
function submitRanking() {
  if (ranking.length !== state.query.clips.length) { showError(`Rank all ${state.query.clips.length} clips first.`); return; }
  send({order: ranking.slice()});
}
function showError(msg) { document.getElementById('error').textContent = msg; }
let busy = false;
async function send(body) {
  if (busy || !state.query) return; busy = true;
  try {
    const r = await fetch('/api/answer', {method: 'POST', headers: {'Content-Type': 'application/json'},
                                          body: JSON.stringify({query_id: state.query.id, ...body})});
    const out = await r.json();
    if (!r.ok) { showError(out.error); } else { showError(''); state = out; ranking = []; render(); }
  } finally { busy = false; }
}
document.addEventListener('keydown', (ev) => {
  if (!state || !state.query) return;
  const k = ev.key;
  if (k === 'x' || k === 'X') { send({answer: 'cant_tell'}); return; }
  if (state.kind === 'pairs') {
    if (k === 'ArrowLeft' || k === 'a' || k === 'A') send({answer: 'left'});
    else if (k === 'ArrowRight' || k === 'd' || k === 'D') send({answer: 'right'});
    else if (k === 'ArrowDown' || k === 's' || k === 'S') send({answer: 'equal'});
  } else {
    const n = parseInt(k, 10);
    if (n >= 1 && n <= state.query.clips.length) pick(n - 1);
    else if (k === 'Backspace') { ranking.pop(); render(); }
    else if (k === 'Enter') submitRanking();
  }
});
load();
</script></body></html>
"""


def create_app(queries_path: str, answers_path: str | None = None, export_path: str | None = None):
    """The Flask application labelling `queries_path`; see the module docstring."""
    from flask import Flask, Response, jsonify, request

    queries = pq.load_queries(queries_path)
    answers_path = answers_path or queries_path + ".answers.jsonl"
    export_path = export_path or os.path.splitext(queries_path)[0] + ".preferences.h5"
    log = pq.AnswerLog(answers_path, queries)
    width, height = _clip_size(queries)
    app = Flask(__name__)
    app.config["MAX_CONTENT_LENGTH"] = 16 * 1024  # answers are tiny
    app.config["labelling"] = {"queries": queries, "log": log, "answers_path": answers_path,
                               "export_path": export_path}

    def state():
        i = log.next_unanswered()
        query = None
        if i is not None:
            query = {"id": int(queries.query_ids[i]), "index": i,
                     "clips": [f"/clips/{i}/{s}.gif" for s in range(queries.slots)]}
        return {"kind": queries.kind, "total": len(queries), "answered": len(log.answers), "query": query,
                "width": width, "height": height, "exported": exported["rows"]}

    exported = {"rows": pq.usable_count(queries, log.answers)}
    if exported["rows"] and not os.path.exists(export_path):  # answers logged, their export lost to a crash
        pq.export(queries, log.answers, export_path)

    @app.get("/")
    def index():
        return Response(PAGE, mimetype="text/html")

    @app.get("/api/state")
    def api_state():
        return jsonify(state())

    @app.post("/api/answer")
    def api_answer():
        body = request.get_json(silent=True)
        if body is None:
            return jsonify({"error": "the request body must be a JSON object"}), 400
        try:
            log.record(body)
        except pq.AnswerError as e:
            return jsonify({"error": str(e)}), 400
        exported["rows"] = pq.export(queries, log.answers, export_path)
        return jsonify(state())

    @app.get("/clips/<int:index>/<int:slot>.gif")
    def clip(index: int, slot: int):
        if not (0 <= index < len(queries) and 0 <= slot < queries.slots):
            return jsonify({"error": f"no clip {slot} of query index {index}"}), 404
        return Response(queries.clips[index][slot], mimetype="image/gif",
                        headers={"Cache-Control": "private, max-age=3600"})

    @app.after_request
    def headers(resp):
        resp.headers["X-Content-Type-Options"] = "nosniff"
        resp.headers["Content-Security-Policy"] = "default-src 'self'; script-src 'unsafe-inline'; " \
                                                  "style-src 'unsafe-inline'; img-src 'self'"
        return resp
    return app


def _clip_size(queries: pq.QuerySet) -> tuple[int, int]:
    import io

    from PIL import Image
    if len(queries) == 0:  # a round whose candidate segments were all invalid: nothing to show
        return 240, 180
    with Image.open(io.BytesIO(queries.clips[0][0])) as im:
        return im.size


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--queries", required=True, help="query file (rl-preference-queries-v1)")
    p.add_argument("--answers", default=None, help="answer log (default: <queries>.answers.jsonl)")
    p.add_argument("--export", default=None, help="rl-preferences-v1 output (default: <queries>.preferences.h5)")
    p.add_argument("--host", default="127.0.0.1", help="bind address; anything but loopback exposes the page")
    p.add_argument("--port", type=int, default=8765)
    args = p.parse_args(argv)
    if not os.path.exists(args.queries):
        sys.exit(f"--queries: no such file {args.queries!r}")
    app = create_app(args.queries, args.answers, args.export)
    cfg = app.config["labelling"]
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: binding to {args.host}: anyone who can reach this port can submit answers", flush=True)
    log = cfg["log"]
    print(f"{len(cfg['queries'])} queries, {len(log.answers)} answered so far; answers -> {cfg['answers_path']}, "
          f"preferences -> {cfg['export_path']}\nopen http://{args.host}:{args.port}", flush=True)
    app.run(host=args.host, port=args.port, threaded=True, debug=False, use_reloader=False)


if __name__ == "__main__":
    main()
