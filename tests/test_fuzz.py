"""The fuzzer: mutated real files, arguments and actions against every command and env.

``tests/fuzzing.py`` builds each case from ``(seed, index)``: it copies real files (the
reference instances and plans, the shipped scenarios, tiny policies in the real save format,
the run folder of a real one-update ``train``, an MCAP log from the recorder) into a fresh
working folder, mutates one of them and/or the command line (bad numbers, device files,
folders, symlinks, inputs given as outputs, names with ``..``) or an env's arguments, seed or
actions, and runs it in a worker process under memory, file-size and wall-clock limits. Every
case must exit 0, 2, or 1 where that means "invalid" (``validate``, ``replay --check``), with
no traceback and an error of at most three lines; write nothing but its declared outputs;
change no input and no symlink's target; and refuse an output that is an input, a symlink, a
device or a folder; plans that ``solve`` wrote must pass ``validate``. Env cases must refuse
bad input with a one-line ``ValueError`` and leave the episode unchanged. The first 20 cases
are each command and env unmutated: they must succeed, so a template that no longer fits its
command fails loudly instead of making every later case a trivial refusal.

The default is the CI run: seed 0, 300 cases, about a minute on two cores (the module, with its
corpus built twice, about 75 s on this 2-core machine under load). A longer run::

    python -m pytest tests/test_fuzz.py --fuzz-cases 5000 --fuzz-seed 7 [--fuzz-report r.json]

(or ``MARL_HARVEST_FUZZ_CASES`` / ``MARL_HARVEST_FUZZ_SEED``); ``--fuzz-only 17,42`` runs those
cases, ``--fuzz-timeout 2`` doubles the per-case limits on a slow machine. A failure prints its
group, the mutation and a reproducer: ``python tests/fuzzing.py --seed S --case I`` rebuilds
the case, prints its command line and runs it with the full traceback.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import fuzzing
import pytest
from fuzzing import Case, Worker, build_corpus, check, fuzz, make_case, snapshot, summarise

DEFAULT_CASES = 300


def _option(config, name: str, env: str, default):
    value = config.getoption(name)
    if value is None and os.environ.get(env):
        value = type(default)(os.environ[env])
    return default if value is None else value


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return build_corpus(tmp_path_factory.mktemp("fuzz_corpus"))


@pytest.fixture(scope="module")
def worker():
    w = Worker()
    yield w
    w.stop()


@pytest.mark.slow
def test_fuzz_every_command_and_env(request, corpus, worker, tmp_path):
    cfg = request.config
    seed = _option(cfg, "--fuzz-seed", "MARL_HARVEST_FUZZ_SEED", 0)
    count = _option(cfg, "--fuzz-cases", "MARL_HARVEST_FUZZ_CASES", DEFAULT_CASES)
    scale = _option(cfg, "--fuzz-timeout", "MARL_HARVEST_FUZZ_TIMEOUT", 1.0)
    only = cfg.getoption("--fuzz-only")
    cases = [int(i) for i in only.split(",")] if only else list(range(count))
    outcomes = fuzz(seed, cases, corpus, tmp_path, worker, scale)
    assert Path(worker.imported).resolve().parents[1] == Path(fuzzing.__file__).parents[1], (
        f"the worker tested {worker.imported}, not the package beside these tests"
    )
    report = cfg.getoption("--fuzz-report")
    if report:
        rows = [
            {
                "case": o.case.index,
                "command": o.case.command,
                "argv": o.case.argv,
                "notes": o.case.notes,
                "result": o.result,
                "problems": o.problems,
                "stderr": o.stderr[-600:],
                "shell": o.case.shell(),
                "repro": o.case.repro(),
            }
            for o in outcomes
        ]
        Path(report).write_text(
            json.dumps(
                {
                    "seed": seed,
                    "package": worker.imported,
                    "summary": summarise(outcomes),
                    "cases": rows,
                },
                indent=1,
                default=str,
            )
        )
    assert len(outcomes) == len(cases)
    every = set(fuzzing.COMMANDS) | {f"api:{e}" for e in fuzzing.ENVS}
    if not only and count >= len(every):  # the first cases go through every entry point
        assert {o.case.command for o in outcomes} == every
    summary = summarise(outcomes)
    print(summary)  # shown with -s or -rP: the cases per command and what failed
    if any(o.problems for o in outcomes):
        pytest.fail(summary, pytrace=False)


def _files(root: Path) -> dict:
    return {k: v[:2] for k, v in snapshot(root).items()}


@pytest.mark.slow
def test_a_case_is_the_same_under_its_seed(corpus, tmp_path):
    """(seed, index) alone fixes a case: its command line, its mutation and its files."""
    for i in range(40):
        a = make_case(3, i, corpus, tmp_path / "a")
        b = make_case(3, i, corpus, tmp_path / "b")
        assert (a.argv, a.notes, a.inputs, a.outputs, a.api) == (
            b.argv,
            b.notes,
            b.inputs,
            b.outputs,
            b.api,
        )
        assert _files(tmp_path / "a") == _files(tmp_path / "b")
    other = [make_case(4, i, corpus, tmp_path / "c").argv for i in range(40)]
    assert other != [make_case(3, i, corpus, tmp_path / "c").argv for i in range(40)]


@pytest.mark.slow
def test_the_corpus_is_the_same_each_session(corpus, tmp_path):
    """The real files (a training run, an MCAP log) come out byte for byte the same."""
    again = build_corpus(tmp_path)
    assert again.files.keys() == corpus.files.keys()
    assert [k for k in corpus.files if corpus.files[k] != again.files[k]] == []


def _case(**kw) -> Case:
    base = {
        "seed": 0,
        "index": 0,
        "command": "solve",
        "argv": [],
        "inputs": ["in.json"],
        "outputs": ["out.json"],
    }
    return Case(**(base | kw))


IN = {
    "work": ("dir", "", 1),
    "work/in.json": ("file", "h1", 2),
    "outside": ("dir", "", 3),
    "outside/target.txt": ("file", "t", 4),
}

CHECKS = [
    # (what the case did, its result, the files after, stderr, the problem it must show)
    ("a clean exit", {"code": 0}, IN | {"work/out.json": ("file", "o", 9)}, "", None),
    ("a clean refusal", {"code": 2}, IN, "usage: x\nmarl-harvest solve: error: bad", None),
    (
        "a traceback",
        {"code": None, "exc": "KeyError", "where": "x.py:1 in f", "msg": "k"},
        IN,
        "",
        "traceback: solve: KeyError",
    ),
    ("an exit code 3", {"code": 3}, IN, "", "exit code: solve exited 3"),
    ("exit 1 outside validate", {"code": 1}, IN, "", "exit code"),
    ("a long error", {"code": 2}, IN, "a\nb\nc\nmarl-harvest: error: x", "error lines"),
    ("a silent error", {"code": 2}, IN, "", "error lines"),
    (
        "a printed traceback",
        {"code": 0},
        IN,
        "Traceback (most recent call last):\n x",
        "traceback in stderr",
    ),
    (
        "an input rewritten",
        {"code": 0},
        IN | {"work/in.json": ("file", "h2", 2)},
        "",
        "input modified: solve: in.json",
    ),
    (
        "a stray file",
        {"code": 0},
        IN | {"work/other.tmp": ("file", "x", 8)},
        "",
        "wrote outside its outputs: solve: other.tmp",
    ),
    (
        "a symlink target written",
        {"code": 0},
        IN | {"outside/target.txt": ("file", "u", 4)},
        "",
        "wrote through a symlink or outside",
    ),
    (
        "an output that is the input",
        {"code": 0},
        IN | {"work/out.json": ("file", "h1", 2)},
        "",
        "output is an input",
    ),
    (
        "an error that left a file",
        {"code": 2},
        IN | {"work/out.json": ("file", "o", 9)},
        "marl-harvest solve: error: x",
        "half-written on error",
    ),
    ("a hang", {"code": None, "hang": 20}, IN, "", "hang: solve"),
    ("a crash", {"code": None, "died": True, "signal": 9}, IN, "", "crash: solve"),
]


@pytest.mark.parametrize("what,result,after,err,problem", CHECKS, ids=[c[0] for c in CHECKS])
def test_the_checks_see_each_kind_of_failure(what, result, after, err, problem):
    problems = check(_case(), result, IN, after, "", err)
    if problem is None:
        assert problems == []
    else:
        assert any(problem in p for p in problems), problems


def test_a_refusal_is_required_where_the_output_is_illegal():
    case = _case(must_refuse="an output that is an input")
    assert any("accepted" in p for p in check(case, {"code": 0}, IN, IN, "", ""))
    assert check(case, {"code": 2}, IN, IN, "", "marl-harvest solve: error: x") == []


def test_an_unmutated_case_must_succeed():
    """The first cases run each command and env as the template made it: they must exit 0."""
    case = _case(baseline=True)
    assert any("baseline failed" in p for p in check(case, {"code": 2}, IN, IN, "", "x: error: y"))
    assert check(case, {"code": 0}, IN, IN, "", "") == []


@pytest.mark.slow
def test_the_worker_survives_a_hang_a_crash_and_a_memory_blow_up():
    w = Worker(light=True)
    try:
        assert w.run({"selftest": "hang"}, timeout=1.0).get("hang")
        assert w.run({"selftest": "crash"}, timeout=30).get("died")
        assert w.run({"selftest": "memory"}, timeout=30).get("exc") == "MemoryError"
        assert w.run({"selftest": "ok"}, timeout=30) == {"code": 0, "wall": 0.0}
        assert w.starts == 3  # started, restarted after the hang and after the crash
    finally:
        w.stop()
