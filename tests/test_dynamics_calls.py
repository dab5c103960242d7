"""Transcriptions with the dynamics as function calls equal the inlined ones.

``mpc.transcription._builder.dynamics_as_calls`` builds the same NLP with one call of a
``never_inline`` CasADi function per node instead of the dynamics' expression inlined at
each node: same variables and rows, same values and derivatives (checked here at random
points against the inlined NLP, which the fingerprint tests tie to the seed's
formulations), and generated C code that no longer grows with the model's expression at
every node.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import Discretization, transcribe
from ocptune.mpc._jit import generate_code
from ocptune.mpc.models.registry import get_model
from ocptune.mpc.transcription._builder import dynamics_as_calls

GRIDS = [
    ("ms_euler", None, (0.0, 0.1, 0.3, 0.6)),
    ("ms_rk4", None, (0.0, 0.1, 0.3, 0.6)),
    ("trapezoidal", None, (0.0, 0.1, 0.3, 0.6)),
    ("hermite_simpson", None, (0.0, 0.1, 0.3, 0.6)),
    ("lgl", 5, (0.0, 0.6)),
    ("lgr", 5, (0.0, 0.6)),
    ("lgl_loc", 3, (0.0, 0.3, 0.6)),
    ("lgr_loc", 3, (0.0, 0.3, 0.6)),
    ("lgr_loc_star", 2, (0.0, 0.1, 0.3, 0.6)),
    ("lgr_loc_star", 1, (0.0, 0.1, 0.3, 0.6)),
]


def _functions(nlp):
    jac = ca.jacobian(nlp.g, nlp.x)
    lam = ca.SX.sym("lam", nlp.g.numel())
    hess = ca.hessian(nlp.f + ca.dot(lam, nlp.g), nlp.x)[0]
    return ca.Function("check", [nlp.x, nlp.p, lam], [nlp.f, nlp.g, jac, hess])


@pytest.mark.parametrize("model", ["pendulum3", "spacecraft"])
@pytest.mark.parametrize(("method", "n_nodes", "borders"), GRIDS)
def test_calls_give_the_inlined_nlp(model, method, n_nodes, borders) -> None:
    setup = get_model(model)
    disc = Discretization(method=method, n_nodes=n_nodes, borders=borders, control_period=0.1)
    inline = transcribe(setup.problem, disc)
    with dynamics_as_calls():
        calls = transcribe(setup.problem, disc)
    assert (calls.n_x, calls.n_g, calls.n_p) == (inline.n_x, inline.n_g, inline.n_p)
    np.testing.assert_array_equal(calls.lbg, inline.lbg)
    assert calls.structure == inline.structure
    a, b = _functions(inline), _functions(calls)
    rng = np.random.default_rng(0)
    for _ in range(3):
        args = [
            rng.normal(size=inline.n_x),
            rng.normal(size=inline.n_p),
            rng.normal(size=inline.n_g),
        ]
        for va, vb in zip(a(*args), b(*args), strict=True):
            va, vb = np.asarray(ca.DM(va)), np.asarray(ca.DM(vb))
            np.testing.assert_allclose(vb, va, rtol=1e-10, atol=1e-10 * (1 + np.abs(va).max()))
    assert calls.eval_points.sparsity_out(2) == inline.eval_points.sparsity_out(2)


def test_calls_keep_the_generated_code_small() -> None:
    """pendulum3's MS-RK4 on 9 steps: the inlined NLP's code is tens of MB (it grows with
    the steps), the calls' is the dynamics and their derivatives once."""
    setup = get_model("pendulum3")
    disc = Discretization.uniform("ms_rk4", horizon=0.1, n_intervals=9, control_period=0.1 / 9)

    def code_bytes(nlp) -> int:
        fun = {"x": nlp.x, "p": nlp.p, "f": nlp.f, "g": nlp.g}
        return len(generate_code(ca.nlpsol("n", "ipopt", fun, {"print_time": False})))

    inline = code_bytes(transcribe(setup.problem, disc))
    with dynamics_as_calls():
        calls = code_bytes(transcribe(setup.problem, disc))
    print(f"inlined {inline / 1e6:.1f} MB, calls {calls / 1e6:.2f} MB")
    assert inline > 8_000_000 and calls < inline / 10, (inline, calls)
