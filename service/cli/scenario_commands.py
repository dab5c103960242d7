"""``ocptune scenario check``: is a problem package ready for a study, and if not, why?

The check validates the package (statically, then in full), builds its plant once, steps
plant and prediction model for one control period from the same states, runs the baseline
closed loop a study normalises by and turns the numbers into what the user should change,
in the words of the package (its fields, states and units), not of the code.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ocptune.service.cli._common import (
    _PLANTS,
    EXIT_OK,
    UsageError,
    _env_error,
    _error,
    _fill,
    _finite_or_none,
    _sentence,
    add_jit,
    add_no_progress,
    check_writable_dir,
    jit_option,
    logger,
)
from ocptune.sim.errors import FmuBuildError, PackageError

__all__ = ["register"]

#: exit status of a package that loads but whose baseline is unusable
EXIT_UNUSABLE = 1
#: a plant state that differs from the model's by more than this share of the state's
#: scale after one control period is reported (a mapping or unit error is a factor, a sign
#: error 200 %; a deliberately different plant, e.g. a heavier pole, shows too)
MISMATCH_SHARE = 0.05
#: RK4 steps per control period of the model in the plant comparison (fine: the
#: integration error stays far below any mismatch worth reporting)
MODEL_SUBSTEPS = 200
#: a run whose final Q-weighted error is above this share of its initial one has not
#: reached the reference
REACHED_SHARE = 0.1
#: a baseline with more of its solves at the iteration limit is reported
ITERATION_LIMIT_SHARE = 0.1

_CHECK_EPILOG = """\
The check, in order; the first invalid field ends it (exit 2) with a message that names
the file and the field:
  1. static: ocptune.toml, the files it names, the FMU's modelDescription.xml (no code of
     the package runs)
  2. load: the model (a saved CasADi function, or the package's Python factory) evaluates
     at the reference and at every initial state; the OCP and its terminal ingredients
     (by default the LQR at the reference, which must be an equilibrium)
  3. plant: the FMU is instantiated once and stepped for one control period from the
     first initial state
Then it measures and says what to fix:
  4. plant against model: one control period from the reference and from every initial
     state, on the plant and on the prediction model (RK4, fine steps). A difference of
     more than 5 % of a state's scale usually is a wrong [plant] mapping or unit (or a
     plant that differs from the model on purpose)
  5. the baseline every study of the package normalises by: MS Euler on the package's
     baseline grid ([scenario] baseline_intervals steps of the control period), FATROP,
     15 iterations per control step, from every initial state (--sim-time shortens it)

The baseline is unusable (exit 1) when a study would prune it as a candidate: more failed
solves than 2 % of its steps (and more than one), a plant check (state bounds, path
constraint) violated by more than 0.5, or a non-finite cost. Reported but usable: solve
times not real-time on this machine (q95 >= Δt), many solves at the iteration limit, a run
that does not reach the reference (its final Q-weighted error above 10 % of its initial
one) or ends outside the terminal region, a plant that disagrees with the model.

--out DIR writes what `ocptune simulate --out` writes for the baseline run: the closed-loop
figure of each run, the solve-time figure, the trajectories (.npz) and metrics (.json).

exit status:
  0  the package is usable for a study (the notes say what would improve it)
  1  the package loads, but its baseline is unusable (the output says why); or the plant
     cannot be started on this machine (fmpy missing)
  2  an invalid package (the message names the file and the field), or bad options

examples:
  ocptune scenario check examples/cartpole/
  ocptune scenario check examples/cartpole/ --sim-time 1 --out check/
  ocptune scenario check cartpole.zip --json
"""


def register(commands: Any) -> None:
    """Add the ``scenario`` subparser (action ``check``) to ``commands``."""
    group = commands.add_parser(
        "scenario",
        help="check a problem package (your own MPC problem) before tuning it",
        description=_fill(
            "Work with a problem package: a directory (or .zip) with ocptune.toml that "
            "describes your prediction model, OCP, plant FMU and scenario."
        ),
        epilog=_CHECK_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = group.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    check = actions.add_parser(
        "check",
        help="validate a problem package, run its baseline once and say what to fix",
        description=_fill(
            "Validate problem package PACKAGE (a directory with ocptune.toml, or a .zip of "
            "one), build its plant once, compare plant and model over one control period, "
            "run the baseline closed loop and print what needs fixing before a study."
        ),
        epilog=_CHECK_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    check.add_argument(
        "package",
        metavar="PACKAGE",
        help="package directory or .zip, or package:<sha256> from this machine's cache",
    )
    check.add_argument(
        "--sim-time",
        type=float,
        metavar="SECONDS",
        help="simulate only the first SECONDS of each run [the package's duration]",
    )
    check.add_argument(
        "--plant",
        choices=_PLANTS,
        help="fmu = the package's FMU, rk4 = the prediction model integrated by RK4 "
        "[the package's own: its FMU if it has one]",
    )
    check.add_argument(
        "--out",
        metavar="DIR",
        help="write the baseline's figures, trajectories and metrics into DIR (created if missing)",
    )
    add_jit(check)
    check.add_argument(
        "--json", action="store_true", help="print one JSON object instead of the summary"
    )
    add_no_progress(check)
    check.set_defaults(handler=_cmd_check)


# ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Finding:
    """One thing the check found: ``fix`` makes the baseline unusable, ``note`` does not."""

    level: str  # "fix" or "note"
    topic: str  # "fallbacks", "plant_checks", "cost", "real_time", "iterations",
    #             "reference", "terminal_region", "plant_model"
    message: str

    def as_dict(self) -> dict[str, str]:
        return dataclasses.asdict(self)


def _cmd_check(args: argparse.Namespace) -> int:
    from ocptune.sim.problems import load_package, validate_static
    from ocptune.sim.runner import simulate
    from ocptune.tuner.spec import StudySpec

    if args.sim_time is not None and not (math.isfinite(args.sim_time) and args.sim_time > 0):
        raise UsageError(f"`--sim-time > 0` must hold, but got {args.sim_time}.")
    path = _package_path(args.package)
    validate_static(path)  # PackageError (exit 2): file and field
    pkg = load_package(path)
    plant = args.plant or pkg.default_plant
    if plant not in pkg.plant_choices:
        raise UsageError(
            f"`--plant {plant}` does not apply to package {pkg.name!r}: its plant is the "
            "prediction model integrated by RK4 ([plant] kind = 'model'); run without "
            "`--plant`."
        )
    if args.out is not None:
        check_writable_dir("--out", Path(args.out))
    try:
        pkg.check_plant(plant)  # builds it once: an FMU that does not instantiate fails here
        agreement = _plant_vs_model(pkg, plant) if plant == "fmu" else None
        scenario = pkg.scenario(plant=plant)
        spec = StudySpec()  # a new study's defaults: the baseline, the pruning limits
        config = dataclasses.replace(spec.baseline_config(), jit=jit_option(args.jit))
        progress = sys.stderr.isatty() and not args.no_progress and not args.json
        result = simulate(scenario, config, sim_time=args.sim_time, progress=progress)
    except (ImportError, FmuBuildError) as exc:
        logger.debug("plant unavailable", exc_info=True)
        return _env_error(
            f"the plant of package {pkg.name!r} cannot be started on this machine: "
            f"{_sentence(exc)} `--plant rk4` checks the rest without it."
        )
    baseline = _baseline(pkg, scenario, result, spec, args.sim_time)
    findings = _findings(pkg, baseline, agreement, spec)
    usable = not any(f.level == "fix" for f in findings)
    report: dict[str, Any] = {
        "package": pkg.describe(),
        "path": str(path),
        "scenario_name": f"package:{pkg.checksum}",
        "plant": plant,
        "checks": {
            "static": "ok",
            "load": "ok",
            "plant": "ok",
            "terminal": _terminal_words(pkg),
        },
        "plant_vs_model": agreement,
        "baseline": baseline,
        "findings": [f.as_dict() for f in findings],
        "usable": usable,
        "files": [],
        "next": f"ocptune tune --study {pkg.name} --scenarios {args.package}"
        + ("" if plant == pkg.default_plant else f" --plant {plant}"),
    }
    write_error = None
    if args.out is not None:
        try:
            report["files"] = _write_files(result, scenario, Path(args.out))
        except OSError as exc:
            write_error = f"cannot write the output files: {exc}"
    if args.json:
        print(json.dumps(_finite_or_none(report), indent=2))
    else:
        _print_check(report)
    if write_error is not None:
        return _error(write_error)
    return EXIT_OK if usable else EXIT_UNUSABLE


def _package_path(text: str) -> Path:
    """The directory or .zip of ``PACKAGE``; ``package:<sha256>`` is looked up in this
    machine's package cache (where a worker fetched it)."""
    from ocptune.sim.problems import cache_dir, installed

    if not text.startswith("package:"):
        return Path(text)
    root = installed(text.split(":", 1)[1].strip())
    if root is None:
        raise UsageError(
            f"problem package {text.split(':', 1)[1][:12]} is not in this machine's cache "
            f"({cache_dir()}): give the package's directory or .zip instead."
        )
    return root


def _write_files(result: Any, scenario: Any, out: Path) -> list[str]:
    from ocptune.sim.plots import write_plots

    tag = "baseline"
    files = [str(p) for p in write_plots(result, out, scenario=scenario, tag=tag)]
    npz = result.save(out / result.stem(tag))
    return [*files, str(npz), str(npz.with_suffix(".json"))]


# ---- measurements ------------------------------------------------------------------------


def _plant_vs_model(pkg: Any, plant: str) -> dict[str, Any]:
    """One control period from the reference and from every initial state, on the plant
    and on the prediction model (RK4, :data:`MODEL_SUBSTEPS`), under the reference input.

    Returns the largest difference relative to each state's scale (the larger of how far
    the model moved it and how far the initial states lie from the reference), where it
    is, and the starts the plant could not be set to (no [plant] initial_state mapping
    for them)."""
    from ocptune.sim.plant import Rk4Plant

    s = pkg.spec.scenario
    dt = float(s.control_period)
    u = np.asarray(s.reference_input, dtype=float)
    x_ref = np.asarray(s.reference_values[0], dtype=float)
    starts = [("the reference", x_ref)] + [
        (f"initial state {i}", np.asarray(x0, dtype=float)) for i, x0 in enumerate(s.initial_states)
    ]
    model = Rk4Plant(pkg.model.dynamics, substeps=MODEL_SUBSTEPS)
    rows = []
    skipped = []
    with pkg.plant_factory(plant)() as p:
        for label, x0 in starts:
            try:
                p.reset(x0)
            except PackageError as exc:  # the FMU cannot be started from this state
                skipped.append({"start": label, "why": exc.detail})
                continue
            xp = np.asarray(p.step(u, dt), dtype=float)
            model.reset(x0)
            xm = np.asarray(model.step(u, dt), dtype=float)
            rows.append((label, x0, xp, xm))
    names, units = pkg.model.state_names, pkg.model.state_units
    if not rows:
        return {"checked": [], "skipped": skipped, "worst": None, "agree": None}
    spread = np.max([np.abs(np.asarray(x0) - x_ref) for x0 in s.initial_states], axis=0)
    moved = np.max([np.abs(xm - x0) for _, x0, _, xm in rows], axis=0)
    scale = np.maximum(np.maximum(spread, moved), 1e-9)
    worst: dict[str, Any] | None = None
    for label, x0, xp, xm in rows:
        diff = np.abs(xp - xm)
        i = int(np.argmax(diff / scale))
        share = float(diff[i] / scale[i])
        if worst is None or share > worst["share"]:
            worst = {
                "start": label,
                "state": names[i],
                "unit": units[i],
                "difference": float(diff[i]),
                "plant": float(xp[i]),
                "model": float(xm[i]),
                "model_moved": float(abs(xm[i] - x0[i])),
                "scale": float(scale[i]),
                "share": share,
            }
    assert worst is not None
    return {
        "checked": [label for label, *_ in rows],
        "skipped": skipped,
        "period_s": dt,
        "worst": worst,
        "agree": worst["share"] <= MISMATCH_SHARE,
    }


def _baseline(
    pkg: Any, scenario: Any, result: Any, spec: Any, sim_time: float | None
) -> dict[str, Any]:
    """The numbers of the baseline run the findings are made of."""
    from ocptune.sim.runner import planned_steps

    summary = result.summary()
    n = int(summary["n_steps"])
    planned = planned_steps(scenario, sim_time)
    problem = pkg.problem
    P = np.asarray(problem.P, dtype=float)
    Q = np.asarray(problem.Q, dtype=float)
    alpha = problem.terminal_alpha
    runs = []
    for i, run in enumerate(result.runs):
        e = np.asarray(run.x, dtype=float) - np.asarray(run.reference, dtype=float)
        err = np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", e, Q, e), 0.0))
        v = np.einsum("ki,ij,kj->k", e, P, e)
        runs.append(
            {
                "run": i,
                "simulated_s": float(run.t.size * scenario.control_period),
                "error_start": float(err[0]),
                "error_end": float(err[-1]),
                "terminal_value_start": float(v[0]),
                "terminal_value_end": float(v[-1]),
                "cost": float(run.closed_loop_cost),
            }
        )
    rt = result.real_time()
    checks = {k: summary[f"{k}_max"] for k in scenario.plant_checks}
    return {
        "method": result.config.method,
        "solver": result.config.solver,
        "max_iter": result.config.max_iter,
        "intervals": scenario.baseline_intervals,
        "horizon_s": scenario.baseline_horizon,
        "control_period_s": scenario.control_period,
        "duration_s": scenario.duration,
        "sim_time_s": sim_time,
        "n_solves": n,
        "planned_solves": planned,
        "outcomes": summary["outcomes"],
        "fallbacks": int(summary["fallbacks"]),
        "fallback_share": summary["fallbacks"] / n if n else None,
        "allowed_fallbacks": max(1, int(spec.max_failure_share * planned)),
        "iteration_limit": int(summary["iteration_limit"]),
        "solve_time_q95_s": summary["solve_time"]["q95_s"],
        "solve_time_max_s": summary["solve_time"]["max_s"],
        "q95_over_period": rt["q95_over_period"],
        "cpu_q95_over_period": rt["cpu_q95_over_period"],
        "overruns": rt["overruns"],
        "closed_loop_cost": summary["closed_loop_cost"],
        "plant_checks": checks,
        "check_limit": spec.max_check_violation,
        "terminal_alpha": alpha,
        "terminal_soft": problem.terminal_penalty is not None,
        "runs": runs,
        "compiled": summary["compiled"],
    }


# ---- what to fix -------------------------------------------------------------------------


def _pct(share: float) -> str:
    if share == 0 or share >= 0.01:
        return f"{100 * share:.0f} %"
    return f"{100 * share:.1f} %" if share >= 0.001 else "< 0.1 %"


def _runs(runs: list[dict[str, Any]], one: str, many: str) -> str:
    """``run 0 <one>`` / ``runs 0, 1 <many>``."""
    if len(runs) == 1:
        return f"run {runs[0]['run']} {one}"
    return f"runs {', '.join(str(r['run']) for r in runs)} {many}"


def _num(value: float, unit: str = "") -> str:
    return f"{value:.3g}" + (f" {unit}" if unit else "")


def _findings(
    pkg: Any, b: dict[str, Any], agreement: dict[str, Any] | None, spec: Any
) -> list[Finding]:
    out: list[Finding] = []
    horizon = f"{b['intervals']} × {b['control_period_s']:.3g} s = {b['horizon_s']:.3g} s"
    alpha = b["terminal_alpha"]
    outside = [r for r in b["runs"] if alpha is not None and r["terminal_value_start"] > alpha]
    # unusable: the study's own pruning rule
    if b["fallbacks"] > b["allowed_fallbacks"]:
        text = (
            f"the baseline fails {_pct(b['fallback_share'])} of its solves ({b['fallbacks']} "
            f"fallbacks of {b['n_solves']}: previous plan + failed; a study allows "
            f"{b['allowed_fallbacks']}): loosen the input "
            f"bounds ([ocp] u_min, u_max) or lengthen the horizon ([scenario] "
            f"baseline_intervals; now {horizon})"
        )
        if outside and not b["terminal_soft"]:
            starts = ", ".join(str(r["run"]) for r in outside)
            values = ", ".join(f"{r['terminal_value_start']:.3g}" for r in outside)
            which = f"state {starts} lies" if len(outside) == 1 else f"states {starts} lie"
            text += (
                f". Initial {which} outside the terminal region (eᵀPe = {values} > α = "
                f"{alpha:.3g}), which the horizon must reach: lengthen it, start closer to "
                "the reference, or make the region soft ([ocp] terminal_penalty)"
            )
        out.append(Finding("fix", "fallbacks", text))
    bad = {k: v for k, v in b["plant_checks"].items() if v is not None and v > b["check_limit"]}
    for key, value in bad.items():
        what = {
            "state_bound_violation": "leave the state bounds ([ocp] x_min, x_max)",
            "path_violation": "violate the path constraint ([ocp] path)",
        }.get(key, f"violate the plant check {key}")
        out.append(
            Finding(
                "fix",
                "plant_checks",
                f"the plant's states {what} by up to {value:.3g} (a study allows "
                f"{b['check_limit']:g}): the bounds are too tight for the initial states, or "
                "the horizon too short to respect them",
            )
        )
    cost = b["closed_loop_cost"]
    if cost is None or not math.isfinite(cost):
        out.append(
            Finding(
                "fix",
                "cost",
                "the baseline's closed-loop cost is not finite: the plant's states or the "
                "inputs diverged (see the closed-loop figure, --out)",
            )
        )
    # usable, but worth knowing
    ratio = b["q95_over_period"]
    if ratio is not None and ratio >= 1.0:
        out.append(
            Finding(
                "note",
                "real_time",
                f"q95 solve time {ratio:.2g} Δt ({1e3 * b['solve_time_q95_s']:.3g} ms of "
                f"{1e3 * b['control_period_s']:.3g} ms): the baseline is not real-time on this "
                "machine; a study still compares candidates with it (J1 = 1), and faster "
                "ones are what it searches",
            )
        )
    if b["n_solves"] and b["iteration_limit"] / b["n_solves"] > ITERATION_LIMIT_SHARE:
        out.append(
            Finding(
                "note",
                "iterations",
                f"{_pct(b['iteration_limit'] / b['n_solves'])} of the baseline's solves stop "
                f"at the iteration limit ({b['max_iter']}; their iterate is applied): scale "
                "the states and inputs to similar magnitudes, or start closer to the reference",
            )
        )
    within = (
        f"the simulated {b['sim_time_s']:g} s (--sim-time)"
        if b["sim_time_s"]
        else f"its {b['duration_s']:g} s ([scenario] duration)"
    )
    missed = [
        r
        for r in b["runs"]
        if r["error_start"] > 0 and r["error_end"] > max(REACHED_SHARE * r["error_start"], 1e-9)
    ]
    if missed:
        each = ", ".join(
            f"{r['error_start']:.3g} -> {r['error_end']:.3g} (run {r['run']})" for r in missed
        )
        out.append(
            Finding(
                "note",
                "reference",
                f"{_runs(missed, 'does', 'do')} not reach the reference within {within}: the "
                f"Q-weighted error √(eᵀQe) goes {each}, more than {_pct(REACHED_SHARE)} of "
                "where it starts; lengthen [scenario] duration, weigh the states more (Q) or "
                "the inputs less (R)",
            )
        )
    if alpha is not None:
        ends = [r for r in b["runs"] if r["terminal_value_end"] > alpha]
        if ends:
            values = ", ".join(f"{r['terminal_value_end']:.3g}" for r in ends)
            out.append(
                Finding(
                    "note",
                    "terminal_region",
                    f"{_runs(ends, 'ends', 'end')} outside the terminal region after "
                    f"{within}: eᵀPe = {values} > α = {alpha:.3g}",
                )
            )
    if agreement is not None and agreement["worst"] is not None and not agreement["agree"]:
        w = agreement["worst"]
        out.append(
            Finding(
                "note",
                "plant_model",
                f"plant and model disagree by {_num(w['difference'], w['unit'])} in "
                f"{w['state']} after one step ({agreement['period_s']:g} s) from {w['start']} "
                f"(plant {w['plant']:.4g}, model {w['model']:.4g}; {_pct(w['share'])} of the "
                "state's scale): check the [plant] inputs/outputs mapping and the units; "
                "ignore this if the plant differs from the model on purpose",
            )
        )
    return out


def _terminal_words(pkg: Any) -> str:
    o = pkg.spec.ocp
    alpha = pkg.problem.terminal_alpha
    if o.terminal == "none":
        return "none (terminal = 'none')"
    region = "no region (α not given)" if alpha is None else f"α = {alpha:.3g}"
    soft = "" if pkg.problem.terminal_penalty is None else ", soft (terminal_penalty)"
    if o.terminal == "lqr":
        return f"LQR at the reference: P from the Riccati equation, {region}{soft}"
    return f"given ([ocp.terminal]): {region}{soft}"


# ---- printing ----------------------------------------------------------------------------


def _print_check(report: dict[str, Any]) -> None:
    import textwrap

    d = report["package"]
    b = report["baseline"]
    states = ", ".join(s["name"] + (f" [{s['unit']}]" if s["unit"] else "") for s in d["states"])
    inputs = ", ".join(s["name"] + (f" [{s['unit']}]" if s["unit"] else "") for s in d["inputs"])
    plant = d["plant"]
    if report["plant"] == "fmu":
        plant_text = (
            f"its FMU {plant['fmu']} (FMI {plant['fmi_version']} Co-Simulation): built and "
            f"stepped once"
        )
    else:
        plant_text = "the prediction model integrated by RK4"
    lines = [
        ("package", f"{d['name']}: {d['description']}" if d["description"] else d["name"]),
        ("name", f"{report['scenario_name']} (in a study)"),
        ("model", f"states {states}; inputs {inputs}: evaluates at the reference"),
        ("terminal", report["checks"]["terminal"]),
        ("plant", plant_text),
    ]
    agreement = report["plant_vs_model"]
    if agreement is not None and agreement["worst"] is not None:
        w = agreement["worst"]
        verdict = "agree" if agreement["agree"] else "DISAGREE"
        lines.append(
            (
                "plant vs model",
                f"{verdict} after one step of {agreement['period_s']:g} s from "
                f"{', '.join(agreement['checked'])}: largest difference "
                f"{_num(w['difference'], w['unit'])} in {w['state']} (from {w['start']}; "
                f"{_pct(w['share'])} of the state's scale)",
            )
        )
    for skip in (agreement or {}).get("skipped", []):
        lines.append(("", f"not compared from {skip['start']}: {skip['why']}"))
    oc = b["outcomes"]
    sim = f"{b['sim_time_s']:g} s of " if b["sim_time_s"] else ""
    lines += [
        (
            "baseline",
            f"{b['method']} on {b['intervals']} intervals of Δt = {b['control_period_s']:g} s "
            f"(horizon {b['horizon_s']:.3g} s), {b['solver']}, max_iter {b['max_iter']}; "
            f"{sim}{b['duration_s']:g} s × {len(b['runs'])} runs",
        ),
        (
            "solves",
            f"{b['n_solves']}: converged {oc['converged']}, iteration limit "
            f"{oc['iteration_limit']}, previous plan {oc['previous_plan']}, failed "
            f"{oc['failed']}; fallbacks {b['fallbacks']} ({_pct(b['fallback_share'] or 0.0)}; "
            f"a study allows {b['allowed_fallbacks']})",
        ),
        (
            "solve time",
            "-"
            if b["solve_time_q95_s"] is None
            else f"q95 {1e3 * b['solve_time_q95_s']:.3g} ms = {b['q95_over_period']:.2g} Δt, "
            f"longest {1e3 * b['solve_time_max_s']:.3g} ms; {b['overruns']} solves longer "
            "than Δt",
        ),
        ("closed-loop cost", f"Π = {b['closed_loop_cost']:.6g}"),
    ]
    for r in b["runs"]:
        lines.append(
            (
                f"run {r['run']}",
                f"√(eᵀQe) {r['error_start']:.3g} -> {r['error_end']:.3g}"
                + (
                    ""
                    if b["terminal_alpha"] is None
                    else f", eᵀPe at the end {r['terminal_value_end']:.3g} (α = "
                    f"{b['terminal_alpha']:.3g})"
                ),
            )
        )
    for key, value in b["plant_checks"].items():
        lines.append((key, f"max {value:.3g} (a study allows {b['check_limit']:g})"))
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        wrapped = textwrap.wrap(value, max(40, 100 - width - 2)) or [""]
        print(f"{key.ljust(width)}  {wrapped[0]}")
        for more in wrapped[1:]:
            print(f"{' ' * width}  {more}")
    findings = report["findings"]
    print()
    for f in findings:
        head = "fix: " if f["level"] == "fix" else "note: "
        print(textwrap.fill(f["message"], 100, initial_indent=head, subsequent_indent="  "))
    if report["usable"]:
        print(
            "usable: the baseline works"
            + (" (see the notes)" if findings else "")
            + f". Tune it with: {report['next']}"
        )
    else:
        print("unusable: fix the above before a study (its baseline would be pruned)")
    for i, path in enumerate(report["files"]):
        print(f"{'wrote' if i == 0 else '     '}  {path}")
