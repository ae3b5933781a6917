"""Tiles on Dask and on a local process pool: equal to one run, resume, retries, worker loss."""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import signal
import stat
import threading
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import hsurf
from hsurf import cli
from hsurf.distributed import WORK_FOLDER, Summary, find_inputs, process_tiles
from hsurf.io import las as las_io
from hsurf.scene import NORMAL_DIMENSIONS, process_las

from conftest import shared_data
from reference import angle_deg

distributed = pytest.importorskip("distributed")
laspy = pytest.importorskip("laspy")

P = 32
EPS32 = 2.0**-23
BUDGET = 64  # MiB per task


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Autzen cut into 4 spatial tiles plus simple.las (which overlaps them), a merged copy of
    the same points and its single-process normals (scene.process_las), and the model."""
    pytest.importorskip("onnx")
    from hsurf.testing import constant_normal_model

    autzen = laspy.read(shared_data("las", "autzen_trim.las"))
    simple = laspy.read(shared_data("las", "simple.las"))
    root = tmp_path_factory.mktemp("distributed")
    model = root / "model.onnx"
    model.write_bytes(constant_normal_model(P))
    tiles = root / "tiles"
    tiles.mkdir()
    x, y = np.asarray(autzen.x), np.asarray(autzen.y)
    mx, my = np.median(x), np.median(y)
    masks = []
    for i, (east, north) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        mask = ((x >= mx) == bool(east)) & ((y >= my) == bool(north))
        tile = laspy.LasData(autzen.header)
        tile.points = autzen.points[mask].copy()
        tile.write(tiles / f"autzen_{i}.las")
        masks.append(mask)
    simple.write(tiles / "simple.las")

    # The merged scene: autzen's points, then simple's (same scales; offsets are 0 in both).
    merged = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    merged.header.scales, merged.header.offsets = autzen.header.scales, autzen.header.offsets
    points = np.concatenate([xyz(autzen), xyz(simple)])
    merged.x, merged.y, merged.z = points[:, 0], points[:, 1], points[:, 2]
    merged.write(root / "merged.las")
    engine = hsurf.Engine(model, threads=1, memory_budget_mb=BUDGET / 4)
    process_las(root / "merged.las", root / "merged_normals.las", engine,
                memory_budget_mb=BUDGET)
    reference = normals_of(laspy.read(root / "merged_normals.las"))
    return SimpleNamespace(root=root, model=model, tiles=tiles, masks=masks, points=points,
                           reference=reference, n_autzen=len(x))


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    """A LocalCluster on 127.0.0.1: 2 worker processes, 1 thread each, scratch in tmp."""
    import dask

    with dask.config.set({"temporary-directory": str(tmp_path_factory.mktemp("dask"))}):
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                           host="127.0.0.1", dashboard_address=None,
                                           silence_logs=logging.CRITICAL)
        with cluster, distributed.Client(cluster) as c:
            yield c


def xyz(las) -> np.ndarray:
    return np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)


def normals_of(las) -> np.ndarray:
    return np.stack([np.asarray(las[name]) for name in NORMAL_DIMENSIONS], axis=1)


def assert_equals_reference(data, out: Path, autzen_outputs: list[str]) -> None:
    """Outputs keep every input dimension and their normals are the merged run's, as
    test_scene.check_exact states it: < 0.01 deg except float-rounding ties of the P-th and
    (P+1)-th distances or where rounding alone can turn the normal further."""
    got = np.full_like(data.reference, np.nan)
    coords = np.full_like(data.points, np.nan)
    if len(autzen_outputs) == 1:  # the unsplit file
        parts = [(autzen_outputs[0], np.ones(data.n_autzen, dtype=bool))]
    else:
        parts = list(zip(autzen_outputs, data.masks, strict=True))
    inputs = {p.name: p for p in data.tiles.iterdir()}
    inputs["autzen_trim.las"] = shared_data("las", "autzen_trim.las")
    for name, mask in parts + [("simple.las", None)]:
        a, b = laspy.read(inputs[name]), laspy.read(out / name)
        assert b.header.point_count == a.header.point_count
        np.testing.assert_array_equal(b.header.scales, a.header.scales)
        for dim in a.point_format.dimension_names:
            np.testing.assert_array_equal(np.asarray(b[dim]), np.asarray(a[dim]), err_msg=dim)
        rows = np.flatnonzero(mask) if mask is not None else \
            np.arange(data.n_autzen, len(data.points))
        got[rows], coords[rows] = normals_of(b), xyz(b)
    np.testing.assert_array_equal(coords, data.points)
    ref = data.reference
    np.testing.assert_array_equal(np.isnan(got).any(axis=1), np.isnan(ref).any(axis=1))
    angle = angle_deg(got, ref)
    off = np.flatnonzero(angle >= 0.01)
    assert len(off) < 1e-3 * len(ref), f"{len(off)} points differ by >= 0.01 deg"
    nb, d2 = hsurf.Cloud(data.points).knn(off, P + 1)
    dist = np.sqrt(d2.astype(np.float64))
    extent = float(np.ptp(data.points, axis=0).max())
    for j, q in enumerate(off):
        if dist[j, P] - dist[j, P - 1] <= 4 * EPS32 * extent:
            continue  # a tie: the patch may differ
        patch = data.points[nb[j, :P]]
        ev = np.linalg.eigvalsh(np.cov((patch - patch.mean(axis=0)).T, bias=True))
        bound = np.degrees(2 * EPS32 * extent * dist[j, P - 1] / max(ev[1] - ev[0], 1e-300))
        assert angle[q] <= 10 * bound, f"point {q}: {angle[q]:.4f} deg, rounding bound {bound}"


TILES = [f"autzen_{i}.las" for i in range(4)]


def assert_clean(out: Path, names: list[str]) -> None:
    """Only the outputs and the done records are left."""
    assert sorted(p.name for p in out.iterdir()) == sorted(names + [WORK_FOLDER])
    work = out / WORK_FOLDER
    assert sorted(p.name for p in work.iterdir()) == ["done", "parts"]
    assert sorted(p.name for p in (work / "done").iterdir()) == sorted(f"{n}.json" for n in names)
    assert not list((work / "parts").iterdir())


def test_dask_run_equals_the_single_process_run_and_loads_the_model_once(data, client,
                                                                         tmp_path):
    out = tmp_path / "out"
    calls = []
    summary = process_tiles(data.tiles, out, model=data.model, scheduler=client,
                            memory_budget_mb=BUDGET, progress=lambda *a: calls.append(a))
    assert summary.ok and not summary.skipped and len(summary.done) == 5
    assert calls[-1] == (5, 5) and summary.points == len(data.points)
    assert all(r.files_read == 5 for r in summary.done)  # simple.las overlaps every tile
    assert_equals_reference(data, out, TILES)
    assert_clean(out, TILES + ["simple.las"])
    # One model load per worker process, whatever the number of tiles it ran.
    tiles_per_worker = Counter(r.worker for r in summary.done)
    assert len(tiles_per_worker) <= 2 and max(tiles_per_worker.values()) >= 2
    assert all(r.model_loads == 1 for r in summary.done)


def _run_killing_one_worker(data, client, out) -> tuple[Summary, dict[str, object]]:
    """Runs the job while a thread SIGKILLs the first worker seen busy with a tile."""
    pids = client.run(os.getpid)
    killed: dict[str, object] = {}
    stop = threading.Event()

    def killer() -> None:
        while not stop.is_set():
            busy = {w: keys for w, keys in client.processing().items() if keys}
            if busy:
                worker, keys = next(iter(busy.items()))
                time.sleep(0.05)  # let the task start
                if client.processing().get(worker):
                    killed.update(pid=pids[worker], key=str(keys[0]))
                    os.kill(pids[worker], signal.SIGKILL)
                    return
            time.sleep(0.005)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        summary = process_tiles(data.tiles, out, model=data.model, scheduler=client,
                                memory_budget_mb=BUDGET)
    finally:
        stop.set()
        thread.join()
    return summary, killed


def test_killing_a_worker_mid_run_still_completes(data, client, tmp_path):
    # The scheduler may still list a task that has just finished, so a kill can land after
    # it; such an attempt must complete too, and the experiment is repeated until one kill
    # hit a tile before its output was written (the tile was then redone elsewhere).
    hit = False
    for attempt in range(4):
        out = tmp_path / f"out{attempt}"
        summary, killed = _run_killing_one_worker(data, client, out)
        assert killed, "no task was seen running"
        assert summary.ok and len(summary.done) == 5
        assert_equals_reference(data, out, TILES)
        assert_clean(out, TILES + ["simple.las"])
        client.wait_for_workers(2, timeout=60)
        index = int(str(killed["key"]).split("-")[2])
        victim = find_inputs(data.tiles)[index].name
        writer = next(r.worker for r in summary.done if r.input.name == victim)
        if not writer.endswith(f":{killed['pid']}"):
            hit = True
            break
    assert hit, "every kill landed after its task had finished"


def test_rerun_after_a_partial_run_does_only_the_missing_tiles(data, client, tmp_path):
    out = tmp_path / "out"
    first = process_tiles(data.tiles, out, model=data.model, scheduler=client,
                          memory_budget_mb=BUDGET)
    assert first.ok and len(first.done) == 5
    (out / "autzen_1.las").unlink()  # never written
    (out / WORK_FOLDER / "done" / "autzen_2.las.json").unlink()  # died before its record
    with open(out / "autzen_3.las", "r+b") as f:  # a different file where the output was
        f.truncate(1000)
    again = process_tiles(data.tiles, out, model=data.model, scheduler=client,
                          memory_budget_mb=BUDGET)
    assert again.ok
    assert sorted(r.input.name for r in again.done) == ["autzen_1.las", "autzen_2.las",
                                                        "autzen_3.las"]
    assert sorted(p.name for p in again.skipped) == ["autzen_0.las", "simple.las"]
    assert_equals_reference(data, out, TILES)
    # Nothing left to do; a changed input makes stale its output and every output whose halo
    # read it (simple.las overlaps all tiles, so autzen_0 is redone though it did not change).
    assert len(process_tiles(data.tiles, out, model=data.model, scheduler=client).skipped) == 5
    os.utime(data.tiles / "simple.las")
    touched = process_tiles(data.tiles, out, model=data.model, scheduler=client,
                            memory_budget_mb=BUDGET)
    assert len(touched.done) == 5 and not touched.skipped


def test_resume_redoes_outputs_that_new_options_or_a_new_neighbour_change(data, client,
                                                                          tmp_path):
    """A re-run skips an output only if it would come out the same: other options (here an
    orientation) or a new input whose points reach its halo make it stale. Temporaries that
    killed tasks left beside this run's outputs are removed, others are not."""
    from hsurf.io.atomic import temporary_prefix

    folder, out = tmp_path / "in", tmp_path / "out"
    folder.mkdir()
    (folder / "autzen_0.las").write_bytes((data.tiles / "autzen_0.las").read_bytes())
    (out / WORK_FOLDER / "done").mkdir(parents=True)
    stale = [out / f"{temporary_prefix('autzen_0.las')}x1.tmp.las",
             out / WORK_FOLDER / "done" / f"{temporary_prefix('autzen_0.las.json')}x2.tmp.json"]
    other = out / f"{temporary_prefix('other.las')}x3.tmp.las"
    for path in stale + [other]:
        path.write_bytes(b"left by a killed task")
    run = dict(model=data.model, scheduler=client, memory_budget_mb=BUDGET)
    assert len(process_tiles(folder, out, **run).done) == 1
    assert not any(path.exists() for path in stale) and other.exists()
    assert len(process_tiles(folder, out, **run).skipped) == 1
    oriented = dict(run, orient="viewpoint", viewpoint=(0.0, 0.0, 1e4))
    again = process_tiles(folder, out, **oriented)
    assert [r.input.name for r in again.done] == ["autzen_0.las"] and not again.skipped
    # autzen_1 lies north of autzen_0, along the median y: its points reach autzen_0's halo.
    (folder / "autzen_1.las").write_bytes((data.tiles / "autzen_1.las").read_bytes())
    grown = process_tiles(folder, out, **oriented)
    assert sorted(r.input.name for r in grown.done) == ["autzen_0.las", "autzen_1.las"]
    assert not grown.skipped


def test_retry_accounting(tmp_path):
    """`retries` extra attempts, no more, no fewer; a failure the backend retried itself
    reports every attempt, and a cell's error names the cell."""
    from hsurf.distributed import _Job, _Orchestrator

    def orchestrator(retries: int) -> _Orchestrator:
        return _Orchestrator({"files": [{"path": "x.las"}], "output_dir": str(tmp_path)}, "",
                             retries=retries, progress=None)

    once = orchestrator(retries=1)
    once._retry_or_fail(_Job("whole", 0, attempts=1), "boom", "")
    assert len(once.queue) == 1 and not once.failed  # the one retry
    once._retry_or_fail(_Job("whole", 0, attempts=2), "boom", "")
    assert once.failed["x.las"].attempts == 2 and once.failed["x.las"].error == "boom"
    dask = orchestrator(retries=2)
    dask._retry_or_fail(_Job("part", 0, part=3, attempts=1), "lost", "", retried=True)
    assert not dask.queue
    assert (dask.failed["x.las"].attempts, dask.failed["x.las"].error) == (3, "cell 3: lost")
    final = orchestrator(retries=2)
    final._retry_or_fail(_Job("whole", 0, attempts=1), "damaged", "", final=True)
    assert not final.queue and final.failed["x.las"].attempts == 1


def test_a_tile_that_always_fails_is_reported_and_the_others_complete(data, client, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    content = shared_data("las", "vegetation_1_3.las").read_bytes()  # far from Autzen
    (bad / "truncated.las").write_bytes(content[: len(content) // 2])
    (bad / "garbage.las").write_bytes(b"not a LAS file at all" * 10)
    out = tmp_path / "out"
    summary = process_tiles([data.tiles, bad], out, model=data.model, scheduler=client,
                            memory_budget_mb=BUDGET, retries=1)
    assert not summary.ok and len(summary.done) == 5
    failed = {f.input.name: f for f in summary.failed}
    assert sorted(failed) == ["garbage.las", "truncated.las"]
    assert "cannot read the LAS header" in failed["garbage.las"].error
    # Shorter than its header's points: refused when indexed, so no task reads it.
    assert "truncated.las: truncated or lying header" in failed["truncated.las"].error
    assert failed["truncated.las"].attempts == 1
    assert not (out / "truncated.las").exists() and not (out / "garbage.las").exists()
    assert_equals_reference(data, out, TILES)


def _run_with_simple_las_in_the_way(data, out: Path, error: str) -> None:
    """A tiles run into `out`, where something stands in simple.las's output place: that file
    alone fails, at once, with `error`; the others complete."""
    summary = process_tiles(data.tiles, out, model=data.model, workers=1,
                            memory_budget_mb=BUDGET)
    (failure,) = summary.failed
    assert failure.input.name == "simple.las" and failure.attempts == 1
    assert f"simple.las: {error}" in failure.error and not failure.traceback
    assert sorted(r.input.name for r in summary.done) == TILES


def test_a_pipe_in_the_way_of_an_output_fails_that_file_before_any_work(data, tmp_path):
    """A pipe (or device) where a file's output goes would be replaced by the output's
    rename: that file fails on the client, and the pipe stays."""
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / "simple.las")
    _run_with_simple_las_in_the_way(data, out, "is not a regular file")
    assert stat.S_ISFIFO(os.stat(out / "simple.las").st_mode)


def test_a_folder_in_the_way_of_an_output_fails_that_file_before_any_work(data, tmp_path):
    """A folder where a file's output goes fails that file on the client, with no task run
    for it (its points still serve as its neighbours' halo); the other files complete."""
    out = tmp_path / "out"
    (out / "simple.las" / "keep").mkdir(parents=True)
    _run_with_simple_las_in_the_way(data, out, "is a folder, not a file name")
    assert (out / "simple.las" / "keep").is_dir()  # left as it was
    for name, mask in zip(TILES, data.masks, strict=True):  # simple.las's points in halos
        angle = angle_deg(normals_of(laspy.read(out / name)),
                          data.reference[: data.n_autzen][mask])
        assert np.mean(angle >= 0.01) < 1e-3, name


def test_a_neighbour_that_cannot_be_read_fails_the_tiles_that_need_it(data, tmp_path):
    """Its halo points would be missing: the tile fails naming it, tiles far away complete."""
    import shutil
    import struct

    tiles = tmp_path / "tiles"
    shutil.copytree(data.tiles, tiles)
    bad = tiles / "autzen_1.las"
    raw = bytearray(bad.read_bytes())
    max_x, min_x = struct.unpack_from("<2d", raw, 179)
    struct.pack_into("<d", raw, 179, max_x - 0.5 * (max_x - min_x))  # points beyond max x
    bad.write_bytes(bytes(raw))
    far = tmp_path / "far"
    far.mkdir()
    shutil.copy(shared_data("las", "vegetation_1_3.las"), far / "far.las")
    summary = process_tiles([tiles, far], tmp_path / "out", model=data.model, workers=2,
                            memory_budget_mb=BUDGET, retries=2)
    # An error about the data repeats, so it is not retried: one attempt each.
    assert summary.failed and all(f.attempts == 1 for f in summary.failed)
    failed = {f.input.name: f.error for f in summary.failed}
    assert "autzen_1.las: points lie outside the header's bounds" in failed.pop("autzen_1.las")
    assert failed and all("a neighbouring file" in e and "autzen_1.las" in e
                          for e in failed.values())
    assert "far.las" in {r.input.name for r in summary.done}


def test_only_errors_about_the_data_go_unretried():
    """A damaged file fails at once; an error that an OSError caused (a lost mount, a full
    disk) may pass, so it is retried."""
    from hsurf.distributed import _repeats

    def caught(exc: Exception, cause: Exception | None = None) -> Exception:
        """`exc` as an except clause sees it, raised from `cause`."""
        try:
            if cause is None:
                raise exc
            try:
                raise cause
            except Exception as inner:
                raise exc from inner
        except Exception as got:  # noqa: BLE001
            return got

    assert _repeats(caught(hsurf.PointCloudFileError("x.las: not a readable LAS/LAZ file")))
    assert _repeats(caught(hsurf.InputError("x.las: not every point got a normal")))
    file_error = hsurf.PointCloudFileError
    assert _repeats(caught(file_error("a neighbouring file"), file_error("x.las: damaged")))
    assert not _repeats(caught(file_error("x.las: cannot write"), OSError(28, "disk full")))
    assert not _repeats(caught(hsurf.InputError("x"), FileNotFoundError("gone")))
    nested = caught(file_error("a"), caught(hsurf.InputError("b"), OSError(28, "disk full")))
    assert not _repeats(nested)  # an OSError two causes down is still the system's
    assert not _repeats(caught(RuntimeError("worker lost")))


def test_local_pool_splits_one_huge_file_survives_a_killed_process(data, tmp_path):
    """Without a scheduler: autzen_trim.las unsplit, cut into 4 cells by the run itself."""
    autzen = shared_data("las", "autzen_trim.las")
    out = tmp_path / "out"
    before = {p.pid for p in multiprocessing.active_children()}
    killed: list[int] = []
    stop = threading.Event()

    def killer() -> None:  # kill a pool process once a task has made its scratch folder
        while not stop.is_set():
            if list(out.glob(f"{WORK_FOLDER}/run-*/*.hsurf-task")):
                time.sleep(0.2)
                fresh = [p.pid for p in multiprocessing.active_children() if p.pid not in before]
                if fresh:
                    killed.append(fresh[0])
                    os.kill(fresh[0], signal.SIGKILL)
                    return
            time.sleep(0.01)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        summary = process_tiles([autzen, data.tiles / "simple.las"], out, model=data.model,
                                workers=2, memory_budget_mb=BUDGET, split_points=30_000)
    finally:
        stop.set()
        thread.join()
    assert killed
    assert summary.ok, summary.failed
    result = next(r for r in summary.done if r.input.name == "autzen_trim.las")
    assert result.cells >= 4 and result.model_loads == 1
    assert_equals_reference(data, out, ["autzen_trim.las"])
    assert_clean(out, ["autzen_trim.las", "simple.las"])


def test_a_split_file_resumes_from_its_finished_cells(data, tmp_path):
    """A run that stops after a split file's cells (here Ctrl-C once simple.las is done: one
    worker runs the cells, then simple.las, then the split file's last step) keeps their
    records; the re-run only assembles the output from them, without the model, and gives
    the same normals as an uninterrupted run."""
    folder = tmp_path / "in"  # one folder: the inputs are taken in name order
    folder.mkdir()
    for source in (shared_data("las", "autzen_trim.las"), data.tiles / "simple.las"):
        (folder / source.name).write_bytes(source.read_bytes())
    out = tmp_path / "out"
    inputs = [folder / "autzen_trim.las", folder / "simple.las"]

    def interrupt(done: int, total: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        process_tiles(inputs, out, model=data.model, workers=1, memory_budget_mb=BUDGET,
                      split_points=30_000, retries=0, progress=interrupt)
    assert (out / "simple.las").is_file() and not (out / "autzen_trim.las").exists()
    cells = sorted(p.name for p in (out / WORK_FOLDER / "parts" / "autzen_trim.las").iterdir())
    assert len(cells) >= 8 and len(cells) % 2 == 0  # k.bin and k.json for each cell
    again = process_tiles(inputs, out, model=data.model, workers=1, memory_budget_mb=BUDGET,
                          split_points=30_000, retries=0)
    assert again.ok and [p.name for p in again.skipped] == ["simple.las"]
    (result,) = again.done
    assert result.input.name == "autzen_trim.las"
    assert result.cells == len(cells) // 2 and result.model_loads == 0
    assert_equals_reference(data, out, ["autzen_trim.las"])
    assert_clean(out, ["autzen_trim.las", "simple.las"])


@pytest.mark.parametrize("own_scratch", [False, True], ids=["default-scratch", "--scratch"])
def test_sigint_to_the_client_alone_stops_the_pool_at_once(tmp_path, own_scratch):
    """SIGINT sent to the client's process only (a scheduler's or a script's kill, not a
    terminal's Ctrl-C, which reaches the whole group): the pool's task is stopped rather than
    waited for (minutes here), and nothing of the run is left, in --scratch either."""
    import subprocess
    import sys

    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "lone-star.laz").write_bytes(shared_data("las", "lone-star.laz").read_bytes())
    out, scratch = tmp_path / "out", tmp_path / "scratch"
    command = [sys.executable, "-m", "hsurf", "normals", str(folder), "-o", str(out),
               "--workers", "1", "--threads", "1"]
    if own_scratch:
        command += ["--scratch", str(scratch)]
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # the signal below reaches the client only
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    tasks = scratch if own_scratch else out / WORK_FOLDER
    deadline = time.monotonic() + 120
    while not list(tasks.rglob("*.hsurf-task")) and process.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    children = Path(f"/proc/{process.pid}/task/{process.pid}/children").read_text().split()
    process.send_signal(signal.SIGINT)
    try:
        _, err = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        for pid in running(children) + [str(process.pid)]:
            os.kill(int(pid), signal.SIGKILL)
        process.communicate()
        pytest.fail("the client still waited for its pool's task 60 s after SIGINT")
    assert process.returncode == 130, err
    assert "interrupted" in err
    assert not (out / "lone-star.laz").exists()
    assert sorted(p.name for p in (out / WORK_FOLDER).iterdir()) == ["done", "parts"]
    assert not list(out.rglob("*.hsurf-task")) and not list(tasks.rglob("*.hsurf-task"))
    deadline = time.monotonic() + 10  # the pool's processes are gone, not left running
    while running(children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not running(children)


def test_a_killed_client_takes_its_workers_and_its_run_folder_goes_next_time(tmp_path):
    """SIGKILL of the client alone (the OOM killer, kill -9): its pool workers used to wait
    for tasks forever, and its .hsurf/run-* folder (with the task scratch) stayed for good."""
    import subprocess
    import sys

    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "lone-star.laz").write_bytes(shared_data("las", "lone-star.laz").read_bytes())
    out = tmp_path / "out"
    command = [sys.executable, "-m", "hsurf", "normals", str(folder), "-o", str(out),
               "--workers", "1", "--threads", "1"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.monotonic() + 120
    while not list(out.rglob("*.hsurf-task")) and process.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    children = Path(f"/proc/{process.pid}/task/{process.pid}/children").read_text().split()
    assert children and process.poll() is None, "the run ended before it could be killed"
    process.kill()
    process.wait()
    (dead_run,) = (out / WORK_FOLDER).glob("run-*")
    deadline = time.monotonic() + 15
    while running(children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not running(children), "the pool's workers outlived their client"
    # A run folder whose client is alive stays (this process's own pid stands in for one).
    live = out / WORK_FOLDER / "run-live"
    live.mkdir()
    context = json.loads((dead_run / "context.json").read_text())
    context["client"]["pid"] = os.getpid()
    (live / "context.json").write_text(json.dumps(context))
    # Nor does one whose client ran in another container of this machine: its pid, dead here,
    # means nothing in that container's pid namespace.
    other = out / WORK_FOLDER / "run-other-container"
    other.mkdir()
    context["client"].update(pid=process.pid, pid_namespace="pid:[1]")
    (other / "context.json").write_text(json.dumps(context))
    (folder / "lone-star.laz").unlink()  # a short second run: only its cleanup matters here
    (folder / "simple.las").write_bytes(shared_data("las", "simple.las").read_bytes())
    summary = process_tiles(folder, out, workers=1, memory_budget_mb=BUDGET,
                            model=_tiny_model())
    assert summary.ok
    assert sorted(p.name for p in (out / WORK_FOLDER).glob("run-*")) == [
        "run-live", "run-other-container"]


def test_a_client_is_judged_dead_only_where_its_pid_can_be_looked_up():
    """Liveness of a run's client was judged by host name and pid alone: a client in another
    container sharing the host's name (Docker's host network) was taken for dead, and its live
    run's folder removed, whenever its pid was not one of this container's."""
    import subprocess
    import sys

    from hsurf.distributed import _client_identity, _client_is_dead

    own = _client_identity()
    assert own["host"] and own["pid"] == os.getpid()
    if sys.platform.startswith("linux"):
        assert own["pid_namespace"].startswith("pid:") and len(own["boot"]) > 8
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    dead = {**own, "pid": ended.pid}
    assert not _client_is_dead(own, own)  # this process
    assert _client_is_dead(dead, own)
    assert not _client_is_dead({**dead, "host": own["host"] + "-other"}, own)
    assert not _client_is_dead({**dead, "pid_namespace": "pid:[1]"}, own)  # another container
    # A boot of this machine that has ended: every process of it has, whatever its pid.
    assert _client_is_dead({**own, "boot": "an-earlier-boot"}, own)
    # A record of an earlier version (host and pid only) is judged as it was.
    assert _client_is_dead({"host": own["host"], "pid": ended.pid}, own)
    assert not _client_is_dead({"host": own["host"], "pid": os.getpid()}, own)
    for broken in (None, [], {"host": own["host"]}, {**own, "pid": "x"}, {**own, "pid": 2**80}):
        assert not _client_is_dead(broken, own)


def test_inputs_in_different_coordinate_systems_are_not_one_scene(tmp_path):
    """Two tiles stating UTM zones 10N and 11N (whose numbers overlap) were merged into one
    scene without a word, each tile's points the other's halo. Files stating no system, or
    the same one, still run together."""
    from laspy.vlrs.known import WktCoordinateSystemVlr

    zone10 = ('PROJCS["WGS 84 / UTM zone 10N",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID['
              '"WGS 84",6378137,298.257223563]]],PROJECTION["Transverse_Mercator"],PARAMETER['
              '"central_meridian",-123],UNIT["metre",1],AUTHORITY["EPSG","32610"]]')
    zone11 = zone10.replace("10N", "11N").replace("-123", "-117").replace("32610", "32611")
    gen = np.random.default_rng(0)

    def tile(path: Path, x0: float, wkt: str | None) -> None:
        header = laspy.LasHeader(point_format=6, version="1.4")
        header.scales, header.offsets = [0.001] * 3, [500000.0, 4900000.0, 0.0]
        if wkt is not None:
            header.vlrs.append(WktCoordinateSystemVlr(wkt))
            header.global_encoding.wkt = True
        las = laspy.LasData(header)
        las.x = 500000 + x0 + gen.uniform(0, 50, 500)
        las.y, las.z = 4900000 + gen.uniform(0, 50, 500), gen.normal(size=500) * 0.01
        las.write(path)

    folder = tmp_path / "in"
    folder.mkdir()
    tile(folder / "a.las", 0, zone10)
    tile(folder / "b.las", 45, zone11)
    tile(folder / "c.las", 90, None)
    model = _tiny_model()
    with pytest.raises(hsurf.InputError, match=r"a.las and .*b.las state different coordinate "
                                               r'systems \("WGS 84 / UTM zone 10N" \(EPSG:32610\) '
                                               r'and "WGS 84 / UTM zone 11N" \(EPSG:32611\)\)'
                                               r'.*--independent'):
        process_tiles(folder, tmp_path / "out", model=model, workers=1)
    assert not (tmp_path / "out").exists()
    summary = process_tiles(folder, tmp_path / "apart", model=model, workers=1,
                            independent=True)
    assert summary.ok and len(summary.done) == 3
    tile(folder / "b.las", 45, " " + zone10 + "\0")  # the same system, padded differently
    summary = process_tiles(folder, tmp_path / "together", model=model, workers=1)
    assert summary.ok and len(summary.done) == 3
    systems = {}
    for name in ("autzen_trim.las", "lone-star.laz", "simple.las"):  # GeoTIFF keys, or none
        with laspy.open(shared_data("las", name)) as reader:
            systems[name] = las_io.CoordinateSystem.of(reader.header)
    assert systems["lone-star.laz"].name == "EPSG:4326"
    assert systems["simple.las"].name == "none stated"
    assert systems["lone-star.laz"].differs_from(systems["autzen_trim.las"])
    assert not systems["simple.las"].differs_from(systems["autzen_trim.las"])
    with laspy.open(shared_data("las", "autzen_trim.las")) as reader:
        assert not las_io.CoordinateSystem.of(reader.header).differs_from(
            systems["autzen_trim.las"])


def test_one_coordinate_system_written_two_ways_is_one_scene(tmp_path):
    """EPSG:32610 with and without a citation key (which many writers add), and as WKT1 and
    WKT2 text, is one system: such tiles were refused as 'different coordinate systems
    (EPSG:32610 and EPSG:32610)'. Different codes are still told apart."""
    from laspy.vlrs import known

    def geokeys(citation: str | None, code: int = 32610) -> list:
        entries = [(1024, 0, 1, 1), (3072, 0, 1, code)]
        if citation:
            entries.insert(1, (1026, 34737, len(citation) + 1, 0))
        keys = known.GeoKeyDirectoryVlr()
        keys.geo_keys = [known.GeoKeyEntryStruct(*entry) for entry in entries]
        keys.geo_keys_header.key_directory_version = keys.geo_keys_header.key_revision = 1
        keys.geo_keys_header.number_of_keys = len(entries)
        if not citation:
            return [keys]
        ascii_params = known.GeoAsciiParamsVlr()
        ascii_params.strings = [citation]
        return [keys, ascii_params]

    gen = np.random.default_rng(0)

    def tile(path: Path, x0: float, vlrs: list) -> las_io.CoordinateSystem:
        header = laspy.LasHeader(point_format=3, version="1.2")
        header.scales, header.offsets = [0.001] * 3, [500000.0, 4900000.0, 0.0]
        header.vlrs.extend(vlrs)
        las = laspy.LasData(header)
        las.x = 500000 + x0 + gen.uniform(0, 50, 500)
        las.y, las.z = 4900000 + gen.uniform(0, 50, 500), gen.normal(size=500) * 0.01
        las.write(path)
        with laspy.open(path) as reader:
            return las_io.CoordinateSystem.of(reader.header)

    folder = tmp_path / "in"
    folder.mkdir()
    plain = tile(folder / "a.las", 0, geokeys(None))
    cited = tile(folder / "b.las", 45, geokeys("WGS 84 / UTM zone 10N"))
    assert plain.name == cited.name == "EPSG:32610" and not plain.differs_from(cited)
    summary = process_tiles(folder, tmp_path / "out", model=_tiny_model(), workers=1)
    assert summary.ok and len(summary.done) == 2
    assert tile(tmp_path / "c.las", 0, geokeys(None, 32611)).differs_from(plain)
    with_height = geokeys(None)  # a vertical datum beside the same horizontal system
    with_height[0].geo_keys.append(known.GeoKeyEntryStruct(4096, 0, 1, 5703))
    with_height[0].geo_keys_header.number_of_keys = 3
    navd88 = tile(tmp_path / "d.las", 0, with_height)
    assert navd88.name == "EPSG:32610+5703" and not navd88.differs_from(plain)
    with_height[0].geo_keys[-1].value_offset = 5773
    assert tile(tmp_path / "e.las", 0, with_height).differs_from(navd88)

    def wkt_system(wkt: str) -> las_io.CoordinateSystem:
        header = laspy.LasHeader(point_format=6, version="1.4")
        header.vlrs.append(known.WktCoordinateSystemVlr(wkt))
        return las_io.CoordinateSystem.of(header)

    wkt1 = ('PROJCS["WGS 84 / UTM zone 10N",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",'
            '6378137,298.257223563]],AUTHORITY["EPSG","4326"]],PROJECTION["Transverse_Mercator"]'
            ',UNIT["metre",1,AUTHORITY["EPSG","9001"]],AUTHORITY["EPSG","32610"]]')
    wkt2 = ('PROJCRS["WGS 84 / UTM zone 10N",BASEGEOGCRS["WGS 84",DATUM["World Geodetic System '
            '1984",ELLIPSOID["WGS 84",6378137,298.257223563]],ID["EPSG",4326]],CONVERSION['
            '"UTM zone 10N",METHOD["Transverse Mercator",ID["EPSG",9807]]],USAGE[SCOPE["x"],'
            'BBOX[0,-126,84,-120]],ID["EPSG",32610]]')
    first, second = wkt_system(wkt1), wkt_system(wkt2)
    assert first.wkt_code == second.wkt_code == "EPSG:32610"
    assert not first.differs_from(second)
    nested_only = wkt_system(wkt1.replace(',AUTHORITY["EPSG","32610"]]', "]"))
    assert nested_only.wkt_code is None  # the base system's 4326 is not the system's code
    assert wkt_system(wkt2.replace("32610", "32611")).differs_from(first)


def test_an_unreachable_scheduler_leaves_no_output_folder(data, tmp_path):
    pytest.importorskip("distributed")
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}), \
            pytest.raises(hsurf.InputError, match="cannot connect to the Dask scheduler"):
        process_tiles(data.tiles, tmp_path / "out", model=data.model,
                      scheduler="tcp://127.0.0.1:1")
    assert not (tmp_path / "out").exists()


def _tiny_model() -> bytes:
    from hsurf.testing import constant_normal_model

    return constant_normal_model(P)


def running(pids: list[str]) -> list[str]:
    """The processes among `pids` that still run (a zombie, not yet reaped, does not)."""
    alive = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state not in ("Z", "X"):
            alive.append(pid)
    return alive


def test_cli_on_a_folder_and_a_glob(data, client, tmp_path, capsys):
    small = tmp_path / "small"
    small.mkdir()
    for name in ("simple.las", "vegetation_1_3.las"):
        (small / name).write_bytes(shared_data("las", name).read_bytes())
    out = tmp_path / "out"
    args = ["normals", str(small), "-o", str(out), "--model", str(data.model),
            "--memory-budget", str(BUDGET)]
    assert cli.main(args + ["--workers", "2"]) == 0
    text = capsys.readouterr().out
    assert "2 file(s) done" in text and str(out) in text
    assert sorted(p.name for p in out.glob("*.las")) == ["simple.las", "vegetation_1_3.las"]
    assert cli.main(args + ["--quiet", "--workers", "1"]) == 0  # resumed: nothing to do
    assert capsys.readouterr().out == ""

    (small / "broken.las").write_bytes(b"\0" * 300)
    glob = str(small / "*.las")
    code = cli.main(["normals", glob, "-o", str(tmp_path / "out2"), "--model", str(data.model),
                     "--scheduler", client.scheduler.address, "--retries", "0"])
    captured = capsys.readouterr()
    assert code == 1
    assert "broken.las" in captured.err and "cannot read the LAS header" in captured.err
    assert "2 file(s) done" in captured.out and "1 failed" in captured.out


def test_cli_argument_errors(data, tmp_path, capsys):
    src = shared_data("las", "simple.las")
    base = ["normals", str(src), "-o", str(tmp_path / "o"), "--model", str(data.model)]
    assert cli.main(base + ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "--workers" in capsys.readouterr().err
    assert cli.main(base + ["--workers", "2", "--orient", "mst"]) == 2
    assert "mst" in capsys.readouterr().err
    with pytest.MonkeyPatch.context() as patch:  # a plain install has no dask.distributed
        import importlib.util

        find_spec = importlib.util.find_spec
        patch.setattr(importlib.util, "find_spec",
                      lambda name, *a: None if name == "distributed" else find_spec(name, *a))
        assert cli.main(base + ["--scheduler", "tcp://127.0.0.1:1"]) == 2
        assert ("a Dask scheduler needs distributed: pip install 'hsurf[distributed]'"
                in capsys.readouterr().err)
        assert not (tmp_path / "o").exists()
    with pytest.MonkeyPatch.context() as patch:  # laspy without a LAZ backend: .laz outputs
        patch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
        laz = tmp_path / "laz"
        laz.mkdir()
        (laz / "lone-star.laz").write_bytes(shared_data("las", "lone-star.laz").read_bytes())
        with pytest.raises(hsurf.MissingDependencyError, match="needs a LAZ backend"):
            process_tiles(laz, tmp_path / "o", model=data.model)
        assert not (tmp_path / "o").exists()
    assert cli.main(["normals", str(tmp_path / "nothing*.las"), "-o", str(tmp_path / "o"),
                     "--model", str(data.model)]) == 2
    assert "no LAS/LAZ file matches" in capsys.readouterr().err
    with pytest.raises(hsurf.InputError, match="same name"):
        process_tiles([src, data.tiles / "simple.las"], tmp_path / "o", model=data.model)
    with pytest.raises(hsurf.InputError, match="holds this input"):
        process_tiles(data.tiles / "simple.las", data.tiles, model=data.model)
    # The same folder through a link: its inputs would be overwritten by their outputs.
    (tmp_path / "link").symlink_to(data.tiles, target_is_directory=True)
    with pytest.raises(hsurf.InputError, match="holds this input"):
        process_tiles(tmp_path / "link", data.tiles, model=data.model)
    # A link to a file in the output folder, and a link in the output folder to elsewhere.
    linked, held = tmp_path / "linked", tmp_path / "held"
    linked.mkdir()
    held.mkdir()
    (held / "a.las").write_bytes(src.read_bytes())
    (linked / "a.las").symlink_to(held / "a.las")
    with pytest.raises(hsurf.InputError, match="holds this input"):
        process_tiles(linked, held, model=data.model)
    (held / "b.las").symlink_to(src)
    with pytest.raises(hsurf.InputError, match="holds this input"):
        process_tiles(held / "b.las", held, model=data.model)
    before = sorted(p.name for p in tmp_path.iterdir())
    (tmp_path / "a_file").write_text("")
    checks = [
        (["-o", str(tmp_path / "a_file")], "not a folder"),
        (["--orient", "none", "--viewpoint=1,2,3"], "--viewpoint is only used"),
        (["--memory-budget", "1"], "leaves nothing beside the read/write chunks"),
    ]
    for extra, message in checks:
        assert cli.main(["normals", str(data.tiles), "-o", str(tmp_path / "o"), "--model",
                         str(data.model)] + extra) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ["a_file"])
    # One LAS file to another: a viewpoint is not ignored either.
    for orient in ("none", "mst"):
        assert cli.main(["normals", str(src), "-o", str(tmp_path / "o.las"), "--model",
                         str(data.model), "--orient", orient, "--viewpoint=1,2,3"]) == 2
        assert "--viewpoint is only used" in capsys.readouterr().err


def test_independent_files_ignore_their_neighbours(data, client, tmp_path):
    simple = data.tiles / "simple.las"
    out = tmp_path / "out"
    summary = process_tiles([simple, data.tiles / "autzen_0.las"], out, model=data.model,
                            scheduler=client, memory_budget_mb=BUDGET, independent=True)
    assert summary.ok and all(r.files_read == 1 for r in summary.done)
    engine = hsurf.Engine(data.model, threads=1, memory_budget_mb=BUDGET / 4)
    process_las(simple, tmp_path / "alone.las", engine, memory_budget_mb=BUDGET)
    alone = normals_of(laspy.read(tmp_path / "alone.las"))
    angle = angle_deg(normals_of(laspy.read(out / "simple.las")), alone)
    assert np.all(angle < 0.01)


def test_summary_and_cli_report_the_mode_that_ran(data, tmp_path, capsys):
    """"auto" resolves per model (fast with a point head); --fast without a head notes its
    fallback to per-point. The tiles run and the printed line say the resolved mode."""
    from hsurf.testing import constant_normal_model

    src = shared_data("las", "simple.las")
    head = tmp_path / "head.onnx"
    head.write_bytes(constant_normal_model(P, point_normals=16))
    for model, mode, expected in ((data.model, "auto", "per-point"), (head, "auto", "fast"),
                                  (head, "per-point", "per-point")):
        summary = process_tiles(src, tmp_path / f"{model.stem}-{mode}", model=model, workers=1,
                                memory_budget_mb=BUDGET, mode=mode)
        assert summary.ok and summary.mode == expected
    with pytest.raises(hsurf.ModelError, match="point head|patch-to-patch"):
        process_tiles(src, tmp_path / "refused", model=data.model, workers=1, mode="fast")

    base = ["normals", str(src), "--memory-budget", str(BUDGET), "--workers", "1"]
    assert cli.main(base + ["-o", str(tmp_path / "c1"), "--model", str(head)]) == 0
    assert "mode fast" in capsys.readouterr().out
    assert cli.main(base + ["-o", str(tmp_path / "c2"), "--model", str(data.model),
                            "--fast"]) == 0
    captured = capsys.readouterr()
    assert "runs per-point" in captured.err and "mode per-point" in captured.out


def test_fast_smoothing_reaches_the_workers_and_the_run_records(data, tmp_path):
    """Each smoothing gives its own normals, and a rerun with another smoothing into the same
    folder recomputes instead of keeping the first run's outputs."""
    import laspy

    from hsurf.testing import constant_normal_model

    src = shared_data("las", "simple.las")
    head = tmp_path / "head.onnx"
    head.write_bytes(constant_normal_model(P, point_normals=16))
    out = tmp_path / "out"
    normals = {}
    for k in (0, 16, 0):
        summary = process_tiles(src, out, model=head, workers=1, memory_budget_mb=BUDGET,
                                mode="fast", fast_smoothing=k)
        assert summary.ok and summary.mode == "fast"
        result = normals_of(laspy.read(out / src.name))
        if k in normals:
            np.testing.assert_array_equal(result, normals[k])
        normals[k] = result
    assert angle_deg(normals[0], normals[16]).max() > 0.1
    with pytest.raises(hsurf.InputError, match="fast_smoothing"):
        process_tiles(src, tmp_path / "bad", model=head, workers=1, fast_smoothing=-3)


def test_fast_smoothing_min_reaches_the_workers_and_the_run_records(data, tmp_path):
    """The adaptive smoothing's k_min gives its own normals, is recorded, and a rerun with
    another k_min into the same folder recomputes."""
    import json

    import laspy

    from hsurf.testing import constant_normal_model

    src = shared_data("las", "simple.las")
    head = tmp_path / "head.onnx"
    head.write_bytes(constant_normal_model(P, point_normals=16))
    out = tmp_path / "out"
    normals = {}
    for k_min in (0, 4):
        summary = process_tiles(src, out, model=head, workers=1, memory_budget_mb=BUDGET,
                                mode="fast", fast_smoothing=32, fast_smoothing_min=k_min)
        assert summary.ok and [r.input.name for r in summary.done] == [src.name]
        record = json.loads((out / WORK_FOLDER / "done" / f"{src.name}.json").read_text())
        assert record["fast_smoothing_min"] == k_min
        normals[k_min] = normals_of(laspy.read(out / src.name))
    assert angle_deg(normals[0], normals[4]).max() > 0.01
    with pytest.raises(hsurf.InputError, match="fast_smoothing_min"):
        process_tiles(src, tmp_path / "bad", model=head, workers=1, fast_smoothing_min=-1)


def test_outputs_made_before_the_smoothing_fit_was_recorded_are_recomputed(data, tmp_path):
    """The run records name the smoothing fit; a record without it (written before the linear
    fit became the default) does not match, so its output is made again."""
    import json

    from hsurf.testing import constant_normal_model

    src = shared_data("las", "simple.las")
    head = tmp_path / "head.onnx"
    head.write_bytes(constant_normal_model(P, point_normals=16))
    out = tmp_path / "out"
    run = {"model": head, "workers": 1, "memory_budget_mb": BUDGET, "mode": "fast",
           "fast_smoothing": 16}
    first = process_tiles(src, out, **run)
    assert first.ok and len(first.done) == 1
    record_path = out / WORK_FOLDER / "done" / f"{src.name}.json"
    record = json.loads(record_path.read_text())
    assert record["fast_smoothing_fit"] == "linear"
    assert [p.name for p in process_tiles(src, out, **run).skipped] == [src.name]
    del record["fast_smoothing_fit"]
    record_path.write_text(json.dumps(record))
    again = process_tiles(src, out, **run)
    assert again.ok and len(again.done) == 1 and not again.skipped
