"""``aamtrack annotate``: the frames it picks, the files it writes, and the page in a real
browser (headless Chromium through selenium; skipped where either is missing)."""

import http.client
import json
import logging
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from aamtrack import shapes as sh
from aamtrack.annotate import MAX_BODY, Annotation, Server, pick_frames, point_names
from aamtrack.cli import main
from aamtrack.landmarks import read_pts

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
#: Where the browser tests save their screenshots (the README's pictures); default: the test's tmp folder.
SHOTS = os.environ.get("AAMTRACK_SCREENSHOTS")


@pytest.fixture
def served(tmp_path, sequence_files):
    """An annotation folder of the synthetic sequence (6 frames, 14 points), served on a free port."""
    ann = Annotation.create(tmp_path / "ann", sequence_files["video"], 6, n_points=14, contour="0-13:closed")
    server = Server(ann, 0)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    thread.start()
    yield ann, server
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("chromium and chromium-driver are not installed (apt install chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opt = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1200,800"):
        opt.add_argument(a)
    opt.binary_location = CHROMIUM
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opt)
    yield driver
    driver.quit()


def wait_for(driver, script, timeout=30.0):
    """Poll a JavaScript expression until it is truthy; returns its value."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = driver.execute_script("return " + script)
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for: {script}")


def open_page(driver, server):
    driver.get(server.url)
    wait_for(driver, "!!(window.annotate && window.annotate.image && window.annotate.frames.length)")


def click_at(driver, x, y, hold_to=None):
    """Click the canvas at image point (x, y); with ``hold_to`` drag from there to that image point."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.ID, "canvas")
    w, h = canvas.size["width"], canvas.size["height"]
    sx, sy = driver.execute_script("return window.annotate.toClient(arguments[0], arguments[1])", float(x), float(y))
    chain = ActionChains(driver).move_to_element_with_offset(canvas, int(round(sx - w / 2)), int(round(sy - h / 2)))
    if hold_to is None:
        chain.click().perform()
        return
    tx, ty = driver.execute_script("return window.annotate.toClient(arguments[0], arguments[1])", *map(float, hold_to))
    chain.click_and_hold().move_by_offset(int(round(tx - sx)), int(round(ty - sy))).release().perform()


def screenshot(driver, tmp_path, name):
    folder = Path(SHOTS) if SHOTS else tmp_path
    folder.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(folder / name))


def wait_saved(driver):
    wait_for(driver, "window.annotate.busy === 0")


def files_under(root):
    return sorted(str(p.relative_to(root)) for p in Path(root).rglob("*"))


# -- without a browser ------------------------------------------------------------------------------------
def test_picked_frames_spread_over_the_video(sequence_files, sequence):
    idx = pick_frames(sequence_files["video"], 6)
    assert len(idx) == 6 and idx == sorted(set(idx)) and idx[0] == 0
    assert max(idx) >= sequence.n_frames - 10  # the end of the video too
    assert min(np.diff(idx)) >= 5  # no two neighbours
    assert point_names(68)[0] == "jaw 1" and point_names(68)[67] == "inner lip 8" and point_names(5)[4] == "point 5"


def test_points_are_saved_at_once_and_the_folder_trains(tmp_path, sequence_files, sequence, caplog):
    ann = Annotation.create(tmp_path / "ann", sequence_files["video"], 4, n_points=14, contour="0-13:closed")
    # a frame with the object mostly hidden is no training frame: drop it (its files move to
    # dropped/), and add another
    hidden = [n for n in ann.frames if sequence.occluded_fraction[ann.frames[n]["index"]] > 0.1]
    for n in hidden:
        ann.drop_frame(n)
        assert (tmp_path / "ann" / "dropped" / f"{n}.png").is_file() and not (tmp_path / "ann" / f"{n}.png").exists()
    for i in (30, 44)[:len(hidden)]:
        ann.add_frame(i)
    names = sorted(ann.frames)
    assert len(names) == 4
    assert [ann.frames[n]["index"] for n in names] == sorted(ann.frames[n]["index"] for n in names)
    truth = {n: sequence.landmarks[ann.frames[n]["index"]] for n in names}
    for n in names[:3]:
        ann.set_points(n, truth[n].tolist())
    # the fourth: partial, with a hole after point 4 -> its .pts holds points 0-3 (1-based on disk)
    for i in (0, 1, 2, 3, 5):
        ann.set_point(names[3], i, truth[names[3]][i].tolist())
    np.testing.assert_allclose(read_pts(tmp_path / "ann" / f"{names[3]}.pts"), truth[names[3]][:4], atol=1e-3)
    first = (tmp_path / "ann" / f"{names[3]}.pts").read_text().splitlines()[3].split()  # 1-based on disk
    assert float(first[0]) == pytest.approx(truth[names[3]][0, 0] + 1, abs=1e-3)
    # a reload (a new session on the folder) has every point, the hole too
    again = Annotation.create(tmp_path / "ann", sequence_files["video"])
    assert again.frames[names[3]]["points"][4] is None
    np.testing.assert_allclose(again.frames[names[3]]["points"][5], truth[names[3]][5], atol=1e-3)
    assert [again.state_of(n) for n in names] == ["complete"] * 3 + ["partial"]
    # `aamtrack train DIR` on the folder as written: the partial frame is left out, with a warning
    assert main(["train", str(tmp_path / "ann"), "-o", str(tmp_path / "m.npz"), "--contour", "0-13:closed"]) == 0
    assert f"{names[3]}.png: 4 of 14 points (an annotation in progress); left out" in caplog.text
    # the proposal for the partial frame from the three complete ones lands near the truth
    prop = ann.propose(names[3])
    err = sh.normalised_error(np.array(prop["points"]), truth[names[3]])
    assert err < 0.05, (err, prop["how"])
    assert prop["start"] in names[:3] and prop["moved_px"] > 0 and prop["fits"]
    # point 1 deleted: the frame has no .pts any more, and train says why it is left out
    ann.set_point(names[3], 0, None)
    assert not (tmp_path / "ann" / f"{names[3]}.pts").exists()
    caplog.clear()
    assert main(["train", str(tmp_path / "ann"), "-o", str(tmp_path / "m2.npz"), "--contour", "0-13:closed"]) == 0
    assert f"{names[3]}: 4 of 14 points placed, but not point 1; left out" in caplog.text


# -- the page in a real browser ---------------------------------------------------------------------------
def test_place_drag_reload_in_the_browser(browser, served, sequence, tmp_path):
    ann, server = served
    open_page(browser, server)
    name = browser.execute_script("return window.annotate.frames[window.annotate.current].name")
    truth = sequence.landmarks[ann.frames[name]["index"]]
    from selenium.webdriver.common.by import By
    assert browser.find_element(By.ID, "point").text == "point 1 / 14"  # not "point 1 / 14: point 1"
    for i, (x, y) in enumerate(truth):  # 14 clicks, in point order
        click_at(browser, x, y)
        if i == 6:
            screenshot(browser, tmp_path, "annotate-partial.png")
    wait_saved(browser)
    pts = read_pts(ann.dir / f"{name}.pts")
    assert pts.shape == (14, 2)
    scale = browser.execute_script("return window.annotate.view.s")
    np.testing.assert_allclose(pts, truth, atol=1.0 / scale + 0.05)  # a click lands on a CSS pixel
    assert browser.execute_script("return window.annotate.frames[0].state") == "complete"
    # a click that misses every point of the complete frame moves none, and says so
    far = np.array([truth[:, 0].max() + 30, truth[:, 1].min() - 20])
    click_at(browser, *far)
    wait_saved(browser)
    np.testing.assert_allclose(read_pts(ann.dir / f"{name}.pts"), pts, atol=1e-3)
    assert "drag a point to move it" in browser.find_element(By.ID, "message").text

    # drag point 3 by (+12, +6) image pixels
    click_at(browser, *pts[3], hold_to=pts[3] + [12, 6])
    wait_saved(browser)
    moved = read_pts(ann.dir / f"{name}.pts")
    np.testing.assert_allclose(moved[3], pts[3] + [12, 6], atol=1.5 / scale + 0.05)
    np.testing.assert_allclose(np.delete(moved, 3, axis=0), np.delete(pts, 3, axis=0), atol=1e-3)

    # undo puts it back (and saves), redo moves it again
    browser.execute_script("document.getElementById('undo').click()")
    wait_saved(browser)
    np.testing.assert_allclose(read_pts(ann.dir / f"{name}.pts")[3], pts[3], atol=1e-3)
    browser.execute_script("document.getElementById('redo').click()")
    wait_saved(browser)
    np.testing.assert_allclose(read_pts(ann.dir / f"{name}.pts")[3], moved[3], atol=1e-3)

    # a reload shows every point again
    browser.refresh()
    wait_for(browser, "!!(window.annotate && window.annotate.image)")
    again = np.array(browser.execute_script(f"return window.annotate.frames.find(f => f.name === '{name}').points"))
    np.testing.assert_allclose(again, moved, atol=1e-3)
    states = browser.execute_script("return [...document.querySelectorAll('#frames li')].map(li => li.dataset.state)")
    assert states[0] == "complete" and states[1:] == ["empty"] * 5


def test_a_proposal_on_a_fourth_frame(browser, served, sequence, tmp_path, monkeypatch):
    ann, server = served
    slow = ann.propose  # a proposal that takes 3 s more, so that a click surely comes while it is made
    monkeypatch.setattr(ann, "propose", lambda name: (time.sleep(3.0), slow(name))[1])
    for n in [n for n in ann.frames if sequence.occluded_fraction[ann.frames[n]["index"]] > 0.1]:
        ann.drop_frame(n)  # the object hidden: no frame to annotate
    names = sorted(ann.frames, key=lambda n: ann.frames[n]["index"])
    open_page(browser, server)
    canvas_top = "return document.getElementById('canvas').getBoundingClientRect().top"
    top = browser.execute_script(canvas_top)
    for k, n in enumerate(names[:3]):  # three frames completed by clicks, the next frame by the arrow key
        assert browser.execute_script("return window.annotate.frames[window.annotate.current].name") == n
        for x, y in sequence.landmarks[ann.frames[n]["index"]]:
            click_at(browser, x, y)
        wait_saved(browser)
        assert ann.state_of(n) == "complete"
        browser.find_element("tag name", "body").send_keys("\ue014")  # ArrowRight
        wait_for(browser, f"window.annotate.current === {k + 1} && !!window.annotate.image")
    assert browser.execute_script("return window.annotate.frames[window.annotate.current].name") == names[3]
    truth = sequence.landmarks[ann.frames[names[3]]["index"]]
    # a click while the automatic suggestion is being made: the suggestion does not replace it
    mine = truth[0] + [3.0, 2.0]
    assert not browser.execute_script("return window.annotate.lastProposal")
    click_at(browser, *mine)
    clicked = browser.execute_script("return window.annotate.frames[window.annotate.current].points[0]")
    assert clicked is not None and not browser.execute_script("return window.annotate.lastProposal")
    prop = wait_for(browser, "window.annotate.lastProposal", timeout=120)  # the automatic suggestion
    wait_saved(browser)
    err = sh.normalised_error(np.array(prop["points"]), truth)
    assert err < 0.05, err  # within 5% of the object's size
    saved = read_pts(ann.dir / f"{names[3]}.pts")
    np.testing.assert_allclose(saved[0], clicked, atol=1e-3)  # the user's point 1 kept
    assert np.hypot(*(np.array(prop["points"][0]) - clicked)) > 1.0  # (not what the proposal had there)
    np.testing.assert_allclose(saved[1:], np.array(prop["points"])[1:], atol=1e-3)
    msg = browser.execute_script("return document.getElementById('message').textContent")
    assert "moved" in msg and "% of the object's size" in msg and "kept the 1 point you placed meanwhile" in msg
    assert browser.execute_script(canvas_top) == top  # the long message moved nothing
    screenshot(browser, tmp_path, "annotate-proposal.png")


def test_undo_and_redo_put_the_current_point_back(browser, served, sequence):
    """Ctrl+Z after three clicks takes the third point away and makes it the current point again
    (the next click is point 3, not point 4); Ctrl+Y puts both back."""
    from selenium.webdriver.common.keys import Keys
    ann, server = served
    open_page(browser, server)
    name = browser.execute_script("return window.annotate.frames[window.annotate.current].name")
    truth = sequence.landmarks[ann.frames[name]["index"]]
    for x, y in truth[:3]:
        click_at(browser, x, y)
    wait_saved(browser)
    state = "return [window.annotate.point, window.annotate.frames[window.annotate.current].points[2]]"
    assert browser.execute_script(state)[0] == 3
    body = browser.find_element("tag name", "body")
    body.send_keys(Keys.CONTROL, "z")
    wait_saved(browser)
    point, third = browser.execute_script(state)
    assert point == 2 and third is None
    assert browser.find_element("id", "point").text.startswith("point 3 / 14")
    body.send_keys(Keys.CONTROL, "y")
    wait_saved(browser)
    point, third = browser.execute_script(state)
    assert point == 3 and third is not None
    click_at(browser, *truth[3])
    wait_saved(browser)
    assert ann.frames[name]["points"][3] is not None and ann.frames[name]["points"][4] is None


def request(server, method, path, body=None, token=True, host=None, raw=None, headers=None):
    c = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=30)
    h = {"Host": host or f"127.0.0.1:{server.server_address[1]}", "Content-Type": "application/json"}
    if token:
        h["X-Annotate-Token"] = server.token
    h.update(headers or {})
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    c.request(method, path, body=data, headers=h)
    r = c.getresponse()
    out = r.status, r.read()
    c.close()
    return out


def test_malformed_requests_are_refused(served, tmp_path):
    ann, server = served
    name = sorted(ann.frames)[0]
    before = files_under(tmp_path)
    bad = [
        ("GET", "/frames/..%2F..%2Fetc%2Fpasswd.png", None, {}),
        ("GET", "/frames/../annotations.json", None, {}),
        ("POST", "/api/frames/..%2F..%2Fevil/point", {"index": 0, "point": [1, 1]}, {}),
        ("POST", "/api/frames/../../evil/point", {"index": 0, "point": [1, 1]}, {}),
        ("POST", "/api/frames/frame_999999/point", {"index": 0, "point": [1, 1]}, {}),
        ("POST", f"/api/frames/{name}/point", {"index": 0, "point": ["12", 5]}, {}),
        ("POST", f"/api/frames/{name}/point", {"index": 0, "point": ["NaN", 5]}, {}),
        ("POST", f"/api/frames/{name}/point", {"index": 0, "point": [1e9, 5]}, {}),
        ("POST", f"/api/frames/{name}/point", {"index": 14, "point": [1, 1]}, {}),
        ("POST", f"/api/frames/{name}/point", {"index": -1, "point": [1, 1]}, {}),
        ("POST", f"/api/frames/{name}/point", {"index": "3", "point": [1, 1]}, {}),
        ("PUT", f"/api/frames/{name}/points", {"points": [[1, 1]] * 13}, {}),
        ("POST", f"/api/frames/{name}/point", [1, 2], {}),
        ("POST", "/api/frames", {"index": -4}, {}),
        ("POST", f"/api/frames/{name}/propose", {}, {}),  # no complete frames yet
        ("POST", f"/api/frames/{name}/nothing", {}, {}),
    ]
    for method, path, body, kw in bad:
        status, text = request(server, method, path, body, **kw)
        assert 400 <= status < 500, (method, path, status, text)
    assert request(server, "POST", f"/api/frames/{name}/point", raw=b"{not json")[0] == 400
    assert request(server, "POST", f"/api/frames/{name}/point", raw=b"x" * (MAX_BODY + 1))[0] == 413
    assert request(server, "POST", f"/api/frames/{name}/point", {"index": 0, "point": [1, 1]}, token=False)[0] == 403
    assert request(server, "GET", "/api/state", host="evil.example:80")[0] == 403  # DNS rebinding
    assert files_under(tmp_path) == before  # nothing written, inside or outside the folder
    assert all(p is None for p in ann.frames[name]["points"])
    # and a good request still works
    status, text = request(server, "POST", f"/api/frames/{name}/point", {"index": 0, "point": [10.5, 20.25]})
    assert status == 200 and json.loads(text)["points"][0] == [10.5, 20.25]


@pytest.mark.slow
def test_the_command_serves_until_ctrl_c_with_everything_saved(tmp_path, sequence_files):
    import re
    import signal
    import subprocess
    import sys
    import urllib.request

    out = tmp_path / "frames"
    proc = subprocess.Popen([sys.executable, "-m", "aamtrack", "annotate", sequence_files["video"], "-o", str(out),
                             "--points", "14", "--contour", "0-13:closed", "--frames", "3", "--no-browser"],
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        url = re.search(r"http://127\.0\.0\.1:\d+/", line).group(0)
        page = urllib.request.urlopen(url, timeout=30).read().decode()
        token = re.search(r'name="annotate-token" content="([^"]+)"', page).group(1)
        state = json.loads(urllib.request.urlopen(url + "api/state", timeout=30).read())
        name = state["frames"][0]["name"]
        req = urllib.request.Request(url + f"api/frames/{name}/point", method="POST",
                                     data=json.dumps({"index": 0, "point": [40.0, 50.0]}).encode(),
                                     headers={"X-Annotate-Token": token, "Content-Type": "application/json"})
        assert urllib.request.urlopen(req, timeout=30).status == 200
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "0 of 3 frames complete" in err and "aamtrack train" in err
    np.testing.assert_allclose(read_pts(out / f"{name}.pts"), [[40.0, 50.0]])
    assert len(list(out.glob("frame_*.png"))) == 3


def raw_request(server, data: bytes) -> bytes:
    """Send ``data`` as it is on a new connection; the server's reply, whole."""
    import socket
    with socket.create_connection(("127.0.0.1", server.server_address[1]), timeout=30) as s:
        s.sendall(data)
        s.shutdown(socket.SHUT_WR)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


def test_hostile_bodies_get_a_400_and_the_server_goes_on(served, caplog):
    """A coordinate of 400 digits, a frame index of 5000 digits (over Python's limit for int
    parsing), 30,000 nested arrays within the size limit, a Content-Length of non-ASCII digits,
    a write from another origin: each gets its 4xx answer, nothing is written, no traceback."""
    ann, server = served
    name = sorted(ann.frames)[0]
    port = server.server_address[1]
    path = f"/api/frames/{name}/point"
    with caplog.at_level(logging.ERROR):
        assert request(server, "POST", path, {"index": 0, "point": [int("9" * 400), 5]})[0] == 400
        assert request(server, "POST", path, raw=b'{"index": ' + b"9" * 5000 + b', "point": [1, 1]}')[0] == 400
        assert request(server, "POST", path, raw=b"[" * 30000 + b"]" * 30000)[0] == 400
        head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Annotate-Token: {server.token}\r\n"
                "Content-Type: application/json\r\n").encode()
        reply = raw_request(server, head + "Content-Length: ²\r\n\r\n{}".encode())
        assert reply.startswith(b"HTTP/1.1 4"), reply[:80]
        assert request(server, "POST", path, {"index": 0, "point": [1, 1]}, headers={"Origin": "http://evil.example"})[0] == 403
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert all(p is None for p in ann.frames[name]["points"])
    status, _ = request(server, "POST", path, {"index": 0, "point": [2, 3]}, headers={"Origin": f"http://127.0.0.1:{port}"})
    assert status == 200 and ann.frames[name]["points"][0] == [2.0, 3.0]
    request(server, "PUT", f"/api/frames/{name}/points", {"points": [None] * ann.n_points})


def test_the_page_cannot_be_framed_and_takes_a_burst_of_connections(served):
    ann, server = served
    c = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=30)
    c.request("GET", "/", headers={"Host": f"127.0.0.1:{server.server_address[1]}"})
    r = c.getresponse()
    r.read()
    c.close()
    assert r.getheader("X-Frame-Options") == "DENY" and "frame-ancestors 'none'" in r.getheader("Content-Security-Policy")
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(40) as pool:
        codes = list(pool.map(lambda _: request(server, "GET", "/api/state", token=False)[0], range(40)))
    assert codes == [200] * 40


def test_a_client_that_goes_away_is_not_an_error(served, caplog):
    ann, server = served
    with caplog.at_level(logging.DEBUG):
        try:
            raise BrokenPipeError(32, "Broken pipe")
        except BrokenPipeError:
            server.handle_error(None, ("127.0.0.1", 1))
        try:
            raise KeyError("a bug")
        except KeyError:
            server.handle_error(None, ("127.0.0.1", 2))
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "127.0.0.1" in errors[0].getMessage()


def test_a_proposal_that_fails_the_fit_check_places_nothing_and_says_so(browser, served, sequence):
    """On a frame where the object is hidden the provisional fit fails the check: the page places
    no point (they would train the model on the occluder) and says the frame looks occluded."""
    ann, server = served
    for n in list(ann.frames):
        if sequence.occluded_fraction[ann.frames[n]["index"]] > 0.1:
            ann.drop_frame(n)
    names = sorted(ann.frames, key=lambda n: ann.frames[n]["index"])
    for n in names[:3]:
        ann.set_points(n, sequence.landmarks[ann.frames[n]["index"]].tolist())
    hidden = int(np.argmax(sequence.occluded_fraction))
    assert sequence.occluded_fraction[hidden] > 0.9
    added = ann.add_frame(hidden)["name"]
    open_page(browser, server)
    k = browser.execute_script("return window.annotate.frames.findIndex((f) => f.name === arguments[0])", added)
    browser.execute_script("window.openFrame(arguments[0])", k)
    prop = wait_for(browser, "window.annotate.lastProposal", timeout=120)
    assert prop["name"] == added and not prop["fits"]
    msg = browser.execute_script("return document.getElementById('message').textContent")
    assert "looks occluded" in msg and "no point was placed" in msg
    assert browser.execute_script("return window.annotate.frames[window.annotate.current].points.every((p) => p === null)")
    assert ann.state_of(added) == "empty"
