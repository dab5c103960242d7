"""Transcriptions: one registry, three builder families, one configuration per method.

Every method of the seed's survey (ch. 2.3, 3.4, 5.1) is a configuration of one of three
builder families, each in its own module beside the shared :class:`._builder.Builder`:

* :mod:`.shooting` — explicit multiple shooting, ``x_{k+1} = Φ(x_k, u_k, h_k)`` with Φ
  Euler or RK4 (NLP 2.2/2.20);
* :mod:`.newton_cotes` — trapezoidal and compressed Hermite-Simpson collocation
  (NLP 2.3, 2.4, eq. 2.37);
* :mod:`.pseudospectral` — LGL/LGR collocation on one or many intervals (NLP 2.5-2.8) and
  LGR-LOC* (NLP 3.1): "global vs local", "shared vs duplicated interval end" and "input per
  node vs per interval" are its options.

Structured methods (``ms_euler``, ``ms_rk4``, ``lgr_loc_star``) order variables stage by
stage and each stage's dynamics rows before its other rows; that is what CasADi's FATROP
interface needs to detect ``x_{k+1} = Θ(x_k, w_k)`` (measured with CasADi 3.8.2: with the
path rows first the detection fails or finds a different N). They declare the structure
they have, so the FATROP adapter can check what FATROP detected.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from ocptune.mpc.errors import InvalidDiscretizationError, UnknownMethodError
from ocptune.mpc.nlp import Nlp
from ocptune.mpc.problem import Discretization, OcpProblem
from ocptune.mpc.transcription.newton_cotes import newton_cotes_method
from ocptune.mpc.transcription.pseudospectral import pseudospectral_method
from ocptune.mpc.transcription.shooting import euler, rk4, shooting_method

__all__ = [
    "TRANSCRIPTIONS",
    "MethodInfo",
    "check_grid",
    "default_solver",
    "get_method",
    "transcribe",
]


@dataclass(frozen=True)
class MethodInfo:
    """A registry entry: what a method is, which parameters it takes, how it is built.

    ``stage_forms`` are the :attr:`Discretization.stage_form` values the method accepts
    (the first is its default).
    """

    name: str
    description: str
    parameters: tuple[str, ...]
    structured: bool
    default_nodes: int | None
    build: Callable[[OcpProblem, Discretization], Nlp]
    min_nodes: int = 1
    is_global: bool = False
    stage_forms: tuple[str, ...] = ("expanded",)

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "parameters": list(self.parameters),
            "fatrop_structure": self.structured,
            "default_nodes": self.default_nodes,
            "min_nodes": self.min_nodes if "n_nodes" in self.parameters else None,
            "global": self.is_global,
            "stage_forms": list(self.stage_forms),
        }


# ------------------------------------------------------------------------------------------
# Registry
# ------------------------------------------------------------------------------------------


def _ps(
    name: str,
    description: str,
    *,
    default_nodes: int,
    min_nodes: int = 1,
    is_global: bool = False,
    star: bool = False,
) -> MethodInfo:
    """A pseudospectral method: ``lgl*``/``lgr*`` from its name, local unless global."""
    family = name[:3]
    build = pseudospectral_method(
        family, local=not is_global, default_nodes=default_nodes, star=star
    )
    return MethodInfo(
        name,
        description,
        ("n_nodes", "borders"),
        star,
        default_nodes,
        build,
        min_nodes,
        is_global,
        Discretization.STAGE_FORMS if star else ("expanded",),
    )


TRANSCRIPTIONS: dict[str, MethodInfo] = {
    info.name: info
    for info in [
        MethodInfo(
            "ms_euler",
            "Multiple shooting, explicit Euler (seed NLP 2.20), one input per step.",
            ("borders",),
            True,
            None,
            shooting_method(euler),
        ),
        MethodInfo(
            "ms_rk4",
            "Multiple shooting, classic RK4 (seed eq. 2.8), one input per step.",
            ("borders",),
            True,
            None,
            shooting_method(rk4),
        ),
        MethodInfo(
            "trapezoidal",
            "Trapezoidal collocation (seed NLP 2.3), linearly interpolated inputs.",
            ("borders",),
            False,
            None,
            newton_cotes_method("trapezoidal"),
        ),
        MethodInfo(
            "hermite_simpson",
            "Hermite-Simpson collocation, compressed form (seed NLP 2.4, eq. 2.37), "
            "input held per step.",
            ("borders",),
            False,
            None,
            newton_cotes_method("hermite_simpson"),
        ),
        _ps(
            "lgl",
            "Global Legendre-Gauss-Lobatto pseudospectral (seed NLP 2.5); borders = (0, T).",
            default_nodes=9,
            min_nodes=2,
            is_global=True,
        ),
        _ps(
            "lgr",
            "Global Legendre-Gauss-Radau (incl. τ=−1) pseudospectral (seed NLP 2.6); "
            "borders = (0, T).",
            default_nodes=8,
            is_global=True,
        ),
        _ps(
            "lgl_loc",
            "Local LGL pseudospectral on N_int intervals (seed NLP 2.7).",
            default_nodes=7,
            min_nodes=2,
        ),
        _ps(
            "lgr_loc",
            "Local LGR pseudospectral on N_int intervals (seed NLP 2.8).",
            default_nodes=6,
        ),
        _ps(
            "lgr_loc_star",
            "LGR-LOC* (seed NLP 3.1): N_l LGR nodes per interval, constant input per interval, "
            "FATROP stage structure; N_l=1 is explicit Euler multiple shooting.",
            default_nodes=2,
            star=True,
        ),
    ]
}


def get_method(name: str) -> MethodInfo:
    """Look up a transcription; unknown names raise with the list of valid ones."""
    try:
        return TRANSCRIPTIONS[name]
    except KeyError:
        raise UnknownMethodError(
            f"Unknown method {name!r}. Valid methods: {', '.join(sorted(TRANSCRIPTIONS))}."
        ) from None


def default_solver(method: str) -> str:
    """The solver for ``method`` when none is given: FATROP where the transcription declares
    FATROP's stage structure, IPOPT otherwise.

    FATROP on an NLP without stage structure solves it as one stage, densely: the
    trapezoidal baseline took 98 ms per solve on FATROP against 13 ms on IPOPT
    (issue "What a control engineer sees", measured on main).
    """
    return "fatrop" if get_method(method).structured else "ipopt"


def check_grid(
    method: str,
    *,
    n_nodes: int | None = None,
    n_intervals: int | None = None,
    stage_form: str | None = None,
    given: Mapping[str, str] | None = None,
) -> None:
    """Refuse a node or interval count that does not apply to ``method``, in words.

    Parameters
    ----------
    method : str
        A key of :data:`TRANSCRIPTIONS`.
    n_nodes, n_intervals : int or None
        The grid asked for; ``None`` is the method's default (always valid).
    stage_form : str or None
        :attr:`Discretization.stage_form` asked for; ``None`` the default (always valid).
    given : mapping, optional
        How the caller's user wrote each value, by parameter name, e.g.
        ``{"n_nodes": "--nodes 3"}`` for a command line; default ``n_nodes=3``.

    Raises
    ------
    UnknownMethodError
        For an unknown method.
    InvalidDiscretizationError
        Naming the value as given, the method, why it does not apply and what does.
    """
    info = get_method(method)
    spelled = {
        name: f"`{(given or {}).get(name, f'{name}={value}')}`"
        for name, value in (
            ("n_nodes", n_nodes),
            ("n_intervals", n_intervals),
            ("stage_form", stage_form),
        )
    }
    with_nodes = [m for m, i in TRANSCRIPTIONS.items() if "n_nodes" in i.parameters]
    if n_nodes is not None and "n_nodes" not in info.parameters:
        raise InvalidDiscretizationError(
            f"{spelled['n_nodes']} does not apply to {method}: it makes one step per "
            f"interval and has no collocation node count to choose. Methods with a node "
            f"count N_l: {', '.join(with_nodes)}."
        )
    if n_nodes is not None and n_nodes < info.min_nodes:
        why = (
            "N_l = 1 is explicit Euler"
            if info.min_nodes == 1
            else "its nodes include both interval ends"
        )
        raise InvalidDiscretizationError(
            f"{method} needs at least {info.min_nodes} collocation "
            f"node{'s' * (info.min_nodes != 1)} ({why}), but got {spelled['n_nodes']}."
        )
    if n_intervals is not None and info.is_global and n_intervals != 1:
        # the local methods of the same family: lgr -> lgr_loc, lgr_loc_star
        local = [m for m, i in TRANSCRIPTIONS.items() if m.startswith(method) and not i.is_global]
        raise InvalidDiscretizationError(
            f"{spelled['n_intervals']} does not apply to {method}: a global method has "
            f"one interval over the whole horizon. Use {' or '.join(local) or 'a local method'} "
            "for several intervals, or leave the interval count out (one interval)."
        )
    if stage_form is not None and stage_form not in info.stage_forms:
        takes = [m for m, i in TRANSCRIPTIONS.items() if stage_form in i.stage_forms]
        raise InvalidDiscretizationError(
            f"{spelled['stage_form']} does not apply to {method}, which has the stage "
            f"form{'s' * (len(info.stage_forms) != 1)} {', '.join(info.stage_forms)}. "
            f"Methods with stage form {stage_form!r}: {', '.join(takes) or 'none'}."
        )


def _check(disc: Discretization) -> None:
    check_grid(
        disc.method,
        n_nodes=disc.n_nodes,
        n_intervals=disc.n_intervals,
        stage_form=disc.stage_form,
    )


def transcribe(problem: OcpProblem, discretization: Discretization) -> Nlp:
    """Transcribe ``problem`` on ``discretization`` into an :class:`~mpc.nlp.Nlp`.

    Stateless: the same inputs give an equivalent NLP, and nothing is cached on objects.
    The grid is checked here (:func:`check_grid`, including the stage form); a method's
    ``build`` assumes a grid that passed.
    """
    info = get_method(discretization.method)
    _check(discretization)
    return info.build(problem, discretization)
