"""The scheduler: seeds trained in worker processes, and each stage recording the machine that computed it."""

import pytest

from cli_helpers import run_json


def test_two_jobs_train_seeds_in_worker_processes(cli):
    runs = run_json(cli, "train", "--method", "upsa", "--episodes", "1", "--explore-episodes", "2", "--seeds", "0-1",
                    "--allow-flat-potential",
                    "--jobs", "2", "--partitions", "10,10", "--explore-partitions", "3,3")
    assert [r["seed"] for r in runs] == [0, 1] and all(r["status"] == "done" and not r["reused"] for r in runs)
    serial = run_json(cli, "train", "--method", "upsa", "--episodes", "1", "--explore-episodes", "2",
                      "--allow-flat-potential",
                      "--seeds", "0-1", "--partitions", "10,10", "--explore-partitions", "3,3")
    assert [r["id"] for r in serial] == [r["id"] for r in runs] and all(r["reused"] for r in serial)


def test_a_stage_records_the_machine_of_the_process_that_computed_it(cli, monkeypatch):
    """A worker process started with torch's kernels lowered (ATEN_CPU_CAPABILITY=default) records that, not
    the driver's: ``computed_on`` is made where the stage is computed (runs repeat only on one kind of CPU)."""
    import torch

    from abshape_cli.machine import this_machine

    if torch.backends.cpu.get_cpu_capability() == "DEFAULT":
        pytest.skip("this CPU has no vector instructions torch uses: the worker's and the driver's look the same")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")  # read by the spawned workers' torch, not this one's
    runs = run_json(cli, "train", "--method", "dqn", "--episodes", "1", "--seeds", "0-1", "--no-batch-seeds",
                    "--jobs", "2")
    shown = [run_json(cli, "runs", "show", r["id"])["computed_on"] for r in runs]
    assert shown == [this_machine() | {"cpu_capability": "DEFAULT"}] * 2
