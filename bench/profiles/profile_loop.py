"""Profile closed loops end to end: where one control step's time goes.

Run from the repository root::

    python bench/profiles/profile_loop.py [--scenario oos_hybrid] [--plant fmu] \
        [--config baseline|ms_star|both] [--sim-time 150] [--top 30] [--out FILE]

For each configuration (the baseline ``ms_euler`` N = 10 T = 1 s, and the seed's MS* grid
(0, 0.6, 2.1, 4.6) s) it runs the closed loop once untimed (imports, FMU extraction, CasADi
warm-up), then once under :mod:`cProfile`, and prints the loop's split per step (numerical
solver ``SolveResult.solver_time``, the rest of ``Solver.solve``, everything outside it),
then the ``--top`` functions by own time and by cumulative time below ``_run_one``.
cProfile adds a cost per Python call, so it overstates Python-heavy parts against the
CasADi call; read the split line (``loop_overhead_share``) of the unprofiled run for
shares, and the profile for *what* the Python time is. A flame graph of the same loop:
``py-spy record -r 2000 -o loop.svg -- python bench/profiles/profile_loop.py --no-profile``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys

import numpy as np

from ocptune.sim.runner import simulate
from ocptune.sim.scenario import ControllerConfig
from ocptune.sim.scenarios import get_scenario

CONFIGS = {
    "baseline": ControllerConfig(),
    "ms_star": ControllerConfig(borders=(0.0, 0.6, 2.1, 4.6)),
}


def split(result: object) -> str:
    s = result.summary()  # type: ignore[attr-defined]
    runs = result.runs  # type: ignore[attr-defined]
    steps = sum(r.t.size for r in runs)
    solver = sum(float(np.sum(r.solver_time)) for r in runs)
    call = sum(float(np.sum(r.solve_wall)) for r in runs)
    loop = s["loop_time_s"]
    return (
        f"loop {loop:.3f} s, {steps} steps, per step {1e6 * loop / steps:.0f} µs = solver "
        f"{1e6 * solver / steps:.0f} + rest of Solver.solve {1e6 * (call - solver) / steps:.0f}"
        f" + outside {1e6 * (loop - call) / steps:.0f} µs; loop_overhead_share "
        f"{100 * s['loop_overhead_share']:.1f} %"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="oos_hybrid")
    ap.add_argument("--plant", default="fmu", choices=("fmu", "rk4"))
    ap.add_argument("--config", default="both", choices=("baseline", "ms_star", "both"))
    ap.add_argument("--sim-time", type=float, default=None, help="default: the whole scenario")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--no-profile", action="store_true", help="run the loops only (for py-spy)")
    args = ap.parse_args(argv)
    scenario = get_scenario(args.scenario, plant=args.plant)
    names = list(CONFIGS) if args.config == "both" else [args.config]
    for name in names:
        cfg = CONFIGS[name]
        plain = simulate(scenario, cfg, sim_time=args.sim_time)
        print(f"## {args.scenario} ({args.plant} plant) {name}, unprofiled: {split(plain)}")
        if args.no_profile:
            continue
        prof = cProfile.Profile()
        prof.enable()
        profiled = simulate(scenario, cfg, sim_time=args.sim_time)
        prof.disable()
        print(f"## the same under cProfile: {split(profiled)}")
        for key in ("tottime", "cumulative"):
            buf = io.StringIO()
            st = pstats.Stats(prof, stream=buf).strip_dirs().sort_stats(key)
            st.print_stats(args.top)
            text = buf.getvalue()
            print(f"### by {key}\n" + text[text.index("   ncalls") :])
    return 0


if __name__ == "__main__":
    sys.exit(main())
