"""Solver adapters: FATROP, IPOPT and CasADi's sqpmethod behind one result type.

A :class:`Solver` is built once per NLP (building costs milliseconds to seconds) and then
solves many times; only numbers change between solves. Everything per-solve is returned in
a :class:`~mpc.solution.SolveResult`; nothing is stored on the adapter except bounded
caches of matrices that depend on the grid, and the scratch buffers of the call.

Measured facts this module relies on (CasADi 3.8.2):

* FATROP detects the stage structure only with ``structure_detection="auto"`` plus the
  per-row ``equality`` flags; without it FATROP silently runs unstructured, about 18×
  slower on the OOS baseline (``python bench/decisions.py structure``). So the adapter
  compares the detected ``N, nx, nu, ng`` with the structure the transcription declares
  and raises :class:`~mpc.errors.StructureMismatchError` on a mismatch.
* Converting a numpy array costs ~25 µs per argument and call, so bounds are converted to
  ``casadi.DM`` once, and the hot path passes one parameter vector and one guess.
* With an exact, indefinite Hessian OSQP fails in ``osqp_update_P_A``; sqpmethod with
  ``qpsol="osqp"`` therefore convexifies (``convexify_strategy="regularize"``).
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings
from collections import OrderedDict
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import casadi as ca
import numpy as np
import scipy.sparse

from ocptune.mpc._jit import BuildInfo, compiled_library, find_compiler, generate_code
from ocptune.mpc.errors import (
    CompilationError,
    DenseFatropWarning,
    InvalidProblemError,
    StructureMismatchError,
    UnknownSolverError,
)
from ocptune.mpc.nlp import Nlp, StageStructure
from ocptune.mpc.solution import Solution, SolveResult

try:  # the kernel behind scipy's `csr_matrix @ vector`; see _shift_into
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
except ImportError:  # pragma: no cover - a scipy that moved it: use the public operator
    _csr_matvec = None

__all__ = ["SOLVERS", "Solver", "SolverOptions", "check_solver", "make_solver"]

SOLVERS: dict[str, str] = {
    "fatrop": "FATROP interior point, exploits the OCP stage structure when the NLP has one.",
    "ipopt": "IPOPT interior point with MUMPS (general sparse NLP).",
    "sqp": "CasADi sqpmethod, exact Hessian; QP by qrqp (default) or OSQP (convexified).",
}
_QPSOLS = ("qrqp", "osqp")

logger = logging.getLogger(__name__)


def check_solver(name: str) -> str:
    """Return ``name`` if it is a registered solver, else raise with the valid names."""
    if name not in SOLVERS:
        raise UnknownSolverError(
            f"Unknown solver {name!r}. Valid solvers: {', '.join(sorted(SOLVERS))}."
        )
    return name


#: the most solver iterations per solve: the solvers keep the count in a C int, and 2^31
#: made every solve fail while `simulate` exited 0 (issue 26, item 10); an MPC step that
#: needs more than this many iterations is not one
MAX_ITER = 100_000


@dataclass(frozen=True, kw_only=True)
class SolverOptions:
    """Options shared by all adapters.

    Parameters
    ----------
    max_iter : int
        Iteration limit (MPC default 15, as in the seed's OOS controllers).
    tol : float
        Convergence tolerance (IPOPT/FATROP ``tol``, sqpmethod primal and dual tolerance).
    qpsol : str
        QP solver of ``sqp``: ``"qrqp"`` or ``"osqp"``.
    mu_init, bound_push : float or None
        Interior-point start (FATROP, IPOPT): initial barrier parameter, and how far a
        warm start is pushed off active bounds (also used as ``bound_frac``). Warm-started
        MPC solves want both small (``mu_init=1e-3, bound_push=1e-6`` with tol 1e-4 on the
        OOS tracking baseline: ``python bench/decisions.py settings``); ``None`` keeps the
        solver's default.
    jit : bool or "auto"
        Evaluate the NLP functions as compiled C code: CasADi generates the code, the
        machine's C compiler builds it (``$CC``, else ``gcc`` or ``cc`` on ``PATH``; flags
        :data:`mpc._jit.JIT_FLAGS`) and the library is cached on disk under ``cache_dir``
        by the hash of code, CasADi version, compiler and flags, shared by every process of
        the machine (:mod:`mpc._jit`). ``"auto"`` (default) compiles where a compiler is
        found and otherwise runs uncompiled and says so once (a log warning); ``True``
        raises :class:`~mpc.errors.CompilationError` where it cannot compile; ``False``
        never compiles. The first use of a structure on a machine compiles (0.3 s for
        pendulum1, 3.4 s for the OOS baseline, 9 s for LGR-LOC* N_l = 4, N_int = 5), in
        the constructor, so never inside a solve time; later constructors load it (10 ms).
        :attr:`Solver.build_info` says what happened. Compiled and uncompiled solvers
        return the same iterates (``tests/test_jit.py``, 1e-10). Measured with
        ``python bench/bench_mpc.py --jit --methods ms_euler --solvers fatrop --solves 150``
        and the same without ``--jit``, alternated twice (2026-12-15, shared 2-core
        machine): the bare ``nlpsol`` call's median 0.65 and 0.66 ms compiled against 0.92
        and 1.02 ms uncompiled (0.65-0.72×), ``Solver.solve`` 0.78 and 0.80 ms against 1.13
        and 1.02 ms; same iterations (6.1 on average) and failures.
    cache_dir : str or None
        Where compiled NLPs live: ``<cache_dir>/nlp``; default ``$OCPTUNE_CACHE`` or
        ``~/.cache/ocptune``.
    plugin_options : mapping
        Extra options for the CasADi plugin (merged last).
    """

    max_iter: int = 15
    tol: float = 1e-6
    qpsol: str = "qrqp"
    mu_init: float | None = None
    bound_push: float | None = None
    jit: bool | str = "auto"
    cache_dir: str | None = None
    plugin_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.max_iter, int) or not 1 <= self.max_iter <= MAX_ITER:
            raise InvalidProblemError(
                f"`1 <= max_iter <= {MAX_ITER}` must hold, but got max_iter={self.max_iter}."
            )
        if not self.tol > 0:
            raise InvalidProblemError(f"`tol > 0` must hold, but got tol={self.tol}.")
        if self.qpsol not in _QPSOLS:
            raise InvalidProblemError(f"`qpsol` must be one of {_QPSOLS}, but got {self.qpsol!r}.")
        if not (isinstance(self.jit, bool) or self.jit == "auto"):
            raise InvalidProblemError(
                f"`jit` must be True, False or 'auto', but got jit={self.jit!r}."
            )


def _ip_start(opts: SolverOptions) -> dict[str, float]:
    out: dict[str, float] = {}
    if opts.mu_init is not None:
        out["mu_init"] = opts.mu_init
    if opts.bound_push is not None:
        out["bound_push"] = out["bound_frac"] = opts.bound_push
    return out


def _plugin_options(name: str, nlp: Nlp, opts: SolverOptions) -> tuple[str, dict[str, Any]]:
    if name == "fatrop":
        # No option bounds FATROP 1.1.8's inertia correction: in the restoration phase it
        # can factorise forever (dpotrf on a regularised KKT matrix that stays "indefinite",
        # ignoring max_iter and signals; ARCHITECTURE.md has the reproducer). Its options
        # (delta_w0, kappa_wplus, ..., max_soft_resto_iters, linsol_perturbed_mode) were
        # tried on it; none returns. The tuner's trial time limit ends such a solve.
        structured = nlp.structure is not None
        o: dict[str, Any] = {
            "structure_detection": "auto" if structured else "none",
            "equality": list(nlp.equality),
            "print_time": False,
            "fatrop": {
                "print_level": 0,
                "max_iter": opts.max_iter,
                "tol": opts.tol,
                **_ip_start(opts),
            },
        }
        return "fatrop", o
    if name == "ipopt":
        return "ipopt", {
            "print_time": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": opts.max_iter,
                "tol": opts.tol,
                "linear_solver": "mumps",
                **_ip_start(opts),
            },
        }
    if name == "sqp":
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        o = {
            "qpsol": opts.qpsol,
            "max_iter": opts.max_iter,
            "tol_pr": opts.tol,
            "tol_du": opts.tol,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }
        if opts.qpsol == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False, "print_info": False})
        else:
            o["convexify_strategy"] = "regularize"
            qp_opts["osqp"] = {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9}
        o["qpsol_options"] = qp_opts
        return "sqpmethod", o
    check_solver(name)
    raise AssertionError("unreachable")  # pragma: no cover


def _warn_unstructured(nlp: Nlp) -> None:
    """Warn that FATROP will solve ``nlp``, which declares no stage structure, densely.

    Without stage structure FATROP treats the whole NLP as one stage and factorises it
    densely, so its cost grows with the cube of the variable count where IPOPT's sparse
    solver does not. Measured (cold solves from the model's default start, max_iter 100,
    median of 11-21 on a shared 2-core machine, CasADi 3.8.2;
    ``Solver(nlp, name, SolverOptions(max_iter=100)).solve(setup.x0, setup.reference)``
    on ``transcribe(setup.problem, setup.discretization("trapezoidal"))``):

    ==========================  ==========  ========  =======
    model (trapezoidal)          variables   FATROP    IPOPT
    ==========================  ==========  ========  =======
    spacecraft (the OOS model)   204         123 ms    7.7 ms
    pendulum3                    87          48 ms     36 ms
    pendulum1                    29          0.8 ms    2.3 ms
    ==========================  ==========  ========  =======

    so IPOPT is faster except on the smallest NLPs; :func:`mpc.default_solver` picks it.
    """
    warnings.warn(
        f"FATROP on {nlp.method}: the NLP declares no stage structure, so FATROP solves it "
        f"as one dense stage of {nlp.n_x} variables; IPOPT is usually faster for methods "
        "without stage structure (it is their default solver).",
        DenseFatropWarning,
        stacklevel=3,
    )


def _merge(a: dict[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


#: reasons for running uncompiled that this process has reported (each once)
_REPORTED: set[str] = set()


#: the largest generated C code ``jit="auto"`` compiles [bytes]. gcc -O1 takes about 6 s
#: per MB: the OOS NLPs of the tuner's space are 0.5-1.5 MB (2-9 s); pendulum3's ms_rk4 on
#: 29 steps is 115 MB, and its compile had not finished after 600 s in a survey run
#: (2026-12-15, ``ocptune survey --scenario pendulum3``), its ms_euler on 29 steps 13 MB
AUTO_MAX_CODE_BYTES = 8_000_000

#: environment variable that turns ``jit="auto"`` off on a machine (``0``, ``off``,
#: ``false``, ``no``): e.g. where compile time would dominate, as in the test suite, whose
#: hundreds of small NLPs are each solved a few times only
JIT_ENV = "OCPTUNE_JIT"
_OFF = frozenset({"0", "off", "false", "no"})


def _jit_source(
    nlp: Nlp,
    name: str,
    nlp_fun: dict[str, Any],
    plugin: str,
    options: dict[str, Any],
    opts: SolverOptions,
) -> tuple[Any, BuildInfo]:
    """What ``nlpsol`` builds from: the compiled library's path, or the symbolic NLP.

    ``jit="auto"`` without a working compiler (or with one that fails, or on an NLP that
    cannot be compiled) runs uncompiled and logs why, once per process and reason;
    ``jit=True`` raises instead. ``$OCPTUNE_JIT=off`` makes ``"auto"`` run uncompiled
    without a word (``jit=True`` still compiles).
    """
    if opts.jit is False:
        return nlp_fun, BuildInfo(jit=False, compiled=False, reason="jit_off")
    label = f"{nlp.method}/{name}"
    off = os.environ.get(JIT_ENV, "").strip().lower()
    if opts.jit == "auto" and off in _OFF:
        return nlp_fun, BuildInfo(
            jit="auto", compiled=False, note=f"{JIT_ENV}={off}", reason="env_off"
        )
    start = time.perf_counter()
    compiler, reason = find_compiler()
    why = "compile_failed"  # BuildInfo.reason if a CompilationError ends the build
    try:
        if nlp.discretization.stage_form == "condensed":
            why = "condensed"
            # CasADi generates no C code for the Newton rootfinder (nor its csparse
            # solve): gcc would stop at their `#error` lines after seconds of work
            raise CompilationError(
                f"the NLP of {label} has condensed stages, whose rootfinder CasADi cannot "
                "generate C code for; pass jit=False or 'auto' (which runs it uncompiled)"
            )
        if compiler is None:
            why = "no_compiler"
            raise CompilationError(
                f"no C compiler to compile the NLP of {label}: {reason}. Install gcc, set CC "
                "to a C compiler, or pass jit=False (or 'auto', which runs uncompiled)"
            )
        code = generate_code(ca.nlpsol("ocptune_nlp", plugin, nlp_fun, options))
        inlined = 0
        if opts.jit == "auto" and len(code) > AUTO_MAX_CODE_BYTES:
            inlined = len(code)
            calls = _calls_code(nlp, plugin, options)
            if calls is None or len(calls) > AUTO_MAX_CODE_BYTES:
                why = "too_large"
                also = (
                    ""
                    if calls is None
                    else f", {len(calls) / 1e6:.0f} MB with the dynamics as calls"
                )
                raise CompilationError(
                    f"the NLP of {label} is {inlined / 1e6:.0f} MB of C{also}, more than "
                    f"jit='auto' compiles ({AUTO_MAX_CODE_BYTES / 1e6:.0f} MB: gcc would "
                    "take minutes); pass jit=True to compile it anyway"
                )
            code = calls
            logger.info(
                "jit='auto': the NLP of %s is %.0f MB of C inlined; compiling it with the "
                "dynamics as one function called at each node (%.1f MB)",
                label,
                inlined / 1e6,
                len(code) / 1e6,
            )
        path, hit = compiled_library(code, compiler, cache_dir=opts.cache_dir, label=label)
    except CompilationError as exc:
        if opts.jit is True:
            raise
        note = f"no C compiler: {reason}" if why == "no_compiler" else str(exc)
        if note not in _REPORTED:
            _REPORTED.add(note)
            logger.warning("jit='auto': %s; NLPs run uncompiled (slower solves)", note)
        return nlp_fun, BuildInfo(
            jit=opts.jit,
            compiled=False,
            compiler=None if compiler is None else compiler.identity,
            note=note,
            reason=why,
        )
    return str(path), BuildInfo(
        jit=opts.jit,
        compiled=True,
        cache_hit=hit,
        compile_time=time.perf_counter() - start,
        compiler=compiler.identity,
        library=str(path),
        dynamics_calls=inlined > 0,
        inlined_bytes=inlined,
    )


def _calls_code(nlp: Nlp, plugin: str, options: dict[str, Any]) -> bytes | None:
    """The C code of ``nlp`` transcribed again with the dynamics as calls
    (:func:`mpc.transcription.dynamics_as_calls`), or None where that transcription is
    not the same NLP (one built by other means than :func:`mpc.transcribe`).

    Why (``python bench/decisions.py calls``, figures in ``bench/README.md``, "Design
    decisions"): pendulum3's NLPs on 29 steps are 13 MB (MS) and 116 MB (MS-RK4) of C
    inlined, so ``jit="auto"`` ran them uncompiled; as calls they compile in seconds and
    solve faster than uncompiled inlined.
    """
    from ocptune.mpc.transcription import transcribe
    from ocptune.mpc.transcription._builder import dynamics_as_calls

    try:
        with dynamics_as_calls():
            calls = transcribe(nlp.problem, nlp.discretization)
    except Exception:  # an NLP not from transcribe: keep the inlined one
        logger.debug("no calls form of the NLP of %s", nlp.method, exc_info=True)
        return None
    same = (calls.n_x, calls.n_g, calls.n_p, calls.structure) == (
        nlp.n_x,
        nlp.n_g,
        nlp.n_p,
        nlp.structure,
    ) and np.array_equal(calls.lbg, nlp.lbg)
    if not same:
        return None
    fun = {"x": calls.x, "p": calls.p, "f": calls.f, "g": calls.g}
    return generate_code(ca.nlpsol("ocptune_nlp", plugin, fun, options))


class _CallBuffers:
    """Preallocated numpy arrays bound to the solver's inputs and outputs.

    ``casadi.Function.buffer()`` evaluates straight from and into these arrays, about 20 %
    faster per call than converting to ``DM`` and back on the OOS baseline
    (``python bench/decisions.py buffer``); the buffers are scratch memory, every result is
    copied out.

    The outputs a result keeps (``x, g, lam_x, lam_g, f``) are views of one block,
    followed by the parameter vector ``p`` in the same array, so that a result copies
    everything it keeps in one ``numpy`` call (:meth:`keep`) and holds views of the copy.
    In the closed loop the solver's own work has evicted the interpreter's code and data
    from the caches by the time the result is built, and there every numpy call and line
    of Python costs several times what it costs in a tight loop (an array copy: 6 µs as
    the first call after a solve, 0.4 µs as the third). Measured in the closed loop
    (``oos_hybrid``, FMU plant, baseline and MS*; CPU time between checkpoints, 2 loaded
    cores): from the statistics to the returned result 43-64 µs per step with five copies
    (``x, g, lam_x, lam_g, p``), ``isfinite(x).all()`` and the dataclasses' ``__init__``,
    29-48 µs now, of which this one copy takes 6-10 µs.
    """

    def __init__(self, fn: ca.Function, nlp: Nlp) -> None:
        n_x, n_g, n_p = nlp.n_x, nlp.n_g, nlp.n_p
        self.x0 = np.zeros(n_x)
        self.lbx, self.ubx = np.array(nlp.lbx, float), np.array(nlp.ubx, float)
        self.lbg, self.ubg = np.array(nlp.lbg, float), np.array(nlp.ubg, float)
        self.lam_x0, self.lam_g0 = np.zeros(n_x), np.zeros(n_g)
        # [x | g | lam_x | lam_g | f | p | lam_p]: what a result keeps is block[: -n_p]
        sizes = {"x": n_x, "g": n_g, "lam_x": n_x, "lam_g": n_g, "f": 1, "p": n_p}
        self.slices: dict[str, slice] = {}
        offset = 0
        for name, size in sizes.items():
            self.slices[name] = slice(offset, offset + size)
            offset += size
        self.block = np.zeros(offset + n_p)
        self.kept = self.block[:offset]
        view = {name: self.block[sl] for name, sl in self.slices.items()}
        self.p, self.x, self.f, self.g = view["p"], view["x"], view["f"], view["g"]
        self.lam_x, self.lam_g, self.lam_p = view["lam_x"], view["lam_g"], self.block[offset:]
        ins = dict(
            x0=self.x0,
            p=self.p,
            lbx=self.lbx,
            ubx=self.ubx,
            lbg=self.lbg,
            ubg=self.ubg,
            lam_x0=self.lam_x0,
            lam_g0=self.lam_g0,
        )
        outs = dict(
            x=self.x, f=self.f, g=self.g, lam_x=self.lam_x, lam_g=self.lam_g, lam_p=self.lam_p
        )
        #: the built grid's borders as a tuple, the shift cache's key for ``borders=None``
        self.borders_key = tuple(float(v) for v in nlp.discretization.borders)
        self._buf, self.evaluate = fn.buffer()
        self.stats = self._buf.stats  # the buffer's own memory holds the solve's stats
        for i, name in enumerate(fn.name_in()):
            # the wrapper takes (i, buffer): it reads the size from the buffer itself
            self._buf.set_arg(i, memoryview(ins[name]))  # type: ignore[call-arg, arg-type]
        for j, name in enumerate(fn.name_out()):
            self._buf.set_res(j, memoryview(outs[name]))  # type: ignore[call-arg, arg-type]

    def keep(self) -> tuple[np.ndarray, ...]:
        """A copy of the outputs and the parameters, as views of one new array:
        ``(x, g, lam_x, lam_g, f, p)``."""
        kept = self.kept.copy()
        return tuple([kept[sl] for sl in self.slices.values()])


_K = TypeVar("_K", bound=Hashable)
_V = TypeVar("_V")

#: entries kept per solver cache (grids, shift maps); see :class:`Solver`
CACHE_SIZE = 64


class _Lru(Generic[_K, _V]):
    """A dict that keeps the ``maxsize`` most recently used entries."""

    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self._data: OrderedDict[_K, _V] = OrderedDict()

    def get(self, key: _K) -> _V | None:
        value = self._data.get(key)
        if value is not None:
            self._data.move_to_end(key)
        return value

    def put(self, key: _K, value: _V) -> None:
        self._data[key] = value
        self._data.move_to_end(key)
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)

    def __len__(self) -> int:
        return len(self._data)


class Solver:
    """A built solver for one :class:`~mpc.nlp.Nlp`.

    One solver serves one loop at a time: the arrays it evaluates from and into are shared
    scratch memory (:class:`_CallBuffers`), so it is neither thread-safe nor reentrant. Two
    concurrent loops need two solvers; one loop after another may reuse one.

    Per grid (interval borders) it caches the validated borders with their reference times,
    and per (shift, borders) the sparse warm-start map. Both caches are LRUs of
    :data:`CACHE_SIZE` entries: a closed loop uses one grid and one shift (more only after
    failed solves), while a study gives a reused solver new borders every trial and would
    otherwise grow them without end (200 border sets: 200 grids and 199 shift maps kept). An
    LRU hit costs 0.41 µs against 0.27 µs for a plain dict (both mostly hashing the borders
    tuple; CPython 3.11, fastest of 7 × 200 000), two per solve: +0.3 µs on a pendulum1
    closed-loop step of ~220 µs (0.1 %); the closed loops of pendulum1 and oos_tracking
    (RK4 plant) give bit-identical Π and the same time per step within the shared
    machine's noise (±15 %).

    Parameters
    ----------
    nlp : Nlp
        The transcription.
    name : str
        ``"fatrop"``, ``"ipopt"`` or ``"sqp"``.
    options : SolverOptions, optional

    Attributes
    ----------
    build_info : BuildInfo
        Whether the NLP functions run compiled, whether the library came from the cache,
        the seconds the constructor spent compiling (``options.jit``), and the compiler.
        All of it happens here, before any solve: solve times never include it (the
        structure probe of FATROP below runs after it, and is not timed either).
    """

    def __init__(self, nlp: Nlp, name: str, options: SolverOptions | None = None) -> None:
        self.nlp = nlp
        self.name = name
        self.options = options or SolverOptions()
        if name == "fatrop" and nlp.structure is None:
            _warn_unstructured(nlp)
        plugin, o = _plugin_options(name, nlp, self.options)
        o = _merge(o, self.options.plugin_options)
        nlp_fun = {"x": nlp.x, "p": nlp.p, "f": nlp.f, "g": nlp.g}
        source, self.build_info = _jit_source(nlp, name, nlp_fun, plugin, o, self.options)
        self._fn = ca.nlpsol(f"ocptune_{name}", plugin, source, o)
        self.structured = name == "fatrop" and nlp.structure is not None
        self._lbx = ca.DM(nlp.lbx)
        self._ubx = ca.DM(nlp.ubx)
        self._lbg = ca.DM(nlp.lbg)
        self._ubg = ca.DM(nlp.ubg)
        self._buffers = _CallBuffers(self._fn, nlp)
        self._shift_cache: _Lru[tuple[float, tuple[float, ...]], Any] = _Lru(CACHE_SIZE)
        self._grid_cache: _Lru[tuple[float, ...] | None, tuple[np.ndarray, ...]] = _Lru(CACHE_SIZE)
        self.detected_structure: StageStructure | None = None
        if self.structured:
            self._check_structure()

    def _check_structure(self) -> None:
        """Probe solve: read the structure FATROP detected and compare with the declared one.

        FATROP's stats exist only after an evaluation, so construction runs one solve from a
        zero state and reference (its result is discarded).
        """
        nlp = self.nlp
        zeros = np.zeros(nlp.problem.nx)
        p = nlp.parameters(
            zeros,
            zeros,
            stage_params=np.zeros(nlp.problem.n_stage_params)
            if nlp.problem.n_stage_params
            else None,
        )
        self._fn(
            x0=ca.DM(self.initial_guess(zeros)),
            p=ca.DM(p),
            lbx=self._lbx,
            ubx=self._ubx,
            lbg=self._lbg,
            ubg=self._ubg,
        )
        detected = self._detected(self._fn.stats())
        if detected != nlp.structure:
            raise StructureMismatchError(
                f"FATROP detected {None if detected is None else detected.as_dict()} but "
                f"{nlp.method} declares {nlp.structure.as_dict() if nlp.structure else None}. "
                "The variable or constraint ordering is broken; FATROP would run without "
                "exploiting the stage structure."
            )
        self.detected_structure = detected

    @staticmethod
    def _detected(stats: dict[str, Any]) -> StageStructure | None:
        if "N" not in stats:
            return None
        return StageStructure(
            N=int(stats["N"]),
            nx=tuple(int(v) for v in stats["nx"]),
            nu=tuple(int(v) for v in stats["nu"]),
            ng=tuple(int(v) for v in stats["ng"]),
        )

    def cache_info(self) -> dict[str, int]:
        """Entries in the grid and shift-map caches, and their common bound."""
        return {
            "grids": len(self._grid_cache),
            "shifts": len(self._shift_cache),
            "maxsize": CACHE_SIZE,
        }

    # -------------------------------------------------------------------------------------
    def initial_guess(self, x0: Any) -> np.ndarray:
        """Cold start: every state at ``x0``, inputs at zero (clipped to the bounds)."""
        nlp = self.nlp
        nx, nu = nlp.problem.nx, nlp.problem.nu
        guess = np.zeros(nlp.n_x)
        x0 = np.asarray(x0, dtype=float).reshape(nx)
        for var in nlp.point_var:
            if var >= 0:
                guess[var : var + nx] = x0
        u0 = np.clip(np.zeros(nu), nlp.problem.u_min, nlp.problem.u_max)
        for var in set(int(v) for v in nlp.control_var):
            guess[var : var + nu] = u0
        return np.clip(guess, nlp.lbx, nlp.ubx)

    def shifted_guess(self, previous: SolveResult, shift: float, borders: Any = None) -> np.ndarray:
        """``previous`` solution moved ``shift`` seconds ahead (warm start)."""
        b = np.asarray(self.nlp.discretization.borders if borders is None else borders, float)
        return self._shift_map(float(shift), tuple(b.tolist()), b) @ previous.x

    def _shift_map(self, shift: float, key: tuple[float, ...], b: np.ndarray) -> Any:
        """The sparse warm-start map for ``shift`` on the borders ``b`` (``key`` their tuple).

        Sparse: the map is identity blocks, and a dense (n_x, n_x) matrix does not stay in
        cache between solves (measured 25 µs dense vs ~5 µs sparse for n_x = 204). ``S @ x``
        is 2.6-3.0 µs for the baseline, MS* and LGR-LOC* maps, of which 2.1-2.2 µs is
        scipy's own ``csr_matvec``: a gather for the rows that copy one variable (191 of
        204 rows on the baseline, 32 of 71 on MS*) would save under 1 µs and could not
        reproduce scipy's summation order exactly on the others.
        """
        S = self._shift_cache.get((shift, key))
        if S is None:
            S = scipy.sparse.csr_matrix(self.nlp.shift_matrix(shift, b))
            self._shift_cache.put((shift, key), S)
        return S

    def solve(
        self,
        x0: Any,
        reference: Any,
        *,
        stage_params: Any = None,
        borders: Any = None,
        t0: float = 0.0,
        warm_start: SolveResult | np.ndarray | None = None,
        shift: float | None = None,
    ) -> SolveResult:
        """Solve once.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
            Measured state [SI].
        reference, stage_params : see :meth:`mpc.nlp.Nlp.parameters`.
        borders : array_like, optional
            Interval borders of this solve (same structure as built).
        t0 : float
            Absolute time of the horizon start [s] (for callable references).
        warm_start : SolveResult or ndarray, optional
            A previous result (shifted by ``shift``, default the control period) or a
            primal guess; ``None`` is a cold start.

        Notes
        -----
        The parameter vector and the guess are written straight into the arrays the
        CasADi call reads (:class:`_CallBuffers`), so a solve allocates only what its
        result keeps (one array, see :meth:`_CallBuffers.keep`).
        """
        start = (time.perf_counter(), time.process_time())
        nlp = self.nlp
        buf = self._buffers
        if borders is None:
            key = None
        elif isinstance(borders, np.ndarray) and borders.ndim == 1 and borders.dtype == float:
            # what the runner passes a prebuilt solver: 0.13 µs against 0.62 µs for the
            # general conversion below (timeit, 4 borders)
            key = tuple(borders.tolist())
        else:
            key = tuple(np.ravel(borders).astype(float).tolist())
        grid = self._grid_cache.get(key)
        if grid is None:  # validated once per grid, then reused in the closed loop
            b = (
                np.asarray(nlp.discretization.borders, float)
                if borders is None
                else nlp.check_borders(borders)
            )
            b = np.array(b, dtype=float)  # a copy: the cache outlives the caller's array
            times, steps = nlp.reference_times(b), np.diff(b)
            for a in (b, times, steps):
                a.flags.writeable = False  # shared by every result of this grid
            grid = (b, times, steps)
            self._grid_cache.put(key, grid)
        b, ref_times, steps = grid
        nlp._fill_parameters(buf.p, x0, reference, stage_params, t0 + ref_times, steps)
        if warm_start is None:
            np.copyto(buf.x0, self.initial_guess(x0))
        elif isinstance(warm_start, SolveResult):
            dt = nlp.discretization.control_period if shift is None else shift
            S = self._shift_map(float(dt), buf.borders_key if key is None else key, b)
            _shift_into(buf.x0, S, warm_start.x)
        else:
            np.copyto(buf.x0, np.asarray(warm_start, dtype=float).reshape(nlp.n_x))
        return self._call(buf.x0, buf.p, b, start)

    def _call(
        self,
        guess: np.ndarray,
        p: np.ndarray,
        borders: Any,
        start: tuple[float, float] | None = None,
    ) -> SolveResult:
        """Run the CasADi call on ``guess`` and ``p`` and build the result.

        ``guess`` and ``p`` may be the call buffers themselves (:meth:`solve` fills them in
        place); anything else is copied in. The solver's statistics are read once per
        solve: ``FunctionBuffer.stats()`` converts FATROP's 30 entries (a nested dict of 16
        and three lists among them) to Python, 14-26 µs when called again but 35-67 µs as
        the first call after a solve, in the closed loop (``oos_hybrid``, FMU plant), the
        largest cost of ``Solver.solve`` outside the solver; ``record_time=False`` does
        not shrink the dict and nothing else reports the iterations. Iterations, status
        and success are read here, once.
        """
        buf = self._buffers
        if guess is not buf.x0:
            np.copyto(buf.x0, guess)
        if p is not buf.p:
            np.copyto(buf.p, p)
        if start is None:  # process_time() is a system call (0.25 µs warm): only if needed
            start = (time.perf_counter(), time.process_time())
        w0 = time.perf_counter()
        buf.evaluate()
        solver_wall = time.perf_counter() - w0
        stats = buf.stats()
        x, g, lam_x, lam_g, f, p_out = buf.keep()
        success = bool(stats.get("success", False))
        raw = stats.get("return_status", "unknown")
        # FATROP returns an integer code; CasADi's unified status is the readable form
        status = str(raw) if isinstance(raw, str) else str(stats.get("unified_return_status", raw))
        iters = int(stats.get("iter_count", -1))
        max_iter = self.options.max_iter
        limit = not success and iters >= max_iter
        # on the scale of max_iter: FATROP counts one more at its cap (16 for a limit of
        # 15); `iteration_limit` says that the cap was reached
        iters = min(iters, max_iter)
        if success:
            message = f"converged in {iters} iterations"
        elif limit:
            message = f"iteration limit {max_iter} reached"
        else:
            message = f"solver stopped after {iters} iterations with status {status}"
        objective = float(f[0])
        # one reduction instead of isfinite + all: a finite sum means finite values; only a
        # sum that is not finite (also by overflow of finite values) needs the exact test
        if not math.isfinite(objective + float(x.sum())) and not (
            math.isfinite(objective) and np.isfinite(x).all()
        ):
            success = False
            message = "solver returned non-finite values"
        b = (
            borders
            if isinstance(borders, np.ndarray)
            else np.asarray(self.nlp.discretization.borders if borders is None else borders, float)
        )
        wall, cpu = time.perf_counter() - start[0], time.process_time() - start[1]
        return SolveResult._of(
            success=success,
            status=status,
            message=message,
            iterations=iters,
            iteration_limit=limit,
            wall_time=wall,
            cpu_time=cpu,
            solver_time=solver_wall,
            objective=objective,
            x=x,
            p=p_out,  # a copy of buf.p, which holds p either way
            g=g,
            raw_lam_g=lam_g,
            raw_lam_x=lam_x,
            # FATROP's structure is fixed at construction (probed and checked there)
            structure=self.detected_structure if self.name == "fatrop" else None,
            structured=self.structured,
            solver=self.name,
            solution=Solution._of(nlp=self.nlp, x=x, p=p_out, borders=b),
        )


def _shift_into(out: np.ndarray, S: scipy.sparse.csr_matrix, x: np.ndarray) -> None:
    """``out[:] = S @ x`` for the warm-start map ``S`` (CSR), bit for bit.

    ``S @ x`` goes through scipy's operator dispatch in Python (shape and type checks, the
    result's allocation) around one ``csr_matvec``; this calls ``csr_matvec`` on ``out``
    directly: 2.1-2.2 µs against 2.6-3.0 µs for ``S @ x`` in a tight loop (baseline, MS*
    and LGR-LOC* maps, 20 000 calls), more in the closed loop, where each Python call
    right after the solve finds the interpreter's caches cold.
    """
    x = np.ascontiguousarray(x, dtype=float)
    if _csr_matvec is None or x.shape != (S.shape[1],):  # pragma: no cover - scipy fallback
        np.copyto(out, S @ x)
        return
    out.fill(0.0)  # csr_matvec accumulates into its output, from 0 as scipy's @ does
    _csr_matvec(S.shape[0], S.shape[1], S.indptr, S.indices, S.data, x, out)


def make_solver(nlp: Nlp, name: str, options: SolverOptions | None = None) -> Solver:
    """Build the adapter ``name`` for ``nlp``; unknown names raise with the valid ones."""
    return Solver(nlp, check_solver(name), options)
