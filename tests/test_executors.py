"""The episode runner: backends give the same results, a store resumes a sweep, failures are retried and listed."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import executor_jobs as jobs_mod
import numpy as np
import pytest
import torch

from dsafe_agents.evaluation.workers import model_pool
from dsafe_agents.executors import (
    EXECUTORS,
    JobsFailed,
    JobStore,
    RayExecutor,
    StoreMismatchError,
    codec,
    config_fingerprint,
    make_executor,
    run_jobs,
)

TESTS = Path(__file__).parent
ROOT = TESTS.parent
EPISODE_STEPS = 8
KILL_WAIT_S = 30.0  # bound on waiting for the killed run's worker processes to exit


def same(a: Any, b: Any) -> bool:
    """Equal values of equal types, numpy arrays compared bit for bit with their dtypes."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray | np.generic):
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and np.isnan(a):
        return bool(np.isnan(b))
    return a == b


def shared_objects() -> dict[str, Any]:
    torch.manual_seed(0)
    return {"model": torch.nn.Linear(8, 3), "name": "models"}


@pytest.fixture(scope="module")
def process_pool():
    """Two worker processes, started once for the tests that need no fresh ones."""
    with make_executor("processes", workers=2).open(shared_objects()) as pool:
        yield pool


def episode_jobs(n: int = 4) -> dict[tuple[str, int], dict[str, int]]:
    return {("ep", 10 + i): {"seed": 10 + i, "steps": EPISODE_STEPS} for i in range(n)}


def counting_jobs(folder: Path, n: int) -> dict[int, dict[str, Any]]:
    return {i: {"i": i, "dir": str(folder), "main_pid": os.getpid()} for i in range(n)}


def arm(folder: Path, what: str, i: int) -> None:
    (folder / f"arm.{what}.{i}").touch()


# --- the result format -------------------------------------------------------------------------------------------

def test_codec_round_trips_types_exactly():
    value = {"a": [1, 2.5, float("nan"), float("-inf"), None, True, "é"], "t": (1, ("x", -0.0)),
             "int keys": {1: "one", (2, "b"): [np.int8(-3)]}, "__dunder": 1,
             "arrays": [np.arange(6, dtype=np.float32).reshape(2, 3), np.array(True), np.array(["ab", "c"]),
                        np.zeros((0, 4), dtype=np.uint16)], "scalars": (np.float64(0.1), np.bool_(False))}
    back = codec.loads(codec.dumps(value))
    assert same(back, value)
    assert type(back["scalars"][0]) is np.float64 and type(back["t"]) is tuple


@pytest.mark.parametrize("bad, where", [({"x": [object()]}, "result['x'][0]"),
                                        ({"o": np.array([None])}, "result['o']"),
                                        ((Path("p"),), "result[0]")])
def test_codec_refuses_what_it_cannot_store_and_says_where(bad, where):
    with pytest.raises(TypeError) as e:
        codec.dumps(bad)
    assert where in str(e.value)


# --- the backends --------------------------------------------------------------------------------------------------

def test_registry_and_options():
    assert {"local", "processes", "ray"} <= set(EXECUTORS)
    assert make_executor("processes", workers=2).workers == 2
    with pytest.raises(ValueError, match="unknown backend 'threads'.*local"):
        make_executor("threads")
    with pytest.raises(ValueError, match="takes no option address"):
        make_executor("processes", address="auto")
    with pytest.raises(ValueError, match="workers must be an int >= 1 or None, got 0"):
        make_executor("processes", workers=0)
    with pytest.raises(ValueError, match="workers must be 1, got 2"):
        make_executor("local", workers=2)
    with pytest.raises(ValueError, match="ray address must be.*'localhost'"):
        RayExecutor(address="localhost")  # checked before Ray is imported
    assert RayExecutor(address="ray://head:10001").address == "ray://head:10001"


def test_local_and_processes_give_identical_results(process_pool):
    local = dict(run_jobs(jobs_mod.episode, episode_jobs(), executor="local", shared=shared_objects(),
                          progress=False))
    procs = dict(run_jobs(jobs_mod.episode, episode_jobs(), executor=process_pool, progress=False))
    assert list(local) == list(episode_jobs())  # local runs the jobs in order
    assert set(procs) == set(local)
    assert all(same(procs[k], local[k]) for k in local)
    assert local[("ep", 10)]["states"].shape == (EPISODE_STEPS, 5)
    assert not same(local[("ep", 10)]["states"], local[("ep", 11)]["states"])  # the seed matters


def test_ordered_results_come_in_job_order(tmp_path, process_pool):
    out = list(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 6), executor=process_pool, progress=False,
                        ordered=True))
    assert [k for k, _ in out] == list(range(6)) and all(r["shared"] == "models" for _, r in out)
    with pytest.raises(ValueError, match="shared objects go to Executor.open"):
        list(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 1), executor=process_pool, shared={}))


def test_ray_local_instance_gives_the_same_results_as_local(tmp_path):
    pytest.importorskip("ray", reason='Ray is not installed (pip install "diffusion-safe[ray]"): '
                                      "the ray backend's equivalence test did not run")
    local = dict(run_jobs(jobs_mod.episode, episode_jobs(), executor="local", shared=shared_objects(),
                          progress=False))
    with JobStore(tmp_path / "store", config={"sweep": "ray"}) as store, \
            RayExecutor(workers=2).open(shared_objects()) as pool:
        remote = dict(run_jobs(jobs_mod.episode, episode_jobs(), executor=pool, store=store, progress=False))
        assert set(remote) == set(local) and all(same(remote[k], local[k]) for k in local)
        assert remote[("ep", 10)]["states"].flags.writeable  # the driver's own copy, not Ray's object store
        assert len(store) == len(local)
        arm(tmp_path, "die", 1)  # an actor whose process dies is replaced, and its job runs again
        out = dict(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 3), executor=pool, progress=False))
        assert sorted(out) == [0, 1, 2] and out[1]["shared"] == "models"
        assert jobs_mod.calls(tmp_path) == {0: 1, 1: 2, 2: 1}
    import ray

    assert not ray.is_initialized()  # the instance it started is shut down


# --- the store: resume, refusal ------------------------------------------------------------------------------------

def test_store_refuses_another_sweeps_folder(tmp_path):
    with JobStore(tmp_path / "s", config={"episodes": 3, "humans": ("a", "b")}) as store:
        store.put("k", 1)
    with pytest.raises(StoreMismatchError, match="different sweep.*fields that differ: episodes"):
        JobStore(tmp_path / "s", config={"episodes": 4, "humans": ("a", "b")})
    with JobStore(tmp_path / "s", config={"episodes": 3, "humans": ["a", "b"]}) as store:  # the same config
        assert store.get("k") == 1 and store.keys() == ["k"]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="is not a job store"):
        JobStore(tmp_path / "other", config={})
    assert config_fingerprint({"a": 1}) != config_fingerprint({"a": 2})


def test_store_is_held_by_one_process_at_a_time(tmp_path):
    with JobStore(tmp_path / "s", config={}):
        with pytest.raises(BlockingIOError, match="open in another process"):
            JobStore(tmp_path / "s", config={})
    JobStore(tmp_path / "s", config={}).close()  # released


def test_arguments_are_checked_when_called():
    with pytest.raises(TypeError, match="job key must be"):
        run_jobs(jobs_mod.counting, [(1.5, {})], progress=False)
    with pytest.raises(TypeError, match="job key must be"):
        run_jobs(jobs_mod.counting, [(True, {})], progress=False)  # True == 1: refused, not confused
    with pytest.raises(ValueError, match="job key 'a' is given twice"):
        run_jobs(jobs_mod.counting, [("a", {}), ("a", {})], progress=False)
    with pytest.raises(ValueError, match="retries must be an int >= 0, got -1"):
        run_jobs(jobs_mod.counting, [], retries=-1, progress=False)
    with pytest.raises(ValueError, match="unknown backend 'gpu'"):
        run_jobs(jobs_mod.counting, [], executor="gpu")


@pytest.mark.parametrize("backend", ["local", "processes"])
def test_interrupted_sweep_resumes_without_rerunning_finished_jobs(tmp_path, backend, request):
    n, k = 6, 3
    arm(tmp_path, "interrupt", k)
    # The processes' pool stays open across the interrupt, as when a caller catches it and goes on.
    executor, shared = (make_executor("local"), shared_objects()) if backend == "local" else \
        (request.getfixturevalue("process_pool"), None)
    with JobStore(tmp_path / "store", config={"n": n}) as store:
        with pytest.raises(KeyboardInterrupt):
            for _ in run_jobs(jobs_mod.counting, counting_jobs(tmp_path, n), executor=executor, store=store,
                              shared=shared, progress=False):
                pass
        finished = set(store.keys())
    assert k not in finished and (backend != "local" or finished == set(range(k)))
    with JobStore(tmp_path / "store", config={"n": n}) as store:
        results = dict(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, n), executor=executor, store=store,
                                shared=shared, progress=False))
    assert sorted(results) == list(range(n))
    assert all(results[i]["square"][0] == i * i and results[i]["shared"] == "models" for i in range(n))
    counts = jobs_mod.calls(tmp_path)
    assert all(counts[i] == 1 for i in finished)  # resumed from the store, not run again
    assert counts[k] == 2


KILLED_RUN = textwrap.dedent("""
    import sys
    sys.path[:0] = [{tests!r}, {root!r}]
    import executor_jobs
    from dsafe_agents.executors import JobStore, make_executor, run_jobs
    import os
    jobs = {{i: {{"i": i, "dir": {dir!r}, "main_pid": os.getpid()}} for i in range({n})}}
    with JobStore({store!r}, config={{"n": {n}}}) as store:
        for _ in run_jobs(executor_jobs.counting, jobs, executor=make_executor({backend!r}, workers={workers}),
                          store=store, progress=False):
            pass
""")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("backend, workers", [("local", 1), ("processes", 2)])
def test_sweep_killed_by_a_signal_resumes(tmp_path, backend, workers):
    n, k = 6, 3
    arm(tmp_path, "kill", k)
    store_dir = tmp_path / "store"
    script = KILLED_RUN.format(tests=str(TESTS), root=str(ROOT), dir=str(tmp_path), n=n, store=str(store_dir),
                               backend=backend, workers=workers)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr
    with JobStore(store_dir, config={"n": n}) as store:
        finished = set(store.keys())
        assert k not in finished and len(finished) < n
        assert backend != "local" or finished == set(range(k))
        results = dict(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, n), executor="local", store=store,
                                progress=False))
    assert sorted(results) == list(range(n)) and all(results[i]["square"][0] == i * i for i in range(n))
    counts = jobs_mod.calls(tmp_path)
    assert all(counts[i] == 1 for i in finished)
    # The killed run's worker processes notice that it is gone and exit.
    workers_pids = {int(p.name.split(".")[2]) for p in tmp_path.glob("pid.*")} - {os.getpid()}
    deadline = time.monotonic() + KILL_WAIT_S
    while any(_pid_alive(p) for p in workers_pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_pid_alive(p) for p in workers_pids)


def test_progress_bar_counts_resumed_jobs(tmp_path, capsys):
    with JobStore(tmp_path / "store", config={}) as store:
        store.put(0, {"i": 0})
        store.put(1, {"i": 1})
        out = dict(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 4), store=store, desc="drives"))
    assert sorted(out) == [0, 1, 2, 3] and out[0] == {"i": 0}  # resumed results are the stored ones
    err = capsys.readouterr().err
    assert "drives:  50%" in err and "2/4" in err and "4/4" in err
    assert set(jobs_mod.calls(tmp_path)) == {2, 3}


# --- failures ------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["local", "processes"])
def test_flaky_job_is_retried(tmp_path, backend, capsys, request):
    arm(tmp_path, "flaky", 2)
    executor = "local" if backend == "local" else request.getfixturevalue("process_pool")
    out = dict(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 4), executor=executor, retries=1,
                        progress=False))
    assert sorted(out) == [0, 1, 2, 3] and out[2]["square"][0] == 4
    assert jobs_mod.calls(tmp_path) == {0: 1, 1: 1, 2: 2, 3: 1}
    err = capsys.readouterr().err
    assert "job 2 failed (attempt 1 of 2)" in err and "RuntimeError: job 2 is flaky" in err


def test_failed_job_is_listed_after_the_others_are_kept(tmp_path):
    arm(tmp_path, "fail", 1)
    arm(tmp_path, "flaky", 3)
    got = []
    with JobStore(tmp_path / "store", config={}) as store:
        with pytest.raises(JobsFailed) as e:
            for key, _ in run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 5), store=store, retries=1,
                                   progress=False):
                got.append(key)
        assert sorted(got) == [0, 2, 3, 4] and sorted(store.keys()) == [0, 2, 3, 4]
        assert list(e.value.failures) == [1] and "ValueError: job 1 always fails" in str(e.value)
        assert "ValueError: job 1 always fails" in store.failures()[1]
        (tmp_path / "arm.fail.1").unlink()  # mended: a re-run runs only the failed job
        assert sorted(k for k, _ in run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 5), store=store,
                                             progress=False)) == [0, 1, 2, 3, 4]
        assert store.failures() == {}
    assert jobs_mod.calls(tmp_path) == {0: 1, 1: 3, 2: 1, 3: 2, 4: 1}


def test_dead_worker_process_is_replaced_and_its_job_retried(tmp_path, process_pool):
    arm(tmp_path, "die", 1)
    out = dict(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 4), executor=process_pool, retries=2,
                        progress=False))
    assert sorted(out) == [0, 1, 2, 3] and out[1]["square"][0] == 1
    assert jobs_mod.calls(tmp_path)[1] == 2
    again = dict(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 2), executor=process_pool, progress=False))
    assert sorted(again) == [0, 1] and again[1]["square"][0] == 1  # the pool goes on with new workers


def test_fail_fast_raises_the_jobs_own_exception(tmp_path, process_pool):
    arm(tmp_path, "fail", 0)
    with pytest.raises(ValueError, match="job 0 always fails") as e:
        list(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 3), executor=process_pool, retries=0,
                      fail_fast=True, progress=False))
    assert any("in job 0; the worker's traceback" in note for note in e.value.__notes__)


def test_store_refuses_a_result_it_cannot_keep(tmp_path):
    with JobStore(tmp_path / "store", config={}) as store:
        with pytest.raises(TypeError, match="result of job 0.*shared.*object"):
            list(run_jobs(jobs_mod.counting, counting_jobs(tmp_path, 2), shared={"name": object()}, store=store,
                          progress=False))
        assert len(store) == 0


# --- the model pool of the benchmark and the trigger calibration ----------------------------------------------------

@pytest.mark.parametrize("workers", [1, 2])
def test_model_pool_gives_each_job_the_models(workers):
    with model_pool({"m": 1}, workers, ordered=True) as run:
        assert list(run(jobs_mod.with_models, range(5))) == [(i, {"m": 1}) for i in range(5)]
        assert sorted(run(jobs_mod.with_models, [7, 8])) == [(7, {"m": 1}), (8, {"m": 1})]  # the same workers
        with pytest.raises(ValueError, match="negative job -1"):
            list(run(jobs_mod.with_models, [1, -1]))
