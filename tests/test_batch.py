"""``splatkit batch``: Ray and sequential runs agree bit for bit; retries, failures and resuming."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace

import pytest

from splatkit.batching import batch
from splatkit.batching.ray_runner import default_cpus_per_task
from splatkit.batching.tasks import FAULT_ENV, find_instances, injected_faults
from splatkit.change import DetectConfig
from splatkit.errors import ConfigError, InputError

FAST = DetectConfig(ref_iterations=40, change_iterations=20, aug_iterations=10, feature_size=224)
NAMES = ["Tiny/Instance_1", "Tiny2/Instance_1"]


@pytest.fixture(scope="module")
def suite2(tiny_suite, tmp_path_factory):
    """Two instances: the tiny suite's and a copy of it (same files and times: the same stage keys)."""
    root = tmp_path_factory.mktemp("suite2")
    for scene in ("Tiny", "Tiny2"):
        shutil.copytree(tiny_suite / "Tiny", root / scene)
    return root


@pytest.fixture(scope="module")
def sequential(tiny_suite, tmp_path_factory):
    """The tiny suite's batch with ``ray="none"``."""
    out = tmp_path_factory.mktemp("runs_none")
    return out, batch(tiny_suite, out=out, config=FAST, ray="none", progress=False)


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 1024**2, log_to_driver=False)
    yield ray
    ray.shutdown()


def methods(run_dir):
    return json.loads((run_dir / "metrics.json").read_text())["methods"]


def test_ray_matches_sequential_and_retries_a_failed_attempt(tiny_suite, sequential, ray_cluster, tmp_path,
                                                             monkeypatch):
    seq_out, seq = sequential
    assert [r.status for r in seq.results] == ["done"]
    monkeypatch.setenv(FAULT_ENV, "Tiny/Instance_1:1")
    result = batch(tiny_suite, out=tmp_path, config=FAST, ray="local", progress=False)
    assert [(r.status, r.attempts) for r in result.results] == [("done", 2)]
    assert methods(tmp_path / NAMES[0]) == methods(seq_out / NAMES[0])  # exactly: the same floats
    assert (tmp_path / "suite_long.csv").read_text() == (seq_out / "suite_long.csv").read_text()
    log = (tmp_path / NAMES[0] / "batch.log").read_text()
    assert "InjectedFault" in log and "attempt 2" in log
    record = json.loads((tmp_path / "suite.json").read_text())
    assert record["n_instances"] == 1 and "git_commit" in record["provenance"]
    assert (tmp_path / "suite.md").is_file()


def test_default_cpus_per_task_shares_the_cluster_among_the_tasks():
    assert default_cpus_per_task([2], 20) == 1  # more tasks than cores: side by side, one thread each
    assert default_cpus_per_task([2], 2) == 1
    assert default_cpus_per_task([2], 1) == 2  # one task: every core
    assert default_cpus_per_task([8, 8, 8], 4) == 6  # 24 CPUs among 4 tasks
    assert default_cpus_per_task([4, 16], 1) == 4  # never more than the smallest node has
    assert default_cpus_per_task([0, 8], 2) == 4  # a head without CPUs takes no tasks
    assert default_cpus_per_task([0], 3) == 1


def test_two_tasks_on_two_cpus_run_side_by_side_with_the_sequential_numbers(suite2, sequential, ray_cluster,
                                                                              tmp_path):
    seq_out, _ = sequential
    result = batch(suite2, out=tmp_path, config=FAST, ray="local", progress=False)
    assert [r.status for r in result.results] == ["done", "done"]
    workers = set()
    for name in NAMES:
        log = (tmp_path / name / "batch.log").read_text()
        assert ", 1 thread(s)," in log
        workers.add(re.search(r"pid (\d+)", log).group(1))
        # One thread here, the machine's cores in the sequential run: the same floats.
        assert methods(tmp_path / name) == methods(seq_out / NAMES[0])
    assert len(workers) == 2  # two Ray workers, one task each


def test_always_failing_task_is_reported_and_finished_ones_are_read(suite2, sequential, tmp_path, monkeypatch):
    seq_out, _ = sequential
    shutil.copytree(seq_out / NAMES[0], tmp_path / NAMES[0])  # as if interrupted after the first instance
    stamp = (tmp_path / NAMES[0] / "metrics.json").stat().st_mtime_ns
    monkeypatch.setenv(FAULT_ENV, "Tiny2/*:always")
    result = batch(suite2, out=tmp_path, config=FAST, ray="none", retries=1, progress=False)
    ok, bad = result.results
    assert ok.status == "cached" and (tmp_path / NAMES[0] / "metrics.json").stat().st_mtime_ns == stamp
    assert bad.status == "failed" and bad.attempts == 2 and "InjectedFault" in bad.error
    assert bad.task.log_path.is_file()
    record = json.loads((tmp_path / "suite.json").read_text())
    assert {row["scene"] for row in record["long"]} == {"Tiny"}
    assert str(bad.task.log_path) in record["failed"][NAMES[1]]


def test_interrupted_run_resumes_from_its_stage_cache(suite2, sequential, tmp_path):
    seq_out, _ = sequential
    shutil.copytree(seq_out / NAMES[0], tmp_path / NAMES[1])  # Tiny2 is a copy of Tiny
    (tmp_path / NAMES[1] / "metrics.json").unlink()  # every stage finished, the outputs not written
    result = batch(suite2, out=tmp_path, config=FAST, instances="Tiny2/*", ray="none", progress=False)
    (run,) = result.results
    assert run.status == "done"
    assert all(run.summary["stage_seconds"][s] == 0 for s in ("reference", "candidates", "change", "augment"))
    assert methods(tmp_path / NAMES[1]) == methods(seq_out / NAMES[0])


def test_another_configuration_is_not_read_as_finished(suite2, sequential, tmp_path, monkeypatch):
    seq_out, _ = sequential
    shutil.copytree(seq_out / NAMES[0], tmp_path / NAMES[0])
    monkeypatch.setenv(FAULT_ENV, "*:always")  # a rerun would fail at once: shows it was attempted
    result = batch(suite2, out=tmp_path, config=DetectConfig(ref_iterations=41, change_iterations=20,
                                                             aug_iterations=10, feature_size=224),
                   instances="Tiny/*", ray="none", retries=0, progress=False)
    assert result.results[0].status == "failed"


def test_cli_reads_the_finished_runs(tiny_suite, sequential, capsys):
    from splatkit.cli import main

    seq_out, _ = sequential
    code = main(["batch", str(tiny_suite), "--out", str(seq_out), "--ray", "none", "--ref-iters", "40",
                 "--change-iters", "20", "--aug-iters", "10", "--feature-size", "224", "--quiet"])
    assert code == 0
    assert "mIoU / F1 per scene and instance" in capsys.readouterr().out


def test_inputs_from_a_csv_and_bad_inputs(suite2, tmp_path, monkeypatch):
    csv = tmp_path / "pairs.csv"
    csv.write_text("name,ref_dir,inf_dir\nsite/a,before,after\n")
    (name, ref, inf), = find_instances(csv)
    assert name == "site/a" and ref == tmp_path / "before" and inf == tmp_path / "after"
    csv.write_text("name,ref\nx,y\n")
    with pytest.raises(InputError, match="inf_dir"):
        find_instances(csv)
    with pytest.raises(ConfigError, match="--instances"):
        find_instances(suite2, "Nope/*")
    assert [n for n, _, _ in find_instances(suite2)] == NAMES
    with pytest.raises(ConfigError, match="--cpus-per-task"):
        batch(suite2, out=tmp_path / "x", ray="none", cpus_per_task=0, progress=False)
    monkeypatch.setenv(FAULT_ENV, "Tiny/*:2,other:always")
    assert injected_faults("Tiny/Instance_1") == 2 and injected_faults("Tiny2/Instance_1") == 0


def test_a_record_without_a_newer_field_matches_its_default():
    from splatkit.batching.tasks import config_matches

    recorded = FAST.to_dict()
    recorded.pop("feature_size")  # a metrics.json written before the field existed
    assert config_matches(recorded, replace(FAST, feature_size=518))
    assert not config_matches(recorded, FAST)  # FAST asks for 224
    assert not config_matches({**recorded, "feature_size": 300}, replace(FAST, feature_size=518))
