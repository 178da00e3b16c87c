"""``report.html``: kinematic replay against the images the policy saw, the page's content, and the
page in a real headless Chromium (loads from file:// with no console error and no request that
leaves the page, a row per network, sorting, playback, a screenshot that is not blank).

The study here is a small constructed one from real evaluations of the scripted expert (every
episode traced): full insertions, failures (the expert cut off after a few steps), a row with no
success, one with no failure and one whose traces were dropped. The screenshot is kept under
pytest's tmp dir and copied to ``tests/artifacts/report_html.png`` (gitignored).
"""

from __future__ import annotations

import copy
import shutil
import urllib.parse
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from headless_browser import INSTALL_HINT, Browser, find_chromium
from pih.study import playback, report, report_html

ARTIFACTS = Path(__file__).parent / "artifacts"


# ------------------------------------------------------------------ the constructed study
def _merge(*records: dict) -> dict:
    """One record holding the episodes of ``records``, renumbered in order."""
    out = copy.deepcopy(records[0])
    episodes = [e for r in records for e in copy.deepcopy(r["episodes"])]
    out["episodes"] = [dict(e, episode=i) for i, e in enumerate(episodes)]
    return out


def _untraced(record: dict) -> dict:
    out = copy.deepcopy(record)
    for e in out["episodes"]:
        e.pop("trace", None)
    return out


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A study folder with figures and report.html, and what built it."""
    from pih.evaluate import EvalSettings, ExpertSource, evaluate
    from pih.study.questions import answers

    full = evaluate(ExpertSource(), EvalSettings(episodes=3, hole="random", seed=1, batch=3, trace="all"))
    cut = evaluate(ExpertSource(), EvalSettings(episodes=2, hole="random", seed=2, batch=2, max_steps=12, trace="all"))
    assert [e["outcome"] for e in full["episodes"]] == ["full"] * 3
    assert all(e["outcome"] != "full" for e in cut["episodes"])
    evals = report.Evals()
    evals.add("1.1", "random", _merge(full, cut), seed=0)
    evals.add("2.1", "random", _untraced(_merge(full, cut)), seed=0)
    evals.add("1.3", "fixed", cut, seed=0)
    evals.add("expert", "random", full)
    rows = report.build_rows(evals, {"1.1": [0.05]})
    comps = report.comparisons(rows)
    answered = answers(evals.outcomes)
    root = tmp_path_factory.mktemp("study")
    report.figure_success(rows, root / "figures" / "success_by_controller.png")
    settings = {"preset": "constructed", "episodes": 5, "seeds": 1}
    timing = report_html.write_study_page(root, "Table 2 beside ours (constructed study)", rows, comps, answered,
                                          evals, report.default_notes(5, 1), settings)
    return {"root": root, "page": root / "report.html", "rows": rows, "answers": answered, "timing": timing,
            "evals": evals}


# ------------------------------------------------------------------ replay
def test_replayed_wrist_frames_are_the_images_the_policy_saw() -> None:
    """The env's own observations against frames replayed from the traced tip (rounded to 1e-4 mm
    as the trace stores it): equal but for a few edge pixels."""
    from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
    from pih.expert import ExpertConfig, ScriptedExpert

    config = EnvConfig()
    env = PegInHoleEnv(config)
    try:
        obs, info = env.reset(seed=7, options={"hole": "random"})
        expert = ScriptedExpert(ExpertConfig(), config.max_step)
        expert.reset(obs, info["hole_position"])
        images, tips = [obs["image"]], [np.round(env.tip() * 1000.0, 4)]
        for _ in range(40):
            obs, _, terminated, truncated, info = env.step(expert.act(obs)[0])
            images.append(obs["image"])
            tips.append(np.round(env.tip() * 1000.0, 4))
            if terminated or truncated:
                break
    finally:
        env.close()
    with playback.Replayer(config) as replayer:
        wrist, outside = replayer.render(info["hole_position"][:2], np.array(tips) / 1000.0)
    assert wrist.shape == (len(images), 60, 60, 3) and outside.shape == (len(images), 120, 160, 3)
    differing = (np.abs(wrist.astype(int) - np.stack(images)).max(axis=-1) > 0).sum(axis=(1, 2))
    assert differing.max() <= 12 and differing.mean() < 3, differing  # of 3600 pixels
    moved = np.abs(outside[0].astype(int) - outside[-1]).max(axis=-1) > 30
    assert moved.sum() > 100, "the outside view does not show the peg moving"


def test_a_replay_redraws_the_episodes_tilt_and_randomised_look() -> None:
    """Under ``real`` (tilt drawn per episode, randomised look, the arm) a replay given the
    episode's reset seed shows the peg at the episode's tilt and the scene it saw (frames equal
    but for the per-frame pixel noise, drawn afresh); without the seed it is another look."""
    from pih.envs.conditions import env_config_for
    from pih.envs.peg_in_hole import PegInHoleEnv
    from pih.expert import ExpertConfig, ScriptedExpert
    from pih.sim.scene import NAMES, tilt_quat

    config = env_config_for("real")
    env = PegInHoleEnv(config)
    try:
        obs, info = env.reset(seed=11, options={"hole": "random"})
        tilt = env.peg_tilt
        expert = ScriptedExpert(ExpertConfig(), config.max_step)
        expert.reset(obs, info["hole_position"])
        images, tips = [obs["image"]], [env.tip()]
        for _ in range(8):
            obs, *_ = env.step(expert.act(obs)[0])
            images.append(obs["image"])
            tips.append(env.tip())
    finally:
        env.close()
    assert tilt[0] > 0
    with playback.Replayer(config) as replayer:
        wrist, _ = replayer.render(info["hole_position"][:2], np.array(tips), seed=11)
        peg = replayer.model.body(NAMES.peg_body).id
        np.testing.assert_allclose(replayer.model.body_quat[peg], tilt_quat(*tilt), atol=1e-12)
        same = np.abs(wrist.astype(float) - np.stack(images)).mean()
        other, _ = replayer.render(info["hole_position"][:2], np.array(tips), seed=12)
        different = np.abs(other.astype(float) - np.stack(images)).mean()
    assert same < 4.0 and different > 3 * max(same, 1.0), (same, different)


def test_frame_rows_subsample_evenly_and_keep_the_ends() -> None:
    assert playback.frame_rows(5, 40) == [0, 1, 2, 3, 4]
    for n in (41, 97, 151):
        rows = playback.frame_rows(n, 40)
        assert len(rows) == 40 and rows[0] == 0 and rows[-1] == n - 1 and rows == sorted(set(rows))
        assert max(np.diff(rows)) - min(np.diff(rows)) <= 1


def _episode(i: int, outcome: str, contact: list[int], stop: bool = False) -> dict:
    n = len(contact)
    trace = {"contact": contact, "depth": [0.0] * n, "lateral_error": [1.0] * n, "contact_force": [0.0] * n,
             "tip": [[0.0, 0.0, 20.0]] * n, "setpoint": [[0.0, 0.0, 20.0]] * n}
    return {"episode": i, "outcome": outcome, "protective_stop": stop, "trace": trace}


def test_the_failure_shown_is_the_first_of_the_most_frequent_class() -> None:
    stalled = _episode(0, "no_contact", [0, 0, 0])
    landings = [_episode(i, "force_abort", [0, 1, 1], stop=True) for i in (1, 2)]
    success = _episode(3, "full", [0, 1, 1])
    s, f, s_note, f_note = playback.choose([{"episodes": [stalled, *landings, success]}], [0])
    assert f[2]["episode"] == 1 and s[2]["episode"] == 3 and s_note == f_note == ""
    s, f, s_note, f_note = playback.choose([{"episodes": [stalled]}, {"episodes": [success]}], [1, 0])
    assert s[0] == 0 and f[0] == 1  # training seed 0 first
    s, f, s_note, f_note = playback.choose([{"episodes": [dict(success, trace=None), stalled]}], [0])
    assert s is None and s_note == "1 full insertion(s), none traced"
    s, f, s_note, f_note = playback.choose([{"episodes": [success]}], [0])
    assert f is None and f_note == "no failure in 1 episodes"


def test_a_record_that_cannot_be_replayed_costs_its_row_the_clip_only(study) -> None:
    """An env config of another code version (a key this one does not know)."""
    record = copy.deepcopy(study["evals"].get("1.1", "random")[0])
    record["env_config"]["scene"]["bogus"] = 1
    evals = report.Evals()
    evals.add("1.1", "random", record, seed=0)
    [(row_id, clips)] = list(playback.row_clips(report.build_rows(evals), evals))
    assert row_id == "1.1" and clips.success is None and clips.failure is None
    assert clips.success_note.startswith("episode 0 cannot be replayed (PihError: invalid env config: unknown scene")
    assert clips.failure_note.startswith("episode 3 cannot be replayed (PihError:")


# ------------------------------------------------------------------ the page, statically
class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag: str, attrs: list) -> None:
        self.tags.append(tag)
        for name, value in attrs:
            if name in ("src", "href", "srcset", "poster", "action", "data") and value is not None:
                self.refs.append(value)
            if name == "style" and value and "url(" in value:
                self.refs += [part.split(")", 1)[0] for part in value.split("url(")[1:]]


def test_the_page_is_self_contained_and_says_what_it_cannot_play(study) -> None:
    text = study["page"].read_text()
    links = _Links()
    links.feed(text)
    assert links.refs and all(r.startswith(("data:", "#")) for r in links.refs), \
        [r[:60] for r in links.refs if not r.startswith(("data:", "#"))]
    assert "http://" not in text and "https://" not in text and "<link rel=\"stylesheet\"" not in text
    assert links.tags.count("figure") >= 3  # a figure and two players
    clips = {rid: rc for rid, rc in playback.row_clips(study["rows"], study["evals"])}
    players = sum((rc.success is not None) + (rc.failure is not None) for rc in clips.values())
    assert text.count('<figure class="player') == players == 4  # 1.1 both, 1.3 a failure, the expert a success
    assert "none to play back: no full insertion in 2 episodes" in text  # 1.3
    assert "none to play back: no failure in 3 episodes" in text  # expert
    assert "none to play back: 3 full insertion(s), none traced" in text  # 2.1
    assert "none to play back: 2 failure(s), none traced" in text
    assert 0 < study["timing"]["playback_s"] <= study["timing"]["total_s"]  # what the study records; speed: make bench


def test_without_opengl_the_page_says_why_there_is_no_playback(study, monkeypatch, tmp_path: Path) -> None:
    from pih.errors import RenderingUnavailable

    def unavailable(*args, **kwargs):
        raise RenderingUnavailable("no working OpenGL backend: test")

    monkeypatch.setattr(playback.Replayer, "__init__", unavailable)
    report_html.write_study_page(tmp_path, "t", study["rows"], (), (), study["evals"])
    text = (tmp_path / "report.html").read_text()
    assert "No playback: no working OpenGL backend: test." in text and 'class="player' not in text


# ------------------------------------------------------------------ the page in a browser
@pytest.fixture(scope="module")
def chromium() -> str:
    exe = find_chromium()
    if exe is None:
        pytest.fail(INSTALL_HINT)
    return exe


def _url(path: Path) -> str:
    return "file://" + urllib.parse.quote(str(path.resolve()))


def _column(browser: Browser, table: str, col: int) -> list[str]:
    return browser.evaluate(f"[...document.querySelectorAll('#{table} tbody tr')].map(r => r.cells[{col}].textContent)")


def _click_header(browser: Browser, table: str, col: int) -> None:
    browser.evaluate(f"document.querySelectorAll('#{table} thead th')[{col}].click()")


def test_the_page_in_headless_chromium(study, chromium: str, tmp_path: Path) -> None:
    page, rows = study["page"], study["rows"]
    with Browser(chromium, 1280, 800) as browser:
        browser.load(_url(page))
        # every image decodes, each strip holds its frames side by side
        strips = browser.evaluate("""Promise.all([...document.querySelectorAll('figure.player .view')].map(v => {
            const img = new Image(); img.src = getComputedStyle(v).backgroundImage.slice(5, -2);
            return img.decode().then(() => [img.naturalWidth, img.naturalHeight,
                Number(v.closest('figure').dataset.n), v.classList.contains('wrist')]); }))""")
        assert len(strips) == 8  # 4 players x 2 views
        for width, height, frames, wrist in strips:
            assert (width, height) == ((60 * frames, 60) if wrist else (160 * frames, 120))
        assert browser.evaluate("[...document.images].every(i => i.complete && i.naturalWidth > 0)")
        shot = browser.screenshot(tmp_path / "report_html.png")

        # a row per network, in the table's order
        assert _column(browser, "table2", 0) == [r.network_id for r in rows]
        assert browser.evaluate("document.querySelectorAll('#table2 tbody tr').length") == len(rows) == 4

        # sorting by full % (column 5), both ways; the ID column restores the order
        full = sorted(r.ours.percent("full") for r in rows)
        _click_header(browser, "table2", 5)
        assert [float(x) for x in _column(browser, "table2", 5)] == full
        _click_header(browser, "table2", 5)
        assert [float(x) for x in _column(browser, "table2", 5)] == full[::-1]
        _click_header(browser, "table2", 0)
        assert _column(browser, "table2", 0) == [r.network_id for r in rows]
        if study["answers"]:
            _click_header(browser, "answers", 7)
            effects = [float(x) for x in _column(browser, "answers", 7)]
            assert effects == sorted(effects)

        # playback: play advances, the scrubber moves the views and the F/T cursor
        player = "document.querySelector('figure.player')"
        assert browser.evaluate(f"{player}.dataset.frame") == "0"
        browser.evaluate(f"{player}.querySelector('button.play').click()")
        # the button's accessible name follows what it does (a screen reader said "play" while it paused)
        assert browser.evaluate(f"{player}.querySelector('button.play').getAttribute('aria-label')") == "pause"
        browser.evaluate("new Promise(r => setTimeout(r, 700))")
        assert int(browser.evaluate(f"{player}.dataset.frame")) > 0
        state = browser.evaluate(f"""(() => {{ const p = {player}, r = p.querySelector('input[type=range]');
            r.value = r.max; r.dispatchEvent(new Event('input'));
            const s = p.querySelector('svg.chart'), c = s.querySelector('.cursor');
            const v = p.querySelector('.view.outside');
            return [Number(p.dataset.frame), Number(r.max), v.style.backgroundPosition, Number(v.dataset.w),
                    Number(c.getAttribute('x1')), Number(s.dataset.x0), Number(s.dataset.sx),
                    Number(p.dataset.steps.split(' ').pop()), p.querySelector('output').textContent,
                    p.querySelector('button.play').textContent]; }})()""")
        frame, last, position, w, cursor, x0, sx, step, label, button = state
        assert frame == last and position == f"{-last * w}px 0px"
        assert cursor == pytest.approx(x0 + step * sx, abs=0.01) and cursor > x0
        assert label.startswith(f"step {step} / ") and "play" in button  # the scrubber paused it
        assert browser.evaluate(f"{player}.querySelector('button.play').getAttribute('aria-label')") == "play"

        problems, urls = browser.problems(), browser.requested_urls()
    assert problems == [], problems
    assert urls and all(u == _url(page) or u.startswith("data:") for u in urls), [u[:80] for u in urls]

    # the screenshot: 1280 x 800 and not blank
    from matplotlib.image import imread

    image = np.round(imread(shot)[..., :3] * 255).astype(np.uint8)
    assert image.shape == (800, 1280, 3)
    colours = np.unique(image.reshape(-1, 3).astype(np.int64) @ np.array([1 << 16, 1 << 8, 1]))
    assert image.std() > 20 and len(colours) > 200 and (image.min(axis=-1) < 100).mean() > 0.01
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copyfile(shot, ARTIFACTS / "report_html.png")


TEXT_COLUMNS = {"table2": ("Model", "Goal indep.", "Hole", "Played back"),
                "answers": ("Question", "Scope", "Comparison (a vs b)", "Claim"),
                "pooled": ("Question", "Group", "Networks")}


def test_a_click_sorts_text_columns_and_the_outcome_column_too(study, chromium: str) -> None:
    """A text column sorts by its text (case-blind, both ways, blanks last, ties keep their order) and
    "Ours p / t / fa / nc %" by its percentages in order: a header click used to show its arrow and
    leave these columns' rows where they were."""
    def sort_key(texts: list[str], reverse: bool) -> list[str]:
        filled = sorted((t for t in texts if t), key=str.lower, reverse=reverse)
        return filled + [t for t in texts if not t]

    checked = 0
    with Browser(chromium) as browser:
        browser.load(_url(study["page"]))
        for table, names in TEXT_COLUMNS.items():
            if not browser.evaluate(f"document.getElementById('{table}') !== null"):
                continue
            header = browser.evaluate(f"[...document.querySelectorAll('#{table} thead th')].map(h => h.textContent)")
            for name in names:
                col = header.index(name)
                texts = _column(browser, table, col)
                _click_header(browser, table, col)
                ascending = _column(browser, table, col)
                assert ascending == sort_key(texts, False), (table, name)
                _click_header(browser, table, col)
                assert _column(browser, table, col) == sort_key(ascending, True), (table, name)
                checked += len(set(texts)) > 1
        header_t2 = browser.evaluate("[...document.querySelectorAll('#table2 thead th')].map(h => h.textContent)")
        col = header_t2.index("Ours p / t / fa / nc %")
        _click_header(browser, "table2", col)
        outcomes = [[int(x) for x in t.split(" / ")] for t in _column(browser, "table2", col)]
        assert outcomes == sorted(outcomes) and len(set(map(tuple, outcomes))) > 1, outcomes
        assert browser.problems() == []
    assert checked >= 6  # columns whose rows differ, so that their order is a real check


def test_a_header_sorts_from_the_keyboard_and_says_how(study, chromium: str) -> None:
    """Each header takes the keyboard focus; Enter on it sorts as a click does, and the header's
    aria-sort says the direction (a screen reader's only cue), cleared on the other headers."""
    with Browser(chromium) as browser:
        browser.load(_url(study["page"]))
        assert browser.evaluate("[...document.querySelectorAll('table.sortable thead th')]"
                                ".every(h => h.tabIndex === 0)")
        header = browser.evaluate("[...document.querySelectorAll('#table2 thead th')].map(h => h.textContent)")
        col = header.index("Model")
        texts = _column(browser, "table2", col)
        press = ("(() => {{ const h = document.querySelectorAll('#table2 thead th')[{col}];"
                 " h.dispatchEvent(new KeyboardEvent('keydown', {{key: 'Enter', bubbles: true}}));"
                 " return h.getAttribute('aria-sort'); }})()")
        assert browser.evaluate(press.format(col=col)) == "ascending"
        assert _column(browser, "table2", col) == sorted(texts, key=str.lower)
        _click_header(browser, "table2", 0)
        sorts = browser.evaluate("[...document.querySelectorAll('#table2 thead th')]"
                                 ".map(h => h.getAttribute('aria-sort'))")
        assert sorts[0] == "ascending" and sorts.count(None) == len(sorts) - 1
        assert browser.problems() == []


def test_a_long_table_keeps_its_header_in_view_while_it_scrolls(study, chromium: str) -> None:
    """A table taller than the window scrolls inside its box, whose header row stays at the box's top:
    with the box only scrolling sideways the header was sticky to nothing and left the screen. Here
    Table 2's rows are repeated until it is three windows tall."""
    with Browser(chromium, 1280, 600) as browser:
        browser.load(_url(study["page"]))
        state = browser.evaluate("""(() => {
            const table = document.getElementById('table2'), body = table.tBodies[0], box = table.closest('.scroll');
            const rows = [...body.rows];
            while (table.offsetHeight < 3 * innerHeight) rows.forEach(r => body.appendChild(r.cloneNode(true)));
            box.scrollIntoView();
            box.scrollTop = box.scrollHeight / 2;
            const th = table.tHead.rows[0].cells[0].getBoundingClientRect(), b = box.getBoundingClientRect();
            return [box.scrollTop, b.height, innerHeight, th.top - b.top, th.bottom]; })()""")
        scrolled, height, window, offset, bottom = state
        assert scrolled > 0 and height <= window, state
        assert abs(offset) < 1 and 0 < bottom <= window, state
        assert browser.problems() == []


def test_a_phone_wide_window_never_scrolls_the_page_sideways(study, chromium: str) -> None:
    """At 375 CSS px (a phone) the page is no wider than the window: the tables scroll inside their
    boxes and a player shrinks to the width (its 392 px made the whole page scroll sideways)."""
    with Browser(chromium, 375, 700) as browser:
        browser.load(_url(study["page"]))
        page, window = browser.evaluate("[document.documentElement.scrollWidth, document.documentElement.clientWidth]")
        assert page <= window <= 375, (page, window)  # clientWidth: the window less its vertical scrollbar
        players = browser.evaluate("[...document.querySelectorAll('figure.player')]"
                                   ".map(p => p.getBoundingClientRect().right)")
        assert players and max(players) <= window, players
        assert browser.problems() == []


def test_the_browser_check_catches_a_broken_page(chromium: str, tmp_path: Path) -> None:
    """The same checks fail on a page with a missing image, a console error and an exception."""
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><head><link rel="icon" href="data:,"></head><body>'
                    '<img src="missing.png"><script>console.error("boom"); null.x;</script></body></html>')
    with Browser(chromium) as browser:
        browser.load(_url(page))
        browser.evaluate("new Promise(r => setTimeout(r, 200))")
        problems, urls = browser.problems(), browser.requested_urls()
    assert any(p.startswith("failed request:") and "missing.png" in p for p in problems), problems
    assert any(p == "console.error: boom" for p in problems), problems
    assert any(p.startswith("exception:") for p in problems), problems
    assert any(u.endswith("/missing.png") for u in urls)


def test_a_page_that_fails_leaves_the_study_its_results(monkeypatch, capsys, tmp_path: Path) -> None:
    """The pipeline writes results.json after the page: a failing page is reported, not raised."""
    from pih.study import pipeline
    from pih.study.presets import resolve

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(report_html, "write_study_page", broken)
    timing = pipeline._write_page(tmp_path, resolve("smoke"), [], [], [], report.Evals(), {})
    assert timing == {"error": "RuntimeError: boom"}
    assert "report.html not written (RuntimeError: boom)" in capsys.readouterr().err


# ------------------------------------------------------------------ the page holds results.json's numbers
class _Tables(HTMLParser):
    """Every ``<table id=...>``'s body rows (cell texts), the answers' interval marks, the figures."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.marks: list[dict[str, dict[str, str]]] = []
        self.figures: list[tuple[str, str]] = []
        self._table: str | None = None
        self._cell: list[str] | None = None
        self._figure: str | None = None

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if tag == "table":
            self._table = a.get("id")
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self.tables[self._table].append([])
        elif tag == "td" and self._table is not None:
            self._cell = []
        elif tag == "svg" and "ci" in a.get("class", "").split():
            self.marks.append({})
        elif tag in ("circle", "line") and self._table == "answers" and self.marks:
            self.marks[-1][a.get("class", "")] = a
        elif tag == "figure" and a.get("id", "").startswith("fig-"):
            self._figure = a["id"].removeprefix("fig-")
        elif tag == "img" and self._figure is not None:
            self.figures.append((self._figure, a["src"]))

    def handle_endtag(self, tag: str) -> None:
        if tag == "table":
            self._table = None
            for name in self.tables:
                self.tables[name] = [r for r in self.tables[name] if r]  # the header row has no <td>
        elif tag == "td" and self._cell is not None:
            self.tables[self._table][-1].append("".join(self._cell).strip())
            self._cell = None
        elif tag == "figure":
            self._figure = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def _parse(text: str) -> _Tables:
    parser = _Tables()
    parser.feed(text)
    return parser


def _constructed_record(counts: dict[str, int], rng: np.random.Generator) -> dict:
    """Episodes with these outcome counts in a shuffled episode order; stops are the protective stop
    (``force_abort``), the first one inside the hole (the paper's partial), the rest on the surface."""
    episodes, stops = [], 0
    for outcome, n in counts.items():
        for _ in range(n):
            g = outcome if outcome != "force_abort" else ("partial" if stops == 0 else "touch")
            stops += outcome == "force_abort"
            episodes.append({"outcome": outcome, "paper_outcome": g, "protective_stop": outcome == "force_abort"})
    order = rng.permutation(len(episodes))
    return {"episodes": [dict(episodes[j], episode=i) for i, j in enumerate(order)], "summary": {}}


def test_the_pages_tables_and_figures_hold_the_results_json_numbers(tmp_path: Path) -> None:
    """Every cell of Table 2, of the paired answers and of the pooled rates on report.html is what
    results.json keeps for it (``rows``, ``answers``, ``comparisons``: the to_dict of the same
    values), and each figure is its own PNG, in page order. A swapped column, a sign or a figure
    shown twice fails it; so does a table that forgets a row's randomised-hole result."""
    import math

    import matplotlib.image as mpimg

    from pih.study.paper_table import TABLE2, paper_row
    from pih.study.questions import answers
    from pih.study.stats import wilson_interval

    rng = np.random.default_rng(5)
    evals, truth = report.Evals(), {}
    for paper in TABLE2:
        full = int(rng.integers(0, 21))
        rest = rng.multinomial(20 - full, [0.2, 0.3, 0.4, 0.1])
        counts = dict(zip(("full", "partial", "touch", "force_abort", "no_contact"), [full, *map(int, rest)]))
        protocol = "random" if paper.goal_independent else "fixed"
        evals.add(paper.network_id, protocol, _constructed_record(counts, rng), seed=0)
        truth[paper.network_id] = counts
        if not paper.goal_independent:
            evals.add(paper.network_id, "random", _constructed_record({"full": 2, "touch": 18}, rng), seed=0)
    rows = report.build_rows(evals)
    comps = report.comparisons(rows)
    answered = answers(evals.outcomes, resamples=200)
    figures = {}
    for name, colour in (("trajectories", 0.2), ("success_by_controller", 0.8), ("an_extra", 0.5)):
        figures[name] = tmp_path / f"{name}.png"
        mpimg.imsave(figures[name], np.full((4, 6, 3), colour))
    report_html.write_page(tmp_path / "report.html", report_html.Page("t", rows, comps, answered, figures))
    page = _parse((tmp_path / "report.html").read_text())
    assert answered and comps and len(page.tables["table2"]) == len(rows) == 21

    # one row by hand: 1.1's counts against the paper's 30 / 0 / 70
    counts, cells = truth["1.1"], page.tables["table2"][0]
    full = 5 * counts["full"]
    assert cells[0] == "1.1" and cells[5] == f"{full:.0f}" and cells[8] == "30" and cells[9] == f"{full - 30:+.0f}"
    stops_on_the_surface = max(0, counts["force_abort"] - 1)  # the first stop is inside the hole
    assert cells[12] == f"{5 * (counts['touch'] + counts['no_contact'] + stops_on_the_surface):.0f}"
    # every row against its results.json record
    for cells, row in zip(page.tables["table2"], rows):
        d = row.to_dict()
        ours, paper, grades = d["ours"], d["paper"], d["ours"]["paper_grades"]["percent"]
        lo, hi = wilson_interval(ours["counts"]["full"], ours["n"])
        assert cells[0] == d["network_id"] and cells[3] == d["protocol"] and cells[4] == str(ours["n"])
        assert cells[5] == f"{ours['percent']['full']:.0f}" and cells[6] == f"[{100 * lo:.0f}, {100 * hi:.0f}]"
        assert cells[8:10] == [str(paper["full"]), f"{ours['percent']['full'] - paper['full']:+.0f}"], d["network_id"]
        assert cells[10:14] == [f"{grades['partial']:.0f}", str(paper["partial"]),
                                f"{grades['touch'] + grades['no_contact']:.0f}", str(paper["touch"])], d["network_id"]
        assert cells[14] == f"{ours['protective_stop']['percent']:.0f}"
        assert cells[15] == " / ".join(f"{ours['percent'][o]:.0f}" for o in ("partial", "touch", "force_abort",
                                                                               "no_contact"))
        rnd = d["random_hole"]
        if rnd is None:
            assert cells[17] == "= protocol"
        else:
            rlo, rhi = rnd["full_ci95"]
            assert cells[17] == f"{rnd['percent']['full']:.0f} [{rlo:.0f}, {rhi:.0f}]" == "10 [3, 30]"

    # the paired answers, and where each interval mark puts its dot and bar (0 in the middle)
    widest = max(max(abs(a.effect.low), abs(a.effect.high)) for a in answered)
    span = min(100, max(10, 10 * math.ceil(widest / 10)))  # the widest bound, rounded up to 10 points
    assert len(page.tables["answers"]) == len(page.marks) == len(answered)
    for cells, mark, a in zip(page.tables["answers"], page.marks, answered):
        d = a.to_dict()
        low, high = d["ci95"]
        assert cells[:4] == [d["question"], d["scope"], d["label"], d["claim"]]
        assert cells[4:9] == [str(d["n"]), f"{d['a_full']:.0f}", f"{d['b_full']:.0f}", f"{d['effect']:+.1f}",
                              f"[{low:+.1f}, {high:+.1f}]"], d["label"]
        assert cells[10:] == [f"{d['a_only']} / {d['b_only']}", f"{d['p_exact']:.2g}", d["verdict"]]
        x = lambda v: 80 + v / span * 76  # noqa: E731  (160 px wide, 4 px margins)
        assert float(mark["dot"]["cx"]) == pytest.approx(x(d["effect"]), abs=0.06)
        assert (float(mark["bar"]["x1"]), float(mark["bar"]["x2"])) == (pytest.approx(x(low), abs=0.06),
                                                                       pytest.approx(x(high), abs=0.06))
    assert any(a.effect.effect > 0 for a in answered) and any(a.effect.effect < 0 for a in answered)

    # the pooled rates beside the paper's mean of rows
    assert len(page.tables["pooled"]) == len(comps)
    for cells, c in zip(page.tables["pooled"], comps):
        ours = c.ours.to_dict()
        expected_n = sum(20 for _ in c.ids)
        assert cells[:4] == [c.question, c.group, ", ".join(c.ids), str(expected_n)] and ours["n"] == expected_n
        assert cells[4] == f"{ours['percent']['full']:.0f}"
        mean = None if c.paper_full is None else sum(paper_row(i).full for i in c.ids) / len(c.ids)
        assert cells[6] == ("" if mean is None else f"{mean:.0f}"), c.group

    # the figures: known ones in FIGURES order, then the others; each its own file's bytes
    assert [name for name, _ in page.figures] == ["success_by_controller", "trajectories", "an_extra"]
    for name, src in page.figures:
        assert src == report_html.data_uri(figures[name].read_bytes(), "image/png"), name


def test_the_studys_figures_are_on_its_page(study) -> None:
    """write_study_page puts every PNG of the study's ``figures/`` on the page, byte for byte."""
    page = _parse(study["page"].read_text())
    pngs = sorted((study["root"] / "figures").glob("*.png"))
    assert [p.stem for p in pngs] == ["success_by_controller"]
    assert page.figures == [(p.stem, report_html.data_uri(p.read_bytes(), "image/png")) for p in pngs]


def _clip(rows: list[int], steps: int) -> playback.Clip:
    frames = np.zeros((len(rows), 4, 4, 3), dtype=np.uint8)
    jpeg = playback.strip_jpeg(frames)
    return playback.Clip("1.1", "success", 0, 0, "full", "full", steps, tuple(rows), jpeg, 4, jpeg, (4, 4))


def test_a_player_shows_the_trace_rows_and_never_a_frame_shorter_than_its_minimum() -> None:
    """A short episode (every step a frame, 50 ms a step) plays at 100 ms a frame (half speed), a
    long one subsampled to 40 frames at the real time of the rows between them; the cursor's
    steps are the trace rows the frames show."""
    short = _clip(list(range(6)), 5)
    rows = playback.frame_rows(151, 40)
    long = _clip(rows, 150)
    for clip, dt in ((short, report_html.MIN_FRAME_MS), (long, round(1000 * 0.05 * 150 / 39))):
        html = report_html.player(clip)
        assert f'data-dt="{dt}"' in html and f'data-n="{len(clip.rows)}"' in html
        assert f'data-steps="{" ".join(map(str, clip.rows))}"' in html
    assert report_html.MIN_FRAME_MS == 100 and "0.5x real time" in report_html.player(short)


class _RecordingReplayer:
    """Stands in for :class:`playback.Replayer`: records what :func:`playback.replay` asks it to draw."""

    wrist_size, outside_size, step_seconds = (4, 4), (4, 4), 0.05

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def render(self, hole_xy, tips, seed=None):
        self.calls.append((tuple(hole_xy), np.array(tips), seed))
        return np.zeros((len(tips), 4, 4, 3), np.uint8), np.zeros((len(tips), 4, 4, 3), np.uint8)


def test_replay_draws_the_traced_tip_of_the_episode_with_its_reset_seed() -> None:
    """A clip draws the peg where the trace says its tip was (mm in the trace, m to the scene; not the
    servo's setpoint), over the episode's hole, with the episode's reset seed so that its tilt and
    look are redrawn (dropping the seed or reading ``setpoint`` passed every other test)."""
    n = 97
    tip = np.column_stack([np.linspace(1.0, 2.0, n), np.linspace(-3.0, 3.0, n), np.linspace(20.0, 5.0, n)])
    trace = {"tip": tip.tolist(), "setpoint": (tip + 0.5).tolist(), "contact": [0] * n, "ft": [[0.0] * 6] * n,
             "depth": [0.0] * n, "lateral_error": [0.1] * n, "contact_force": [0.0] * n}
    episode = {"episode": 3, "seed": 12345, "outcome": "no_contact", "steps": n - 1,
               "hole_position": [0.01, -0.02, 0.0], "trace": trace}
    replayer = _RecordingReplayer()
    clip = playback.replay(replayer, "1.1", "failure", (2, 0, episode))
    [(hole, tips, seed)] = replayer.calls
    rows = playback.frame_rows(n, playback.MAX_FRAMES)
    assert hole == (0.01, -0.02) and seed == 12345
    np.testing.assert_array_equal(tips, tip[rows] / 1000.0)
    assert clip.rows == tuple(rows) and (clip.seed, clip.episode, clip.steps) == (2, 3, n - 1)
    assert clip.mode == "stalled" and set(clip.trace) == set(playback.TRACE_KEYS)
