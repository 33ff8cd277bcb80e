"""``vsmatch batch --dask``: a real Dask scheduler and two one-thread workers on 127.0.0.1.

The cluster is started with Dask's own commands (``python -m dask scheduler`` / ``worker``),
each in its own process group, and stopped with os.killpg in a finally. The batch runs on
downscaled KITTI frames with the default (network) method and must give the local run's files
bit for bit; a worker killed while it runs a pair, a driver killed midway, and a scheduler that
goes away lose nothing.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from click.testing import CliRunner

from conftest import REPO_ROOT, run_cli, sigint_as_at_a_terminal
from test_batch import kitti_folder
from test_batch_resume import assert_same, kill_when, results, summary
from vsmatch.batch import run_batch

import distributed  # noqa: F401 - Dask is in the test extra: a missing install fails, never skips

PAIRING = ("--pairing", "sequential:1")  # 6 frames: 5 pairs
NUM_PAIRS = 5
# The test's client and the drivers give up on a lost scheduler after this, not after 30 s;
# a task is given up (KilledWorker) after killing 2 workers, not 4.
FAST_TIMEOUTS = {"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "3s",
                 "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"}


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", **FAST_TIMEOUTS)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@dataclass
class Cluster:
    """A scheduler and its workers, each a process group of its own."""

    folder: Path
    scheduler: subprocess.Popen | None = None
    workers: list[subprocess.Popen] = field(default_factory=list)

    @property
    def scheduler_file(self) -> Path:
        return self.folder / "scheduler.json"

    def _start(self, *args: str, log: str) -> subprocess.Popen:
        with open(self.folder / log, "w") as fh:
            return subprocess.Popen([sys.executable, "-m", "dask", *args], cwd=str(self.folder),
                                    env=_env(), stdout=fh, stderr=subprocess.STDOUT,
                                    start_new_session=True)

    def start(self, workers: int) -> "Cluster":
        self.folder.mkdir(parents=True, exist_ok=True)
        self.scheduler = self._start("scheduler", "--host", "127.0.0.1", "--port", "0",
                                     "--scheduler-file", str(self.scheduler_file),
                                     "--no-dashboard", log="scheduler.log")
        t_end = time.monotonic() + 60
        while not self.scheduler_file.is_file():
            assert self.scheduler.poll() is None and time.monotonic() < t_end, self.log("scheduler")
            time.sleep(0.05)
        for i in range(workers):
            self.workers.append(self._start(
                "worker", "--scheduler-file", str(self.scheduler_file), "--host", "127.0.0.1",
                "--nthreads", "1", "--nworkers", "1", "--no-dashboard", log=f"worker{i}.log"))
        with self.client() as c:
            c.wait_for_workers(workers, timeout=120)
        return self

    def client(self):
        from distributed import Client

        return Client(scheduler_file=str(self.scheduler_file), set_as_default=False)

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text(errors="replace")[-3000:]

    def stop(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p is not None and p.poll() is None:
                kill_group(p)


def kill_group(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait(timeout=30)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    c = Cluster(tmp_path_factory.mktemp("dask"))
    try:
        yield c.start(workers=2)
    finally:
        c.stop()


@pytest.fixture(scope="module")
def frames(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(image folder, K file, the local run's OUT): 6 KITTI frames and their local batch."""
    base = tmp_path_factory.mktemp("frames")
    folder = base / "images"
    _, K = kitti_folder(shared_data, folder, 6)
    ref = base / "local"
    rep = run_batch(folder, ref, k_file=K, pairing=PAIRING[1])
    assert rep.num_failed == 0 and len(rep.records) == NUM_PAIRS
    return folder, K, ref


def batch_args(frames, out: Path, cluster: Cluster) -> tuple:
    folder, K, _ = frames
    return (folder, "--out", out, "--K", K, *PAIRING, "--dask-scheduler-file",
            cluster.scheduler_file, "-q")


def start_driver(*args: object) -> subprocess.Popen:
    """``vsmatch ARGS`` in a subprocess (the driver) with the short Dask timeouts."""
    return subprocess.Popen([sys.executable, "-m", "vsmatch.cli", *map(str, args)],
                            cwd=str(REPO_ROOT), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def test_dask_run_equals_local_run(frames, cluster: Cluster, tmp_path: Path) -> None:
    out = tmp_path / "dask"
    r = run_cli("batch", *batch_args(frames, out, cluster))
    assert r.returncode == 0, r.stderr + cluster.log("worker0")
    assert r.stderr == "", r.stderr
    assert_same(results(out), results(frames[2]))
    assert summary(out) == summary(frames[2])
    doc = json.loads((out / "summary.json").read_text())
    assert doc["executor"].startswith("dask tcp://127.0.0.1:") and doc["workers"] == 2
    # Each image described once (the pair stage read them from OUT/features).
    assert len(list((out / "features").glob("*.npz"))) == 6
    with cluster.client() as c:  # the network loaded once in each worker process
        loaded = c.run(lambda: len(sys.modules["vsmatch.pipeline"]._PRUNERS)
                       if "vsmatch.pipeline" in sys.modules else 0)
    assert sorted(loaded.values()) == [1, 1], loaded


def test_self_calibrated_run_on_dask_equals_local_run(shared_data: Path, cluster: Cluster,
                                                     tmp_path: Path) -> None:
    """No --K: the image infos and the focal-length tasks run on the cluster too, and give the
    local run's cameras.json and results."""
    import cv2

    folder = tmp_path / "castle"
    folder.mkdir()
    for s in sorted((shared_data / "strecha" / "castle-P19" / "images").glob("*.jpg"))[:4]:
        img = cv2.resize(cv2.imread(str(s)), (768, 512), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / s.name), img)
    local = tmp_path / "local"
    run_batch(folder, local, pairing="sequential:1")
    out = tmp_path / "dask"
    r = run_cli("batch", folder, "--out", out, "--pairing", "sequential:1",
                "--dask-scheduler-file", cluster.scheduler_file, "-q")
    assert r.returncode == 0, r.stderr + cluster.log("worker0")
    cams = [json.loads((d / "cameras.json").read_text()) for d in (local, out)]
    assert cams[0]["groups"] == cams[1]["groups"]
    assert [e["source"] for e in cams[1]["images"].values()] == ["estimated"] * 4
    assert_same(results(out), results(local))


def test_killed_driver_resumes(frames, cluster: Cluster, tmp_path: Path) -> None:
    out = tmp_path / "dask"
    proc = start_driver("batch", *batch_args(frames, out, cluster))
    kill_when(proc, out / "pairs", "*_matches.npz")
    done = len(list((out / "pairs").glob("*_matches.npz")))
    assert 1 <= done < NUM_PAIRS, done
    r = run_cli("batch", *batch_args(frames, out, cluster))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    doc = json.loads((out / "summary.json").read_text())
    assert doc["resumed"] >= done and doc["resumed"] + doc["computed"] == NUM_PAIRS
    assert_same(results(out), results(frames[2]))
    assert summary(out) == summary(frames[2])


def test_ctrl_c_of_the_driver_is_one_line_and_resumable(frames, cluster: Cluster, tmp_path: Path) -> None:
    """SIGINT to the driver's process group (a terminal's Ctrl-C): one line, exit 130, soon;
    the kept pairs are skipped by the same command."""
    from test_batch_interrupt import RESUME_LINE, interrupt_after_first_result

    out = tmp_path / "dask"
    proc = subprocess.Popen([sys.executable, "-m", "vsmatch.cli", "batch",
                             *map(str, batch_args(frames, out, cluster))], cwd=str(REPO_ROOT),
                            env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=sigint_as_at_a_terminal)
    try:
        seconds, err = interrupt_after_first_result(proc, out / "pairs")
    finally:
        if proc.poll() is None:
            kill_group(proc)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 130 and len(lines) == 1 and RESUME_LINE in lines[0], err
    assert seconds < 8, seconds
    kept = len(list((out / "pairs").glob("*_matches.npz")))
    r = run_cli("batch", *batch_args(frames, out, cluster))
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "summary.json").read_text())
    assert doc["resumed"] >= kept >= 1 and doc["resumed"] + doc["computed"] == NUM_PAIRS
    assert_same(results(out), results(frames[2]))


def test_task_that_kills_every_worker_is_recorded_as_lost(cluster: Cluster) -> None:
    """A task whose worker dies every time it runs it (here: os._exit) ends as ``on_lost``,
    and batch records such a pair as failed without a file, so that a rerun retries it."""
    from vsmatch.batch import BatchPair
    from vsmatch.batch.run import _lost_pair
    from vsmatch.parallel import DaskPool, DaskTarget

    with DaskPool(DaskTarget(scheduler_file=str(cluster.scheduler_file))) as pool:
        got = list(pool.imap_unordered(os._exit, [3], on_lost=lambda item, why: (item, why)))
    assert len(got) == 1 and got[0][0] == 3, got
    assert got[0][1].startswith("lost: every Dask worker that ran it died"), got
    _, rec = _lost_pair(("pair", BatchPair(4, "a.png", "b.png", "a_b")), got[0][1])
    assert rec["status"] == "failed" and rec["result"] is None and rec["pair"] == 4
    with cluster.client() as c:
        c.wait_for_workers(2, timeout=120)  # their nannies restarted the killed workers


def test_killed_worker_loses_nothing(frames, cluster: Cluster, tmp_path: Path) -> None:
    """A worker killed (its whole process group: nanny and worker) while it runs a pair: the
    scheduler reruns its tasks on the other worker and every pair is as in the local run."""
    out = tmp_path / "dask"
    proc = start_driver("batch", *batch_args(frames, out, cluster))
    try:
        with cluster.client() as c:
            c.wait_for_workers(2, timeout=120)
            by_group = {os.getpgid(pid): addr for addr, pid in c.run(os.getpid).items()}
            victim = None
            t_end = time.monotonic() + 300
            while victim is None:
                assert proc.poll() is None, "the run ended before a worker could be killed"
                assert time.monotonic() < t_end, "no pair running"
                if any((out / "pairs").glob("*_matches.npz")):  # the pair stage is under way
                    busy = {addr for addr, tasks in c.call_stack().items() if tasks}
                    victim = next((w for w in cluster.workers
                                   if by_group.get(w.pid) in busy), None)
                time.sleep(0.02)
            kill_group(victim)
            done = len(list((out / "pairs").glob("*_matches.npz")))
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert done < NUM_PAIRS, done  # killed midway: pairs were left for the other worker
    assert_same(results(out), results(frames[2]))
    assert summary(out) == summary(frames[2])


def test_lost_scheduler_is_one_line_and_resumable(frames, tmp_path: Path) -> None:
    own = Cluster(tmp_path / "cluster")
    out = tmp_path / "dask"
    try:
        own.start(workers=1)
        proc = start_driver("batch", *batch_args(frames, out, own))
        try:
            kill_when_then(proc, out / "pairs", "*_matches.npz", lambda: kill_group(own.scheduler))
            _, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
    finally:
        own.stop()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 1 and len(lines) == 1, err
    assert lines[0].startswith("error: lost the Dask scheduler at tcp://127.0.0.1:"), err
    assert "resumable" in lines[0]
    # The same folder finishes locally (no scheduler needed) with the local run's results.
    folder, K, ref = frames
    rep = run_batch(folder, out, k_file=K, pairing=PAIRING[1])
    assert rep.resumed >= 1 and rep.num_failed == 0
    assert_same(results(out), results(ref))
    assert summary(out) == summary(ref)


def kill_when_then(proc: subprocess.Popen, folder: Path, pattern: str, action,
                   timeout: float = 300) -> None:
    """Run ``action`` as soon as a file matching ``pattern`` appears (``proc`` still running)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if folder.is_dir() and any(folder.glob(pattern)):
            action()
            return
        assert proc.poll() is None, f"the run ended first: {proc.stderr.read() if proc.stderr else ''}"
        time.sleep(0.01)
    raise AssertionError(f"no {pattern} in {folder} after {timeout} s")


def test_dask_option_errors_are_one_line(frames, tmp_path: Path) -> None:
    from vsmatch.cli import main

    folder, K, _ = frames
    runner = CliRunner()

    def run(*args: object) -> tuple[int, str]:
        res = runner.invoke(main, ["batch", str(folder), "--out", str(tmp_path / "out"),
                                   "--K", str(K), *map(str, args)])
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), (res.stderr, res.exc_info)
        return res.exit_code, lines[0]

    code, msg = run("--dask", "tcp://127.0.0.1:1", "--dask-scheduler-file", K)
    assert code == 2 and "not both" in msg
    code, msg = run("--dask-scheduler-file", tmp_path / "none.json")
    assert code == 2 and "scheduler file not found" in msg
    code, msg = run("--dask", "tcp://127.0.0.1:1", "--workers", "2")
    assert code == 2 and "--workers" in msg
    # The lock is taken before the cluster is contacted: a second driver is refused.
    import fcntl

    import socket

    (tmp_path / "out").mkdir()
    with socket.create_server(("127.0.0.1", 0)) as listening, \
            open(tmp_path / "out" / ".lock", "a+") as fh:
        # (a port that answers: the start's probe passes, the lock refuses before any client)
        fcntl.flock(fh, fcntl.LOCK_EX)
        code, msg = run("--dask", f"tcp://127.0.0.1:{listening.getsockname()[1]}")
    assert code == 2 and "another vsmatch batch" in msg
    # Nothing listens on the port: one line, from a subprocess as a user sees it.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free once closed
    r = subprocess.run([sys.executable, "-m", "vsmatch.cli", "batch", str(folder), "--out",
                        str(tmp_path / "out"), "--K", str(K), "--dask", f"tcp://127.0.0.1:{port}",
                        "-q"], cwd=str(REPO_ROOT), env=_env(), capture_output=True, text=True,
                       timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"error: cannot reach the Dask scheduler at tcp://127.0.0.1:{port}")


def _closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (bound, then closed)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bad_scheduler_file_or_address_is_one_line_and_creates_nothing(frames, tmp_path: Path) -> None:
    """Every way --dask-scheduler-file / --dask can be wrong: one line naming the file (or the
    option) and what it lacks, exit 2, OUT not created, no Dask client made (an empty file
    used to give distributed's AssertionError and a 60 s wait in Client.__del__)."""
    from vsmatch.cli import main

    folder, K, _ = frames
    out = tmp_path / "out"
    port = _closed_port()
    files = {"empty.json": "", "blank.json": "  \n", "obj.json": "{}", "list.json": "[1, 2]",
             "text.json": "tcp://127.0.0.1:8786", "noaddr.json": '{"id": "Scheduler-1"}',
             "http.json": '{"address": "http://127.0.0.1:8787"}',
             "stale.json": json.dumps({"address": f"tcp://127.0.0.1:{port}"})}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    f = {n: str(tmp_path / n) for n in files}
    cases = [
        (["--dask-scheduler-file", f["empty.json"]], [f["empty.json"], "is empty"]),
        (["--dask-scheduler-file", f["blank.json"]], [f["blank.json"], "is empty"]),
        (["--dask-scheduler-file", f["obj.json"]], [f["obj.json"], 'has no "address"']),
        (["--dask-scheduler-file", f["list.json"]], [f["list.json"], 'has no "address"']),
        (["--dask-scheduler-file", f["noaddr.json"]], [f["noaddr.json"], 'has no "address"']),
        (["--dask-scheduler-file", f["text.json"]], [f["text.json"], "is not JSON"]),
        (["--dask-scheduler-file", f["http.json"]], [f["http.json"], "protocol 'http'", "dashboard"]),
        (["--dask-scheduler-file", f["stale.json"]],
         [f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port} (from the scheduler file "
          f"{f['stale.json']})", "connection refused", "stale"]),
        (["--dask", f"tcp://127.0.0.1:{port}"],
         [f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}:", "connection refused"]),
        (["--dask", f"127.0.0.1:{port}"], ["cannot reach", "connection refused"]),  # tcp implied
        (["--dask", "http://127.0.0.1:8787"], ["--dask: 'http://127.0.0.1:8787'", "protocol 'http'"]),
        (["--dask", "ftp://127.0.0.1:8786"], ["protocol 'ftp'"]),
        (["--dask", "tcp://127.0.0.1:port"], ["is not a Dask scheduler address"]),
        (["--dask", "tcp://:8786"], ["is not a Dask scheduler address"]),
    ]
    runner = CliRunner()
    for args, needles in cases:
        res = runner.invoke(main, ["batch", str(folder), "--out", str(out), "--K", str(K), *args])
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.exit_code == 2 and len(lines) == 1, (args, res.stderr, res.exc_info)
        assert lines[0].startswith("error: ") and all(n in lines[0] for n in needles), (args, lines)
        assert not out.exists(), args


def test_scheduler_probe_gives_up_after_its_timeout() -> None:
    """A port that never answers (a listening socket whose accept queue is full drops further
    connects) is one line after the probe's timeout, not after Dask's 30 s."""
    import socket

    from vsmatch.errors import InputError
    from vsmatch.parallel import DaskTarget

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(0)
        port = srv.getsockname()[1]
        # Fill the accept queue (never accepted) so that a further connect gets no answer.
        fillers = []
        try:
            for _ in range(8):
                c = socket.socket()
                c.setblocking(False)
                c.connect_ex(("127.0.0.1", port))
                fillers.append(c)
            t0 = time.monotonic()
            try:
                DaskTarget(address=f"tcp://127.0.0.1:{port}").probe(timeout=0.3)
            except InputError as exc:
                assert "no answer in 0.3 s" in str(exc), exc
            else:  # the kernel accepted it after all (a larger backlog): nothing to check
                pytest.skip("this kernel's listen backlog accepted every connect")
            assert time.monotonic() - t0 < 10
        finally:
            for c in fillers:
                c.close()


def test_scheduler_probe_sees_a_kill_before_the_client_does(tmp_path: Path) -> None:
    """A comm error can reach the driver before its client notices the lost scheduler (its
    status is still "running"): the pool asks the scheduler itself, so the run ends with the
    one-line "lost the Dask scheduler" error, not a traceback."""
    from vsmatch.parallel import DaskPool, DaskTarget

    own = Cluster(tmp_path / "cluster")
    try:
        own.start(workers=1)
        with DaskPool(DaskTarget(scheduler_file=str(own.scheduler_file))) as pool:
            assert not pool._scheduler_lost()
            kill_group(own.scheduler)
            assert pool._scheduler_lost()
    finally:
        own.stop()
