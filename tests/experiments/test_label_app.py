"""The labelling web application: validation and file safety (Flask's test client), and the real
page in headless Chromium driven by Playwright (Debian's chromium; .ci/run installs it)."""
import json
import os
import shutil
import threading

import numpy as np
import pytest

from envs.render import SegmentRenderer, to_gif
from experiments.label import create_app
from rl_core import preference_data
from rl_core import preference_queries as pq
from tests.rl_core.test_preference_queries import _segment

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _clips(n, slots):
    """Real rendered point_mass clips: the mass at different places, 3 frames each."""
    with SegmentRenderer("point_mass", width=64, height=48) as r:
        out = []
        for i in range(n):
            row = []
            for s in range(slots):
                x = -0.2 + 0.1 * ((i * slots + s) % 5)
                states = np.array([[x + 0.02 * t, 0.0, 0.1, 0.1] for t in range(3)])
                row.append(to_gif(r.frames(states), fps=10))
            out.append(row)
    return out


def write_pairs(path, n=4):
    from rl_core.types import PreferenceBatch
    import jax.numpy as jnp
    batch = PreferenceBatch(a=_segment(n, seed=1), b=_segment(n, seed=2), label=jnp.zeros(n), weight=jnp.ones(n))
    pq.save_queries(str(path), batch, _clips(n, 2), query_ids=np.arange(n) * 10)


def write_rankings(path, n=2, k=3):
    from rl_core.types import RankingBatch
    import jax.numpy as jnp
    batch = RankingBatch(segments=_segment(n, (k,)), order=jnp.tile(jnp.arange(k), (n, 1)), weight=jnp.ones(n))
    pq.save_queries(str(path), batch, _clips(n, k))


def test_api_validates_answers_and_serves_only_query_clips(tmp_path):
    qpath = tmp_path / "q.h5"
    write_pairs(qpath)
    app = create_app(str(qpath))
    client = app.test_client()
    state = client.get("/api/state").get_json()
    assert state["total"] == 4 and state["answered"] == 0 and state["query"]["id"] == 0
    gif = client.get(state["query"]["clips"][1])
    assert gif.status_code == 200 and gif.mimetype == "image/gif" and gif.data.startswith(b"GIF8")
    r = client.post("/api/answer", json={"query_id": 0, "answer": "right"})
    assert r.status_code == 200 and r.get_json()["answered"] == 1
    log_path = tmp_path / "q.h5.answers.jsonl"
    before = log_path.read_bytes()
    for body, message in [({"query_id": 5, "answer": "left"}, "no query with id 5"),
                          ({"query_id": 10, "answer": "up"}, "must be one of"),
                          ({"query_id": 0, "answer": "left"}, "already answered"),
                          ({"query_id": 10, "answer": "left", "file": "../../x"}, "unknown field")]:
        bad = client.post("/api/answer", json=body)
        assert bad.status_code == 400 and message in bad.get_json()["error"]
    assert client.post("/api/answer", data="left", content_type="text/plain").status_code == 400
    assert log_path.read_bytes() == before
    for url in ("/clips/4/0.gif", "/clips/0/2.gif", "/clips/../../etc/passwd", "/clips/0/..%2f..%2fq.h5",
                "/q.h5", "/static/../q.h5"):
        assert client.get(url).status_code == 404, url
    # every accepted answer is also exported as a preference file, atomically
    exported, _ = preference_data.load(str(tmp_path / "q.preferences.h5"))
    assert np.asarray(exported.label).tolist() == [0.0]


def test_export_waits_for_a_usable_answer_and_is_rewritten_after_a_crash(tmp_path):
    qpath, out = tmp_path / "q.h5", tmp_path / "q.preferences.h5"
    write_pairs(qpath)
    client = create_app(str(qpath)).test_client()
    state = client.post("/api/answer", json={"query_id": 0, "answer": "cant_tell"}).get_json()
    assert state["answered"] == 1 and state["exported"] == 0 and not out.exists()  # nothing to train on yet
    state = client.post("/api/answer", json={"query_id": 10, "answer": "left"}).get_json()
    assert state["exported"] == 1 and np.asarray(preference_data.load(str(out))[0].label).tolist() == [1.0]
    out.unlink()  # as if the process died between logging the answer and exporting it
    state = create_app(str(qpath)).test_client().get("/api/state").get_json()
    assert state["answered"] == 2 and state["exported"] == 1
    assert np.asarray(preference_data.load(str(out))[0].label).tolist() == [1.0]


@pytest.fixture
def browser():
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("Chromium is not installed; .ci/run installs Debian's chromium package")
        pytest.skip("needs Debian's chromium (apt-get install chromium); CI installs it")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                                    "--disable-background-networking", "--disable-component-update",
                                    "--disable-sync"])
        yield b
        b.close()


class Server:
    """The app on a free loopback port in a background thread."""

    def __init__(self, qpath):
        from werkzeug.serving import make_server
        self.app = create_app(str(qpath))
        self.server = make_server("127.0.0.1", 0, self.app, threaded=True)
        self.url = f"http://127.0.0.1:{self.server.server_port}/"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self):
        self.server.shutdown()
        self.app.config["labelling"]["log"].close()


def open_page(browser, qpath, first_line):
    """A server for `qpath` and a page showing it, once `first_line` is on screen."""
    server = Server(qpath)
    page = browser.new_page()
    page.goto(server.url)
    page.wait_for_selector(f"text={first_line}")
    return server, page


def _answers(path):
    return [json.loads(x) for x in open(path).read().splitlines()[1:]]


def test_pairs_by_click_and_keyboard_and_resume_after_restart(tmp_path, browser):
    qpath = tmp_path / "q.h5"
    write_pairs(qpath)
    server, page = open_page(browser, qpath, "Answered 0 of 4")
    assert page.eval_on_selector("#clip-0 img", "img => img.complete && img.naturalWidth") == 64
    page.click("#btn-left")
    page.wait_for_selector("text=Answered 1 of 4")
    page.keyboard.press("ArrowRight")
    page.wait_for_selector("text=Answered 2 of 4")
    server.stop()  # quit half-way

    server = Server(qpath)
    page.goto(server.url)
    page.wait_for_selector("text=Answered 2 of 4")
    page.keyboard.press("s")
    page.wait_for_selector("text=Answered 3 of 4")
    page.click("#btn-cant-tell")
    page.wait_for_selector("text=All queries are answered")
    server.stop()
    assert _answers(tmp_path / "q.h5.answers.jsonl") == [
        {"query_id": 0, "answer": "left"}, {"query_id": 10, "answer": "right"},
        {"query_id": 20, "answer": "equal"}, {"query_id": 30, "answer": "cant_tell"}]
    exported, _ = preference_data.load(str(tmp_path / "q.preferences.h5"))
    assert np.asarray(exported.label).tolist() == [1.0, 0.0, 0.5]


def test_ranking_by_click_and_keys(tmp_path, browser):
    qpath = tmp_path / "r.h5"
    write_rankings(qpath)
    server, page = open_page(browser, qpath, "Answered 0 of 2")
    page.click("#btn-submit")  # not all ranked yet: an error, nothing saved
    page.wait_for_selector("text=Rank all 3 clips first.")
    page.click("#clip-2")
    page.click("#clip-0")
    page.keyboard.press("Backspace")  # undo the last pick
    page.keyboard.press("2")
    page.click("#clip-0")
    page.keyboard.press("Enter")
    page.wait_for_selector("text=Answered 1 of 2")
    page.keyboard.press("x")
    page.wait_for_selector("text=All queries are answered")
    server.stop()
    assert _answers(tmp_path / "r.h5.answers.jsonl") == [{"query_id": 0, "order": [2, 1, 0]},
                                                         {"query_id": 1, "answer": "cant_tell"}]
