"""bench/bench_sampler.py: its indicators on fronts known by hand, and a tiny run end to end.

Hypervolume is Optuna's (``optuna._hypervolume.compute_hypervolume``), IGD pymoo's
(``pymoo.indicators.igd.IGD``, in the test extra too); the tests check the bench's use of
them against areas and distances worked out by hand, and the multi-fidelity replay on a
run whose stops are worked out by hand. The
end-to-end run is the bench as a separate process on 2 s scenarios, 6 trials per run: the
same code path as a measurement, about as long as a few closed loops.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "bench_sampler.py"


@pytest.fixture(scope="module")
def bench() -> Iterator[Any]:
    spec = importlib.util.spec_from_file_location("bench_sampler", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_sampler"] = module  # its dataclass looks itself up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        del sys.modules["bench_sampler"]


def test_hypervolume_of_two_rectangles(bench: Any) -> None:
    # [1,3]x[2,3] and [2,3]x[1,3]: 2 + 2 - the overlap [2,3]x[2,3] = 3
    assert bench.hypervolume(np.array([[1.0, 2.0], [2.0, 1.0]]), (3, 3)) == pytest.approx(3.0)
    # a dominated point and one beyond the reference add nothing
    pts = np.array([[1.0, 2.0], [2.0, 1.0], [2.5, 2.5], [0.5, 4.0]])
    assert bench.hypervolume(pts, (3, 3)) == pytest.approx(3.0)
    assert bench.hypervolume(np.array([[0.0, 0.0]]), (3, 3)) == pytest.approx(9.0)
    assert bench.hypervolume(np.zeros((0, 2)), (3, 3)) == 0.0
    # a staircase (0,2), (1,1), (2,0) to (3, 3): columns of heights 1, 2 and 3
    stairs = np.array([[0.0, 2.0], [1.0, 1.0], [2.0, 0.0]])
    assert bench.hypervolume(stairs, (3, 3)) == pytest.approx(1 + 2 + 3)


def test_igd_of_fronts_known_by_hand(bench: Any) -> None:
    ref = np.array([[0.0, 1.0], [1.0, 0.0]])
    assert bench.igd(ref, ref) == pytest.approx(0.0)
    # one end found: distances 0 and sqrt(2)
    assert bench.igd(np.array([[0.0, 1.0]]), ref) == pytest.approx(math.sqrt(2) / 2)
    # the middle: sqrt(0.5) from both ends
    assert bench.igd(np.array([[0.5, 0.5]]), ref) == pytest.approx(math.sqrt(0.5))
    assert bench.igd(np.zeros((0, 2)), ref) == math.inf


def test_only_feasible_completed_trials_count(bench: Any) -> None:
    trials = [
        {"state": "pruned"},
        {"state": "complete", "values": [1.0, 2.0]},
        {"state": "complete", "values": [0.0, 0.0], "constraint": [0.1, -0.5]},  # infeasible
        {"state": "failed"},
        {"state": "complete", "values": [2.0, 1.0], "constraint": [-0.01, -0.5]},
    ]
    assert bench.hv_history(trials) == pytest.approx([0.0, 2.0, 2.0, 2.0, 3.0])
    front = bench.front_after(trials, 5)
    assert sorted(map(tuple, front)) == [(1.0, 2.0), (2.0, 1.0)]
    # the report's rule at J1 <= 1: (1, 2) after 2 trials, not the infeasible (0, 0)
    assert bench.recommended_j2(trials, 1) != bench.recommended_j2(trials, 1)  # nan: none yet
    assert bench.recommended_j2(trials, 5) == 2.0
    assert bench.recommended_j2(trials, 5, budget=2.0) == 1.0


def _trial(short: Any, full: Any, seconds: float = 3.0) -> dict[str, Any]:
    """A ``fidelity`` trial: ``short``/``full`` are (J1, J2) or None (pruned)."""
    row: dict[str, Any] = {"evaluate_s": seconds}
    row.update({"state": "complete", "values": list(full)} if full else {"state": "pruned"})
    row["short"] = (
        {"state": "complete", "values": list(short), "evaluate_s": 1.0}
        if short
        else {"state": "pruned", "evaluate_s": 1.0}
    )
    return row


#: kept (front empty); stopped by (1, 1) x 1.1 though its full run is on the final front;
#: kept (its short run is not dominated); stopped (its short run pruned)
REPLAYED = {
    "task": {"seed": 0},
    "trials": [
        _trial((1.0, 1.0), (1.0, 1.0)),
        _trial((2.0, 2.0), (0.5, 2.0)),
        _trial((1.05, 0.5), (2.0, 0.5)),
        _trial(None, None),
    ],
}


def test_the_fidelity_replay_stops_what_the_rule_says_and_counts_the_pareto_losses(
    bench: Any,
) -> None:
    r = bench.fidelity_replay(REPLAYED, 0.1)
    assert (r["stopped"], r["pareto"], r["pareto_stopped"]) == (2, 3, 1)
    # 4 full runs of 3 s without the rule; with it 3 + 1 + 3 + 1
    assert (r["seconds_plain"], r["seconds_rule"]) == pytest.approx((12.0, 8.0))
    # run again from the start, a kept one costs its short run too: 1 + 4 + 4 + 1
    assert r["seconds_rerun"] == pytest.approx(10.0)
    # to (3, 3): (1,1), (0.5,2), (2,0.5) cover 4 + 2.5 + 2.5 - 2 - 2 - 1 + 1 = 5; without
    # the stopped (0.5, 2): 4 + 2.5 - 2 = 4.5, short of 99 % of 5
    assert (r["hv_plain"], r["hv_rule"]) == pytest.approx((5.0, 4.5))
    assert r["reach99_plain_s"] == pytest.approx(9.0) and r["reach99_rule_s"] is None
    # a margin of 150 %: (2.5, 2.5) does not dominate (2, 2): only the pruned one stops
    wide = bench.fidelity_replay(REPLAYED, 1.5)
    assert (wide["stopped"], wide["pareto_stopped"], wide["hv_rule"]) == (1, 0, pytest.approx(5.0))
    assert wide["seconds_rule"] == pytest.approx(10.0)
    assert wide["seconds_rerun"] == pytest.approx(13.0)
    assert wide["reach99_rule_s"] == pytest.approx(wide["reach100_rule_s"]) == pytest.approx(9.0)


def test_the_goal_compares_the_default_at_150_with_the_previous_default_at_600(
    bench: Any,
) -> None:
    # tpe_mv (the previous default): HV 1 from trial 1 on ((2, 2) to (3, 3)), 4 from
    # trial 301 on ((1, 1)); the default: 2.25 from trial 1 on ((1.5, 1.5))
    trials = [{"state": "pruned"} for _ in range(600)]
    trials[0] = {"state": "complete", "values": [2.0, 2.0]}
    trials[300] = {"state": "complete", "values": [1.0, 1.0]}
    short = [{"state": "complete", "values": [1.5, 1.5]}] + [{"state": "pruned"}] * 149
    for t in [*trials, *short]:
        t.update(sample_s=0.0, evaluate_s=1.0)
    task = {"variant": "plain", "seed": 0}
    records = [
        {"task": {**task, "sampler": "tpe_mv"}, "trials": trials, "seconds": 1},
        {"task": {**task, "sampler": "ocptune"}, "trials": short, "seconds": 1},
    ]
    result = bench.analyse(records, 150)
    assert result["goal"] == {
        "seeds": 1,
        "against": "tpe_mv",
        "against_seeds": 1,
        "hv150": 2.25,
        "hv600": 4.0,
        "ratio": 2.25 / 4.0,
    }
    rows = {r["sampler"]: r for r in result["rows"]}
    assert set(rows["tpe_mv"]["hv"]) == {50, 100, 150, 300, 600}
    assert set(rows["ocptune"]["hv"]) == {50, 100, 150}  # its runs end at 150
    assert rows["tpe_mv"]["hv"][150]["median"] == pytest.approx(1.0)
    (win,) = result["wins"]
    assert (win["against"], win["at"], win["ocptune_higher"]) == ("tpe_mv", 100, 1)  # 2.25 > 1


def test_the_short_rule_is_compared_with_plain_by_the_time_to_plains_final_front(
    bench: Any,
) -> None:
    # plain: (1, 1) then (0.5, 0.5), 1 s each: final HV 2.5^2 = 6.25 after 2 s; short: a
    # dominated trial of 0.25 s, then (0.5, 0.5) in 0.5 s: 6.25 after 0.75 s of its 0.75 s
    plain = [
        {"state": "complete", "values": [1.0, 1.0], "evaluate_s": 1.0, "sample_s": 0.0},
        {"state": "complete", "values": [0.5, 0.5], "evaluate_s": 1.0, "sample_s": 0.0},
    ]
    short = [
        {"state": "pruned", "reason": "dominated after ...", "evaluate_s": 0.25, "sample_s": 0},
        {"state": "complete", "values": [0.5, 0.5], "evaluate_s": 0.5, "sample_s": 0.0},
    ]
    records = [
        {"task": {"sampler": "ocptune", "variant": v, "seed": 3}, "trials": t, "seconds": 1}
        for v, t in (("plain", plain), ("short", short))
    ]
    result = bench.analyse(records, 2)
    (pair,) = result["paired"]
    assert pair["seed"] == 3 and pair["plain_s"] == 2.0 and pair["short_s"] == 0.75
    assert pair["hv_ratio"] == pytest.approx(1.0) and pair["seconds_ratio"] == 0.75 / 2.0
    rows = {r["variant"]: r for r in result["rows"]}
    assert rows["short"]["dominated"] == 1 and rows["plain"]["dominated"] == 0
    # 95 % of the union front's HV (6.25): plain after 2 s, short after 0.75 s
    assert rows["plain"]["reach_s"][0.95]["median"] == 2.0
    assert rows["short"]["reach_s"][0.95]["median"] == 0.75
    assert (
        "short reaches plain's final HV in 1 (evaluation time to it over plain's: median 0.38x"
        in (bench.text(result, "header"))
    )


def test_the_stopped_candidates_are_counted_against_their_run_and_the_union_front(
    bench: Any,
) -> None:
    # short run: (1, 1) completed, trials 1 and 2 stopped; evaluated in full, trial 1 is
    # (0.5, 2) — not dominated by (1, 1): a Pareto trial of its run, lost — and trial 2
    # (2, 2), dominated; the plain run's (0.4, 1.5) dominates (0.5, 2) on the union front
    short = [
        {"state": "complete", "values": [1.0, 1.0]},
        {"state": "pruned", "reason": "dominated after ..."},
        {"state": "pruned", "reason": "dominated after ..."},
    ]
    plain = [{"state": "complete", "values": [0.4, 1.5]}]
    task = {"sampler": "ocptune", "seed": 0, "trials": 3}
    records = [
        {"task": {**task, "variant": "short"}, "trials": short},
        {"task": {**task, "variant": "plain", "trials": 1}, "trials": plain},
    ]
    checks = {
        "ocptune-short-seed0-n3": [
            {"number": 1, "state": "complete", "values": [0.5, 2.0]},
            {"number": 2, "state": "complete", "values": [2.0, 2.0]},
        ]
    }
    assert bench.check_stopped(records, checks) == {
        "runs": 1,
        "evaluated": 2,
        "on_run_front": 1,
        "runs_losing": 1,
        "on_union_front": 0,
    }
    checks["ocptune-short-seed0-n3"][0]["values"] = [0.3, 2.0]  # now on the union front too
    assert bench.check_stopped(records, checks)["on_union_front"] == 1


def test_candidates_for_the_default_are_counted_against_tpe_seed_by_seed(bench: Any) -> None:
    # seed 0: tpe (1, 1) -> HV 4, tpe_ei (2, 2) -> 1; seed 1: tpe (2, 2), tpe_ei (1, 1)
    def run(sampler: str, seed: int, point: list[float]) -> dict[str, Any]:
        trial = {"state": "complete", "values": point, "evaluate_s": 1.0, "sample_s": 0.0}
        task = {"sampler": sampler, "variant": "plain", "seed": seed, "trials": 1}
        return {"task": task, "trials": [trial], "seconds": 1}

    records = [
        run("tpe", 0, [1.0, 1.0]),
        run("tpe_ei", 0, [2.0, 2.0]),
        run("tpe", 1, [2.0, 2.0]),
        run("tpe_ei", 1, [1.0, 1.0]),
    ]
    result = bench.analyse(records, 1)
    # union front (1, 1): HV 4; the paired differences -3 and +3 are -75 and +75 points
    assert result["wins_over_tpe"] == [
        {
            "sampler": "tpe_ei",
            "variant": "plain",
            "at": 1,
            "seeds": 2,
            "against": "plain",
            "higher": 1,
            "diff_median": pytest.approx(0.0),
            "diff_abs_mean": pytest.approx(75.0),
        }
    ]
    assert (
        "tpe_ei (plain) vs tpe (plain), HV at 1 trials: higher in 1 of 2 seeds; difference "
        "median +0.00, mean |difference| 75.00 points of the union front's HV"
    ) in bench.text(result, "header")


def test_a_change_of_the_space_is_counted_against_tpe_on_the_space_as_it_is(bench: Any) -> None:
    # tpe pool_h against tpe plain (not against a tpe pool_h): seed 0 (1, 1) vs (2, 2)
    def run(variant: str, point: list[float]) -> dict[str, Any]:
        trial = {"state": "complete", "values": point, "evaluate_s": 1.0, "sample_s": 0.0}
        task = {"sampler": "tpe", "variant": variant, "seed": 0, "trials": 1}
        return {"task": task, "trials": [trial], "seconds": 1}

    result = bench.analyse([run("plain", [2.0, 2.0]), run("pool_h", [1.0, 1.0])], 1)
    (w,) = result["wins_over_tpe"]
    assert (w["sampler"], w["variant"], w["against"], w["higher"]) == ("tpe", "pool_h", "plain", 1)
    assert w["diff_median"] == pytest.approx(75.0)  # (4 - 1) / 4


def _run(out: Path) -> subprocess.CompletedProcess[str]:
    args = ["--samplers", "ocptune,random", "--seeds", "1", "--trials", "6", "--sim-time", "2"]
    args += ["--short-time", "1", "--interleave", "--check-stopped"]
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args, "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )


def test_a_tiny_bench_runs_end_to_end_and_resumes(bench: Any, tmp_path: Path) -> None:
    first = _run(tmp_path)
    result = json.loads(first.stdout)
    runs = sorted(p.name for p in (tmp_path / "runs").glob("*.json"))
    # random takes no constraints: its constraints variant would be its plain one
    assert runs == [
        f"{s}-{v}-seed0-n6.json"
        for s, v in [
            ("ocptune", "constraints"),
            ("ocptune", "fidelity"),
            ("ocptune", "parallel"),
            ("ocptune", "plain"),
            ("ocptune", "seeded"),
            ("ocptune", "short"),
            ("random", "fidelity"),
            ("random", "parallel"),
            ("random", "plain"),
            ("random", "seeded"),
            ("random", "short"),
        ]
    ]
    assert (tmp_path / "hypervolume.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "hypervolume_time.png").read_bytes()[:4] == b"\x89PNG"  # short vs plain
    assert result["reference"] == [3.0, 3.0] and result["checkpoints"] == [6]
    rows = {(r["sampler"], r["variant"]): r for r in result["rows"]}
    assert set(rows) == {tuple(n.split("-")[:2]) for n in runs}
    for r in rows.values():
        assert 0 <= r["hv"]["6"]["median"] <= result["union_hv"] + 1e-12
    seeded = json.loads((tmp_path / "runs" / "ocptune-seeded-seed0-n6.json").read_text())
    # the seed's MS* grid first: borders 0, 0.6, 2.1, 4.6 s, N_l = 1
    assert seeded["trials"][0]["lengths"] == pytest.approx([0.6, 1.5, 2.5])
    assert seeded["trials"][0]["n_nodes"] == 1
    constrained = json.loads((tmp_path / "runs" / "ocptune-constraints-seed0-n6.json").read_text())
    for t in constrained["trials"]:
        if t["state"] == "complete":  # what Optuna stored is what the evaluator gave
            assert t["stored_constraints"] == pytest.approx(t["constraint"])
    fidelity = json.loads((tmp_path / "runs" / "ocptune-fidelity-seed0-n6.json").read_text())
    for t in fidelity["trials"]:  # each candidate's short run before its full one
        assert t["short"]["state"] in {"complete", "pruned", "failed"}
        assert t["short"]["evaluate_s"] > 0
    assert {f["margin"] for f in result["fidelity"]} == set(bench.MARGINS)
    assert all(f["trials"] == 6 for f in result["fidelity"])
    assert {f["sampler"] for f in result["fidelity"]} == {"ocptune", "random"}
    rule = json.loads((tmp_path / "runs" / "ocptune-short-seed0-n6.json").read_text())
    for t in rule["trials"]:  # the study's rule: a short run first, stored for the front
        if t["state"] == "complete" or "dominated" in t.get("reason", ""):
            assert len(t["short_values"]) == 2
    short_row = rows[("ocptune", "short")]
    assert short_row["dominated"] == sum("dominated" in t.get("reason", "") for t in rule["trials"])
    total = sum(t["evaluate_s"] for t in rule["trials"])
    assert short_row["evaluate_s_total"]["median"] == pytest.approx(total)
    for q in short_row["reach_s"].values():  # evaluation time to a share of the union HV
        assert q["reached"] == 0 or 0 < q["median"] <= total
    # parallel: each trial but the first sampled while the one before it ran
    par = json.loads((tmp_path / "runs" / "ocptune-parallel-seed0-n6.json").read_text())
    assert [t["running_at_ask"] for t in par["trials"]] == [0, 1, 1, 1, 1, 1]
    plain = json.loads((tmp_path / "runs" / "ocptune-plain-seed0-n6.json").read_text())
    assert [t["running_at_ask"] for t in plain["trials"]] == [0] * 6
    check = result["stopped_check"]  # the stopped candidates, evaluated in full
    stopped = sum(
        "dominated" in t.get("reason", "")
        for s in ("ocptune", "random")
        for t in json.loads((tmp_path / "runs" / f"{s}-short-seed0-n6.json").read_text())["trials"]
    )
    if stopped:
        assert check["runs"] == 2 and check["evaluated"] == stopped
    again = _run(tmp_path)
    assert "11 runs, 11 found" in again.stderr and "running 0" in again.stderr
    assert json.loads(again.stdout)["rows"] == result["rows"]


def test_the_pooled_space_answers_each_count_from_one_horizon_and_shares_by_position(
    bench: Any,
) -> None:
    import optuna

    from ocptune.tuner.space import SearchSpace

    space = SearchSpace()  # lengths 0.1-5 s, horizons 0.5-8 s: one interval holds <= 5 s
    assert space.horizon_range(1, 0.1) == (0.5, 5.0)
    union = (0.5, 8.0)
    one = optuna.trial.FixedTrial({"n_nodes": 1, "n_intervals": 1, "horizon": 7.5})
    assert space.suggest(bench._Pooled(one, union, shares=False), 0.1).lengths == (5.0,)
    # pool_hs: share_0 is the first share of any count; shares 0 and 1 place the first
    # length at its lowest and highest
    for share, first in ((0.0, 0.1), (1.0, 5.0)):
        three = optuna.trial.FixedTrial(
            {"n_nodes": 2, "n_intervals": 3, "horizon": 6.0, "share_0": share, "share_1": 0.0}
        )
        c = space.suggest(bench._Pooled(three, union, shares=True), 0.1)
        assert c.horizon == pytest.approx(6.0) and c.lengths[0] == pytest.approx(first)


def test_the_classic_start_is_each_nodes_count_on_uniform_grids_inside_the_space(
    bench: Any,
) -> None:
    from ocptune.tuner.space import SearchSpace
    from ocptune.tuner.study import configuration_params

    space = SearchSpace()  # N_l 1, 2; 1..5 intervals; horizons 0.5-5 s (one), 0.5-8 s
    grids = bench.classic_grids(space, 0.1)
    assert [(g["n_nodes"], len(g["lengths"])) for g in grids] == [
        (n, k) for n in (1, 2) for k in (1, 3, 5)
    ]
    for g in grids:
        assert sum(g["lengths"]) == pytest.approx(2.75 if len(g["lengths"]) == 1 else 4.25)
        assert len(set(g["lengths"])) == 1
        params = configuration_params(space, 0.1, g)  # raises if outside the space
        assert space.candidate(params, 0.1).lengths == pytest.approx(g["lengths"])


def test_repeats_tell_the_median_of_the_closed_loops_that_ran(bench: Any) -> None:
    from types import SimpleNamespace

    from ocptune.tuner.errors import InfeasibleCandidate

    class Evaluator:  # J1 0.8 then a failed loop then 1.4 after a first of 1.0
        def __init__(self) -> None:
            self.outcomes: list[Any] = [(0.8, 0.5), None, (1.4, 0.5)]

        def evaluate(self, candidate: Any, baseline: Any) -> Any:
            got = self.outcomes.pop(0)
            if got is None:
                raise InfeasibleCandidate("the solver failed")
            return SimpleNamespace(values=got)

    out = bench._repeated(Evaluator(), None, {}, [1.0, 0.5], 4)
    assert out[:2] == [pytest.approx(1.0), pytest.approx(0.5)]  # median of 1.0, 0.8, 1.4
    assert out[2:] == [1.0, 0.5, 0.8, 0.5, 1.4, 0.5]


def test_the_loops_spread_is_read_off_the_repeats_of_each_candidate(bench: Any) -> None:
    def trial(rv: list[float] | None) -> dict[str, Any]:
        return {"state": "complete", "values": [1.0, 1.0], "repeat_values": rv}

    # J1 1, 2, 4 (spread (4 - 1) / 2 = 1.5) and 2, 2, 2 (0); one loop failed: left out
    trials = [trial([1, 0.5, 2, 0.5, 4, 0.5]), trial([2, 0.5, 2, 0.6, 2, 0.5])]
    trials += [trial([9, 0.5, 1, 0.5]), trial(None)]
    spread = bench.loop_spread([{"trials": trials}])
    assert (spread["loops"], spread["n"], spread["j2_same"]) == (3, 2, 1)
    assert spread["median"] == pytest.approx(0.75)
    assert bench.loop_spread([{"trials": [trial(None)]}]) is None


def test_twin_runs_end_at_the_first_other_candidate(bench: Any) -> None:
    def trial(n: int, j1: float, state: str = "complete") -> dict[str, Any]:
        return {"n_nodes": n, "lengths": [0.5] * n, "state": state, "values": [j1, 1.0]}

    def run(sampler: str, trials: list[dict[str, Any]], seed: int = 0) -> dict[str, Any]:
        return {"task": {"sampler": sampler, "variant": "plain", "seed": seed}, "trials": trials}

    # seed 0: the same three candidates (the second pruned in both), the fourth differs;
    # J1 1.0 against 1.1 and 2.0 against 2.0: differences 0.1 / 1.1 and 0
    a = [trial(1, 1.0), trial(2, 0, "pruned"), trial(3, 2.0), trial(1, 5.0)]
    b = [trial(1, 1.1), trial(2, 0, "pruned"), trial(3, 2.0), trial(2, 5.0)]
    # seed 1: apart from the first trial; a run of another sampler is no twin
    records = [run("ocptune", a), run("tpe", b), run("ocptune", [trial(1, 1)], 1)]
    records += [run("tpe", [trial(2, 1)], 1), run("random", a)]
    twins = bench.twin_runs(records)
    assert twins["pairs"] == 2
    assert (twins["first_differing"]["q25"], twins["first_differing"]["q75"]) == (0.75, 2.25)
    assert twins["j1_difference"]["n"] == 2
    assert twins["j1_difference"]["median"] == pytest.approx(0.1 / 1.1 / 2)
    assert bench.twin_runs([run("random", a)]) is None


def test_the_classic_variant_evaluates_its_grids_as_enqueued(bench: Any) -> None:
    import optuna

    from ocptune.tuner.space import SearchSpace
    from ocptune.tuner.study import configuration_params

    space = SearchSpace()
    study = optuna.create_study(directions=["minimize", "minimize"])
    grids = bench.classic_grids(space, 0.1)
    for g in grids:
        study.enqueue_trial(configuration_params(space, 0.1, g))
    suggest = bench.suggest_for("classic", space, 0.1)
    for g in grids:  # the space's own parameters, not the pooled ones
        trial = study.ask()
        assert suggest(trial, 0.1).lengths == pytest.approx(g["lengths"])
        study.tell(trial, [1.0, 1.0])


def test_the_local_tpe_samples_neighbours_of_pareto_trials(bench: Any) -> None:
    """``tpe_ls*`` with every trial local after TPE's 10 startup trials: each trial's parent
    is a trial of the front it was sampled from, its count within one of the parent's and
    its float a normal step of a tenth of the range from the parent's (median distance
    ~0.67 sigma: a TPE or uniform draw would be several sigma away), folded into range."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = bench._local_tpe(seed=3, share=1.0)
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=sampler)

    def objective(trial: optuna.Trial) -> tuple[float, float]:
        n = trial.suggest_int("n", 1, 6)
        kind = trial.suggest_categorical("kind", ["a", "b", "c"])
        x = trial.suggest_float(f"x_k{n}", 0.0, 10.0)
        return x + n, (10.0 - x) + (0.0 if kind == "a" else 1.0)

    study.optimize(objective, n_trials=10)
    steps, moved = [], 0
    for _ in range(40):
        front = {t.number for t in study.best_trials}
        trial = study.ask()
        values = objective(trial)
        parent = sampler._parents[trial.number]
        assert parent.number in front
        p, q = trial.params, parent.params
        assert abs(p["n"] - q["n"]) <= 1
        moved += p["n"] != q["n"] or p["kind"] != q["kind"]
        key = f"x_k{p['n']}"
        if key in q:
            steps.append(abs(p[key] - q[key]))
        study.tell(trial, values)
        assert trial.number not in sampler._parents  # forgotten once told
    sigma = 1.0
    assert len(steps) >= 20
    assert np.median(steps) < 1.2 * sigma
    assert max(steps) < 5 * sigma
    assert 0 < moved < 40  # a count or kind moves sometimes, not always
    assert all(0.0 <= v <= 10.0 for t in study.trials for k, v in t.params.items() if k[0] == "x")


@pytest.mark.parametrize("n_variants", [1, 3])
def test_the_hv_figures_title_fits_its_width(bench: Any, n_variants: int) -> None:
    """The title names the reference point and the clock; on one panel it overflowed the
    figure's left and right edges."""
    variants = bench.VARIANTS[:n_variants]
    history = np.linspace(5.0, 5.9, 20)[None, :].repeat(3, axis=0)
    result = {
        "rows": [{"sampler": "tpe", "variant": v, "history": history.tolist()} for v in variants],
        "union_hv": 6.0,
        "reference": [3.0, 3.0],
        "clock": "calibrated",
    }
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = bench.hv_figure(result)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    box, page = fig._suptitle.get_window_extent(renderer), fig.bbox
    assert page.x0 <= box.x0 and box.x1 <= page.x1, (box, page)
    assert "calibrated clock" in fig._suptitle.get_text().replace("\n", " ")
