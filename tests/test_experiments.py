"""``marl-harvest experiment NAME``: each experiment end to end, tiny, with the real solvers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from marl_harvest.cli import main
from marl_harvest.experiments import EXPERIMENTS, ScaledPolicySolver
from marl_harvest.problem import validate
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver

REPO = Path(__file__).resolve().parents[1]
POLICIES = REPO / "policies"


def _run(name: str, out: Path, *extra: str) -> dict:
    assert main(["experiment", name, "--quick", "--out-dir", str(out), *extra]) == 0
    for png in [out / f"{name}.png"]:
        assert png.exists() and png.stat().st_size > 1000
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / f"{name}.md").read_text()
    assert md.startswith("`marl-harvest experiment") and "seed 0" in md
    data = json.loads((out / f"{name}.json").read_text())
    for key in ("experiment", "command", "seeds", "notes", "skipped", "figures", "wall_s"):
        assert key in data, key
    assert data["experiment"] == name and data["seeds"]["instances"] == 0
    return data


def _finite_positive(x) -> bool:
    return x is not None and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_arm_improvement(tmp_path, capsys):
    data = _run("arm_improvement", tmp_path, "--count", "3")
    assert (tmp_path / "arm_improvement_makespan.png").stat().st_size > 1000
    assert "v = 1 m/s, g = 1 s" in capsys.readouterr().out
    nn = np.array(data["results"]["nearest_neighbour"]["improvement"], dtype=float)
    assert nn.shape == (len(data["velocities"]), len(data["grasp_times"]))
    assert np.all(nn > 0) and np.all(nn < 1.5)  # a second arm helps, and at most ~2x
    assert data["invalid_plans"]["nearest_neighbour"] == 0
    assert "mean(T_1arm) / mean(T_2arm) - 1" in data["definition"]
    if (POLICIES / "cube10_1arm_multi.pt").exists() and (
        POLICIES / "cube10_2arm_multi.pt"
    ).exists():
        pol = np.array(data["results"]["policy"]["improvement"], dtype=float)
        assert np.all(np.isfinite(pol)) and np.all(pol > 0)
        p = data["point_v1_g1"]["policy"]
        assert 5 < p["makespan_2arm"] < p["makespan_1arm"] < 20
        # The 1-arm policy sees no v or g: its makespan scales exactly as travel / v + n g.
        ms1 = np.array(data["results"]["policy"]["ms1"], dtype=float)
        v, g = np.array(data["velocities"]), np.array(data["grasp_times"])
        travel = (ms1 - 10 * g[None, :]) * v[:, None]
        assert np.allclose(travel, travel[0, 0], rtol=1e-9)


@pytest.mark.slow
def test_generalisation(tmp_path):
    data = _run("generalisation", tmp_path, "--count", "2")
    rows = data["results"]
    assert data["ns"] == [5, 10]
    for k in ("nearest_neighbour", "ortools", "ortools_relaxed"):
        assert set(rows[k]) == {"5", "10"}
    for per in rows.values():
        for r in per.values():
            assert _finite_positive(r["vs_nearest_neighbour"]) and _finite_positive(r["vs_ortools"])
            assert r["invalid"] == 0
    assert rows["nearest_neighbour"]["10"]["vs_nearest_neighbour"] == 1.0
    if (POLICIES / "cube10_2arm_multi.pt").exists():
        assert rows["cube10_2arm_multi"]["10"]["vs_nearest_neighbour"] < 1.3


@pytest.mark.slow
def test_inference_time(tmp_path):
    data = _run("inference_time", tmp_path)
    assert data["torch_threads"] == 1
    assert any(k.startswith("ortools") for k in data["results"])
    for per in data["results"].values():
        assert set(per) == {"5", "20"}
        assert all(_finite_positive(r["mean_s"]) for r in per.values())
    if (POLICIES / "cube20_2arm_multi.pt").exists():
        greedy = data["results"]["policy greedy, one at a time"]
        assert greedy["5"]["mean_s"] < 5


@pytest.mark.slow
def test_tree(tmp_path):
    data = _run("tree", tmp_path, "--count", "2")
    rows = data["results"]
    assert {"nearest_neighbour", "nearest_neighbour+ls", "ortools", "ortools_relaxed"} <= set(rows)
    assert data["test_set"]["targets"] == 30
    for k, r in rows.items():
        assert _finite_positive(r["mean"]) and _finite_positive(r["vs_ortools"]), k
        assert r["valid"] == ("bound" if k == "ortools_relaxed" else "yes"), k
    assert rows["nearest_neighbour+ls"]["mean"] <= rows["nearest_neighbour"]["mean"] + 1e-9
    if (POLICIES / "cube10_2arm_multi.pt").exists():
        assert "cube10_2arm_multi (scaled)" in rows


@pytest.mark.slow
def test_arms(tmp_path):
    data = _run("arms", tmp_path, "--count", "2")
    nn = data["results"]["nearest_neighbour"]["by_arms"]
    assert nn["1"]["improvement_vs_own_1arm"] == 0.0
    assert 0 < nn["2"]["improvement_vs_own_1arm"] < 1.2
    assert data["invalid_plans"] == 0
    if (POLICIES / "cube20_2arm_multi.pt").exists():
        assert "1" not in data["results"]["cube20_2arm_multi"]["by_arms"]  # per-arm decoders
        assert _finite_positive(data["results"]["cube20_2arm_multi"]["by_arms"]["2"]["mean"])


@pytest.mark.slow
def test_default_policies_that_are_missing_are_skipped_with_a_note(tmp_path):
    data = _run("generalisation", tmp_path, "--count", "1", "--policies-dir", str(tmp_path))
    assert set(data["results"]) == {"nearest_neighbour", "ortools", "ortools_relaxed"}
    assert any("cube10_2arm_multi.pt: not present" in s for s in data["skipped"])
    assert "Skipped:" in (tmp_path / "generalisation.md").read_text()


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_a_missing_named_policy_is_an_error_naming_it(tmp_path, capsys, name):
    missing = tmp_path / "no_such_policy.pt"
    args = ["experiment", name, "--quick", "--out-dir", str(tmp_path), "--policy", str(missing)]
    assert main(args) == 2
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / f"{name}.json").exists()


@pytest.mark.skipif(not (POLICIES / "cube10_2arm_multi.pt").exists(), reason="no policy")
def test_scaling_changes_the_length_unit_only():
    """The scaled instance has the same durations, so its plan is valid on the original."""
    insts = load_scenario(REPO / "scenarios" / "tree_2arm.toml").generate(2, seed=0)
    inner = get_solver(f"policy:{POLICIES / 'cube10_2arm_multi.pt'}")
    scaled = ScaledPolicySolver(inner, np.array([0.5, 0.5, 1.0]), 1.45)
    for inst, plan in zip(insts, scaled.solve(insts), strict=True):
        assert validate(inst, plan) == []
        s = scaled.scaled(inst)
        assert s.duration(s.homes[0], s.targets[3]) == pytest.approx(
            inst.duration(inst.homes[0], inst.targets[3]), rel=1e-12
        )


PARETO_SCENARIOS = ["cube10_2arm", "cube20_2arm"]


@pytest.mark.slow
def test_pareto(tmp_path):
    """A tiny front: 2 instances, greedy and 10 ms, two scenarios; gaps against the best known."""
    scen = ",".join(PARETO_SCENARIOS)
    args = ["--instances", "2", "--budgets", "greedy,0.01", "--scenarios", scen]
    data = _run("pareto", tmp_path, *args, "--exact-limit", "10")
    md = (tmp_path / "pareto.md").read_text()
    assert "| method | greedy / first | 10 ms |" in md and "| scenario (policy; reference) |" in md
    assert data["budgets"] == ["greedy", "0.01"] and data["invalid_plans"] == 0
    assert data["below_proven_optimum"] == 0
    assert [s["name"] for s in data["scenarios"]] == PARETO_SCENARIOS
    for sc in data["scenarios"]:
        pts = {(p["method"], p["budget"]): p for p in sc["points"]}
        gaps = np.array([p["gaps"] for p in pts.values() if p["error"] is None], dtype=float)
        assert (gaps >= -1e-12).all(), sc["name"]  # the reference is the best known
        assert np.allclose(gaps.min(0), 0, atol=1e-12)  # and some method (or exact) made it
        ref = np.array(sc["reference_makespans"])
        for p in pts.values():
            if p["error"] is not None:  # e.g. OR-Tools without a routing in 10 ms, when loaded
                assert p["method"] == "ortools" and p["gaps"] is None
                continue
            assert np.allclose(np.array(p["makespans"]) / ref - 1, p["gaps"], atol=1e-12)
            assert 0 < p["cpu_share"] <= 1.5  # one thread: CPU time at most about the wall
        # anytime methods: a larger budget never does worse than the plan they start from
        nn = np.array(pts[("nearest_neighbour", "greedy")]["makespans"])
        ls = np.array(pts[("nearest_neighbour+ls", "0.01")]["makespans"])
        assert (ls <= nn + 1e-9).all()
        if sc["policy"] is not None:
            g = np.array(pts[("policy greedy", "greedy")]["makespans"])
            for k in ("policy sampled", "policy+search"):
                assert (np.array(pts[(k, "0.01")]["makespans"]) <= g + 1e-9).all(), k
        assert pts[("exact", "exact")]["proven"] is not None
    # n = 10, m = 2: exact proves both instances, so the reference is the optimum
    c10 = data["scenarios"][0]
    assert c10["proven"] == 2 and c10["reference"] == "the proven optimum"
    exact = next(p for p in c10["points"] if p["method"] == "exact")
    assert exact["gaps"] == [0.0, 0.0] and exact["proven"] == [True, True]
    assert any(g["goal"].startswith("exact proves n = 20") for g in data["goals"])


@pytest.mark.slow
def test_pareto_jobs_run_the_scenarios_in_processes(tmp_path):
    """--jobs 2: the scenarios in two processes; the deterministic points equal --jobs 1's."""
    args = ["--instances", "2", "--budgets", "greedy", "--scenarios", ",".join(PARETO_SCENARIOS)]
    one = _run("pareto", tmp_path / "one", *args, "--exact-limit", "0.2")
    two = _run("pareto", tmp_path / "two", *args, "--exact-limit", "0.2", "--jobs", "2")
    assert "--jobs 2" in two["command"]
    assert [s["name"] for s in two["scenarios"]] == [s["name"] for s in one["scenarios"]]
    for a, b in zip(one["scenarios"], two["scenarios"], strict=True):
        pa = {(p["method"], p["budget"]): p["makespans"] for p in a["points"]}
        pb = {(p["method"], p["budget"]): p["makespans"] for p in b["points"]}
        assert pa.keys() == pb.keys()
        for key in ("nearest_neighbour", "greedy"), ("policy greedy", "greedy"):
            assert pa[key] == pb[key], (a["name"], key)


@pytest.mark.skipif(
    not all((POLICIES / f"{p}.pt").exists() for p in ("cube20_4arm_multi", "tree_2arm_multi")),
    reason="no policies",
)
def test_pareto_picks_the_policy_of_the_closest_arm_count():
    from marl_harvest.experiments import Options, resolve_policies
    from marl_harvest.experiments.pareto import POLICIES as NAMES
    from marl_harvest.experiments.pareto import load_case, pick_policy

    refs = resolve_policies(Options("pareto"), NAMES, [])
    want = {
        "cube10_2arm": "cube10_2arm_multi",
        "cube10_4arm": "cube20_4arm_multi",  # no 10-target 4-arm policy: the arm count wins
        "cube50_2arm": "cube20_2arm_multi",  # closest n of the cube ones, not the 30-apple tree
        "tree_2arm": "tree_2arm_multi",
    }
    for name, label in want.items():
        scen, _ = load_case(name)
        assert pick_policy(scen, refs).label == label, name
    scen, source = load_case("cube10_4arm")
    assert (scen.arms, scen.targets) == (4, 10)  # scenarios/cube10_4arm.toml since issue 29


@pytest.mark.parametrize(
    "args,says",
    [
        (["pareto", "--budgets", "greedy,fast"], "--budgets: 'fast'"),
        (["pareto", "--budgets", "0.1,0.10"], "--budgets: 0.1 given twice"),
        (["pareto", "--budgets", "-1"], "--budgets: '-1'"),
        (["pareto", "--scenarios", "cube99_2arm"], "unknown scenario 'cube99_2arm'"),
        (["pareto", "--exact-limit", "0"], "--exact-limit must be > 0"),
        (["pareto", "--time-limit", "1"], "--time-limit does not apply"),
        (["pareto", "--jobs", "0"], "--jobs must be between 1 and 64"),
        (["arms", "--jobs", "2"], "--jobs applies to the pareto experiment only"),
        (["arms", "--budgets", "0.1"], "--budgets applies to the pareto experiment only"),
    ],
)
def test_pareto_bad_options_are_one_line_errors(tmp_path, capsys, args, says):
    assert main(["experiment", *args, "--quick", "--out-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / f"{args[0]}.json").exists()


def test_an_output_that_cannot_be_written_fails_before_the_work(tmp_path, capsys):
    """--out-dir a regular file, or NAME.md a directory: one line, exit 2, before computing
    (a run that had started would have logged a line per point on the captured stderr)."""
    afile = tmp_path / "afile"
    afile.write_text("keep")
    (tmp_path / "od" / "pareto.md").mkdir(parents=True)
    for out, says in ((afile, "is not a directory"), (tmp_path / "od", "is a directory")):
        assert main(["experiment", "pareto", "--quick", "--jobs", "2", "--out-dir", str(out)]) == 2
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1 and "pareto:" not in err
    assert afile.read_text() == "keep"
    assert sorted(p.name for p in (tmp_path / "od").iterdir()) == ["pareto.md"]
