"""The guidance page (issue 11) in a real browser: Debian's headless Chromium through Selenium.

The training runs in a thread of this process (as `kbs train --guidance web` runs it beside its
server); the browser talks to the page's server on 127.0.0.1 only. Budgets are tiny: a 5x5
grid, a few short episodes.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("aiohttp")
webdriver = pytest.importorskip("selenium.webdriver")

CHROMIUM, CHROMEDRIVER = shutil.which("chromium") or "/usr/bin/chromium", "/usr/bin/chromedriver"
FLAGS = (
    "--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking "
    "--disable-component-update --disable-sync --disable-dev-shm-usage"
).split()


@pytest.fixture(scope="module")
def browser():
    import os

    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        pytest.skip("Debian's chromium and chromium-driver are not installed (scripts/setup installs them)")
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="kbs-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    opts.add_argument("--window-size=1280,800")
    opts.add_argument(f"--user-data-dir={profile}")
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    drv.set_script_timeout(20)
    yield drv
    drv.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _cfg(tmp_path, name, **kw):
    from rl.config import TrainConfig

    base = dict(
        name=name,
        runs_dir=str(tmp_path),
        grid_size=5,
        epochs=1,
        episodes_per_epoch=3,
        train_episodes=2,
        max_steps=12,
        guidance="web",
        replay="aper",
        record=False,
        progress=False,
        tensorboard=False,
        replay_size=2000,
        batch_size=16,
        learning_starts=16,
        target_update=50,
        seed=3,
    )
    base.update(kw)
    return TrainConfig(**base)


class Training:
    """A Trainer in a thread, and what it stored (the guided flags of each transition)."""

    def __init__(self, cfg):
        from rl.train import Trainer

        self.trainer = Trainer(cfg, log=lambda *a: None)
        self.stored: list = []
        orig = self.trainer._store

        def spy(obs, actions, rew, next_obs, term, trunc, next_mask, active, guided=None):
            self.stored.append((self.trainer._episodes_begun, None if guided is None else guided.copy()))
            return orig(obs, actions, rew, next_obs, term, trunc, next_mask, active, guided)

        self.trainer._store = spy
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    @property
    def url(self) -> str:
        return self.trainer.guidance.server.url

    def _run(self):
        try:
            self.result = self.trainer.run()
        except BaseException as e:  # noqa: BLE001 - re-raised by join
            self.error = e

    def start(self):
        self.thread.start()
        return self

    def join(self, timeout=120):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "training did not finish"
        if self.error:
            raise self.error


def _wait(pred, timeout=20.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def _last(drv) -> dict | None:
    return drv.execute_script("return window.kbsGuide && window.kbsGuide.last")


def _grid(drv) -> dict:
    out = {}
    for el in drv.find_elements("css selector", ".cell"):
        for name in (el.get_attribute("data-content") or "").split():
            out[name] = [int(el.get_attribute("data-r")), int(el.get_attribute("data-c"))]
    return out


def _cell(drv, r, c):
    return drv.find_element("css selector", f'.cell[data-r="{r}"][data-c="{c}"]')


def _rows(path):
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def test_the_page_shows_the_live_grid_a_click_is_recorded_and_guides_pause_resume_and_close(browser, tmp_path, rules):
    run = Training(_cfg(tmp_path, "web", record=True, max_steps=25))
    browser.get(run.url)
    _wait(lambda: "connected" in browser.find_element("id", "status").text, what="the page's connection")
    browser.find_element("id", "pause").click()  # before the first step: training stops there
    run.start()
    s = _wait(lambda: (x := _last(browser)) and x["paused"] and x, what="a paused state")
    env = run.trainer.train_env
    # the grid shown equals the environment's positions at that step (the loop waits in it)
    want = {f"predator_{i}": p for i, p in enumerate(env.predators[0].tolist())}
    want |= {f"prey_{i}": p for i, p in enumerate(env.prey[0].tolist()) if env.prey_alive[0, i]}
    assert _grid(browser) == want
    assert (s["episode"], s["t"]) == (1, int(env.t[0]))
    # pause stops steps
    t_paused, n_stored = int(env.t[0]), len(run.stored)
    time.sleep(0.4)
    assert int(env.t[0]) == t_paused and len(run.stored) == n_stored
    # the selected predator's options: the KBS's legal actions, worded as `kbs explain` words them
    browser.find_element("css selector", '#predators button[data-agent="predator_0"]').click()
    _wait(lambda: browser.find_elements("css selector", "#options li"), what="the options")
    from explain.live import options

    exp = options(
        rules,
        (5, 5),
        {k: v for k, v in want.items() if k.startswith("predator")},
        {k: v for k, v in want.items() if k.startswith("prey")},
        "predator_0",
    )
    shown = {li.get_attribute("data-action"): li.text for li in browser.find_elements("css selector", "#options li")}
    assert set(shown) == {o["action"] for o in exp}
    for o in exp:
        assert ("illegal" if not o["legal"] else "legal") in shown[o["action"]]
        assert o["why"] in shown[o["action"]].replace("\n", " ")
    # a click marks a cell not held by a predator, for the coming steps
    held = {tuple(p) for p in want.values()}
    target = next((r, c) for r in range(5) for c in range(5) if (r, c) not in held)
    _cell(browser, *target).click()
    _wait(lambda: _cell(browser, *target).get_attribute("data-salient") == "person-1", what="the mark shown")
    browser.find_element("id", "step").click()  # one step
    _wait(lambda: int(env.t[0]) == t_paused + 1, what="one step")
    time.sleep(0.3)
    assert int(env.t[0]) == t_paused + 1, "step takes one step only"
    rows = _rows(run.trainer.dir / "guidance.jsonl")
    row = rows[-1]
    assert (row["episode"], row["t"], row["cells"], row["by"]) == (1, t_paused, [list(target)], ["person-1"])
    (click,) = row["marks"]
    assert click["agent"] == "person-1" and click["kind"] == "on" and click["latency_ms"] >= 0
    assert click["shown"] == {"episode": 1, "t": t_paused}
    # the following transitions are guided: a predator that moves closer to the cell is flagged
    browser.find_element("id", "resume").click()
    _wait(lambda: len(run.stored) > n_stored + 5, what="training resumed")
    browser.get("about:blank")  # close the page: training goes on to the end
    run.join()
    flags = [g for _, g in run.stored[n_stored:] if g is not None]
    assert any(g.any() for g in flags)
    rows = _rows(run.trainer.dir / "guidance.jsonl")
    assert all(r["cells"] == [list(target)] for r in rows)  # the mark held until the page closed
    # in the run store too: the step's salient cell, marked by the person (a prov:Agent), with the latency
    from kbs.records import open_store

    store = open_store(run.trainer.dir, read_only=True)
    q = f"""SELECT ?t ?r ?c ?id ?lat ?seen WHERE {{
        ?s run:guidanceMark ?m ; run:stepIndex ?t ; run:inEpisode/run:episodeNumber 1 .
        ?m run:atCell ?cell ; prov:wasAttributedTo ?g . ?cell <https://w3id.org/kbs/state#row> ?r ;
        <https://w3id.org/kbs/state#col> ?c . ?g a prov:Person, prov:Agent ; run:guideId ?id .
        OPTIONAL {{ ?m run:latencyMs ?lat }} OPTIONAL {{ ?m run:shownStep ?seen }} FILTER(?t = {t_paused}) }}"""
    got = store.query(q).values()
    assert len(got) == 1
    t, r, c, gid, lat, seen = got[0]
    assert (int(t), int(r), int(c), str(gid)) == (t_paused, *target, "person-1")
    assert str(seen).endswith(f"/web/e1/t{t_paused}")  # the step the page showed at the click: this one
    assert float(lat) == pytest.approx(click["latency_ms"])
    # examples/queries/person_guided_steps.rq: the steps a person guided and what the predators did next
    from pathlib import Path

    rq = (Path(__file__).resolve().parents[2] / "examples" / "queries" / "person_guided_steps.rq").read_text()
    guided = store.query(rq).values()
    assert {(int(r[2]), str(r[3]), int(r[4]), int(r[5])) for r in guided} >= {(t_paused, "person-1", *target)}
    assert {str(r[7]) for r in guided if int(r[2]) == t_paused} == {"predator_0", "predator_1", "predator_2"}
    if hasattr(store, "close"):
        store.close()
    # kbs explain shows who marked the salient cell
    import subprocess
    import sys

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "kbs",
            "explain",
            "--runs-dir",
            str(tmp_path),
            "--run",
            "web",
            "--episode",
            "1",
            "--step",
            str(t_paused),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert f"salient cells ({target[0]}, {target[1]}) marked by person-1 (" in out.stdout
    assert "ms after this step was shown)" in out.stdout
    assert "marked by person-1" in out.stdout.split("guidance:", 1)[1]


def test_a_wrong_token_a_foreign_host_or_origin_are_refused(browser, tmp_path):
    run = Training(_cfg(tmp_path, "sec"))
    srv = run.trainer.guidance.server
    try:
        base = f"http://127.0.0.1:{srv.port}"
        browser.get(f"{base}/?token=wrong")
        assert "unauthorized" in browser.find_element("tag name", "body").text
        browser.get(f"{base}/")
        assert "unauthorized" in browser.find_element("tag name", "body").text

        def status(path, **headers):
            req = urllib.request.Request(base + path, headers=headers)
            try:
                return urllib.request.urlopen(req, timeout=5).status
            except urllib.error.HTTPError as e:
                return e.code

        tok = srv.token
        assert status(f"/?token={tok}") == 200
        assert status(f"/?token={tok[:-1]}") == 401
        assert status(f"/static/app.js?token={tok}") == 200
        assert status("/static/app.js") == 401
        assert status("/ws?token=nope", Upgrade="websocket", Connection="Upgrade") == 401
        assert status(f"/?token={tok}", Host=f"evil.example:{srv.port}") == 403  # DNS rebinding
        assert status(f"/?token={tok}", Host=f"localhost:{srv.port}") == 200
        ws_headers = {
            "Upgrade": "websocket",
            "Connection": "Upgrade",
            "Sec-WebSocket-Version": "13",
            "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
        }
        assert status(f"/ws?token={tok}", Origin="http://evil.example", **ws_headers) == 403
        assert status(f"/ws?token={tok}", **ws_headers) == 403  # no Origin: not a page of ours
        assert len(tok) >= 22  # >= 128 bits of token_urlsafe
    finally:
        run.trainer.guidance.close()


def test_bad_messages_get_an_error_reply_while_training_goes_on(browser, tmp_path):
    run = Training(_cfg(tmp_path, "bad", episodes_per_epoch=4, train_episodes=3, max_steps=40))
    browser.get(run.url)
    _wait(lambda: "connected" in browser.find_element("id", "status").text, what="the page's connection")
    browser.find_element("id", "pace").send_keys("30")  # a person watches at 30 steps/s
    run.start()
    _wait(lambda: (x := _last(browser)) and x["t"] > 0, what="training steps")
    replies = browser.execute_async_script(
        """
        const done = arguments[arguments.length - 1];
        const tok = document.getElementById("app").dataset.token;
        const ws = new WebSocket(`ws://${location.host}/ws?token=${tok}`);
        const errors = [];
        const msgs = ['{"type": "mark", "cell": [9, 9]}', '{"type": "mark", "cell": [-1, 0]}', 'not json',
                      '{"type": "mark", "cell": [1, 1], "colour": "red"}', '{"type": "nuke"}',
                      JSON.stringify({type: "mark", cell: [1, 1], pad: "x".repeat(6000)})];
        ws.onopen = () => { for (const m of msgs) ws.send(m); for (let i = 0; i < 120; i++) ws.send('{"type":"pause"}'); };
        ws.onmessage = (ev) => { const m = JSON.parse(ev.data); if (m.type === "error") errors.push(m.error); };
        setTimeout(() => { ws.send('{"type":"resume"}'); setTimeout(() => done({errors, open: ws.readyState === 1}), 300); }, 1500);
        """
    )
    errs = replies["errors"]
    assert replies["open"], "the connection stays open"
    assert any("outside the 5x5 grid" in e for e in errs[:2]) and "outside" in errs[1]
    assert "malformed JSON" in errs[2]
    assert "unknown field" in errs[3] and "unknown message type" in errs[4]
    assert "too large" in errs[5]
    assert any("rate limit" in e for e in errs)  # 120 at once: a flood
    t0 = _last(browser)["seq"]
    _wait(lambda: _last(browser)["seq"] > t0, what="training going on")
    browser.get("about:blank")
    run.join()
    assert not _rows(run.trainer.dir / "guidance.jsonl")  # nothing bad was marked
    assert len(run.trainer.epochs) == 1


def test_a_scripted_person_guides_through_the_page_and_the_log_replays_bit_identically(browser, tmp_path, rules):
    """The oracle clicks through the page (not through Python): at every step the page asks for
    guidance, the oracle shift-clicks (this step only) the cells it would choose, then presses Step."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    from rl.guidance import ScriptedOracle

    tiny = dict(max_steps=8, learning_starts=8, batch_size=8)
    run = Training(_cfg(tmp_path, "person", **tiny))
    browser.get(run.url)
    _wait(lambda: "connected" in browser.find_element("id", "status").text, what="the page's connection")
    from selenium.webdriver.support.ui import Select

    Select(browser.find_element("id", "ask")).select_by_value("1")  # ask me every step
    run.start()
    oracle = ScriptedOracle(rules, (5, 5), rate=1.0)
    chosen, seen = [], set()
    while run.thread.is_alive():
        s = _last(browser)
        if not s or not s["asked"] or (s["episode"], s["t"]) in seen:
            time.sleep(0.02)
            continue
        seen.add((s["episode"], s["t"]))
        pred = np.array([[s["predators"][f"predator_{i}"] for i in range(3)]])
        prey = np.array([[s["prey"]["prey_0"]]])
        cells = oracle.salient(s["episode"], s["t"], pred, prey, np.array([[True]]))[0]
        for r, c in cells:
            ActionChains(browser).key_down(Keys.SHIFT).click(_cell(browser, r, c)).key_up(Keys.SHIFT).perform()
        if cells:
            chosen.append({"episode": s["episode"], "t": s["t"], "cells": [list(x) for x in cells]})
        browser.find_element("id", "step").click()
    browser.get("about:blank")
    run.join()
    log = run.trainer.dir / "guidance.jsonl"
    rows = _rows(log)
    assert chosen and [{k: r[k] for k in ("episode", "t", "cells")} for r in rows] == chosen
    assert all(r["by"] == ["person-1"] * len(r["cells"]) for r in rows)
    assert all(m["kind"] == "once" for r in rows for m in r["marks"])
    # replay:PATH reproduces the guided run without the person, bit for bit
    rep = Training(_cfg(tmp_path, "replayed", guidance=f"replay:{log}", **tiny))
    rep.start().join()
    strip = lambda rows: json.dumps([{k: v for k, v in r.items() if k not in ("steps_per_s", "seconds")} for r in rows])  # noqa: E731
    assert strip(rep.trainer.epochs) == strip(run.trainer.epochs)
    assert not np.isnan(run.trainer.epochs[0]["loss"])  # the networks learned from the guided steps
    import torch

    a, b = run.trainer.agent.state_dict()["online"], rep.trainer.agent.state_dict()["online"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # the same networks, bit for bit
    assert _rows(rep.trainer.dir / "guidance.jsonl") == rows


def test_guides_are_prov_agents_the_oracle_and_a_replay_on_behalf_of_a_person():
    from kbs.records.quads import guidance_provenance

    base, run, declared = "https://w3id.org/kbs/run/x/", "https://w3id.org/kbs/run/x", set()
    guides = {
        "replay-abc": {"kind": "replay", "label": "a replay", "file": "ab" * 32, "on_behalf_of": ["person-1"]},
        "oracle": {"kind": "oracle", "label": "the oracle"},
    }
    nt = guidance_provenance(base, run, 3, guides, [[0, 1, 2, "replay-abc", None], [0, 2, 2, "oracle", 12.5]], declared)
    assert f"<{base}e3/t0> <https://w3id.org/kbs/run#guidanceMark> <{base}e3/t0/mark1> ." in nt
    assert f"<{base}guide/replay-abc> <http://www.w3.org/ns/prov#actedOnBehalfOf> <{base}guide/person-1> ." in nt
    assert (
        f"<{base}guide/person-1> <http://www.w3.org/1999/02/22-rdf-syntax-ns#type> <http://www.w3.org/ns/prov#Person> ."
        in nt
    )
    assert (
        f"<{base}guide/oracle> <http://www.w3.org/1999/02/22-rdf-syntax-ns#type> <http://www.w3.org/ns/prov#SoftwareAgent> ."
        in nt
    )
    assert "<https://w3id.org/kbs/run#latencyMs>" in nt and "<ni:///sha-256;" in nt
    assert guidance_provenance(base, run, 4, guides, [[0, 1, 2, "oracle", None]], declared).count("guideId") == 0


def test_kbs_train_guidance_web_prints_the_page_address_once_and_finishes(tmp_path):
    import subprocess
    import sys

    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "kbs",
            "train",
            "--guidance",
            "web",
            "--name",
            "cli",
            "--runs-dir",
            str(tmp_path),
            "--grid-size",
            "5",
            "--epochs",
            "1",
            "--episodes-per-epoch",
            "2",
            "--train-episodes",
            "1",
            "--max-steps",
            "10",
            "--no-progress",
            "--no-tensorboard",
            "--no-record",
            "--replay-size",
            "500",
            "--batch-size",
            "8",
            "--learning-starts",
            "8",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    out, err = p.communicate(timeout=180)
    assert p.returncode == 0, err
    lines = [x for x in out.splitlines() if x.startswith("guidance page: ")]
    assert len(lines) == 1 and lines[0].startswith("guidance page: http://127.0.0.1:")
    assert "?token=" in lines[0] and len(lines[0].split("?token=")[1]) >= 22
    assert "warning" not in err


def test_the_page_listens_on_loopback_by_default_and_any_other_host_is_warned_about(tmp_path):
    """`--guide-host` (gap 1): no host is 127.0.0.1 and no warning; a loopback host no warning; any
    other address (all interfaces, a LAN address, a name) a warning on stderr. Only the default is
    bound here: tests never listen beyond 127.0.0.1."""
    import io

    from rl.config import TrainConfig
    from rl.guide_server import GuideServer, exposure_warning, warn_if_exposed

    for host in ("", "127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert exposure_warning(host) is None, host
        err = io.StringIO()
        assert not warn_if_exposed(host, err) and err.getvalue() == ""
    for host in ("0.0.0.0", "::", "192.168.1.5", "10.0.0.7", "fe80::1", "example.org", "my-laptop"):
        err = io.StringIO()
        assert warn_if_exposed(host, err), host
        text = err.getvalue()
        assert text.startswith(f"warning: the guidance page listens on {host}, not only on this machine")
        assert text == exposure_warning(host) + "\n"
    # the default: the config's empty host is 127.0.0.1, and the socket is bound there
    assert TrainConfig().guide_host == ""
    run = Training(_cfg(tmp_path, "host"))
    srv = run.trainer.guidance.server
    try:
        assert srv.host == "127.0.0.1" and srv.url.startswith(f"http://127.0.0.1:{srv.port}/?token=")
        assert srv.bound and all(addr[0] == "127.0.0.1" for addr in srv.bound)
    finally:
        run.trainer.guidance.close()
    assert GuideServer((5, 5), ["predator_0"]).host == "127.0.0.1"


def _connected(drv):
    _wait(lambda: "connected" in drv.find_element("id", "status").text, what="the page's connection")
    return drv.execute_script("return window.kbsGuide && window.kbsGuide.last && window.kbsGuide.last.you")


def _free_cells(want, n):
    held = {tuple(p) for p in want.values()}
    return [(r, c) for r in range(5) for c in range(5) if (r, c) not in held][:n]


def _positions(env):
    want = {f"predator_{i}": p for i, p in enumerate(env.predators[0].tolist())}
    return want | {f"prey_{i}": p for i, p in enumerate(env.prey[0].tolist()) if env.prey_alive[0, i]}


def test_two_tabs_are_two_people_and_their_marks_are_kept_apart(browser, tmp_path):
    """Gap 2: two tabs at once, each its own person-N; each one's marks are its own on the page, in
    guidance.jsonl and in the run store; closing one tab ends its marks only."""
    run = Training(_cfg(tmp_path, "two", record=True, max_steps=20))
    tab_a = browser.current_window_handle
    browser.get(run.url)
    _connected(browser)
    browser.find_element("id", "pause").click()
    browser.switch_to.new_window("tab")
    tab_b = browser.current_window_handle
    try:
        browser.get(run.url)
        _connected(browser)
        run.start()
        s = _wait(
            lambda: (x := _last(browser)) and x["paused"] and x["watchers"] == 2 and x, what="paused, two watching"
        )
        assert s["you"] == "person-2"
        env = run.trainer.train_env
        t0 = int(env.t[0])
        x, y = _free_cells(_positions(env), 2)
        _cell(browser, *y).click()  # person-2 marks y
        _wait(lambda: _cell(browser, *y).get_attribute("data-salient") == "person-2", what="person-2's mark shown")
        browser.switch_to.window(tab_a)
        assert _last(browser)["you"] == "person-1"
        _cell(browser, *x).click()  # person-1 marks x
        _wait(lambda: _cell(browser, *x).get_attribute("data-salient") == "person-1", what="person-1's mark shown")
        _wait(lambda: _cell(browser, *y).get_attribute("data-salient") == "person-2", what="person-2's mark on tab A")
        # each tab outlines its own marks only
        assert "mine" in _cell(browser, *x).get_attribute("class") and "mine" not in _cell(browser, *y).get_attribute(
            "class"
        )
        assert _last(browser)["marks"] == {"person-1": [list(x)], "person-2": [list(y)]}
        browser.find_element("id", "step").click()
        _wait(lambda: int(env.t[0]) == t0 + 1, what="one step")
        browser.switch_to.window(tab_b)
        _wait(lambda: _last(browser)["t"] == t0 + 1, what="tab B at the next step")
        assert "mine" in _cell(browser, *y).get_attribute("class") and "mine" not in _cell(browser, *x).get_attribute(
            "class"
        )
        row = _rows(run.trainer.dir / "guidance.jsonl")[-1]
        assert (row["t"], row["cells"], row["by"]) == (t0, [list(y), list(x)], ["person-2", "person-1"])
        assert sorted((m["agent"], tuple(m["cell"]), m["kind"]) for m in row["marks"]) == [
            ("person-1", x, "on"),
            ("person-2", y, "on"),
        ]
    finally:
        if tab_b in browser.window_handles:
            browser.switch_to.window(tab_b)
            browser.close()  # tab B closes: person-2's marks end, person-1's hold
        browser.switch_to.window(tab_a)
    _wait(lambda: _last(browser)["watchers"] == 1 or None, what="one watcher left")
    n = len(_rows(run.trainer.dir / "guidance.jsonl"))
    browser.find_element("id", "resume").click()
    _wait(
        lambda: len(_rows(run.trainer.dir / "guidance.jsonl")) > n + 3 or not run.thread.is_alive(),
        what="training resumed",
    )
    browser.get("about:blank")
    run.join()
    rows = _rows(run.trainer.dir / "guidance.jsonl")
    assert all(r["cells"] == [list(x)] and r["by"] == ["person-1"] for r in rows[n:])
    from kbs.records import open_store

    store = open_store(run.trainer.dir, read_only=True)
    q = f"""SELECT ?r ?c ?id WHERE {{
        ?s run:guidanceMark ?m ; run:stepIndex {t0} ; run:inEpisode/run:episodeNumber 1 .
        ?m run:atCell ?cell ; prov:wasAttributedTo ?g . ?cell <https://w3id.org/kbs/state#row> ?r ;
        <https://w3id.org/kbs/state#col> ?c . ?g a prov:Person ; run:guideId ?id . }}"""
    got = sorted((int(r), int(c), str(i)) for r, c, i in store.query(q).values())
    assert got == sorted([(*x, "person-1"), (*y, "person-2")])
    if hasattr(store, "close"):
        store.close()


def test_the_page_is_usable_from_the_keyboard_alone(browser, tmp_path):
    """Gap 3: keys only (Selenium send_keys to the focused element): p pauses, Tab reaches the grid,
    the arrows move the cell cursor, Enter toggles a cell, o marks one for this step only, n takes
    one step, 1 selects predator_0, r resumes, p pauses and p again resumes."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    def press(*keys):
        for k in keys:
            ActionChains(browser).send_keys(k).perform()

    def focused():
        el = browser.switch_to.active_element
        return (
            (int(el.get_attribute("data-r")), int(el.get_attribute("data-c"))) if el.get_attribute("data-r") else None
        )

    run = Training(_cfg(tmp_path, "keys", max_steps=25))
    browser.get(run.url)
    _connected(browser)
    press("p")  # before the first step
    run.start()
    _wait(lambda: (x := _last(browser)) and x["paused"], what="paused by p")
    env = run.trainer.train_env
    t0 = int(env.t[0])
    time.sleep(0.3)
    assert int(env.t[0]) == t0
    press(Keys.TAB)
    assert focused() == (0, 0), "Tab reaches the grid's first cell"
    press(Keys.ARROW_UP, Keys.ARROW_LEFT)
    assert focused() == (0, 0), "the cursor stays on the grid"
    x, y = _free_cells(_positions(env), 2)
    press(*[Keys.ARROW_DOWN] * x[0], *[Keys.ARROW_RIGHT] * x[1])
    assert focused() == x
    press(Keys.ENTER)  # toggle x on, for the coming steps
    _wait(lambda: _cell(browser, *x).get_attribute("data-salient") == "person-1", what="x marked by Enter")
    dr, dc = y[0] - x[0], y[1] - x[1]
    press(
        *[Keys.ARROW_DOWN if dr > 0 else Keys.ARROW_UP] * abs(dr),
        *[Keys.ARROW_RIGHT if dc > 0 else Keys.ARROW_LEFT] * abs(dc),
    )
    assert focused() == y
    press("o")  # y for this step only
    _wait(lambda: _cell(browser, *y).get_attribute("data-salient") == "person-1", what="y marked by o")
    assert _last(browser)["t"] == t0 and int(env.t[0]) == t0, "marking does not step"
    press("n")
    _wait(lambda: int(env.t[0]) == t0 + 1, what="one step by n")
    time.sleep(0.3)
    assert int(env.t[0]) == t0 + 1, "n takes one step only"
    (row,) = _rows(run.trainer.dir / "guidance.jsonl")
    assert (row["t"], row["cells"], row["by"]) == (t0, [list(x), list(y)], ["person-1", "person-1"])
    assert sorted((tuple(m["cell"]), m["kind"]) for m in row["marks"]) == sorted([(x, "on"), (y, "once")])
    press("1")
    _wait(lambda: browser.find_elements("css selector", "#options li"), what="predator_0's options by 1")
    pressed = browser.find_element("css selector", '#predators button[data-agent="predator_0"]').get_attribute(
        "aria-pressed"
    )
    assert pressed == "true"
    press("r")
    _wait(
        lambda: (x_ := _last(browser)) and not x_["paused"] and (x_["t"] > t0 + 2 or x_["episode"] > 1),
        what="resumed by r",
    )
    press("p")
    s = _wait(lambda: (x_ := _last(browser)) and x_["paused"] and x_, what="paused again by p")
    t1 = int(env.t[0])
    time.sleep(0.3)
    assert int(env.t[0]) == t1 and s["t"] == t1
    press("p")  # p toggles: resume
    _wait(
        lambda: (x_ := _last(browser)) and not x_["paused"] and (x_["t"] > t1 or x_["episode"] > 1), what="resumed by p"
    )
    browser.get("about:blank")
    run.join()
    rows = _rows(run.trainer.dir / "guidance.jsonl")
    assert len(rows) > 2 and all(r["cells"] == [list(x)] for r in rows[1:]), (
        "o held for one step, Enter until the page closed"
    )


FIT = """
const W = window.innerWidth, doc = document.documentElement, g = document.getElementById("grid").getBoundingClientRect();
const boxes = {};
for (const el of document.querySelectorAll("#grid, .cell, #pause, #step, #resume, #pace, #ask, #predators button, #options, #last"))
  { const r = el.getBoundingClientRect(); boxes[el.id || el.className + (el.dataset.r !== undefined ? `@${el.dataset.r},${el.dataset.c}` : el.dataset.agent || "")] = [r.left, r.right, r.width, r.height]; }
return {W, H: window.innerHeight, scrollWidth: doc.scrollWidth, grid: [g.left, g.right, g.width, g.height], boxes};
"""


@pytest.mark.parametrize("grid", [5, 10])
@pytest.mark.parametrize("size", [(390, 844), (360, 740), (1280, 800)])
def test_the_page_fits_a_phone_and_a_laptop_window_without_horizontal_scrolling(browser, tmp_path, size, grid):
    """Gap 4: at 390x844 (a phone) and 1280x800 the grid (5x5 and the paper's 10x10) and the
    controls fit the window's width: no horizontal scrolling, every cell and control inside it."""
    run = Training(_cfg(tmp_path, f"fit{grid}", grid_size=grid, max_steps=12))
    try:
        browser.set_window_size(*size)
        browser.get(run.url)
        _connected(browser)
        browser.find_element("id", "pause").click()
        run.start()
        _wait(lambda: (x := _last(browser)) and x["paused"], what="paused")
        browser.find_element("id", "step").click()  # the last actions shown
        browser.find_element("css selector", '#predators button[data-agent="predator_0"]').click()
        _wait(
            lambda: (
                browser.find_elements("css selector", "#options li")
                and browser.find_elements("css selector", "#last li")
            ),
            what="options and last actions",
        )
        m = browser.execute_script(FIT)
        W = m["W"]
        assert abs(W - size[0]) <= 20, m["W"]  # the window is the size asked for (no browser chrome headless)
        assert m["scrollWidth"] <= W, f"horizontal scrolling: {m['scrollWidth']} > {W}"
        left, right, width, height = m["grid"]
        assert left >= 0 and right <= W, m["grid"]
        assert len([k for k in m["boxes"] if k.startswith("cell")]) == grid * grid
        for name, (lft, rgt, wd, ht) in m["boxes"].items():
            assert lft >= 0 and rgt <= W + 0.5 and wd > 0 and ht > 0, (name, lft, rgt, W)
        cell = m["boxes"]["cell@0,0"]
        assert cell[2] >= 24 and abs(cell[2] - cell[3]) < 1, f"cells are square and at least 24 px: {cell}"
        assert height <= m["H"], "the grid fits the window's height too"
    finally:
        browser.get("about:blank")
        browser.set_window_size(1280, 800)
        if run.thread.is_alive():
            run.join()
        else:
            run.trainer.guidance.close()


def _latencies(drv, since_ms: float) -> dict[str, list[float]]:
    shown = drv.execute_script("return window.kbsGuide.shown")
    recs = [r for r in shown if r["phase"] == "train" and r["published"] > since_ms and r["painted"] is not None]
    return {k: [r[k] - r["published"] for r in recs] for k in ("received", "rendered", "painted")}


LATENCY: dict = {}  #: pace -> the measured latencies (printed by the test, for the report)


@pytest.mark.parametrize("pace", [10, 30])
def test_a_step_reaches_the_screen_within_100_ms_at_the_chosen_pace(browser, tmp_path, pace):
    """Gap 5: from the server publishing a step's snapshot (its `time`) to the page having rendered
    it (the DOM updated; and the next animation frame, i.e. painted), over the training steps at
    the pace a person chose: the median is under 100 ms on loopback."""
    from selenium.webdriver.support.ui import Select

    # enough training episodes for 40 shown steps even when the guided predators capture early
    run = Training(_cfg(tmp_path, f"lat{pace}", max_steps=40, episodes_per_epoch=6, train_episodes=5))
    browser.get(run.url)
    _connected(browser)
    Select(browser.find_element("id", "pace")).select_by_value(str(pace))
    _wait(lambda: browser.execute_script("return window.kbsGuide.acks") >= 1, what="the pace acknowledged")
    since = browser.execute_script("return performance.timeOrigin + performance.now()")
    run.start()
    want = 25 if pace == 10 else 40
    _wait(lambda: len(_latencies(browser, since)["painted"]) >= want, timeout=30, what=f"{want} steps shown")
    lat = _latencies(browser, since)
    s = _last(browser)
    browser.get("about:blank")
    run.join()
    assert s["pace"] == pace
    import statistics

    stats = {k: (statistics.median(v), max(v), len(v)) for k, v in lat.items()}
    LATENCY[pace] = stats
    print(
        f"\nlatency at {pace} steps/s: "
        + "; ".join(f"{k} median {m:.1f} ms max {x:.1f} ms (n={n})" for k, (m, x, n) in stats.items())
    )
    assert all(x > -5 for v in lat.values() for x in v), "the page's clock is the server's (loopback)"
    assert stats["rendered"][0] < 100 and stats["painted"][0] < 100, stats


def test_kbs_experiment_guidance_web_one_page_names_the_run_being_trained(browser, tmp_path):
    """Gap 6: `kbs experiment --guidance web` on a tiny budget: the address is printed once, and the
    one page shows each guided run by name while it trains, keeping the pace its person chose."""
    import os
    import subprocess
    import sys

    from selenium.webdriver.support.ui import Select

    argv = [sys.executable, "-m", "kbs", "experiment", "--name", "ex", "--methods", "adaptable", "--modes", "R"]
    argv += ["--seeds", "0", "1"]
    argv += ["--runs-dir", str(tmp_path), "--guidance", "web", "--grid-size", "5", "--epochs", "1"]
    argv += ["--episodes-per-epoch", "2", "--train-episodes", "1", "--max-steps", "10", "--no-progress"]
    argv += ["--no-tensorboard", "--no-record", "--replay-size", "500", "--batch-size", "8", "--learning-starts", "8"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        url = _wait(
            lambda: next((x.split(": ", 1)[1].strip() for x in lines if x.startswith("guidance page: ")), None),
            timeout=60,
            what="the page's address",
        )
        assert url.startswith("http://127.0.0.1:") and "?token=" in url
        browser.get(url)
        _connected(browser)
        Select(browser.find_element("id", "pace")).select_by_value("10")
        browser.execute_script(
            """window.__runs = []; const el = document.getElementById("run");
            new MutationObserver(() => { const n = el.textContent; if (n && window.__runs.at(-1) !== n) window.__runs.push(n); })
              .observe(el, {childList: true, characterData: true, subtree: true});"""
        )
        seen = set()
        while p.poll() is None:
            s = _last(browser)
            if s and s["phase"] == "train":
                seen.add((s["run"], s["pace"]))
            time.sleep(0.05)
        runs = browser.execute_script("return window.__runs")
    finally:
        browser.get("about:blank")
        if p.poll() is None:
            p.kill()
        p.wait(60)
        reader.join(5)
    err = p.stderr.read()
    assert p.returncode == 0, err
    assert sum(x.startswith("guidance page: ") for x in lines) == 1, lines
    assert runs == ["— run adaptable-R-s0", "— run adaptable-R-s1"], runs
    assert {r for r, _ in seen} == {"adaptable-R-s0", "adaptable-R-s1"}
    assert {pace for _, pace in seen} == {10}, "the person's pace holds across the experiment's runs"
    assert "warning" not in err


def test_a_guide_port_in_use_or_a_host_not_of_this_machine_is_an_error_not_a_traceback(tmp_path):
    """`--guide-port` another program listens on: exit 9 (in use by another process) with one line naming
    the address and what to do, before the run's directory is made; an address that is not this machine's
    (192.0.2.1: TEST-NET, never assigned) is a bad argument (exit 2)."""
    import socket
    import subprocess
    import sys

    from kbs.errors import BusyError, UsageError
    from rl.guide_server import GuideServer

    other = socket.socket()
    other.bind(("127.0.0.1", 0))
    other.listen()
    port = other.getsockname()[1]
    try:
        with pytest.raises(BusyError, match=f"cannot listen on 127.0.0.1:{port}: the port is in use"):
            GuideServer((5, 5), ["predator_0"], port=port).start()
        argv = [sys.executable, "-m", "kbs", "train", "--guidance", "web", "--guide-port", str(port)]
        argv += ["--name", "busy", "--runs-dir", str(tmp_path), "--grid-size", "5", "--epochs", "1"]
        argv += ["--episodes-per-epoch", "2", "--train-episodes", "1", "--max-steps", "5", "--no-progress"]
        argv += ["--no-tensorboard", "--no-record"]
        out = subprocess.run(argv, capture_output=True, text=True, timeout=180, cwd=tmp_path)
    finally:
        other.close()
    assert out.returncode == 9, out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.startswith(f"error: the guidance page cannot listen on 127.0.0.1:{port}: the port is in use")
    assert "--guide-port" in out.stderr and not (tmp_path / "busy").exists()
    with pytest.raises(UsageError, match="cannot listen on 192.0.2.1:0 .*--guide-host must be an address of this"):
        GuideServer((5, 5), ["predator_0"], host="192.0.2.1").start()


def test_a_resumed_runs_page_numbers_its_people_after_those_of_the_log(browser, tmp_path):
    """A run killed and resumed serves a new page: its first tab is not `person-1` again (the run's
    record would take two sessions' people for one prov:Person), but the next number after the people
    its guidance log names; so is the shared page of an experiment run again."""
    from rl.guidance import next_person
    from rl.train import Trainer

    cfg = _cfg(tmp_path, "again", epochs=2)
    first = Trainer(cfg, log=lambda *a: None)  # the first session: its run directory, then killed
    first.close()  # its page, its files, the run's lock
    log = first.dir / "guidance.jsonl"
    marks = [{"cell": [0, 0], "agent": "person-3", "kind": "on"}]
    log.write_text(
        json.dumps({"episode": 1, "t": 0, "grid": 0, "cells": [[0, 0]], "by": ["person-3"], "marks": marks}) + "\n"
    )
    assert next_person([log, tmp_path / "none.jsonl"]) == 4 and next_person([]) == 1
    again = Trainer(cfg, resume=True, log=lambda *a: None)
    try:
        browser.get(again.guidance.server.url)
        _wait(lambda: "connected as person-4" in browser.find_element("id", "status").text, what="person-4")
    finally:
        browser.get("about:blank")
        again.close()


def test_a_click_while_the_shown_grid_has_ended_and_others_play_on_is_kept_not_lost(browser, tmp_path):
    """Several grids (--parallel-envs): the page shows the first; when its episode ends before the
    others', a click then was consumed at the next step of the others and dropped unlogged (rl.train
    logs only the grids still playing), while its mark went on taking effect in the next episode. Now the
    click waits for the next episode's first step and is logged there. (Seed 4 on 3x3: grid 0 captures
    at step 1 of episode 1, grid 1 plays on.)"""
    from selenium.webdriver.support.ui import Select

    run = Training(_cfg(tmp_path, "ended", grid_size=3, max_steps=30, parallel_envs=2, seed=4, episodes_per_epoch=3))
    browser.get(run.url)
    _connected(browser)
    Select(browser.find_element("id", "ask")).select_by_value("1")  # every step waits for the page
    run.start()
    env, clicked = run.trainer.train_env, None
    while run.thread.is_alive():
        s = _last(browser)
        if not s or not s["asked"]:
            time.sleep(0.02)
            continue
        ended = bool(env.done[0]) and not bool(env.done[1])
        if ended and clicked is None and s["episode"] == 1:
            held = {tuple(p) for p in s["predators"].values()} | {tuple(p) for p in s["prey"].values()}
            clicked = next((r, c) for r in range(3) for c in range(3) if (r, c) not in held)
            acks = browser.execute_script("return window.kbsGuide.acks")
            _cell(browser, *clicked).click()
            _wait(lambda a=acks: browser.execute_script("return window.kbsGuide.acks") > a, what="the click's ack")
        if clicked is not None:
            browser.get("about:blank")  # the rest at full speed
            break
        seq = s["seq"]
        browser.find_element("id", "step").click()
        _wait(lambda q=seq: _last(browser)["seq"] != q or not run.thread.is_alive(), what="the next step")
    run.join()
    assert clicked is not None, "grid 0's episode did not end before grid 1's"
    rows = _rows(run.trainer.dir / "guidance.jsonl")
    marks = [(r["episode"], r["t"], m) for r in rows for m in r.get("marks", [])]
    assert [(e, t, m["cell"], m["agent"], m["kind"]) for e, t, m in marks] == [(3, 0, list(clicked), "person-1", "on")]
    assert marks[0][2]["shown"]["episode"] == 1


def test_bound_to_every_interface_the_page_answers_at_any_of_this_machines_addresses():
    """`--guide-host 0.0.0.0` (or `::`) is for a browser elsewhere, which names the address it reached
    (192.168.1.5:PORT); the Host check took only "0.0.0.0:PORT" and localhost, so every such request
    (127.0.0.1 too) got 403. Any IP address with our port is this server's then (DNS rebinding names a
    host name, still refused); a server bound to one address keeps to it. (Not started: tests never
    listen beyond 127.0.0.1.)"""
    from rl.guide_server import GuideServer

    for wild in ("0.0.0.0", "::"):
        srv = GuideServer((5, 5), ["predator_0"], host=wild, port=8765)
        for ok in ("192.168.1.5:8765", "127.0.0.1:8765", "[fd00::2]:8765", "localhost:8765"):
            assert srv.host_ok(ok), (wild, ok)
        for bad in ("evil.example:8765", "192.168.1.5:9999", "192.168.1.5", "[fd00::2]", "", "1.2.3.4.5:8765"):
            assert not srv.host_ok(bad), (wild, bad)
    one = GuideServer((5, 5), ["predator_0"], host="192.168.1.5", port=8765)
    assert one.host_ok("192.168.1.5:8765") and not one.host_ok("10.0.0.7:8765")
    loop = GuideServer((5, 5), ["predator_0"], port=8765)
    assert loop.host_ok("127.0.0.1:8765") and loop.host_ok("[::1]:8765") and not loop.host_ok("192.168.1.5:8765")
