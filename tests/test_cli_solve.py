"""``ocptune methods`` and ``ocptune solve``: the default solver, FATROP's warning on an NLP
without stage structure, sizes in words and messages that name the option and the method.

Expected values come from the registry (:data:`mpc.TRANSCRIPTIONS`) and from the built NLP,
not from the command's own code.
"""

from __future__ import annotations

import json
import warnings

import pytest

from ocptune.mpc import TRANSCRIPTIONS, Discretization, make_solver, transcribe
from ocptune.mpc.errors import InvalidDiscretizationError
from ocptune.mpc.models.registry import get_model
from ocptune.service.cli import main


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def fields(out: str) -> dict[str, str]:
    return dict(line.split(None, 1) for line in out.splitlines())


@pytest.mark.parametrize(
    ("method", "expected", "structure"),
    [("trapezoidal", "ipopt", "has no"), ("ms_euler", "fatrop", "has")],
)
def test_solve_without_solver_takes_the_methods_default_and_says_so(
    capsys, method: str, expected: str, structure: str
) -> None:
    code, out, err = run(capsys, "solve", "--model", "pendulum1", "--method", method)
    assert (code, err) == (0, "")
    assert TRANSCRIPTIONS[method].structured == (expected == "fatrop")
    assert fields(out)["solver"].startswith(
        f"{expected} (default for {method}, which {structure} FATROP's stage structure;"
    )
    code, out, _ = run(capsys, "solve", "--model", "pendulum1", "--method", method, "--json")
    report = json.loads(out)
    assert (report["solver"], report["solver_given"]) == (expected, False)


def test_a_given_solver_is_not_called_a_default(capsys) -> None:
    argv = ("solve", "--model", "pendulum1", "--method", "ms_euler", "--solver", "ipopt")
    code, out, _ = run(capsys, *argv)
    assert code == 0 and fields(out)["solver"].startswith("ipopt (max_iter 100,")
    _, out, _ = run(capsys, *argv, "--json")
    assert json.loads(out)["solver_given"] is True


def test_fatrop_on_an_nlp_without_stage_structure_warns() -> None:
    setup = get_model("pendulum1")
    plain = transcribe(setup.problem, setup.discretization("trapezoidal"))
    assert plain.structure is None
    with pytest.warns(UserWarning, match="FATROP on trapezoidal.*one dense stage of 29 var"):
        make_solver(plain, "fatrop")
    structured = transcribe(setup.problem, setup.discretization("ms_euler"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # neither of these warns
        make_solver(structured, "fatrop")
        make_solver(plain, "ipopt")


def test_solve_shows_the_fatrop_warning_as_one_line(capsys) -> None:
    code, out, err = run(
        capsys, "solve", "--model", "pendulum1", "--method", "trapezoidal", "--solver", "fatrop"
    )
    assert code == 0
    assert err.count("\n") == 1 and err.startswith("warning: FATROP on trapezoidal: ")
    assert "IPOPT is usually faster" in err
    assert "NOT exploited" in fields(out)["structure"]


def test_solve_reports_variables_and_constraints(capsys) -> None:
    setup = get_model("pendulum1")
    nlp = transcribe(setup.problem, setup.discretization("hermite_simpson"))
    code, out, _ = run(capsys, "solve", "--model", "pendulum1", "--method", "hermite_simpson")
    assert code == 0
    assert fields(out)["NLP"] == f"{nlp.n_x} variables, {nlp.n_g} constraints"
    assert "n_x" not in out and "n_g" not in out


def test_methods_table_names_the_default_node_count_and_solver(capsys) -> None:
    code, out, _ = run(capsys, "methods")
    assert code == 0
    header, *lines = out.splitlines()
    a, b, c = (header.index(h) for h in ("DEFAULT N_l", "DEFAULT SOLVER", "DESCRIPTION"))
    rows = {line.split()[0]: line for line in lines if not line[0].isspace()}
    assert list(rows) == list(TRANSCRIPTIONS)
    for name, info in TRANSCRIPTIONS.items():
        nodes = "-" if info.default_nodes is None else str(info.default_nodes)
        solver = "fatrop (stages)" if info.structured else "ipopt"
        assert (rows[name][a:b].strip(), rows[name][b:c].strip()) == (nodes, solver)
    _, out, _ = run(capsys, "methods", "--json")
    assert {e["name"]: e["default_solver"] for e in json.loads(out)} == {
        name: "fatrop" if info.structured else "ipopt" for name, info in TRANSCRIPTIONS.items()
    }


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (
            ["--method", "ms_euler", "--nodes", "3"],
            ["`--nodes 3` does not apply to ms_euler", "Methods with a node count N_l: lgl,"],
        ),
        (
            ["--method", "hermite_simpson", "--nodes", "2"],
            ["`--nodes 2` does not apply to hermite_simpson"],
        ),
        (
            ["--method", "lgl", "--nodes", "1"],
            ["lgl needs at least 2 collocation nodes", "but got `--nodes 1`"],
        ),
        (
            ["--method", "lgr_loc_star", "--nodes", "0"],
            ["lgr_loc_star needs at least 1 collocation node", "but got `--nodes 0`"],
        ),
        (
            ["--method", "lgr", "--intervals", "3"],
            ["`--intervals 3` does not apply to lgr", "Use lgr_loc or lgr_loc_star"],
        ),
        (
            ["--method", "lgl", "--borders", "0,0.05,0.099"],
            ["`--borders 0,0.05,0.099` does not apply to lgl", "Use lgl_loc"],
        ),
        (["--method", "ms_euler", "--intervals", "0"], ["`--intervals >= 1` must hold"]),
    ],
    ids=[
        "nodes-ms",
        "nodes-hs",
        "nodes-lgl",
        "nodes-star",
        "intervals-global",
        "borders-global",
        "intervals0",
    ],
)
def test_options_that_do_not_apply_name_the_option_and_the_method(
    capsys, args: list[str], expected: list[str]
) -> None:
    code, out, err = run(capsys, "solve", "--model", "pendulum1", *args)
    assert (code, out) == (2, "")
    assert err.startswith("error: ") and err.count("\n") == 1
    for text in expected:
        assert text in err
    for internal in ("disc.", "self.", "must be None", "np.float64"):
        assert internal not in err


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"borders": (0.0,)}, "but got [0.0]."),
        ({"borders": (0.0, 1.0), "n_nodes": 0}, "but got n_nodes=0."),
        ({"borders": (0.0, 1.0), "control_period": 0.0}, "but got control_period=0.0."),
    ],
)
def test_library_messages_name_the_parameter_not_the_attribute(kwargs, expected: str) -> None:
    options = {"method": "lgr_loc_star", "control_period": 0.1, **kwargs}
    with pytest.raises(InvalidDiscretizationError) as info:
        Discretization(**options)
    assert str(info.value).endswith(expected)
