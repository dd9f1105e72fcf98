"""``aamtrack batch`` on a real Dask LocalCluster of worker processes, with real video files."""

import csv
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from aamtrack.batch import (BatchSettings, Job, PROGRESS_TOPIC, exit_status, jobs_from_videos,  # noqa: E402
                            local_cluster, read_manifest, track_many)
from aamtrack.cli import main  # noqa: E402
from aamtrack.errors import InputError  # noqa: E402
from aamtrack.landmarks import write_pts  # noqa: E402

PARTICLES = 100


def write_clip(path, sequence, start, n):
    """Frames ``start .. start + n - 1`` of the synthetic sequence as an MJPG video, and the
    first frame's true landmarks beside it as ``<stem>.pts``; past its last frame the sequence
    plays backwards, then forwards again (the motion stays continuous)."""
    h, w = sequence.frames.shape[1:3]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (w, h))
    L = len(sequence.frames)
    order = [i % (2 * L - 2) for i in range(start, start + n)]
    for f in (sequence.frames[i if i < L else 2 * L - 2 - i] for i in order):
        g = np.clip(f, 0, 255).astype(np.uint8)
        out.write(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR) if g.ndim == 2 else g)
    out.release()
    write_pts(path.with_suffix(".pts"), sequence.landmarks[start])
    return path


@pytest.fixture
def clips(tmp_path, sequence, model_file):
    """Three short good clips, one corrupt file, and a manifest of the four (aam-pf, per-row seeds)."""
    d = tmp_path / "clips"
    d.mkdir()
    for k, start in enumerate((0, 30, 50)):
        write_clip(d / f"clip{k}.avi", sequence, start, 14)
    (d / "broken.avi").write_bytes(np.random.default_rng(0).bytes(4000))
    write_pts(d / "broken.pts", sequence.landmarks[0])
    rows = [f"clip{k}.avi,clip{k}.pts,{model_file},aam-pf,{PARTICLES},{k}" for k in range(3)]
    rows.append(f"broken.avi,broken.pts,{model_file},,,")
    (d / "manifest.csv").write_text("video,init,model,tracker,particles,seed\n" + "\n".join(rows) + "\n")
    return d


def summary(outdir):
    with open(outdir / "summary.csv") as fh:
        return {os.path.basename(r["video"]): r for r in csv.DictReader(fh)}


def track_reference(clip, model_file, out, seed, particles=PARTICLES):
    rc = main(["track", str(clip), "-m", str(model_file), "--init", str(clip.with_suffix(".pts")), "--tracker", "aam-pf",
               "--particles", str(particles), "--seed", str(seed), "-o", str(out), "-q"])
    assert rc == 0
    return out.read_bytes()


@pytest.mark.slow
def test_two_workers_four_videos_one_corrupt_then_a_rerun_that_does_no_work(clips, model_file, tmp_path, capsys,
                                                                            monkeypatch):
    out = tmp_path / "out"
    rc = main(["batch", str(clips / "manifest.csv"), "-o", str(out), "--workers", "2", "-q"])
    assert rc == 2  # a video failed on bad input
    s = summary(out)
    assert [s[f"clip{k}.avi"]["status"] for k in range(3)] == ["done"] * 3
    assert s["broken.avi"]["status"] == "failed" and "not a video" in s["broken.avi"]["error"]
    assert {int(s[f"clip{k}.avi"]["frames"]) for k in range(3)} == {14}
    assert [s[f"clip{k}.avi"]["output"] for k in range(3)] == [str((out / f"clip{k}.csv").absolute()) for k in range(3)]
    assert len({s[f"clip{k}.avi"]["worker"] for k in range(3)} | {s["broken.avi"]["worker"]}) == 2  # both worked
    report = (out / "report.md").read_text()
    assert "3 done, 1 failed of 4 videos" in report and "broken.avi | failed |" in report
    # each CSV byte-identical to `aamtrack track` with the same seed
    for k in range(3):
        ref = track_reference(clips / f"clip{k}.avi", model_file, tmp_path / f"ref{k}.csv", seed=k)
        assert (out / f"clip{k}.csv").read_bytes() == ref
    assert not list(out.glob(".*part*"))

    # a rerun: the done videos are skipped (not rewritten), the broken one is tried and fails again
    mtimes = {k: (out / f"clip{k}.csv").stat().st_mtime_ns for k in range(3)}
    monkeypatch.chdir(tmp_path)  # the output folder given relative: the summary's paths are absolute still
    assert main(["batch", str(clips / "manifest.csv"), "-o", "out", "--workers", "2"]) == 2
    s = summary(out)
    assert [s[f"clip{k}.avi"]["status"] for k in range(3)] == ["skipped"] * 3
    assert [int(s[f"clip{k}.avi"]["frames"]) for k in range(3)] == [14] * 3  # read back from the CSVs
    assert [s[f"clip{k}.avi"]["output"] for k in range(3)] == [str((out / f"clip{k}.csv").absolute()) for k in range(3)]
    assert {k: (out / f"clip{k}.csv").stat().st_mtime_ns for k in range(3)} == mtimes
    # without the broken row there is nothing to do: no cluster is started, exit 0
    good = clips / "good.csv"
    good.write_text("\n".join((clips / "manifest.csv").read_text().splitlines()[:4]) + "\n")
    capsys.readouterr()
    assert main(["batch", str(good), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "3 of 3 videos already done" in err and "local cluster" not in err
    # an input newer than its output is tracked again
    os.utime(clips / "clip1.pts")
    assert main(["batch", str(good), "-o", str(out), "-q"]) == 0
    s = summary(out)
    assert [s[f"clip{k}.avi"]["status"] for k in range(3)] == ["skipped", "done", "skipped"]


def test_manifest_and_shorthand_inputs(clips, model_file, tmp_path):
    jobs = read_manifest(clips / "manifest.csv")
    assert [j.video for j in jobs] == [clips / f"clip{k}.avi" for k in range(3)] + [clips / "broken.avi"]
    # a row that names no tracker gets the default one
    assert [(j.tracker, j.particles, j.seed) for j in jobs] == [("aam-pf", PARTICLES, k) for k in range(3)] + [("aam-pf", None, None)]
    assert jobs[0].init == clips / "clip0.pts" and jobs[0].model == model_file
    short = jobs_from_videos([clips / "clip0.avi", clips / "clip1.avi"], model_file, clips, "ac")
    assert [j.init for j in short] == [clips / "clip0.pts", clips / "clip1.pts"] and short[0].tracker == "ac"
    assert jobs_from_videos([clips / "clip0.avi"], model_file, "auto")[0].init == "auto"
    # two videos of one stem in two folders get their folder's name; one video twice is refused
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    named = jobs_from_videos([tmp_path / "a" / "x.avi", tmp_path / "b" / "x.avi"], model_file, "auto")
    assert [j.name for j in named] == ["a_x", "b_x"]
    with pytest.raises(InputError, match="listed 2 times"):
        jobs_from_videos([clips / "clip0.avi", clips / "clip0.avi"], model_file, clips)

    bad = {
        "video,model\nx.avi,m.npz\n": "no column init",
        "video,init,model,colour\nx.avi,x.pts,m.npz,red\n": "unknown manifest column",
        "video,init,model\n": "lists no video",
        "video,init,model,tracker\nx.avi,x.pts,m.npz,kalman\n": "line 2: unknown tracker 'kalman'",
        "video,init,model,particles\nx.avi,x.pts,m.npz,many\n": "line 2: particles 'many' is not a whole number",
        "video,init,model,seed\nx.avi,x.pts,m.npz,-1\n": "seed -1 must be at least 0",
        "video,init,model\nx.avi,,m.npz\n": "line 2: empty init",
        "video,init,model\nx.avi,x.pts,m.npz,aam-pf,500\n": "line 2: 2 more cell",
        "video,init,model\nx\x00.avi,x.pts,m.npz\n": "line 2: video holds a NUL byte",
    }
    for text, message in bad.items():
        m = tmp_path / "bad.csv"
        m.write_text(text)
        with pytest.raises(InputError, match=message):
            read_manifest(m)
    with pytest.raises(InputError, match="no such manifest"):
        read_manifest(tmp_path / "missing.csv")


def test_command_line_errors(clips, model_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["batch", str(clips / "clip0.avi"), str(clips / "clip1.avi"), "-o", str(out)]) == 2
    assert "without -m MODEL" in capsys.readouterr().err
    assert main(["batch", str(clips / "clip0.avi"), "-m", str(model_file), "-o", str(out)]) == 2
    assert "--init-dir" in capsys.readouterr().err
    assert main(["batch", str(clips / "clip0.avi"), "-m", str(model_file), "--init-dir", str(tmp_path / "nope"), "-o", str(out)]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["batch", str(clips / "manifest.csv"), "-o", str(tmp_path / "file")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert not out.exists()


def test_exit_status():
    done, skipped = {"status": "done"}, {"status": "skipped"}
    bad = {"status": "failed", "bad_input": True}
    ours = {"status": "failed", "bad_input": False}
    assert exit_status([done, skipped]) == 0
    assert exit_status([done, bad, ours]) == 2
    assert exit_status([done, ours]) == 1
    assert exit_status([done, {"status": "cancelled"}]) == 1


@pytest.mark.slow
def test_a_killed_worker_has_its_video_rerun(sequence, model_file, tmp_path):
    """SIGKILL the worker process that is tracking a video, halfway: the scheduler reruns the
    task (on the restarted or the other worker) and the video is done, its CSV the same as
    ``aamtrack track``'s."""
    # long enough that the worker is still tracking when the progress event arrives and the
    # kill follows (at 100-300 frames per second 60 frames were done before the client's
    # subscription took effect)
    n_frames = 690
    clip = write_clip(tmp_path / "long.avi", sequence, 0, n_frames)
    job = Job(clip, clip.with_suffix(".pts"), model_file, "aam-pf", 300, 4)
    out = tmp_path / "out"
    cluster, how = local_cluster(2)
    assert "2 worker processes x 1 PoCL thread" in how or os.cpu_count() != 2
    started = threading.Event()
    try:
        with distributed.Client(cluster) as client:
            client.subscribe_topic(PROGRESS_TOPIC, lambda event: started.set() if event[1]["frames"] >= 10 else None)
            (future,) = track_many([job], client, out, BatchSettings())
            assert started.wait(120), "no progress event from the worker"
            busy = [w for w, keys in client.processing().items() if future.key in keys]
            assert len(busy) == 1
            pids = client.run(os.getpid)
            os.kill(pids[busy[0]], signal.SIGKILL)
            row = future.result(timeout=300)
    finally:
        cluster.close()
    assert row["status"] == "done" and row["frames"] == n_frames
    ref = track_reference(clip, model_file, tmp_path / "ref.csv", seed=4, particles=300)
    assert (out / "long.csv").read_bytes() == ref


@pytest.mark.slow
def test_ctrl_c_cancels_the_rest_and_keeps_what_is_finished(sequence, model_file, tmp_path):
    """SIGINT to the whole process group, as a terminal's Ctrl-C sends it: exit 130, the finished
    videos' CSVs complete and kept, the others cancelled and not left half-written under
    their names; summary.csv says which is which."""
    d = tmp_path / "clips"
    d.mkdir()
    clips = [write_clip(d / f"c{k}.avi", sequence, 0, 12 if k == 0 else 80) for k in range(4)]
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "aamtrack", "batch", *map(str, clips), "-m", str(model_file), "--init-dir", str(d),
           "--tracker", "aam-pf", "--particles", "500", "--workers", "1", "-o", str(out), "-q"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "c0.csv").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the first video did not finish"
            time.sleep(0.1)
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    s = summary(out)
    assert s["c0.avi"]["status"] == "done"
    assert len((out / "c0.csv").read_text().splitlines()) == 13  # header + 12 frames
    said = {k: (r["status"], r["error"]) for k, r in s.items()}  # the whole rows are cut short in a report
    assert {s[f"c{k}.avi"]["status"] for k in (1, 2, 3)} <= {"cancelled", "done"}, (said, err[-2000:])
    assert "cancelled" in {s[f"c{k}.avi"]["status"] for k in (1, 2, 3)}
    for k in (1, 2, 3):
        if s[f"c{k}.avi"]["status"] == "cancelled":
            assert not (out / f"c{k}.csv").exists()


def _worker_caches():
    from aamtrack import batch

    return len(batch._BACKENDS), len(batch._MODELS), sorted(id(b) for b in batch._BACKENDS.values())


@pytest.mark.slow
def test_a_worker_builds_its_backend_and_loads_its_model_once(clips, model_file, tmp_path):
    jobs = read_manifest(clips / "manifest.csv")[:3]
    cluster, _ = local_cluster(1)
    try:
        with distributed.Client(cluster) as client:
            rows = client.gather(track_many(jobs, client, tmp_path / "out"))
            caches = client.run(_worker_caches)
    finally:
        cluster.close()
    assert [r["status"] for r in rows] == ["done"] * 3
    assert len({r["worker"] for r in rows}) == 1
    (n_backends, n_models, _), = caches.values()
    assert (n_backends, n_models) == (1, 1)  # three videos, one OpenCL context, one model load


def read_only_folder(tmp_path):
    """A folder this process cannot write in: a mode-0500 folder where permissions bind (not as
    root), else a read-only file system's folder; ``None`` where there is neither."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    for cand in (ro, "/proc/self", "/sys/kernel"):
        try:
            (Path(cand) / ".probe").write_text("")
            (Path(cand) / ".probe").unlink()
        except OSError:
            return Path(cand)
    return None


def test_bad_cells_and_outputs_are_refused_before_any_work(clips, model_file, tmp_path, capsys):
    """A NUL byte in a manifest's path is exit 2 through the command line (the other bad cells:
    test_manifest_and_shorthand_inputs); a video called summary does not overwrite the batch's
    summary; an output folder that cannot be written is found before any video is tracked
    (batch and track, exit 2)."""
    (tmp_path / "bad.csv").write_text("video,init,model\nx\x00.avi,x.pts,m.npz\n")
    assert main(["batch", str(tmp_path / "bad.csv"), "-o", str(tmp_path / "o")]) == 2
    assert "NUL byte" in capsys.readouterr().err
    names = [j.name for j in jobs_from_videos([tmp_path / "summary.avi", tmp_path / "Report.avi"], model_file, "auto")]
    assert names == ["summary_video", "Report_video"]
    ro = read_only_folder(tmp_path)
    if ro is None:
        pytest.skip("no folder here that this process cannot write")
    assert main(["batch", str(clips / "clip0.avi"), "-m", str(model_file), "--init-dir", str(clips), "-o", str(ro)]) == 2
    assert "cannot write" in capsys.readouterr().err
    assert main(["track", str(clips / "clip0.avi"), "-m", str(model_file), "--init", str(clips / "clip0.pts"),
                 "-o", str(ro / "clip0.csv")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_a_scheduler_address_that_does_not_answer_is_a_clear_error(clips, model_file, tmp_path, capsys):
    import socket
    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = ["batch", str(clips / "clip0.avi"), "-m", str(model_file), "--init-dir", str(clips), "-o", str(tmp_path / "o")]
    t0 = time.monotonic()
    assert main(base + ["--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    assert time.monotonic() - t0 < 10 and "no scheduler answered" in capsys.readouterr().err
    assert main(base + ["--scheduler", "foo://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err
    assert "not an address" in err and "internal error" not in err


def test_more_workers_than_cores_are_capped_and_the_dashboard_is_local(caplog):
    from aamtrack.batch import cores, local_cluster
    with caplog.at_level("WARNING"):
        cluster, how = local_cluster(1000)
    try:
        assert len(cluster.workers) == cores() and "capped" in how and "--workers 1000" in caplog.text
        assert cluster.scheduler.http_server is None or all(
            s.getsockname()[0] == "127.0.0.1" for s in cluster.scheduler.http_server._sockets.values())
    finally:
        cluster.close()


@pytest.mark.slow
def test_a_video_cut_short_stays_failed_until_it_is_tracked_whole(sequence, model_file, tmp_path):
    """A truncated video's frames read go to <stem>.incomplete.csv, not <stem>.csv: a rerun
    tracks it again and reports it failed again (not skipped); once the video is whole it is
    done and the incomplete file is gone."""
    d = tmp_path / "v"
    d.mkdir()
    clip = d / "cut.avi"
    write_clip(clip, sequence, 0, 20)
    whole = clip.read_bytes()
    clip.write_bytes(whole[:len(whole) // 2])  # the header still says 20 frames
    out = tmp_path / "out"
    argv = ["batch", str(clip), "-m", str(model_file), "--init-dir", str(d), "-o", str(out), "--workers", "1", "-q"]
    for _ in range(2):
        assert main(argv) == 2
        s = summary(out)["cut.avi"]
        assert s["status"] == "failed" and "reading stopped" in s["error"], s
        assert (out / "cut.incomplete.csv").exists() and not (out / "cut.csv").exists()
        assert 0 < int(s["frames"]) < 20
    clip.write_bytes(whole)
    assert main(argv) == 0
    assert summary(out)["cut.avi"]["status"] == "done" and (out / "cut.csv").exists()
    assert not (out / "cut.incomplete.csv").exists()


@pytest.mark.slow
def test_ctrl_c_with_a_scheduler_that_has_no_workers(sequence, model_file, tmp_path):
    """A real scheduler with no worker: the videos wait; Ctrl-C then ends the batch at once with
    exit 130 and a summary that says they were cancelled (no 30 s wait, no internal error)."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sched = subprocess.Popen([str(Path(sys.executable).with_name("dask")), "scheduler", "--host", "127.0.0.1",
                              "--port", str(port), "--dashboard-address", "127.0.0.1:0"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    d = tmp_path / "clips"
    d.mkdir()
    clip = write_clip(d / "c.avi", sequence, 0, 5)
    out = tmp_path / "out"
    try:
        deadline = time.monotonic() + 60
        while True:  # the scheduler up
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and sched.poll() is None, "the scheduler did not start"
                time.sleep(0.2)
        cmd = [sys.executable, "-m", "aamtrack", "batch", str(clip), "-m", str(model_file), "--init-dir", str(d),
               "-o", str(out), "--scheduler", f"tcp://127.0.0.1:{port}"]
        proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = proc.stderr.readline()
        assert "0 workers connected" in line, line
        time.sleep(1.0)
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        for p in (sched, locals().get("proc")):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    assert proc.returncode == 130 and "internal error" not in err, err
    assert took < 15 and summary(out)["c.avi"]["status"] == "cancelled"
