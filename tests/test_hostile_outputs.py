"""Hostile and careless outputs: each exits 2 with one line naming the file and touches nothing.

One row per case. Every output flag of every command goes through one gate
(:class:`marl_harvest.atomic.OutputGate`): an output is checked against *all* of the command's
inputs (scenario, policy, instances, log, run folder, init file), an existing output that is
a symbolic link (dangling too), a directory or a device is refused rather than written
through or replaced, folders derived from a name (``--out-dir`` children, ``logs/``) are held
to the same rule, and two flags of one command may not name one file. A scenario's ``name``
and a published policy's ``--name`` are plain names, so no look-up or file leaves its folder.

Each row runs in an empty working folder holding only the files the row made; afterwards the
folder must be byte-for-byte as before (symbolic links still pointing where they pointed, their
targets unchanged), stderr one line with no traceback, naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest
import torch
from helpers import SCENARIOS_DIR, VECTORS

from marl_harvest import data
from marl_harvest.atomic import OutputGate, check_output, is_plain_name, plain_name
from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.policies.model import HarvestPolicy, PolicyConfig, save_policy

CUBE = SCENARIOS_DIR / "cube10_2arm.toml"
INST = VECTORS / "n6_m2_instances.json"

# --------------------------------------------------------------------------- file makers


def put(tmp: Path, rel: str, content: bytes | str = b"keep me\n") -> str:
    """A file at ``tmp/rel`` (folders made); returns its path as the user types it."""
    path = tmp / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return rel


def link(tmp: Path, rel: str, target: str = "target.txt", make_target: bool = True) -> str:
    """A symbolic link ``rel`` -> ``target`` (the target made with content unless asked not)."""
    if make_target:
        put(tmp, target, b"the link's target: keep me\n")
    path = tmp / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to(target if "/" not in rel else os.path.relpath(tmp / target, path.parent))
    return rel


def dir_link(tmp: Path, rel: str) -> str:
    """A symbolic link ``rel`` to a folder ``elsewhere/`` (made)."""
    folder(tmp, "elsewhere")
    return link(tmp, rel, "elsewhere", make_target=False)


def made(*_: object) -> str:
    """For files a row only makes (not an argument): the table drops the empty string."""
    return ""


def folder(tmp: Path, rel: str) -> str:
    (tmp / rel).mkdir(parents=True, exist_ok=True)
    return rel


def scenario(tmp: Path, rel: str = "s.toml", name: str | None = None) -> str:
    """A copy of cube10_2arm (10 targets, 2 arms), with another ``name`` line if asked."""
    text = CUBE.read_text()
    if name is not None:
        text = text.replace('name = "cube10_2arm"', f"name = {json.dumps(name)}")
    return put(tmp, rel, text)


def instances(tmp: Path, rel: str = "inst.json") -> str:
    doc = json.loads(INST.read_text())
    doc["instances"] = doc["instances"][:2]
    return put(tmp, rel, json.dumps(doc))


def policy(tmp: Path, rel: str = "pol.pt") -> str:
    """A tiny 2-arm policy file in the real format."""
    torch.manual_seed(0)
    net = HarvestPolicy(PolicyConfig(embed_dim=8, hidden_dim=8, n_layers=1))
    (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
    save_policy(tmp / rel, net)
    return rel


def run_folder(tmp: Path, rel: str = "run") -> str:
    """A finished training run as publish reads it: best.pt, last.pt, summary.json, metrics."""
    policy(tmp, f"{rel}/best.pt")
    put(tmp, f"{rel}/last.pt", (tmp / rel / "best.pt").read_bytes())
    summary = {"config": {"formulation": "multi", "seed": 0, "val_size": 1, "val_seed": 9},
               "updates": 1, "episodes": 1, "wall_s": 1.0, "best_val_makespan": 1.0,
               "git_commit": "x"}  # fmt: skip
    put(tmp, f"{rel}/summary.json", json.dumps(summary))
    put(tmp, f"{rel}/metrics.csv", "update,wall_s,train_makespan,val_makespan\n1,1,9,9\n")
    return rel


@cache
def _log_bytes() -> bytes:
    """One analytic episode log (made once per session)."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "t.mcap"
        argv = ["simulate", "--scenario", str(CUBE), "--method", "nearest_neighbour"]
        assert main([*argv, "--log", str(path)]) == 0
        return path.read_bytes()


def log(tmp: Path, rel: str = "t.mcap") -> str:
    return put(tmp, rel, _log_bytes())


def hard_link(tmp: Path, rel: str, to: str) -> str:
    os.link(tmp / to, tmp / rel)
    return rel


def fifo(tmp: Path, rel: str) -> str:
    os.mkfifo(tmp / rel)
    return rel


# The commands, each with the flags that keep it small; outputs and inputs come from the row.


def simulate(t: Path, *extra: str, method: str = "nearest_neighbour") -> list[str]:
    return ["simulate", "--scenario", scenario(t), "--method", method, *extra]


def run_cmd(t: Path, *extra: str, sc: str | None = None) -> list[str]:
    return ["run", "--backend", "analytic", "--scenario", sc or scenario(t), *extra]


def physics(t: Path, *extra: str) -> list[str]:
    return ["physics-compare", "--scenario", scenario(t), "--count", "1",
            "--methods", "nearest_neighbour", *extra]  # fmt: skip


def evaluate(t: Path, *extra: str) -> list[str]:
    return ["evaluate", "--count", "2", "--methods", "random", *extra]


def publish(t: Path, name: str, out_dir: str = "run") -> list[str]:
    return ["publish", run_folder(t), "--name", name, "--out-dir", out_dir, "--count", "1"]


def train(t: Path, *extra: str) -> list[str]:
    tiny = ["--embed-dim", "8", "--hidden-dim", "8", "--n-layers", "1"]
    return ["train", "--updates", "1", "--val-size", "1", *tiny, *extra]  # policy()'s network


def experiment(t: Path, name: str, *extra: str) -> list[str]:
    return ["experiment", name, "--quick", "--count", "1", *extra]


# --------------------------------------------------------------------------- the table


@dataclass
class Case:
    id: str
    argv: Callable[[Path], list[str]]
    names: str  # the file the error line must name
    says: str  # and a fragment saying what is wrong


LINK = "a symbolic link"
INPUT = "is the input"
CASES = [
    # replay --png: never through a link, never over its own log (the examples).
    Case(
        "replay --png a symlink",
        lambda t: ["replay", log(t), "--png", link(t, "out.png")],
        "out.png",
        LINK,
    ),
    Case(
        "replay --png a dangling symlink",
        lambda t: ["replay", log(t), "--png", link(t, "out.png", "nowhere.png", False)],
        "out.png",
        LINK,
    ),
    Case(
        "replay --png its own log", lambda t: ["replay", log(t), "--png", "t.mcap"], "t.mcap", INPUT
    ),
    Case(
        "replay --png a hard link to its log",
        lambda t: ["replay", log(t), "--png", hard_link(t, "alias.png", "t.mcap")],
        "alias.png",
        "is the input t.mcap",
    ),
    Case(
        "replay --png a folder",
        lambda t: ["replay", log(t), "--png", folder(t, "d")],
        "d",
        "is a directory",
    ),
    Case(
        "replay --png under a file",
        lambda t: ["replay", log(t), "--png", "t.mcap/x.png"],
        "t.mcap",
        "is not a directory",
    ),
    Case(
        "replay --png a FIFO",
        lambda t: ["replay", log(t), "--png", fifo(t, "f.png")],
        "f.png",
        "a FIFO",
    ),
    Case(
        "layout --out a symlink",
        lambda t: ["layout", "--arms", "2", "--out", link(t, "l.json")],
        "l.json",
        LINK,
    ),
    # publish: never the run's own files, never out of the policies folder.
    Case(
        "publish --name summary into the run",
        lambda t: publish(t, "summary"),
        "summary.json",
        INPUT,
    ),
    Case("publish --name last into the run", lambda t: publish(t, "last"), "last.pt", INPUT),
    Case("publish --name best into the run", lambda t: publish(t, "best"), "best.pt", INPUT),
    Case(
        "publish --name ../escape",
        lambda t: publish(t, "../escape", "pol"),
        "../escape",
        "not a plain name",
    ),
    Case(
        "publish --name absolute",
        lambda t: publish(t, "/tmp/x", "pol"),
        "/tmp/x",
        "not a plain name",
    ),
    Case(
        "publish --name .hidden",
        lambda t: publish(t, ".hidden", "pol"),
        ".hidden",
        "not a plain name",
    ),
    Case("publish --name a/b", lambda t: publish(t, "a/b", "pol"), "a/b", "not a plain name"),
    Case(
        "publish card a symlink",
        lambda t: [*publish(t, "p", folder(t, "pol")), made(link(t, "pol/p.md"))],
        "p.md",
        LINK,
    ),
    Case(
        "publish --out-dir a file",
        lambda t: publish(t, "p", put(t, "afile")),
        "afile",
        "is not a directory",
    ),
    # run: the log, its layout and the plan, against the scenario and the policy.
    Case("run --log the --scenario", lambda t: run_cmd(t, "--log", "s.toml"), "s.toml", INPUT),
    Case(
        "run --log the --policy",
        lambda t: run_cmd(t, "--policy", policy(t), "--log", "pol.pt"),
        "pol.pt",
        INPUT,
    ),
    Case("run --log a symlink", lambda t: run_cmd(t, "--log", link(t, "r.mcap")), "r.mcap", LINK),
    Case(
        "run --log whose layout is a symlink",
        lambda t: run_cmd(t, "--log", "r.mcap", made(link(t, "r.layout.json"))),
        "r.layout.json",
        LINK,
    ),
    Case(
        "run --log whose layout is the scenario",
        lambda t: run_cmd(t, "--log", "r.mcap", sc=scenario(t, "r.layout.json")),
        "r.layout.json",
        INPUT,
    ),
    Case(
        "run --out-dir plan.json is the scenario",
        lambda t: run_cmd(t, "--out-dir", "d", sc=scenario(t, "d/plan.json")),
        "plan.json",
        INPUT,
    ),
    Case(
        "run --out-dir plan.json a symlink",
        lambda t: run_cmd(t, "--out-dir", "d", made(link(t, "d/plan.json"))),
        "plan.json",
        LINK,
    ),
    Case(
        "run default log under logs/ a symlink",
        lambda t: run_cmd(t, made(link(t, "logs/run_cube10_2arm_s0.mcap"))),
        "run_cube10_2arm_s0.mcap",
        LINK,
    ),
    Case(
        "run --out-dir a FIFO",
        lambda t: run_cmd(t, "--out-dir", fifo(t, "f")),
        "f",
        "is not a directory",
    ),
    # run: a scenario's name is a plain name, so the policy looked up by it stays in policies/.
    Case(
        "run scenario name absolute",
        lambda t: run_cmd(t, sc=scenario(t, name=str(t / "evil"))),
        "key 'name'",
        "not a plain name",
    ),
    Case(
        "run scenario name with ..",
        lambda t: run_cmd(t, sc=scenario(t, name="../../policies/cube10_2arm")),
        "key 'name'",
        "not a plain name",
    ),
    Case(
        "run scenario name hidden",
        lambda t: run_cmd(t, sc=scenario(t, name=".x")),
        "key 'name'",
        "not a plain name",
    ),
    Case(
        "run scenario name with a space",
        lambda t: run_cmd(t, sc=scenario(t, name="a b")),
        "key 'name'",
        "not a plain name",
    ),
    # physics-compare --out: checked at all, before the work.
    Case(
        "physics-compare --out the scenario",
        lambda t: physics(t, "--out", "s.toml"),
        "s.toml",
        INPUT,
    ),
    Case(
        "physics-compare --out a symlink",
        lambda t: physics(t, "--out", link(t, "p.json")),
        "p.json",
        LINK,
    ),
    Case(
        "physics-compare --out a policy it plays",
        lambda t: [*physics(t), "--methods", f"policy:{policy(t)}", "--out", "pol.pt"],
        "pol.pt",
        INPUT,
    ),
    Case(
        "physics-compare --out a folder",
        lambda t: physics(t, "--out", folder(t, "d")),
        "d",
        "is a directory",
    ),
    Case(
        "calibrate --out a symlink",
        lambda t: ["calibrate", "--scenario", scenario(t), "--out", link(t, "c.toml")],
        "c.toml",
        LINK,
    ),
    Case(
        "calibrate --out a name that is no scenario name",
        lambda t: ["calibrate", "--scenario", scenario(t), "--out", "my cal.toml"],
        "my cal.toml",
        "not a plain name",
    ),
    # evaluate --out-dir: its children, against every input.
    Case(
        "evaluate --out-dir rewrites its --instances",
        lambda t: evaluate(
            t, "--instances", instances(t, "ev/instances/instances.json"), "--out-dir", "ev"
        ),
        "instances.json",
        INPUT,
    ),  # fmt: skip
    Case(
        "evaluate --out-dir rewrites its plans input",
        lambda t: evaluate(
            t, "--instances", instances(t, "ev/plans_random/plans_random.json"), "--out-dir", "ev"
        ),
        "plans_random.json",
        INPUT,
    ),  # fmt: skip
    Case(
        "evaluate --out-dir rewrites its --scenario",
        lambda t: evaluate(
            t, "--scenario", scenario(t, "ev/cube10_2arm_n2_s0/summary.json"), "--out-dir", "ev"
        ),
        "summary.json",
        INPUT,
    ),  # fmt: skip
    Case(
        "evaluate --out-dir child folder a symlink",
        lambda t: evaluate(
            t,
            "--scenario",
            scenario(t),
            "--out-dir",
            "ev",
            made(dir_link(t, "ev/cube10_2arm_n2_s0")),
        ),
        "cube10_2arm_n2_s0",
        "folder is a symbolic link",
    ),  # fmt: skip
    Case(
        "evaluate --out-dir summary a symlink",
        lambda t: evaluate(
            t,
            "--scenario",
            scenario(t),
            "--out-dir",
            "ev",
            made(link(t, "ev/cube10_2arm_n2_s0/summary.csv")),
        ),
        "summary.csv",
        LINK,
    ),  # fmt: skip
    Case(
        "evaluate two methods into one plans file",
        lambda t: evaluate(
            t,
            "--scenario",
            scenario(t),
            "--methods",  # policy:p/x.pt and policy:p_x.pt: both plans_policy_p_x.pt.json
            f"policy:{policy(t, 'p/x.pt')},policy:{policy(t, 'p_x.pt')}",
            "--out-dir",
            "ev",
        ),
        "plans_policy_p_x.pt.json",
        "two methods",
    ),
    Case(
        "evaluate --out-dir a policy it runs",
        lambda t: [
            "evaluate",
            "--instances",
            instances(t, "ev/pol/x.json"),
            "--methods",
            f"policy:{policy(t, 'ev/x/instances.json')}",
            "--out-dir",
            "ev",
        ],
        "instances.json",
        INPUT,
    ),  # fmt: skip
    # solve, generate, simulate: every input, and no two outputs in one file.
    Case(
        "solve --out the policy it runs",
        lambda t: [
            "solve",
            "--instances",
            instances(t),
            "--method",
            f"policy:{policy(t)}",
            "--out",
            "pol.pt",
        ],
        "pol.pt",
        INPUT,
    ),  # fmt: skip
    Case(
        "solve --out under a file",
        lambda t: [
            "solve",
            "--instances",
            instances(t),
            "--method",
            "random",
            "--out",
            f"{put(t, 'afile')}/p.json",
        ],
        "afile",
        "is not a directory",
    ),
    Case(
        "generate --out a symlink to the scenario",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t),
            "--count",
            "1",
            "--out",
            link(t, "i.json", "s.toml", False),
        ],
        "i.json",
        LINK,
    ),  # fmt: skip
    Case(
        "simulate --plan-out the policy it plays",
        lambda t: simulate(t, "--plan-out", "pol.pt", method=f"policy:{policy(t)}"),
        "pol.pt",
        INPUT,
    ),
    Case(
        "simulate --log and --plan-out one file",
        lambda t: simulate(t, "--log", "a.mcap", "--plan-out", "a.mcap"),
        "a.mcap",
        "also the --log output",
    ),
    Case(
        "simulate --plan-out the log's layout",
        lambda t: simulate(t, "--log", "a.mcap", "--plan-out", "a.layout.json"),
        "a.layout.json",
        "also the --log output",
    ),
    Case(
        "simulate --log whose layout is a symlink",
        lambda t: simulate(t, "--log", "a.mcap", made(link(t, "a.layout.json"))),
        "a.layout.json",
        LINK,
    ),
    Case(
        "simulate default log under logs/ a symlink",
        lambda t: simulate(t, made(link(t, "logs/cube10_2arm_nearest_neighbour_s0.mcap")), "--log"),
        "cube10_2arm_nearest_neighbour_s0.mcap",
        LINK,
    ),
    # train: the run folder's files against the scenario, instances and --init file.
    Case(
        "train --out over its --init",
        lambda t: train(t, "--init", policy(t, "r/best.pt"), "--out", "r"),
        "best.pt",
        INPUT,
    ),
    Case(
        "train --out over its --scenario",
        lambda t: train(t, "--scenario", scenario(t, "r/summary.json"), "--out", "r"),
        "summary.json",
        INPUT,
    ),
    Case(
        "train --out metrics a symlink",
        lambda t: train(t, "--out", "r", made(link(t, "r/metrics.csv"))),
        "metrics.csv",
        LINK,
    ),
    Case(
        "train --out tensorboard a symlink",
        lambda t: train(t, "--out", "r", made(dir_link(t, "r/tensorboard"))),
        "tensorboard",
        "folder is a symbolic link",
    ),
    Case(
        "train --out a file",
        lambda t: train(t, "--out", put(t, "afile")),
        "afile",
        "is not a directory",
    ),
    Case(
        "train --out over its --instances",
        lambda t: train(t, "--instances", instances(t, "r/last.pt"), "--out", "r"),
        "last.pt",
        INPUT,
    ),
    # plot-training, experiment.
    Case(
        "plot-training --out a run's metrics",
        lambda t: ["plot-training", run_folder(t), "--out", "run/metrics.csv"],
        "metrics.csv",
        INPUT,
    ),
    Case(
        "plot-training --out a symlink",
        lambda t: ["plot-training", run_folder(t), "--out", link(t, "c.png")],
        "c.png",
        LINK,
    ),
    Case(
        "experiment figure a symlink",
        lambda t: experiment(t, "tree", "--out-dir", "d", made(link(t, "d/tree.png"))),
        "tree.png",
        LINK,
    ),
    Case(
        "experiment second figure a symlink",
        lambda t: experiment(
            t, "arm_improvement", "--out-dir", "d", made(link(t, "d/arm_improvement_makespan.png"))
        ),
        "arm_improvement_makespan.png",
        LINK,
    ),  # fmt: skip
    Case(
        "experiment json over a --policy's card",
        lambda t: experiment(
            t,
            "arms",
            "--policy",
            policy(t, "d/arms.pt"),
            "--out-dir",
            "d",
            made(put(t, "d/arms.json", "{}")),
        ),
        "arms.json",
        INPUT,
    ),  # fmt: skip
]


def _flatten(argv: list[str]) -> list[str]:
    """The rows' helpers that only make a file return "" (or the file) as an argument: drop
    the empty ones."""
    return [a for a in argv if a != ""]


# --------------------------------------------------------------------------- the checks


def snapshot(root: Path) -> dict[str, str]:
    """Every entry under ``root``, links not followed: a file's hash, a link's target (and the
    hash of what it points to, when that is a file), a folder, a FIFO."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in sorted(dirnames + filenames):
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            st = os.lstat(p)
            if stat.S_ISLNK(st.st_mode):
                target = os.readlink(p)
                kept = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "-"
                out[rel] = f"link -> {target} ({kept})"
            elif stat.S_ISREG(st.st_mode):
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            elif stat.S_ISFIFO(st.st_mode):
                out[rel] = "fifo"
            else:
                out[rel] = "folder"
    return out


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_bad_output_is_one_line_exit_2_and_clobbers_nothing(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # relative paths, and default outputs (logs/...), land here
    argv = _flatten(case.argv(tmp_path))
    before = snapshot(tmp_path)
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert "Traceback" not in err and len(lines) == 1, err
    assert "error:" in lines[0] and case.names in lines[0] and case.says in lines[0], err
    assert snapshot(tmp_path) == before


def test_cases_are_distinct():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))


@pytest.mark.slow
def test_the_same_commands_with_good_outputs_pass(tmp_path, monkeypatch, capsys):
    """The rows' commands succeed once the output is fine, so the rows test the gate."""
    monkeypatch.chdir(tmp_path)
    assert main(["replay", log(tmp_path), "--png", "out.png"]) == 0
    assert (tmp_path / "out.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    argv = simulate(tmp_path, "--log", "a.mcap", "--plan-out", "a.json")
    assert main(argv) == 0
    assert {"a.mcap", "a.layout.json", "a.json"} <= {p.name for p in tmp_path.iterdir()}
    ev = evaluate(tmp_path, "--instances", instances(tmp_path), "--out-dir", "ev")
    assert main(ev) == 0
    assert (tmp_path / "ev" / "inst" / "plans_random.json").is_file()
    assert main(["layout", "--arms", "3", "--out", "l.json"]) == 0
    # and a rewrite of an earlier output (a regular file that is no input) is allowed
    assert main(["replay", "t.mcap", "--png", "out.png"]) == 0
    assert not [p for p in tmp_path.rglob(".*")], "a temp file was left"


def test_resuming_in_its_own_folder_still_rewrites_its_checkpoint(tmp_path, monkeypatch):
    """--resume DIR --out DIR is how a run continues: its own files are its to rewrite."""
    from marl_harvest.train import TrainConfig, run_folder

    run = tmp_path / "r"
    run.mkdir()
    (run / "last.pt").write_bytes(b"checkpoint")
    assert run_folder(TrainConfig(out=str(run), resume=str(run))) == run
    # another folder holding a hard link to the resumed checkpoint
    other = tmp_path / "b"
    other.mkdir()
    os.link(run / "last.pt", other / "last.pt")
    with pytest.raises(HarvestError, match="is the input"):
        run_folder(TrainConfig(out=str(other), resume=str(run)))


def test_the_gate_holds_writes_deep_in_the_library_to_the_inputs(tmp_path):
    """While a gate is active, every check_output and atomic write in the process is held to
    its inputs (the layout written beside a log, an --out-dir's children)."""
    src = tmp_path / "in.json"
    src.write_text("input")
    gate = OutputGate(src)
    with gate, pytest.raises(HarvestError, match="is the input"):
        check_output(src)
    check_output(src)  # no gate active: an ordinary existing file
    with pytest.raises(HarvestError, match="is the input"):
        gate.text(src, "clobbered")
    assert src.read_text() == "input"
    out = gate.text(tmp_path / "out.json", "fine")
    assert out.read_text() == "fine" and sorted(p.name for p in tmp_path.iterdir()) == [
        "in.json", "out.json"]  # fmt: skip


@pytest.mark.parametrize(
    "name, ok",
    [
        ("cube10_2arm", True),
        ("tree_2arm.v2", True),
        ("A-1", True),
        ("x" * 120, True),
        ("", False),
        (".", False),
        ("..", False),
        (".hidden", False),
        ("a/b", False),
        ("a\\b", False),
        ("/etc/passwd", False),
        ("a b", False),
        ("a\n", False),
        ("x" * 121, False),
        ("ü", False),
        (None, False),
        (3, False),
    ],  # fmt: skip
)
def test_plain_names(name, ok):
    assert is_plain_name(name) is ok
    if not ok:
        with pytest.raises(HarvestError, match="not a plain name"):
            plain_name(name, "--name")


@pytest.mark.parametrize("name", ["/etc/evil", "../../x", "..", ".hidden", "a/../../b"])
def test_shipped_look_ups_stay_in_their_folder(name):
    """Defence in depth: the look-up itself refuses a name that would leave its folder."""
    for look_up in (data.policy_path, data.scenario_path):
        with pytest.raises(HarvestError, match="leaves"):
            look_up(name)


def test_a_model_card_cannot_send_a_scenario_look_up_out_of_the_repository(tmp_path):
    from marl_harvest.experiments.common import repository_file

    outside = tmp_path / "outside.toml"
    outside.write_text(CUBE.read_text())
    assert repository_file("scenarios/cube10_2arm.toml") is not None
    for bad in (str(outside), f"../../../../../../../../{outside}", "the default cube", None, 3):
        assert repository_file(bad) is None, bad
