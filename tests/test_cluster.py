"""``--ray`` (marl_harvest/cluster.py): a local Ray with two CPUs gives the same deterministic
results as a local run, survives a worker that dies, resumes, and refuses bad input in one
line (exit 2)."""

from __future__ import annotations

import json
import os
import socket
import sys
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from marl_harvest.cli import main  # noqa: E402
from marl_harvest.cluster import JobFolder, Task, connect, disconnect, run_tasks  # noqa: E402
from marl_harvest.errors import HarvestError  # noqa: E402


class _Bar:
    def __init__(self) -> None:
        self.n = 0

    def update(self, k: int) -> None:
        self.n += k


def _points(path: Path) -> dict:
    d = json.loads((path / "pareto.json").read_text())
    return {(c["name"], p["method"], p["budget"]): p["makespans"] for c in d["scenarios"]
            for p in c["points"]}  # fmt: skip


@pytest.mark.slow
def test_pareto_and_evaluate_on_ray_match_a_local_run(tmp_path):
    job = ["experiment", "pareto", "--instances", "7", "--budgets", "greedy",
           "--scenarios", "cube10_2arm"]  # fmt: skip
    assert main([*job, "--out-dir", str(tmp_path / "local"), "--jobs", "1"]) == 0
    folder = tmp_path / "tasks"
    ray_job = [*job, "--out-dir", str(tmp_path / "ray"), "--ray", "--resume", str(folder)]
    assert main(ray_job) == 0
    local, remote = _points(tmp_path / "local"), _points(tmp_path / "ray")
    assert local.keys() == remote.keys() and len(local) >= 4
    assert local == remote  # greedy methods and the exact search: bit for bit
    assert len(list(folder.glob("*__*.json"))) == len(local) * 2  # 7 instances: 2 chunks
    # A rerun with the same folder skips every finished task (and gives the same front).
    assert main([*ray_job[:-5], "--out-dir", str(tmp_path / "again"), "--ray", "--resume",
                 str(folder)]) == 0  # fmt: skip
    assert _points(tmp_path / "again") == local
    # A finished task's file that was tampered with is one line, exit 2, naming it.
    victim = sorted(folder.glob("*__*.json"))[0]
    victim.write_text('{"makespans": "x"}')
    assert main([*ray_job[:-5], "--out-dir", str(tmp_path / "bad"), "--ray", "--resume",
                 str(folder)]) == 2  # fmt: skip
    ev = ["evaluate", "--count", "12", "--methods",
          "nearest_neighbour,random,policy:policies/cube10_2arm_multi.pt"]  # fmt: skip
    assert main([*ev, "--out-dir", str(tmp_path / "ev_local")]) == 0
    assert main([*ev, "--out-dir", str(tmp_path / "ev_ray"), "--ray"]) == 0
    name = "cube10_2arm_n12_s0/makespans.csv"
    assert (tmp_path / "ev_local" / name).read_text() == (tmp_path / "ev_ray" / name).read_text()


def _dies_once(marker: str, x: int) -> int:
    """A task whose first run kills its worker process (as a crashed node would)."""
    if x == 1 and not os.path.exists(marker):
        Path(marker).write_text("died")
        os._exit(1)
    return x * 10


def _fails(x: int) -> int:
    raise ValueError(f"bad instance {x}")


def _never(x: int) -> int:
    raise AssertionError("a finished task ran again")


@pytest.fixture(scope="module")
def local_ray():
    # The tasks below live in this test module, which the workers cannot import: send them.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    r = connect(None, num_cpus=2)
    yield r
    disconnect(r)


@pytest.mark.slow
def test_a_worker_that_dies_is_retried_and_the_job_completes(local_ray, tmp_path):
    marker = str(tmp_path / "marker")
    tasks = [Task(f"t{i}", f"task {i}", 1, (marker, i)) for i in range(4)]
    bar = _Bar()
    assert run_tasks(local_ray, _dies_once, tasks, None, bar) == [0, 10, 20, 30]
    assert Path(marker).read_text() == "died" and bar.n == 4


@pytest.mark.slow
def test_a_failing_task_names_what_it_was_doing(local_ray):
    tasks = [Task("t0", "ortools 0.1 on instances 5..9", 5, (7,))]
    with pytest.raises(
        HarvestError, match="ortools 0.1 on instances 5..9 failed: .*bad instance 7"
    ):
        run_tasks(local_ray, _fails, tasks, None, _Bar())


@pytest.mark.slow
def test_finished_tasks_are_skipped_and_another_jobs_folder_is_refused(local_ray, tmp_path):
    folder = JobFolder(tmp_path / "job", {"job": 1})
    tasks = [Task("a", "a", 1, (1,)), Task("b", "b", 1, (2,))]
    for t, r in zip(tasks, ([1], {"x": 2}), strict=True):
        folder.save(t, r)
    assert run_tasks(local_ray, _never, tasks, JobFolder(tmp_path / "job", {"job": 1}),
                     _Bar()) == [[1], {"x": 2}]  # fmt: skip
    with pytest.raises(HarvestError, match="another job's results"):
        JobFolder(tmp_path / "job", {"job": 2})
    assert not list((tmp_path / "job").glob(".*"))  # no temp file left behind


@pytest.mark.slow
def test_a_cluster_without_the_project_is_one_line(local_ray):
    with pytest.raises(HarvestError, match="workers cannot run no_such_package_xyz"):
        connect(None, num_cpus=1, package="no_such_package_xyz")
    connect(None, num_cpus=2)  # the fixture's Ray for the other tests


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])  # closed once the socket is


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--ray", f"127.0.0.1:{_closed_port()}"], "nothing answers there"),
        (["--ray", "nonsense"], "expected local, auto, or HOST:PORT"),
        (["--ray", ""], "expected local, auto, or HOST:PORT"),
        (["--ray", "a" * 5000 + ":1"], "expected local, auto, or HOST:PORT"),
        (["--ray", "--resume", ""], "--resume: an empty path"),
        (["--resume", "d"], "add --ray"),
        (["--ray", "--jobs", "2"], "choose one"),
    ],
)
def test_bad_ray_arguments_exit_2_with_one_line(extra, message, tmp_path, capsys):
    argv = ["experiment", "pareto", "--instances", "1", "--budgets", "greedy", "--scenarios",
            "cube10_2arm", "--out-dir", str(tmp_path), *extra]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_ray_without_the_extra_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails, as where it is missing
    argv = ["evaluate", "--count", "2", "--methods", "nearest_neighbour", "--out-dir",
            str(tmp_path), "--ray"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'marl-harvest[ray]'" in err[0]


@pytest.mark.slow
def test_uncertainty_on_ray_matches_a_local_run(tmp_path):
    """The slow parts (replanning, the hindsight search) as Ray tasks: the same hindsight
    optima, and every trace still checked."""
    base = ["experiment", "uncertainty", "--quick"]
    assert main([*base, "--out-dir", str(tmp_path / "local")]) == 0
    assert main([*base, "--out-dir", str(tmp_path / "ray"), "--ray"]) == 0
    runs = [json.loads((tmp_path / d / "uncertainty.json").read_text()) for d in ("local", "ray")]
    keep = ("hindsight", "nominal_plan", "expected_plan", "policy", "nearest_neighbour")
    a, b = ([(r["scenario"], r["method"], r["makespan"]) for r in d["runs"] if r["method"] in keep]
            for d in runs)  # fmt: skip
    assert a == b and len(a) > 10
    assert runs[1]["counts"]["trace_violations"] == 0


@pytest.mark.slow
def test_arms_on_ray_matches_a_local_run(tmp_path):
    """The experiments built on Runner (arms, arm_improvement, generalisation, tree): each run
    of a named method goes to Ray in the local chunks; untimed methods agree to the bit."""
    base = ["experiment", "arms", "--quick"]
    assert main([*base, "--out-dir", str(tmp_path / "local")]) == 0
    assert main([*base, "--out-dir", str(tmp_path / "ray"), "--ray"]) == 0
    a, b = (
        json.loads((tmp_path / d / "arms.json").read_text())["results"] for d in ("local", "ray")
    )
    untimed = [m for m in a if m in ("nearest_neighbour", "cube20_2arm_multi", "general_multi")]
    keep = ("mean", "std", "invalid")
    for m in untimed:
        for k, row in a[m]["by_arms"].items():
            assert {x: row[x] for x in keep} == {x: b[m]["by_arms"][k][x] for x in keep}, (m, k)
    assert untimed
