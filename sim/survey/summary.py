"""The survey's table (``results.csv``) and findings (``summary.md``), computed from the tasks.

Each finding restates one of the seed's remarks 3.3.1–3.4.2, the seed's claim beside what
the data say and a verdict: ``reproduced``, ``partly reproduced``, ``not reproduced``, or
``cannot be decided`` when the survey lacks what the remark compares (a reduced run: one
configuration, no IPOPT, no global method, ...), saying what is missing.

Thresholds, stated once: two solve times are "comparable" within a factor
:data:`COMPARABLE` (1.5×) either way; a method's closed-loop cost is at "parity" with MS
when the median of ``(Π^m − Π^MS)/Π^MS`` over the runs is within :data:`COST_PARITY`
(±20 %, the spread the seed reports for N = 10 in remark 3.3.6).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ocptune.sim.survey.closed_loop import LGR_LOC_STAR, warm_times

__all__ = [
    "COLUMNS",
    "COMPARABLE",
    "COST_PARITY",
    "Finding",
    "findings",
    "relative_costs",
    "results_rows",
    "write_results_csv",
    "write_summary",
]

#: two solve times within this factor either way are "comparable"
COMPARABLE = 1.5
#: |median relative cost| within this share is "parity" with MS
COST_PARITY = 0.20
#: the shooting baseline every cost is normalised to (seed fig. 3.5)
BASELINE = "ms_euler"
SHOOTING = ("ms_euler", "ms_rk4")
#: collocation methods with a sparse Jacobian FATROP cannot exploit (seed remark 3.3.2)
SPARSE_COLLOCATION = ("trapezoidal", "hermite_simpson", "lgl_loc", "lgr_loc")
GLOBAL_PS = ("lgl", "lgr")

#: results.csv: column name -> what it counts (the header is the name; the units are in it)
COLUMNS: dict[str, str] = {
    "scenario": "scenario name",
    "config": "configuration code TTNN (T = TT/10 s, N^MS = NN)",
    "horizon_s": "prediction horizon T [s]",
    "ms_nodes": "MS nodes N^MS of the configuration (N^MS - 1 steps)",
    "method": "transcription (registry name)",
    "solver": "NLP solver",
    "n_nodes": "the method's node count N^m (seed table 3.3; LGR-LOC*: sum of N_l)",
    "n_intervals": "intervals of the grid",
    "nlp_variables": "NLP decision variables n_x",
    "nlp_constraints": "NLP constraints n_g",
    "runs": "closed loops (initial states) N_CL",
    "warm_solves": "warm-started solves timed (all runs, cold first ones left out)",
    "solve_p05_ms": "5 % quantile of the warm solve times [ms]",
    "solve_median_ms": "median warm solve time [ms]",
    "solve_q95_ms": "95 % quantile of the warm solve times [ms]",
    "solve_max_ms": "longest warm solve [ms]",
    "cold_solve_max_ms": "longest cold first solve of a run [ms]",
    "control_period_ms": "MPC sampling period Δt, the real-time budget [ms]",
    "q95_over_period": "solve_q95_ms / control_period_ms [-]",
    "cost_mean": "closed-loop cost Π (eq. 3.10), mean over runs [-]",
    "cost_rel_ms_median": "median over runs of (Π^m - Π^MS)/Π^MS, same solver [-]",
    "solves_converged": "solves that converged",
    "solves_iteration_limit": "solves stopped at the iteration cap, iterate applied",
    "solves_previous_plan": "solves of class 'previous plan': failed, last plan's input applied",
    "solves_failed": "solves of class 'failed': failed with no plan to fall back on",
    "task_wall_s": "wall time of the task (build and all runs) [s]",
    "error": "why the task failed (empty: it ran)",
}


def _key(rec: Mapping[str, Any]) -> tuple[str, str, str, str]:
    t = rec["task"]
    return (t["scenario"], t["config"], t["method"], t["solver"])


def _q(values: np.ndarray, q: float) -> float:
    return float(np.quantile(values, q)) if values.size else math.nan


def relative_costs(
    records: Sequence[Mapping[str, Any]],
) -> dict[tuple[str, str, str, str], np.ndarray]:
    """Per task, ``(Π^m_k − Π^MS_k)/Π^MS_k`` for each run ``k`` against MS (``ms_euler``) on
    the same scenario, configuration and initial states, with the same solver if that task
    ran, else FATROP's, IPOPT's or any MS task that ran."""
    ms: dict[tuple[str, str, str], np.ndarray] = {}
    for rec in records:
        s, c, m, solver = _key(rec)
        if m == BASELINE and rec.get("ok"):
            ms[(s, c, solver)] = np.asarray(rec["cost"], dtype=float)
    out = {}
    for rec in records:
        if not rec.get("ok"):
            continue
        s, c, _m, solver = _key(rec)
        base = ms.get((s, c, solver))
        for other in ("fatrop", "ipopt", *sorted(x for (ss, cc, x) in ms if (ss, cc) == (s, c))):
            if base is None:
                base = ms.get((s, c, other))
        cost = np.asarray(rec["cost"], dtype=float)
        if base is not None and base.shape == cost.shape:
            out[_key(rec)] = (cost - base) / base
    return out


def results_rows(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per task with the columns of :data:`COLUMNS`."""
    from ocptune.sim.survey.alignment import parse_config

    rel = relative_costs(records)
    rows = []
    for rec in sorted(records, key=_key):
        t = rec["task"]
        cfg = parse_config(t["config"])
        warm = warm_times(rec)
        ok = bool(rec.get("ok"))
        dt = float(rec.get("control_period_s") or t["discretization"]["control_period"])
        outcomes = rec.get("outcomes") or {}
        r = rel.get(_key(rec))
        q95 = _q(warm, 0.95)
        rows.append(
            {
                "scenario": t["scenario"],
                "config": t["config"],
                "horizon_s": cfg.horizon,
                "ms_nodes": cfg.n_steps,
                "method": t["method"],
                "solver": t["solver"],
                "n_nodes": t["n_nodes"],
                "n_intervals": len(t["discretization"]["borders"]) - 1,
                "nlp_variables": rec.get("n_x", ""),
                "nlp_constraints": rec.get("n_g", ""),
                "runs": len(rec.get("cost") or []) if ok else 0,
                "warm_solves": int(warm.size),
                "solve_p05_ms": 1e3 * _q(warm, 0.05),
                "solve_median_ms": 1e3 * _q(warm, 0.5),
                "solve_q95_ms": 1e3 * q95,
                "solve_max_ms": 1e3 * float(warm.max()) if warm.size else math.nan,
                "cold_solve_max_ms": 1e3 * max(rec["cold_solve_s"]) if ok else math.nan,
                "control_period_ms": 1e3 * dt,
                "q95_over_period": q95 / dt,
                "cost_mean": float(np.mean(rec["cost"])) if ok else math.nan,
                "cost_rel_ms_median": float(np.median(r)) if r is not None else math.nan,
                "solves_converged": outcomes.get("converged", ""),
                "solves_iteration_limit": outcomes.get("iteration_limit", ""),
                "solves_previous_plan": outcomes.get("previous_plan", ""),
                "solves_failed": outcomes.get("failed", ""),
                "task_wall_s": rec.get("wall_time_s", math.nan),
                "error": "" if ok else str(rec.get("error", "unknown error")),
            }
        )
    return rows


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def write_results_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """``results.csv``: the header row names the columns of :data:`COLUMNS` (units inside)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _fmt(row.get(k, "")) for k in COLUMNS})
    return write_text_if_changed(path, buf.getvalue())


def write_text_if_changed(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` (atomically) unless the file holds it already."""
    path = Path(path)
    if path.exists() and path.read_text(encoding="utf-8") == text:
        return path
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


# ---- findings ----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Finding:
    """One remark of the seed checked on the data."""

    remark: str
    seed_claim: str
    verdict: str  # reproduced | partly reproduced | not reproduced | cannot be decided
    detail: str

    def markdown(self) -> str:
        return (
            f"### Remark {self.remark}: {self.verdict}\n\n"
            f"- **Seed:** {self.seed_claim}\n- **Here:** {self.detail}\n"
        )


class _Table:
    """q95 and relative cost looked up by (config, method, solver) for one scenario."""

    def __init__(self, rows: Iterable[Mapping[str, Any]], scenario: str) -> None:
        self.rows = [r for r in rows if r["scenario"] == scenario and not r["error"]]
        self.q95 = {
            (r["config"], r["method"], r["solver"]): float(r["solve_q95_ms"]) for r in self.rows
        }
        self.median = {
            (r["config"], r["method"], r["solver"]): float(r["solve_median_ms"]) for r in self.rows
        }
        self.max = {
            (r["config"], r["method"], r["solver"]): float(r["solve_max_ms"]) for r in self.rows
        }
        self.nodes = {(r["config"], r["method"]): int(r["n_nodes"]) for r in self.rows}
        self.rel = {
            (r["config"], r["method"], r["solver"]): float(r["cost_rel_ms_median"])
            for r in self.rows
        }
        self.n_ms = {r["config"]: int(r["ms_nodes"]) for r in self.rows}
        self.configs = sorted(self.n_ms, key=self.n_ms.__getitem__)

    def get(self, config: str, method: str, solver: str) -> float | None:
        v = self.q95.get((config, method, solver))
        return None if v is None or math.isnan(v) else v


def _verdict(hits: int, total: int) -> str:
    if hits == total:
        return "reproduced"
    return "not reproduced" if hits == 0 else "partly reproduced"


def _undecided(remark: str, claim: str, why: str) -> Finding:
    return Finding(remark=remark, seed_claim=claim, verdict="cannot be decided", detail=why)


def _remark_331(t: _Table) -> Finding:
    claim = "MS + FATROP has the lowest 95 % quantile (and maximum) of the solve time for N ≤ 50."
    if not t.configs or not any(t.get(c, BASELINE, "fatrop") for c in t.configs):
        return _undecided("3.3.1", claim, "no MS + FATROP task ran.")
    parts, hits, total = [], 0, 0
    for c in t.configs:
        ms = t.get(c, BASELINE, "fatrop")
        others = {
            (m, s): v
            for (cc, m, s), v in t.q95.items()
            if cc == c and (m, s) != (BASELINE, "fatrop")
        }
        others = {k: v for k, v in others.items() if not math.isnan(v)}
        if ms is None or not others:
            continue
        total += 1
        (bm, bs), best = min(others.items(), key=lambda kv: kv[1])
        hits += ms < best
        parts.append(
            f"{c} (N^MS = {t.n_ms[c]}): {'yes' if ms < best else 'no'}, "
            f"{ms / best:.2f}× the next best ({bm} + {bs}, {best:.3g} ms)"
        )
    if total == 0:
        return _undecided("3.3.1", claim, "only MS + FATROP ran: nothing to compare with.")
    return Finding(
        remark="3.3.1", seed_claim=claim, verdict=_verdict(hits, total), detail="; ".join(parts)
    )


def _remark_332(t: _Table) -> Finding:
    claim = (
        "FATROP is the best solver for shooting (MS, MS-RK4); IPOPT for the sparse collocation "
        "methods (TC, HS, LGL-LOC, LGR-LOC), which FATROP cannot exploit. MS-RK4 is 2.75× "
        "(N = 10) to 3.5× (N = 30, 50) slower than MS on FATROP."
    )
    pairs = []
    for c in t.configs:
        for m in (*SHOOTING, *SPARSE_COLLOCATION):
            f, i = t.get(c, m, "fatrop"), t.get(c, m, "ipopt")
            if f is not None and i is not None:
                pairs.append((c, m, f, i))
    if not pairs:
        return _undecided("3.3.2", claim, "no method ran on both FATROP and IPOPT.")
    shoot = [(c, m, f, i) for c, m, f, i in pairs if m in SHOOTING]
    coll = [(c, m, f, i) for c, m, f, i in pairs if m in SPARSE_COLLOCATION]
    parts, hits = [], 0
    if shoot:
        good = sum(f < i for _c, _m, f, i in shoot)
        hits += good
        ratios = ", ".join(f"{m} {c} {i / f:.2f}×" for c, m, f, i in shoot)
        parts.append(
            f"shooting: FATROP faster in {good} of {len(shoot)} (IPOPT/FATROP q95: {ratios})"
        )
    if coll:
        good = sum(i < f for _c, _m, f, i in coll)
        hits += good
        ratios = ", ".join(f"{m} {c} {f / i:.2f}×" for c, m, f, i in coll)
        parts.append(
            f"sparse collocation: IPOPT faster in {good} of {len(coll)} "
            f"(FATROP/IPOPT q95: {ratios})"
        )
    rk4 = [
        f"{c} {t.get(c, 'ms_rk4', 'fatrop') / t.get(c, BASELINE, 'fatrop'):.2f}×"  # type: ignore[operator]
        for c in t.configs
        if t.get(c, "ms_rk4", "fatrop") and t.get(c, BASELINE, "fatrop")
    ]
    if rk4:
        parts.append("MS-RK4/MS on FATROP: " + ", ".join(rk4))
    return Finding(
        remark="3.3.2",
        seed_claim=claim,
        verdict=_verdict(hits, len(shoot) + len(coll)),
        detail="; ".join(parts),
    )


def _remark_333(t: _Table) -> Finding:
    claim = (
        "Global pseudospectral methods (LGL, LGR) scale better over the horizon than shooting: "
        "their q95 grows less from the shortest to the longest configuration."
    )
    if len(t.configs) < 2:
        return _undecided("3.3.3", claim, "one configuration only: no scaling over N to compare.")
    lo, hi = t.configs[0], t.configs[-1]
    parts, hits, total = [], 0, 0
    for s in ("fatrop", "ipopt", "sqp"):
        ref = [t.get(lo, m, s) for m in SHOOTING], [t.get(hi, m, s) for m in SHOOTING]
        growth_shoot = [b / a for a, b in zip(*ref, strict=True) if a and b]
        for m in GLOBAL_PS:
            a, b = t.get(lo, m, s), t.get(hi, m, s)
            if not (a and b and growth_shoot):
                continue
            total += 1
            g = b / a
            hits += g < min(growth_shoot)
            parts.append(
                f"{m} + {s}: ×{g:.2f} from {lo} to {hi} against shooting's "
                + "/".join(f"×{x:.2f}" for x in growth_shoot)
            )
    if total == 0:
        return _undecided(
            "3.3.3", claim, "no global PS and shooting method ran in two configurations."
        )
    return Finding(
        remark="3.3.3", seed_claim=claim, verdict=_verdict(hits, total), detail="; ".join(parts)
    )


def _remark_334(t: _Table) -> Finding:
    from ocptune.sim.survey.alignment import SEED_TABLE_3_3

    seed = {c: (v["lgl"], v["lgr"]) for c, v in SEED_TABLE_3_3.items()}
    claim = (
        "LGL and LGR need different node counts for the same accuracy (LGL 9, 10, 13; LGR 8, "
        "16, 20 for 0110, 0330, 0550), and the finer grid takes the longer solve."
    )
    parts, hits, total = [], 0, 0
    for c in t.configs:
        n_lgl, n_lgr = t.nodes.get((c, "lgl")), t.nodes.get((c, "lgr"))
        if n_lgl is None or n_lgr is None:
            continue
        total += 1
        differ = n_lgl != n_lgr
        hits += differ
        in_seed = f" (seed {seed[c][0]}, {seed[c][1]})" if c in seed else ""
        text = f"{c}: N^LGL = {n_lgl}, N^LGR = {n_lgr}{in_seed}"
        if differ:
            finer = "lgl" if n_lgl > n_lgr else "lgr"
            coarser = "lgr" if finer == "lgl" else "lgl"
            for solver in ("fatrop", "ipopt", "sqp"):
                a, b = t.get(c, finer, solver), t.get(c, coarser, solver)
                if a and b:
                    total += 1
                    hits += a > b
                    text += f"; {finer.upper()}/{coarser.upper()} q95 on {solver} {a / b:.2f}×"
        parts.append(text)
    if total == 0:
        return _undecided("3.3.4", claim, "LGL and LGR did not both run.")
    return Finding(
        remark="3.3.4",
        seed_claim=claim,
        verdict=_verdict(hits, total),
        detail=f"as claimed in {hits} of {total} comparisons: " + "; ".join(parts),
    )


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two samples (no ties expected: measured times)."""
    if a.size < 3:
        return math.nan
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def _sensitivity(rec: Mapping[str, Any]) -> tuple[float, float] | None:
    """``(ρ, spread)`` of a task: Spearman's ρ of its warm solve times against how far the
    state moved before each (``state_step``), and ``q95 / median`` of those times."""
    steps = rec.get("state_step")
    if not rec.get("ok") or not steps:
        return None
    times = warm_times(rec)
    moved = np.concatenate([np.asarray(r, dtype=float) for r in steps])
    if moved.size != times.size or times.size < 3:
        return None
    return _spearman(times, moved), _q(times, 0.95) / _q(times, 0.5)


def _remark_337(records: Sequence[Mapping[str, Any]], scenario: str) -> Finding:
    claim = (
        "SQP's solve times follow how much the state changes from one MPC step to the next; "
        "FATROP's stay at a constant level."
    )
    by_key = {_key(r): r for r in records if r["task"]["scenario"] == scenario}
    parts, hits, total = [], 0, 0
    for (sc, c, m, solver), rec in sorted(by_key.items()):
        if solver != "sqp":
            continue
        other = by_key.get((sc, c, m, "fatrop"))
        sqp, fat = _sensitivity(rec), _sensitivity(other) if other else None
        if sqp is None or fat is None:
            continue
        total += 1
        hits += sqp[0] > fat[0] and sqp[1] > fat[1]
        parts.append(
            f"{c} {m}: ρ {sqp[0]:+.2f} SQP / {fat[0]:+.2f} FATROP, q95/median "
            f"{sqp[1]:.2f} / {fat[1]:.2f}"
        )
    if total == 0:
        return _undecided(
            "3.3.7", claim, "no method ran on both SQP and FATROP (with the state steps recorded)."
        )
    return Finding(
        remark="3.3.7",
        seed_claim=claim,
        verdict=_verdict(hits, total),
        detail=(
            f"SQP more sensitive (larger Spearman ρ of solve time against ‖x_k − x_(k−1)‖_Q "
            f"and larger spread) in {hits} of {total}: " + "; ".join(parts)
        ),
    )


def _remark_3310(rows: Sequence[Mapping[str, Any]], scenarios: Sequence[str]) -> Finding:
    claim = (
        "On the simpler model SQP is a comparable alternative at N^MS = 10: the lowest median "
        "solve time, q95 comparable to or below FATROP's and IPOPT's for every method but "
        "LGL-LOC, and a worst case between FATROP's and IPOPT's."
    )
    if len(scenarios) < 2:
        return _undecided(
            "3.3.10", claim, "one scenario only: which model is the simpler one needs two."
        )
    simple = _by_size(rows, scenarios)[0]
    t = _Table(rows, simple)
    short = [c for c in t.configs if t.n_ms[c] <= 10]
    if not short:
        return _undecided("3.3.10", claim, f"no configuration with N^MS ≤ 10 ran on {simple}.")
    c = short[-1]
    parts, hits, total = [], 0, 0
    for m in sorted({m for (cc, m, _s) in t.q95 if cc == c}):
        if m == "lgl_loc":
            continue
        got = [
            (
                t.median.get((c, m, s), math.nan),
                t.q95.get((c, m, s), math.nan),
                t.max.get((c, m, s), math.nan),
            )
            for s in ("sqp", "fatrop", "ipopt")
        ]
        if not all(math.isfinite(v) for triple in got for v in triple):
            continue
        (sm, sq, sx), (fm, fq, fx), (im, iq, ix) = got
        checks = (
            sm <= min(fm, im),
            sq <= COMPARABLE * min(fq, iq),
            min(fx, ix) <= sx <= max(fx, ix),
        )
        total += 3
        hits += sum(checks)
        parts.append(
            f"{m}: median SQP {sm:.3g} ms (FATROP {fm:.3g}, IPOPT {im:.3g}), q95 {sq:.3g} "
            f"({fq:.3g}, {iq:.3g}), max {sx:.3g} ({fx:.3g}, {ix:.3g})"
        )
    if total == 0:
        return _undecided("3.3.10", claim, f"no method ran on SQP, FATROP and IPOPT in {c}.")
    return Finding(
        remark="3.3.10",
        seed_claim=claim,
        verdict=_verdict(hits, total),
        detail=f"[{simple}] {c}, {hits} of {total} checks hold: " + "; ".join(parts),
    )


def _remark_335(t: _Table) -> Finding:
    claim = "HS and TC take comparable solve times at similar accuracy."
    parts, hits, total = [], 0, 0
    for c in t.configs:
        for s in ("fatrop", "ipopt", "sqp"):
            hs, tc = t.get(c, "hermite_simpson", s), t.get(c, "trapezoidal", s)
            if hs and tc:
                total += 1
                r = hs / tc
                hits += 1 / COMPARABLE <= r <= COMPARABLE
                parts.append(f"{c} {s}: HS/TC q95 {r:.2f}")
    if total == 0:
        return _undecided("3.3.5", claim, "HS and TC did not both run.")
    return Finding(
        remark="3.3.5",
        seed_claim=claim,
        verdict=_verdict(hits, total),
        detail=f"comparable (within {COMPARABLE}×) in {hits} of {total}: " + "; ".join(parts),
    )


def _remark_336(t: _Table) -> Finding:
    claim = (
        "Closed-loop cost: collocation at the aligned node counts is at parity with MS (median "
        "10–20 % better at N = 10, the methods align as N grows): not generally better."
    )
    parts, hits, total = [], 0, 0
    for c in t.configs:
        vals = {
            (m, s): v
            for (cc, m, s), v in t.rel.items()
            if cc == c and m not in (BASELINE, LGR_LOC_STAR) and not math.isnan(v)
        }
        if not vals:
            continue
        total += len(vals)
        good = sum(abs(v) <= COST_PARITY for v in vals.values())
        hits += good
        lo, hi = min(vals.values()), max(vals.values())
        parts.append(
            f"{c}: {good} of {len(vals)} within ±{COST_PARITY:.0%}, medians {lo:+.1%} to {hi:+.1%}"
        )
    if total == 0:
        return _undecided("3.3.6", claim, "no method beside MS ran with MS on the same states.")
    return Finding(
        remark="3.3.6", seed_claim=claim, verdict=_verdict(hits, total), detail="; ".join(parts)
    )


def _remark_34(t: _Table) -> list[Finding]:
    claim1 = "LGR-LOC* and MS on FATROP are comparable at N^MS ≈ 10 (q95 and Π)."
    claim2 = (
        "LGR-LOC* on FATROP beats MS for N^MS > 10: q95 1.75× lower at N = 30, 2.45× at N = 50, "
        "at comparable cost; and it is faster on FATROP than on IPOPT."
    )
    pairs: list[tuple[str, float, float]] = []
    for c in t.configs:
        star, ms = t.get(c, LGR_LOC_STAR, "fatrop"), t.get(c, BASELINE, "fatrop")
        if star and ms:
            pairs.append((c, star, ms))
    if not pairs:
        why = "LGR-LOC* and MS did not both run on FATROP."
        return [_undecided("3.4.1", claim1, why), _undecided("3.4.2", claim2, why)]
    out = []
    short = [(c, a, b) for c, a, b in pairs if t.n_ms[c] <= 10]
    if short:
        hits = 0
        parts = []
        for c, a, b in short:
            rel = t.rel.get((c, LGR_LOC_STAR, "fatrop"), math.nan)
            ok = 1 / COMPARABLE <= b / a <= COMPARABLE
            hits += ok
            parts.append(f"{c}: MS/LGR-LOC* q95 {b / a:.2f}×, Π {rel:+.1%} against MS")
        out.append(
            Finding(
                remark="3.4.1",
                seed_claim=claim1,
                verdict=_verdict(hits, len(short)),
                detail="; ".join(parts),
            )
        )
    else:
        out.append(_undecided("3.4.1", claim1, "no configuration with N^MS ≤ 10 ran."))
    long = [(c, a, b) for c, a, b in pairs if t.n_ms[c] > 10]
    if long:
        hits = 0
        parts = []
        for c, a, b in long:
            rel = t.rel.get((c, LGR_LOC_STAR, "fatrop"), math.nan)
            hits += a < b
            ip = t.get(c, LGR_LOC_STAR, "ipopt")
            vs = f", IPOPT/FATROP {ip / a:.2f}×" if ip else ""
            parts.append(f"{c}: MS/LGR-LOC* q95 {b / a:.2f}×, Π {rel:+.1%}{vs}")
        out.append(
            Finding(
                remark="3.4.2",
                seed_claim=claim2,
                verdict=_verdict(hits, len(long)),
                detail="; ".join(parts),
            )
        )
    else:
        out.append(_undecided("3.4.2", claim2, "no configuration with N^MS > 10 ran."))
    return out


def _remark_3311(rows: Sequence[Mapping[str, Any]], scenarios: Sequence[str]) -> Finding:
    claim = (
        "MS + FATROP grows least in solve time from the 1-joint to the 3-joint pendulum "
        "(q95 of configuration 0330) and is the fastest on both."
    )
    if len(scenarios) < 2:
        return _undecided("3.3.11", claim, "one scenario only: no model comparison.")
    simple, complex_ = _by_size(rows, scenarios)
    b, a = _Table(rows, simple), _Table(rows, complex_)
    common = [c for c in a.configs if c in b.configs]
    if not common:
        return _undecided("3.3.11", claim, "the two scenarios share no configuration.")
    c = "0330" if "0330" in common else common[len(common) // 2]
    growth = {}
    for (cc, m, s), v in a.q95.items():
        w = b.get(cc, m, s)
        if cc == c and w and not math.isnan(v):
            growth[(m, s)] = v / w
    if (BASELINE, "fatrop") not in growth:
        return _undecided("3.3.11", claim, f"MS + FATROP did not run on both in {c}.")
    least = min(growth, key=growth.__getitem__)
    fastest = all(
        t.get(c, BASELINE, "fatrop") == min(v for (cc, _m, _s), v in t.q95.items() if cc == c)
        for t in (a, b)
    )
    hits = (least == (BASELINE, "fatrop")) + fastest
    words = ", ".join(
        f"{m} + {s} ×{g:.2f}" for (m, s), g in sorted(growth.items(), key=lambda kv: kv[1])
    )
    return Finding(
        remark="3.3.11",
        seed_claim=claim,
        verdict=_verdict(hits, 2),
        detail=(
            f"q95 {complex_}/{simple} in {c}, least growth first: {words}; MS + FATROP "
            f"{'is' if fastest else 'is not'} the fastest on both"
        ),
    )


def _by_size(rows: Sequence[Mapping[str, Any]], scenarios: Sequence[str]) -> tuple[str, str]:
    """The first two scenarios, the smaller model first (fewer NLP variables of MS in its
    shortest configuration)."""

    def size(scenario: str) -> float:
        ms = [
            (int(r["ms_nodes"]), float(r["nlp_variables"]))
            for r in rows
            if r["scenario"] == scenario and r["method"] == BASELINE and not r["error"]
        ]
        return min(ms)[1] if ms else math.inf

    first, second = sorted(scenarios[:2], key=size)
    return first, second


def _remark_3312(rows: Sequence[Mapping[str, Any]], scenarios: Sequence[str]) -> Finding:
    claim = (
        "Collocation methods are best solved by FATROP on the simple model (1-joint) and by "
        "IPOPT on the complex one (3-joint), configuration 0330 (IPOPT/FATROP > 1 on the "
        "simple, < 1 on the complex model)."
    )
    if len(scenarios) < 2:
        return _undecided("3.3.12", claim, "one scenario only: no model comparison.")
    names = _by_size(rows, scenarios)
    simple, complex_ = _Table(rows, names[0]), _Table(rows, names[1])
    common = [c for c in simple.configs if c in complex_.configs]
    if not common:
        return _undecided("3.3.12", claim, "the two scenarios share no configuration.")
    c = "0330" if "0330" in common else common[len(common) // 2]
    parts, hits, total = [], 0, 0
    for m in (*SPARSE_COLLOCATION, *GLOBAL_PS):
        fs, is_ = simple.get(c, m, "fatrop"), simple.get(c, m, "ipopt")
        fc, ic = complex_.get(c, m, "fatrop"), complex_.get(c, m, "ipopt")
        if not (fs and is_ and fc and ic):
            continue
        total += 1
        hits += fs < is_ and ic < fc
        parts.append(
            f"{m}: IPOPT/FATROP q95 {is_ / fs:.2f}× on pendulum1, {ic / fc:.2f}× on pendulum3"
        )
    if total == 0:
        return _undecided("3.3.12", claim, f"no collocation method ran on FATROP and IPOPT in {c}.")
    return Finding(
        remark="3.3.12",
        seed_claim=claim,
        verdict=_verdict(hits, total),
        detail=f"{c}, as claimed for {hits} of {total}: " + "; ".join(parts),
    )


def findings(
    rows: Sequence[Mapping[str, Any]],
    scenarios: Sequence[str],
    records: Sequence[Mapping[str, Any]] = (),
) -> list[Finding]:
    """The seed's remarks checked on the table's rows (and, for remark 3.3.7, the task
    records' solve and state sequences); per scenario for one-model remarks."""
    out: list[Finding] = []
    for s in scenarios:
        t = _Table(rows, s)
        for f in (
            _remark_331(t),
            _remark_332(t),
            _remark_333(t),
            _remark_334(t),
            _remark_335(t),
            _remark_336(t),
            _remark_337(records, s),
            *_remark_34(t),
        ):
            out.append(
                Finding(
                    remark=f.remark,
                    seed_claim=f.seed_claim,
                    verdict=f.verdict,
                    detail=f"[{s}] {f.detail}" if len(scenarios) > 1 else f.detail,
                )
            )
    out.append(_remark_3310(rows, scenarios))
    out.append(_remark_3311(rows, scenarios))
    out.append(_remark_3312(rows, scenarios))
    return out


def _cost_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """``## Cost``: the tasks' wall time [s] in all and by configuration, method and solver
    (what a survey spends where; with ``--workers K`` the survey takes about the total / K
    plus the alignments)."""
    times = [(r, float(r["task_wall_s"])) for r in rows if not math.isnan(float(r["task_wall_s"]))]
    if not times:
        return []
    total = sum(t for _r, t in times)
    lines = ["## Cost", "", f"Tasks' wall time: {total:.0f} s in all ({len(times)} tasks).", ""]
    for key, label in (("config", "configuration"), ("method", "method"), ("solver", "solver")):
        sums: dict[str, float] = {}
        for r, t in times:
            sums[str(r[key])] = sums.get(str(r[key]), 0.0) + t
        parts = [
            f"{k} {v:.0f} s ({v / total:.0%})"
            for k, v in sorted(sums.items(), key=lambda kv: -kv[1])
        ]
        lines.append(f"- by {label}: " + ", ".join(parts))
    longest = sorted(times, key=lambda rt: -rt[1])[:5]
    lines.append(
        "- longest: "
        + ", ".join(f"{r['config']} {r['method']} + {r['solver']} {t:.0f} s" for r, t in longest)
    )
    lines.append("")
    return lines


def write_summary(
    path: Path,
    rows: Sequence[Mapping[str, Any]],
    scenarios: Sequence[str],
    *,
    settings: Mapping[str, Any],
    records: Sequence[Mapping[str, Any]] = (),
) -> Path:
    """``summary.md``: the run's settings, every finding, the failed tasks."""
    lines = [
        "# Survey of methods × solvers (seed ch. 3)",
        "",
        "Settings: " + ", ".join(f"{k} = {v}" for k, v in settings.items()) + ".",
        "",
        f"Solve times are wall-clock, warm solves only (the cold first solve of each run is "
        f"left out). 'Comparable' means within {COMPARABLE}× either way; cost 'parity' a "
        f"median (Π^m − Π^MS)/Π^MS within ±{COST_PARITY:.0%}. Times measured on a shared "
        "machine: compare ratios within one run.",
        "",
        "## Findings",
        "",
    ]
    for f in findings(rows, scenarios, records):
        lines.append(f.markdown())
    lines += ["## Columns of results.csv", "", "| column | what it counts |", "|---|---|"]
    lines += [f"| `{name}` | {what} |" for name, what in COLUMNS.items()]
    lines.append("")
    lines += _cost_lines(rows)
    failed = [r for r in rows if r["error"]]
    lines += ["## Failed tasks", ""]
    if failed:
        for r in failed:
            lines.append(
                f"- {r['scenario']} {r['config']} {r['method']} + {r['solver']}: {r['error']}"
            )
    else:
        lines.append("None.")
    return write_text_if_changed(path, "\n".join(lines) + "\n")
