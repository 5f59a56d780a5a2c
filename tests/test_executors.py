"""The executors: `--executor local` (this process, or worker processes) and `--executor ray`
give the same stages, bit for bit; the driver is the only writer; asking for Ray without it installed is
one line that says how to install it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from cli_helpers import STORE, assert_user_error, run_json, store_state

TINY = ["--episodes", "3", "--set", "explore.episodes=3", "--set", "explore.partitions=10,10",
        "--set", "explore.explore_partitions=3,3", "--set", "dqn.learning_starts=100", "--allow-flat-potential"]
SWEEP = ["sweep", "--method", "dqn,upsa", "--grid", "shaping.omega=0.1,1", "--seeds", "0-2", *TINY]


def test_ray_not_installed_is_one_line_and_writes_nothing(cli, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as where it is not installed
    for args in (["train", "--method", "dqn", "--episodes", "1", "--executor", "ray"],
                 ["sweep", "--method", "dqn", "--episodes", "1", "--executor", "ray"],
                 ["sweep", "--method", "dqn", "--episodes", "1", "--executor", "ray", "--dry-run"]):
        assert_user_error(cli, tmp_path / STORE, args, "pip install 'abshape[ray]'")  # no store: none is made
        assert store_state(tmp_path / STORE) is None
    run_json(cli, "train", "--method", "dqn", "--episodes", "1")
    on_a_cluster = ["train", "--method", "dqn", "--seeds", "0-1", "--episodes", "1", "--executor", "ray",
                    "--ray-address", "10.0.0.1:6379"]
    assert_user_error(cli, tmp_path / STORE, on_a_cluster, "make install RAY=1")


def test_the_library_says_the_same(fresh_store, monkeypatch):
    from abshape_cli.errors import AbshapeError
    from abshape_cli.pipeline.stages import train_stage
    from abshape_cli.presets import preset

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(AbshapeError, match=r"needs Ray, which is not installed: pip install 'abshape\[ray\]'"):
        train_stage(fresh_store, "dqn", preset("MountainCar-v0"), [0, 1], executor="ray")
    assert fresh_store.stages() == []


@pytest.mark.parametrize("args, message", [
    (["--executor", "spark"], "unknown executor 'spark'; choose one of: local, ray"),
    (["--ray-address", "10.0.0.1:6379"], "--ray-address 10.0.0.1:6379 is for --executor ray"),
    (["--jobs", "0", "--executor", "ray"], "--jobs must be at least 1"),
])
def test_bad_executor_options(cli, tmp_path, args, message):
    run_json(cli, "train", "--method", "dqn", "--episodes", "1")
    for command in ("train", "sweep"):
        assert_user_error(cli, tmp_path / STORE, [command, "--method", "dqn", "--episodes", "1", *args], message)


def _same_runs(tmp_path, a: str, b: str, runs: list[dict]) -> None:
    """The stages of ``runs`` in stores ``a`` and ``b``: the same metrics (but the clock), artifacts, summaries."""
    import numpy as np

    from abshape_cli.pipeline.artifacts import load_npz
    from abshape_cli.results import metrics_frame
    from abshape_cli.store import open_store

    x, y = open_store(tmp_path / a), open_store(tmp_path / b)
    ids = {stage["id"] for run in runs for stage in run["stages"]}
    assert len(ids) == 3 * 3 + 3 * 2 + 3  # explore, amdp, solve per seed; two ω of upsa and one dqn per seed
    for sid in ids:
        sx, sy = x.get(sid), y.get(sid)
        assert sx["status"] == sy["status"] == "done"
        drop = [c for c in ("time_s",) if c in metrics_frame(x, sid)]
        assert metrics_frame(x, sid).drop(columns=drop).equals(metrics_frame(y, sid).drop(columns=drop))
        steady = {k: v for k, v in sx["summary"].items() if not any(w in k for w in ("second", "per_s", "batch"))}
        assert steady == {k: v for k, v in sy["summary"].items() if k in steady}
        for artifact in x.artifacts(sid):
            name = artifact["name"]
            if name.endswith(".npz"):  # a zip: its members' dates are the time of writing
                a, b = (load_npz(store.read_artifact(sid, name), name) for store in (x, y))
                assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a if "time" not in k)
            else:
                assert x.read_artifact(sid, name) == y.read_artifact(sid, name)


@pytest.mark.slow  # Ray's start-up and its workers' first import of torch: 10-30 s on 2 cores
def test_ray_trains_the_seeds_this_process_trains(cli, tmp_path):
    """`train --executor ray` on a local Ray instance of 2 CPUs: the stages of a run in this process, bit for bit."""
    pytest.importorskip("ray")
    args = ["train", "--method", "dqn", "--seeds", "0-1", "--episodes", "2", "--set", "dqn.learning_starts=100"]
    here = run_json(cli, *args, "--store", "here")
    on_ray = run_json(cli, *args, "--store", "ray", "--executor", "ray", "--jobs", "2")
    assert [r["id"] for r in here] == [r["id"] for r in on_ray] and all(not r["reused"] for r in on_ray)
    from abshape_cli.results import metrics_frame
    from abshape_cli.store import open_store

    stores = ("here", "ray")
    for run in here:
        frames = [metrics_frame(open_store(tmp_path / name), run["id"]).drop(columns="time_s") for name in stores]
        assert frames[0].equals(frames[1])
        weights = [(tmp_path / name / "artifacts" / run["id"] / "q_network.pt").read_bytes() for name in stores]
        assert weights[0] == weights[1]


@pytest.mark.slow
def test_ray_and_local_executors_give_the_same_stages(cli, tmp_path):
    """The same sweep in this process, on 2 worker processes and on a local Ray instance of 2 CPUs: the same
    stage ids, and identical metrics and weights (the clock aside)."""
    pytest.importorskip("ray")
    inline = run_json(cli, *SWEEP, "--store", "inline")["points"]
    pool = run_json(cli, *SWEEP, "--store", "pool", "--jobs", "2")["points"]
    on_ray = run_json(cli, *SWEEP, "--store", "ray", "--executor", "ray", "--jobs", "2")["points"]
    assert [r["id"] for r in inline] == [r["id"] for r in pool] == [r["id"] for r in on_ray]
    assert [[s["id"] for s in r["stages"]] for r in inline] == [[s["id"] for s in r["stages"]] for r in on_ray]
    assert all(s["status"] == "done" and not s["reused"] for r in on_ray for s in r["stages"])
    _same_runs(tmp_path, "inline", "ray", inline)
    _same_runs(tmp_path, "inline", "pool", inline)
    again = run_json(cli, *SWEEP, "--store", "ray", "--executor", "ray")["points"]  # all reused: Ray is never started
    assert all(r["reused"] for r in again)
    [trained] = run_json(cli, "train", "--method", "upsa", "--seed", "2", "--set", "shaping.omega=1", *TINY,
                         "--store", "train-ray", "--executor", "ray")
    assert trained["id"] == inline[-1]["id"]


def _abshape() -> str:
    return os.path.join(os.path.dirname(sys.executable), "abshape")


def _ray_tasks() -> list[int]:
    found = subprocess.run(["pgrep", "-f", "ray::seed_job"], capture_output=True, text=True).stdout.split()
    return [int(pid) for pid in found]


@pytest.mark.slow
def test_a_worker_killed_mid_task_is_retried_and_no_partial_stage_is_stored(tmp_path):
    """kill -9 a Ray worker while it trains; Ray runs its task again, the sweep completes, and
    every stage is the one an undisturbed local run stores."""
    pytest.importorskip("ray")
    args = ["sweep", "--method", "dqn", "--seeds", "0-3", "--episodes", "60", "--jobs", "2", "--json"]
    process = subprocess.Popen([_abshape(), *args, "--store", str(tmp_path / "ray"), "--executor", "ray"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not _ray_tasks():
        time.sleep(0.2)
    time.sleep(2.0)  # well into training
    victims = _ray_tasks()
    assert victims, "no Ray task found"
    os.kill(victims[0], signal.SIGKILL)
    out, err = process.communicate(timeout=600)
    assert process.returncode == 0, err
    local = subprocess.run([_abshape(), *args, "--store", str(tmp_path / "local")], capture_output=True, text=True)
    assert local.returncode == 0, local.stderr
    on_ray, alone = json.loads(out)["points"], json.loads(local.stdout)["points"]
    assert [r["id"] for r in on_ray] == [r["id"] for r in alone] and all(r["status"] == "done" for r in on_ray)
    from abshape_cli.results import metrics_frame
    from abshape_cli.store import open_store

    x, y = open_store(tmp_path / "ray"), open_store(tmp_path / "local")
    assert {s["status"] for s in x.stages()} == {"done"} and len(x.stages()) == 4
    for run in on_ray:
        assert metrics_frame(x, run["id"]).drop(columns="time_s").equals(
            metrics_frame(y, run["id"]).drop(columns="time_s"))


@pytest.mark.slow
def test_ctrl_c_on_ray_keeps_finished_stages_and_marks_the_running_ones_interrupted(tmp_path):
    """As on the local executor (test_crash): exit 130 within 2 s, training marked interrupted."""
    pytest.importorskip("ray")
    from test_crash import _interrupt_during_training

    code, seconds, err, statuses = _interrupt_during_training(tmp_path, ["--seeds", "0-1", "--executor", "ray"])
    assert code == 130 and seconds < 2.0, (code, seconds, err)
    assert "run the same command again" in err and "Traceback" not in err, err
    assert statuses == {"explore": {"done"}, "amdp": {"done"}, "solve": {"done"}, "train": {"interrupted"}}, statuses


def test_task_map_on_ray_stores_the_shared_function_once():
    """A TaskMap's function (World Models' ~7 MB evaluator) goes to the Ray object store once per call,
    not with every task, and each task still gets it whole."""
    pytest.importorskip("ray")
    import functools

    import numpy as np

    from abshape_cli.executors import Choice, TaskMap

    weights = np.arange(1_000_000, dtype=np.float64)  # 8 MB
    executor = Choice("ray").start(2)
    shares: list[int] = []
    share = executor.share
    executor.share = lambda value: shares.append(1) or share(value)  # type: ignore[method-assign]
    tasks = TaskMap(lambda: executor, failed=lambda error: error)
    try:
        assert tasks(functools.partial(np.take, weights), [3, 999_999, 17, 5]) == [3.0, 999_999.0, 17.0, 5.0]
    finally:
        tasks.close()
    assert shares == [1]
