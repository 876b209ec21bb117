"""Hostile and careless command lines: each exits 2 with one short error and touches no file.

One row per bad input. Every row runs in an empty working folder holding only the files the
row made; afterwards the folder must be exactly as before (nothing half-written), stderr must
have no traceback and at most three lines (argparse: a usage line and an error line), and
the error must name what is wrong. Most rows call ``marl_harvest.cli.main`` in-process; the
rows marked ``subprocess`` run ``python -m marl_harvest.cli`` the way a user does.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import pytest
import torch
from helpers import SCENARIOS_DIR, VECTORS

from marl_harvest.cli import main
from marl_harvest.policies.model import HarvestPolicy, PolicyConfig
from marl_harvest.sim.features import OBSERVATION_LAYOUT_VERSION

REPO = Path(__file__).resolve().parents[1]
INST = VECTORS / "n6_m2_instances.json"  # 20 instances, 6 targets, 2 arms
INST3 = VECTORS / "n6_m3_instances.json"  # 3 arms
POLICY_2ARM = REPO / "policies" / "cube10_2arm_multi.pt"  # per-arm decoders for 2 arms
CUBE = SCENARIOS_DIR / "cube10_2arm.toml"


# --------------------------------------------------------------------------- file makers


def _doc(path: Path = INST) -> dict:
    return json.loads(path.read_text())


def instances(tmp: Path, edit: Callable[[dict], object] | None = None, text: str | None = None):
    """A copy of the n6_m2 vectors (one instance) changed by ``edit``, or raw ``text``."""
    path = tmp / "inst.json"
    if text is None:
        doc = _doc()
        doc["instances"] = doc["instances"][:1]
        if edit is not None:
            edit(doc)
        text = json.dumps(doc)
    path.write_text(text)
    return str(path)


def first(doc: dict) -> dict:
    return doc["instances"][0]


def scenario(tmp: Path, text: str | bytes) -> str:
    path = tmp / "s.toml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return str(path)


def policy(tmp: Path, edit: Callable[[dict], object] | None = None, **cfg) -> str:
    """A tiny policy file (the real format, save_policy's blob) changed by ``edit``."""
    torch.manual_seed(0)
    kw = {"embed_dim": 8, "hidden_dim": 8, "n_layers": 1, "n_heads": 2} | cfg
    net = HarvestPolicy(PolicyConfig(**kw))
    blob = {"config": asdict(net.cfg), "state_dict": net.state_dict(), "extra": {},
            "observation_layout": OBSERVATION_LAYOUT_VERSION}  # fmt: skip
    if edit is not None:
        edit(blob)
    path = tmp / "pol.pt"
    torch.save(blob, path)
    return str(path)


def solve(path: str, method: str = "nearest_neighbour", *extra: str) -> list[str]:
    return ["solve", "--instances", path, "--method", method, *extra, "--out", "plans.json"]


def plans(tmp: Path, items: list) -> str:
    path = tmp / "plans_in.json"
    path.write_text(json.dumps({"format": "marl-harvest/plans@1", "plans": items}))
    return str(path)


def set_key(d: dict, key: str, value: object) -> None:
    d[key] = value


def nested(depth: int) -> str:
    return '{"format": "marl-harvest/instances@1", "instances": ' + "[" * depth + "]" * depth + "}"


def cut_weight(blob: dict) -> None:
    blob["state_dict"]["encoder.embed.weight"] = torch.zeros(8, 4)


def nan_weight(blob: dict) -> None:
    blob["state_dict"]["encoder.embed.weight"][0, 0] = float("nan")


def drop_weight(blob: dict) -> None:
    del blob["state_dict"]["encoder.embed.bias"]


def rename_key(blob: dict) -> None:
    blob["config"]["embed_dims"] = blob["config"].pop("embed_dim")


# --------------------------------------------------------------------------- the table


@dataclass
class Case:
    id: str
    argv: Callable[[Path], list[str]]
    says: str  # a fragment the error line must contain
    subprocess: bool = False


CASES = [
    # Instances files: empty, malformed, strings, deep, overflowing.
    Case(
        "empty instances: solve",
        lambda t: solve(instances(t, lambda d: set_key(d, "instances", []))),
        "key 'instances': the list is empty",
        subprocess=True,
    ),
    Case(
        "empty instances: evaluate",
        lambda t: [
            "evaluate",
            "--instances",
            instances(t, lambda d: set_key(d, "instances", [])),
            "--methods",
            "random",
        ],
        "the list is empty",
    ),
    Case(
        "empty files: validate",
        lambda t: [
            "validate",
            "--instances",
            instances(t, lambda d: set_key(d, "instances", [])),
            "--plans",
            plans(t, []),
        ],
        "the list is empty",
    ),
    Case(
        "empty plans: validate",
        lambda t: ["validate", "--instances", instances(t), "--plans", plans(t, [])],
        "key 'plans': the list is empty",
    ),
    Case(
        "skeleton a string",
        lambda t: solve(instances(t, lambda d: set_key(first(d), "skeleton", "tree"))),
        "instance 0: key 'skeleton'",
    ),
    Case(
        "skeleton wrong shape",
        lambda t: solve(instances(t, lambda d: set_key(first(d), "skeleton", [[1, 2]]))),
        "key 'skeleton': item 0",
    ),
    Case(
        "skeleton non-numeric",
        lambda t: solve(
            instances(t, lambda d: set_key(first(d), "skeleton", [[[0, 0, "x"], [0, 0, 1]]]))
        ),
        "key 'skeleton': item 0: coordinates",
    ),
    Case(
        "JSON nested 100000 deep",
        lambda t: solve(instances(t, text=nested(100_000))),
        "nested too deeply",
    ),
    Case(
        "target coordinates as strings",
        lambda t: solve(
            instances(t, lambda d: set_key(first(d), "targets", [["0.1", "0.2", "0.3"]]))
        ),
        "key 'targets': item 0: coordinates must be numbers",
    ),
    Case(
        "target coordinate null",
        lambda t: solve(instances(t, lambda d: set_key(first(d), "targets", [[0.1, None, 0.3]]))),
        "key 'targets'",
    ),
    Case(
        "target coordinate true",
        lambda t: solve(instances(t, lambda d: set_key(first(d), "targets", [[0.1, True, 0.3]]))),
        "key 'targets'",
    ),
    Case(
        "home coordinates as strings",
        lambda t: solve(
            instances(
                t, lambda d: set_key(first(d), "homes", [["0.5", "0", "0.25"], [0.5, 0, 0.75]])
            )
        ),
        "key 'homes'",
    ),
    Case(
        "grasp_time a string",
        lambda t: solve(instances(t, lambda d: set_key(first(d), "grasp_time", "1"))),
        "key 'grasp_time'",
    ),
    Case(
        "distances overflow",
        lambda t: solve(
            instances(
                t, lambda d: set_key(first(d), "targets", [[1e308, 0, 0.3], [-1e308, 0, 0.6]])
            )
        ),
        "overflow",
    ),
    Case(
        "velocity underflows times",
        lambda t: solve(instances(t, lambda d: set_key(first(d), "velocity", 1e-320))),
        "overflow",
    ),
    Case(
        "grasp times add up to infinity",
        lambda t: solve(instances(t, lambda d: set_key(first(d), "grasp_time", 1e308))),
        "overflow",
    ),
    Case(
        "integer beyond float range",
        lambda t: solve(
            instances(
                t,
                text=json.dumps(
                    {"format": "marl-harvest/instances@1", "instances": [first(_doc())]}
                ).replace('"velocity": 1.0', '"velocity": 1' + "0" * 400),
            )
        ),
        "key 'velocity'",
    ),
    Case(
        "coordinate beyond float range",
        lambda t: solve(
            instances(
                t,
                text=json.dumps(
                    {"format": "marl-harvest/instances@1", "instances": [first(_doc())]}
                ).replace("[0.5, 0.0, 0.25]", "[1" + "0" * 400 + ", 0.0, 0.25]", 1),
            )
        ),
        "key 'homes'",
    ),
    Case("instances not UTF-8", lambda t: solve(_bytes(t, b"\xff\xfe{]")), "UTF-8"),
    Case("instances file a directory", lambda t: solve(_mkdir(t, "a_dir")), "a_dir"),
    Case(
        "plan start a string",
        lambda t: [
            "validate",
            "--instances",
            instances(t),
            "--plans",
            plans(t, [{"routes": [[{"target": 0, "start": "0"}], []], "makespan": 1.0}]),
        ],
        "key 'start'",
    ),
    # Counts and seeds.
    Case("evaluate --count 0", lambda t: ["evaluate", "--count", "0"], "--count"),
    Case("evaluate --count -5", lambda t: ["evaluate", "--count", "-5"], "--count"),
    Case(
        "generate --seed -1",
        lambda t: [
            "generate",
            "--scenario",
            str(CUBE),
            "--count",
            "1",
            "--seed",
            "-1",
            "--out",
            "i.json",
        ],
        "--seed",
        subprocess=True,
    ),
    Case(
        "simulate --seed -1",
        lambda t: ["simulate", "--scenario", str(CUBE), "--method", "random", "--seed", "-1"],
        "--seed",
    ),
    Case("evaluate --seed -1", lambda t: ["evaluate", "--seed", "-1"], "--seed"),
    Case("run --seed -1", lambda t: ["run", "--seed", "-1"], "--seed"),
    Case(
        "solve --samples -1", lambda t: solve(str(INST), "random", "--samples", "-1"), "--samples"
    ),
    Case(
        "solve +ls --time-limit nan",
        lambda t: solve(str(INST), "random+ls", "--time-limit", "nan"),
        "--time-limit",
    ),
    Case("bench --count 0", lambda t: ["bench", "--count", "0"], "--count"),
    Case(
        "generate: count * targets too large",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "targets = 100000\n"),
            "--count",
            "2000",
            "--out",
            "i.json",
        ],
        "at most",
    ),
    # Scenarios.
    Case(
        "scenario low NaN",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "[distribution]\nlow = [nan, 0.0, 0.0]\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "key 'distribution.low'",
    ),
    Case(
        "scenario high infinite",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "[distribution]\nhigh = [inf, 1.0, 1.0]\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "key 'distribution.high'",
    ),
    Case(
        "scenario box overflows",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "[distribution]\nlow = [-1e308, 0, 0]\nhigh = [1e308, 1, 1]\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "key 'distribution.high'",
    ),
    Case(
        "scenario not UTF-8",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, b"name = '\xff'\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "not UTF-8",
    ),
    Case(
        "scenario nested deep",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "x = " + "[" * 50_000 + "]" * 50_000 + "\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "nested too deeply",
    ),
    Case(
        "scenario arms 10**6",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "arms = 1000000\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "key 'arms'",
    ),
    Case(
        "scenario integer beyond float",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "grasp_time = 1" + "0" * 400 + "\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "grasp_time",
    ),
    Case(
        "tree apples cannot fit",
        lambda t: [
            "generate",
            "--scenario",
            scenario(t, "targets = 3\n[distribution]\nkind = 'apple_tree'\napple_radius = 5.0\n"),
            "--count",
            "1",
            "--out",
            "i.json",
        ],
        "apples",
    ),
    # Methods and their limits.
    Case(
        "ortools --time-limit 0",
        lambda t: solve(str(INST), "ortools", "--time-limit", "0"),
        "--time-limit",
    ),
    Case(
        "ortools limit too short",
        lambda t: solve(instances(t), "ortools", "--time-limit", "1e-9"),
        "no routing within the time limit",
    ),
    Case(
        "ortools limit too long",
        lambda t: solve(instances(t), "ortools", "--time-limit", "1e300"),
        "<= 86400",
    ),
    Case(
        "relaxed_bound beyond its size",
        lambda t: [
            "evaluate",
            "--scenario",
            scenario(t, "targets = 19\n"),
            "--count",
            "1",
            "--methods",
            "relaxed_bound",
        ],
        "too large",
    ),
    # Policy files.
    Case(
        "policy: unknown config key",
        lambda t: solve(
            instances(t), "policy:" + policy(t, lambda b: set_key(b["config"], "colour", "red"))
        ),
        "config key 'colour': unknown",
    ),
    Case(
        "policy: renamed config key",
        lambda t: solve(instances(t), "policy:" + policy(t, rename_key)),
        "config key 'embed_dims'",
    ),
    Case(
        "policy: config not a dict",
        lambda t: solve(
            instances(t), "policy:" + policy(t, lambda b: set_key(b, "config", [1, 2]))
        ),
        "key 'config'",
    ),
    Case(
        "policy: config value a string",
        lambda t: solve(
            instances(t), "policy:" + policy(t, lambda b: set_key(b["config"], "embed_dim", "8"))
        ),
        "config key 'embed_dim'",
    ),
    Case(
        "policy: unknown formulation",
        lambda t: solve(
            instances(t),
            "policy:" + policy(t, lambda b: set_key(b["config"], "formulation", "swarm")),
        ),
        "formulation",
    ),
    Case(
        "policy: weights of another shape",
        lambda t: solve(instances(t), "policy:" + policy(t, cut_weight)),
        "'encoder.embed.weight' has shape [8, 4]",
    ),
    Case(
        "policy: config says other widths",
        lambda t: solve(
            instances(t), "policy:" + policy(t, lambda b: set_key(b["config"], "embed_dim", 16))
        ),
        "has shape",
    ),
    Case(
        "policy: weight missing",
        lambda t: solve(instances(t), "policy:" + policy(t, drop_weight)),
        "missing 'encoder.embed.bias'",
    ),
    Case(
        "policy: NaN weight",
        lambda t: solve(instances(t), "policy:" + policy(t, nan_weight)),
        "NaN",
    ),
    Case(
        "policy: not a policy file",
        lambda t: solve(instances(t), "policy:" + str(_bytes(t, b"not a pickle", "junk.pt"))),
        "not a policy file",
    ),
    Case(
        "per-arm policy, other arm count",
        lambda t: solve(str(INST3), f"policy:{POLICY_2ARM}"),
        "per-arm decoders for 2 arms, instance 0 has 3 arms",
        subprocess=True,
    ),
    Case(
        "run: per-arm policy, 3-arm scenario",
        lambda t: [
            "run",
            "--scenario",
            str(SCENARIOS_DIR / "cube10_3arm.toml"),
            "--policy",
            str(POLICY_2ARM),
        ],
        "cube10_2arm_multi.pt: has per-arm decoders for 2 arms",
    ),
    Case(
        "single policy on more arms than it knows",
        lambda t: solve(str(INST3), "policy:" + policy(t, formulation="single", max_arms=2)),
        "knows at most 2 arms",
    ),
    Case(
        "shared decoders on more arms than they know",
        lambda t: solve(str(INST3), "policy:" + policy(t, share_decoders=True, max_arms=2)),
        "knows at most 2 arms",
    ),
    Case(
        "policy: samples beyond the limit",
        lambda t: solve(str(INST), f"policy:{POLICY_2ARM}", "--samples", "100000000"),
        "samples must be in 0..10000",
    ),
    Case(
        "bench --policy for other arms",
        lambda t: [
            "bench",
            "--policy",
            str(POLICY_2ARM),
            "--arms",
            "3",
            "--solvers",
            "10",
            "--count",
            "1",
        ],
        "per-arm decoders for 2 arms, --arms has 3",
    ),
    # Training flags (TrainConfig refuses them before any work).
    Case("train --updates 0", lambda t: ["train", "--updates", "0"], "--updates"),
    Case(
        "train --pomo 0 with a critic",
        lambda t: ["train", "--pomo", "0", "--baseline", "critic", "--algo", "a2c"],
        "--pomo",
    ),
    Case("train --lr nan", lambda t: ["train", "--lr", "nan"], "--lr"),
    Case("train --embed-dim 12", lambda t: ["train", "--embed-dim", "12"], "--embed-dim"),
    Case("train --device nonsense", lambda t: ["train", "--device", "quantum"], "--device"),
    Case("train --gamma 2", lambda t: ["train", "--gamma", "2"], "--gamma"),
    Case("train --mix-arms 0-3", lambda t: ["train", "--mix-arms", "0-3"], "--mix-arms"),
    Case(
        "train --mix-arms 4-2",
        lambda t: ["train", "--mix-arms", "4-2", "--share-decoders"],
        "1 <= LO <= HI",
    ),  # fmt: skip
    Case("train --mix-targets ten", lambda t: ["train", "--mix-targets", "ten"], "--mix-targets"),
    Case("train --mix-arms 1-2-3", lambda t: ["train", "--mix-arms", "1-2-3"], "--mix-arms"),
    Case(
        "train --mix-arms per-arm",
        lambda t: ["train", "--mix-arms", "1-4"],
        "per-arm decoders serve one arm count",
    ),  # fmt: skip
    Case(
        "train --mix with --instances",
        lambda t: ["train", "--mix-targets", "5-9", "--instances", str(INST)],
        "--instances",
    ),  # fmt: skip
    Case(
        "train --arm-context sideways",
        lambda t: ["train", "--arm-context", "sideways"],
        "--arm-context",
    ),  # fmt: skip
    Case(
        "train --arm-context relative per-arm",
        lambda t: ["train", "--arm-context", "relative"],
        "needs --share-decoders",
    ),  # fmt: skip
    Case(
        "bench --against nonsense",
        lambda t: ["bench", "--training", "multi", "--against", "no-such-revision-x"],
        "--against no-such-revision-x",
    ),  # fmt: skip
    # Logs, animations, outputs: refused before the work.
    Case(
        "replay --png --at -5",
        lambda t: ["replay", "x.mcap", "--png", "x.png", "--at", "-5"],
        "--at",
    ),
    Case("run --log DIR", lambda t: ["run", "--log", _mkdir(t, "logdir")], "is a directory"),
    Case(
        "simulate --gif without pybullet",
        lambda t: [
            "simulate",
            "--scenario",
            str(CUBE),
            "--method",
            "random",
            "--gif",
            "a.gif",
            "--plan-out",
            "p.json",
        ],
        "--gif",
    ),
    Case(
        "evaluate --out-dir a file",
        lambda t: [
            "evaluate",
            "--count",
            "2",
            "--methods",
            "random",
            "--out-dir",
            _bytes(t, b"", "a_file"),
        ],
        "--out-dir",
    ),
    Case(
        "simulate --log DIR",
        lambda t: [
            "simulate",
            "--scenario",
            str(CUBE),
            "--method",
            "random",
            "--log",
            _mkdir(t, "logdir"),
            "--plan-out",
            "p.json",
        ],
        "is a directory",
    ),
]


def _bytes(tmp: Path, data: bytes, name: str = "raw.json") -> str:
    path = tmp / name
    path.write_bytes(data)
    return str(path)


def _mkdir(tmp: Path, name: str) -> str:
    (tmp / name).mkdir()
    return str(tmp / name)


# --------------------------------------------------------------------------- the checks


def snapshot(root: Path) -> dict[str, str]:
    """Every file (its hash) and folder under ``root``."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "folder"
    return out


def run_cli(argv: list[str], cwd: Path, capsys, via_subprocess: bool) -> tuple[int, str]:
    """The exit status and stderr of ``marl-harvest ARGV``."""
    if via_subprocess:
        env = os.environ | {"PYTHONPATH": str(REPO)}
        proc = subprocess.run([sys.executable, "-m", "marl_harvest.cli", *argv], cwd=cwd,
                              capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
        return proc.returncode, proc.stderr
    try:
        code = main(argv)
    except SystemExit as e:  # argparse refuses a flag by exiting
        code = e.code
    return code, capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # default outputs (logs/...) would land here
    argv = case.argv(tmp_path)
    before = snapshot(tmp_path)
    code, err = run_cli(argv, tmp_path, capsys, case.subprocess)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert "Traceback" not in err, err
    assert 1 <= len(lines) <= 3, err
    assert "error:" in lines[-1] and case.says in lines[-1], err
    assert snapshot(tmp_path) == before


def test_cases_are_distinct():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))


def test_train_on_a_missing_cuda_is_refused(tmp_path, monkeypatch, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    monkeypatch.chdir(tmp_path)
    code, err = run_cli(["train", "--device", "cuda"], tmp_path, capsys, False)
    assert code == 2 and "no CUDA device" in err and len(err.strip().splitlines()) == 1
    assert snapshot(tmp_path) == {}


def test_replay_check_of_a_cut_log_says_the_cause_once(tmp_path, monkeypatch, capsys):
    """A log cut in half breaks every later apple: one line for the cut, one count."""
    monkeypatch.chdir(tmp_path)
    tree = str(SCENARIOS_DIR / "tree_2arm.toml")
    argv = ["simulate", "--scenario", tree, "--method", "nearest_neighbour", "--log", "t.mcap"]
    assert main(argv) == 0
    data = (tmp_path / "t.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    assert main(["replay", "cut.mcap", "--check"]) == 1
    checks = [line for line in capsys.readouterr().out.splitlines() if line.startswith("check:")]
    assert any("cut short" in line for line in checks)
    assert any("apples without exactly one pick_start" in line for line in checks)
    assert len(checks) <= 5, checks


def test_valid_inputs_still_pass(tmp_path, monkeypatch, capsys):
    """The same commands on the untouched files succeed, so the rows above test the change."""
    monkeypatch.chdir(tmp_path)
    assert main(solve(instances(tmp_path))) == 0
    assert main(solve(instances(tmp_path), "policy:" + policy(tmp_path))) == 0
    inst3 = json.loads(INST3.read_text())
    assert inst3["instances"][0]["homes"][2]  # three arms
    assert main(solve(str(INST3), "policy:" + policy(tmp_path, formulation="single"))) == 0
    doc = copy.deepcopy(_doc())
    first(doc)["skeleton"] = [[[0.5, 0.5, 0.0], [0.5, 0.5, 1.0]]]
    doc["instances"] = doc["instances"][:1]
    assert main(solve(instances(tmp_path, text=json.dumps(doc)))) == 0


def test_replay_check_reads_on_past_a_corrupt_chunk(tmp_path, monkeypatch, capsys):
    """One flipped byte inside one chunk of a properly closed log: the check names the chunk's
    byte range once, reads the later chunks through the index, and counts what was lost."""
    from mcap.reader import make_reader

    from marl_harvest.logging import read_log
    from marl_harvest.logging import topics as tp

    monkeypatch.chdir(tmp_path)
    tree = str(SCENARIOS_DIR / "tree_2arm.toml")
    argv = ["simulate", "--scenario", tree, "--method", "nearest_neighbour", "--log", "t.mcap"]
    assert main(argv) == 0
    with open(tmp_path / "t.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    ci = chunks[len(chunks) // 2]
    data = bytearray((tmp_path / "t.mcap").read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0xFF  # inside its compressed records
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    capsys.readouterr()
    assert main(["replay", "bad.mcap", "--check"]) == 1
    checks = [line for line in capsys.readouterr().out.splitlines() if line.startswith("check:")]
    a, b = ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length
    assert sum(f"corrupt chunk at bytes {a}..{b}" in line for line in checks) == 1, checks
    assert not any("never closed" in line or "cut short" in line for line in checks), checks
    assert len(checks) <= 6, checks
    log = read_log(tmp_path / "bad.mcap")
    total = sum(summary.statistics.channel_message_counts.values())
    assert 0 < total - len(log.messages) < total / 2  # only that chunk's messages are lost
    last = [m for m in log.messages if m.topic == tp.EPISODE][-1]  # read past the bad chunk
    assert b'"status":"complete"' in last.data


@pytest.mark.slow
def test_the_training_module_s_own_parser_errors_in_two_lines(tmp_path):
    """``python -m marl_harvest.train`` (for torchrun) errs like the CLI: usage on one line, then
    one error line, exit code 2."""
    for argv in (["--updates", "x"], ["--algo", "magic", "--out", str(tmp_path / "r")]):
        r = subprocess.run([sys.executable, "-m", "marl_harvest.train", *argv],
                           capture_output=True, text=True, timeout=120)  # fmt: skip
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert 1 <= len(lines) <= 2 and "error:" in lines[-1], r.stderr


def test_publish_and_plot_refuse_bad_runs_and_outputs_before_writing(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.pt").write_bytes(b"")  # an empty policy file
    summary = {"config": {"formulation": "multi", "seed": 0, "val_size": 1}, "updates": 1,
               "episodes": 1, "wall_s": 1.0, "best_val_makespan": 1.0,
               "git_commit": "x"}  # fmt: skip
    for text, why in (("{}", "no 'config'"), ("[1", "not readable JSON"),
                      (json.dumps(summary), "not a policy file")):  # fmt: skip
        (run / "summary.json").write_text(text)
        assert main(["publish", str(run), "--name", "p", "--out-dir", str(tmp_path / "pol")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], err
    assert not (tmp_path / "pol").exists()
    (run / "metrics.csv").write_text("update,wall_s,train_makespan,val_makespan\n1,1,9,9\n")
    (tmp_path / "out").mkdir()
    assert main(["plot-training", str(run), "--out", str(tmp_path / "out")]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "run"]  # no temp file left
