"""Security and data loss: no code runs from a file, nothing is clobbered, nothing half-written.

Each test plays an attacker or a careless user against the real commands and files.
"""

from __future__ import annotations

import os
import pickle
import signal
import stat
import subprocess
import sys
import textwrap
import threading

import pytest
import torch
from helpers import SCENARIOS_DIR

from marl_harvest.atomic import check_output, safe_file_name
from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.logging import Recorder, decisions_from_plan
from marl_harvest.policies import load_policy
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver
from marl_harvest.train import TrainConfig, train

CUBE = str(SCENARIOS_DIR / "cube10_2arm.toml")


class _Exploit:
    """A pickle that, loaded without ``weights_only``, creates a file (a harmless ``os.system``)."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted(path, marker, wrap=lambda x: x) -> None:
    with open(path, "wb") as f:
        pickle.dump(wrap(_Exploit(marker)), f)


def test_the_crafted_pickle_is_a_real_exploit(tmp_path):
    marker = tmp_path / "pwned"
    _crafted(tmp_path / "evil.pt", marker)
    with open(tmp_path / "evil.pt", "rb") as f:
        pickle.load(f)  # what weights_only=False would do
    assert marker.exists()


def test_a_crafted_pickle_does_not_run_as_a_policy(tmp_path):
    marker = tmp_path / "pwned"
    _crafted(tmp_path / "evil.pt", marker, lambda x: {"config": x, "state_dict": {}})
    with pytest.raises(HarvestError, match="not a policy file"):
        load_policy(tmp_path / "evil.pt")
    assert not marker.exists()


def _tiny(out, **kw) -> TrainConfig:
    base = {"updates": 2, "sample_size": 8, "pomo": 4, "val_every": 1, "val_size": 4,
            "embed_dim": 16, "hidden_dim": 16, "n_layers": 1, "threads": 1}  # fmt: skip
    return TrainConfig(**(base | kw | {"out": str(out)}))


def test_a_crafted_pickle_does_not_run_as_a_resumed_checkpoint(tmp_path, capsys):
    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    run.mkdir()
    _crafted(run / "last.pt", marker, lambda x: {"model": x})
    assert main(["train", "--resume", str(run), "--out", str(run), "--updates", "3"]) == 2
    err = capsys.readouterr().err
    assert not marker.exists()
    assert "not a training checkpoint" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "content,message",
    [(b"not a zip", "not a training checkpoint"), (None, "not found")],
    ids=["garbage", "missing"],
)
def test_a_bad_checkpoint_is_one_line(tmp_path, capsys, content, message):
    run = tmp_path / "run"
    run.mkdir()
    if content is not None:
        (run / "last.pt").write_bytes(content)
    assert main(["train", "--resume", str(run), "--out", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_resume_with_another_architecture_is_refused(tmp_path):
    train(_tiny(tmp_path / "a"))
    with pytest.raises(HarvestError, match="architecture differs"):
        train(_tiny(tmp_path / "a", resume=str(tmp_path / "a"), updates=3, embed_dim=32))


def test_resuming_a_finished_run_changes_nothing(tmp_path, capsys):
    run = tmp_path / "a"
    first = train(_tiny(run))
    files = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    again = train(_tiny(run, resume=str(run)))
    assert again["updates"] == first["updates"] == 2 and again["nothing_left"]
    assert "nothing left to do" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == files
    more = train(_tiny(run, resume=str(run), updates=3))  # and it still continues exactly
    assert more["updates"] == 3
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["update"] == 3 and len(ck["metrics"]) == 3


def _special_outputs(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    target = tmp_path / "target.json"
    target.write_text("keep me")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    out = [("fifo", fifo, stat.S_ISFIFO), ("symlink", link, stat.S_ISLNK)]
    out.append(("directory", tmp_path / "dir", stat.S_ISDIR))
    (tmp_path / "dir").mkdir()
    try:  # a character device like /dev/null, made in the temp folder (needs root)
        dev = tmp_path / "null"
        os.mknod(dev, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        out.append(("device", dev, stat.S_ISCHR))
    except PermissionError:
        pass
    return out


@pytest.mark.parametrize("command", ["generate", "solve"])
def test_special_files_as_out_are_left_as_they_were(tmp_path, capsys, command):
    inst = tmp_path / "i.json"
    assert main(["generate", "--scenario", CUBE, "--count", "2", "--out", str(inst)]) == 0
    for kind, path, is_kind in _special_outputs(tmp_path):
        before = os.lstat(path)
        if command == "generate":
            args = ["generate", "--scenario", CUBE, "--count", "2", "--out", str(path)]
        else:
            args = ["solve", "--instances", str(inst), "--method", "random", "--out", str(path)]
        capsys.readouterr()
        assert main(args) == 2, kind
        err = capsys.readouterr().err
        assert "refusing to replace" in err and len(err.strip().splitlines()) == 1, kind
        after = os.lstat(path)
        assert is_kind(after.st_mode) and after.st_ino == before.st_ino, kind
    assert (tmp_path / "target.json").read_text() == "keep me"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_an_output_equal_to_an_input_is_refused(tmp_path, capsys):
    inst = tmp_path / "i.json"
    main(["generate", "--scenario", CUBE, "--count", "2", "--out", str(inst)])
    before = inst.read_bytes()
    args = ["solve", "--instances", str(inst), "--method", "random", "--out", str(inst)]
    assert main(args) == 2
    assert "is the input" in capsys.readouterr().err and inst.read_bytes() == before
    scenario = tmp_path / "s.toml"
    scenario.write_text((SCENARIOS_DIR / "cube10_2arm.toml").read_text())
    text = scenario.read_text()
    args = ["generate", "--scenario", str(scenario), "--count", "2", "--out", str(scenario)]
    assert main(args) == 2
    assert "is the input" in capsys.readouterr().err and scenario.read_text() == text
    # The same file through another name (a hard link) is the same input.
    os.link(inst, tmp_path / "alias.json")
    with pytest.raises(HarvestError, match="is the input"):
        check_output(tmp_path / "alias.json", [inst])
    args = ["solve", "--instances", str(inst), "--method", "random"]
    assert main([*args, "--out", str(tmp_path / "alias.json")]) == 2
    assert inst.read_bytes() == before


def _no_temp_files(folder) -> bool:
    return not [p for p in folder.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_sigterm_during_solve_keeps_the_previous_plans_file(tmp_path):
    inst, out = tmp_path / "i.json", tmp_path / "p.json"
    main(["generate", "--scenario", CUBE, "--count", "40", "--out", str(inst)])
    out.write_text("previous plans")
    args = ["solve", "--instances", str(inst), "--method", "ortools", "--time-limit", "0.5"]
    # In-process, so the signal cannot arrive while the interpreter is still importing.
    timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGTERM))
    previous = signal.getsignal(signal.SIGTERM)
    try:
        timer.start()
        with pytest.raises(SystemExit) as stop:
            main([*args, "--out", str(out)])
    finally:
        timer.cancel()
        signal.signal(signal.SIGTERM, previous)
    assert stop.value.code == 143
    assert out.read_text() == "previous plans" and _no_temp_files(tmp_path)


def _plan_and_instance():
    inst = load_scenario(CUBE).generate(1, 0)[0]
    return inst, get_solver("nearest_neighbour").solve([inst], 0)[0]


def _record(path, inst, plan, stop_after: int | None = None, error=None) -> Recorder:
    rec = Recorder(path, inst, method="nn", seed=0, plan=plan)
    with rec:
        for i, (k, a, t) in enumerate(decisions_from_plan(inst, plan)):
            if stop_after is not None and i == stop_after:
                raise error
            rec.decide(k, a, t)
        rec.finish(plan.makespan)
    return rec


def test_a_failed_or_interrupted_rewrite_keeps_the_old_log(tmp_path):
    inst, plan = _plan_and_instance()
    path = tmp_path / "log.mcap"
    _record(path, inst, plan)
    old = path.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        _record(path, inst, plan, stop_after=3, error=KeyboardInterrupt())
    assert path.read_bytes() == old and _no_temp_files(tmp_path)
    with pytest.raises(RuntimeError):  # a crash: its partial log is kept beside the old one
        _record(path, inst, plan, stop_after=3, error=RuntimeError("policy crashed"))
    assert path.read_bytes() == old and _no_temp_files(tmp_path)
    assert (tmp_path / "log.aborted.mcap").stat().st_size > 0
    rec = _record(path, inst, plan)  # a good rewrite replaces it
    assert rec.path == path and path.read_bytes() != b"" and _no_temp_files(tmp_path)


@pytest.mark.slow
def test_sigterm_during_a_recording_keeps_the_old_log(tmp_path):
    inst, plan = _plan_and_instance()
    path = tmp_path / "log.mcap"
    _record(path, inst, plan)
    old = path.read_bytes()
    script = textwrap.dedent(f"""
        import sys, time
        from marl_harvest.atomic import exit_on_sigterm
        from marl_harvest.logging import Recorder, decisions_from_plan
        from marl_harvest.scenario import load_scenario
        from marl_harvest.solvers import get_solver
        exit_on_sigterm()
        inst = load_scenario({CUBE!r}).generate(1, 0)[0]
        plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
        with Recorder({str(path)!r}, inst, method="nn", seed=0, plan=plan) as rec:
            for k, a, t in decisions_from_plan(inst, plan)[:4]:
                rec.decide(k, a, t)
            print("recording", flush=True)
            time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "recording"
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == 143
    assert path.read_bytes() == old and _no_temp_files(tmp_path)


@pytest.mark.slow
def test_names_never_become_paths(tmp_path, capsys):
    for bad in ["../../x", "/etc/passwd", "..", ".hidden", "a/b\\c", ""]:
        name = safe_file_name(bad)
        assert "/" not in name and not name.startswith(".") and name
    evil = tmp_path / "evil.toml"
    text = (SCENARIOS_DIR / "cube10_2arm.toml").read_text()
    evil.write_text(text.replace('name = "cube10_2arm"', 'name = "../../escaped"'))
    assert 'name = "../../escaped"' in evil.read_text()
    out = tmp_path / "deep" / "er" / "out"
    args = ["evaluate", "--scenario", str(evil), "--count", "2", "--methods", "random"]
    assert main([*args, "--out-dir", str(out)]) == 2  # a scenario name is a plain name or refused
    assert "key 'name': '../../escaped' is not a plain name" in capsys.readouterr().err
    assert [p for p in tmp_path.rglob("*")] == [evil]
    # A method's label (free text) still becomes a file name only after sanitising.
    args = ["evaluate", "--scenario", str(SCENARIOS_DIR / "cube10_2arm.toml"), "--count", "2"]
    assert main([*args, "--methods", "nearest_neighbour+ls", "--out-dir", str(out)]) == 0
    written = [p for p in tmp_path.rglob("*") if p.is_file() and p != evil]
    assert written and all(out in p.parents for p in written), written
    assert any(p.name == "plans_nearest_neighbour+ls.json" for p in written), written
