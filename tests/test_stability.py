"""Linear stability of LGR-LOC*, computed from the transcription's own constraints.

For Dahlquist's test equation ``ẋ = λx`` one interval of LGR-LOC* maps ``x_1`` to
``x_end = R(z) x_1`` with ``z = hλ``. ``R`` is read off the NLP: the dynamics and
collocation rows are linear in the states, so the states follow from one linear solve.
For N_l = 2 it is ``R(z) = (1 + 2z/3 + z²/6) / (1 − z/3)`` — not the A-stable
``(1 + z/3) / (1 − 2z/3 + z²/6)`` of the Radau IA Runge-Kutta method the seed names in B.1.2:
collocating at the *left* Radau points (−1, 1/3) gives the reflection of Radau IIA's
function, which grows without bound for z → −∞. So the seed's "stable choice for stiff
ODEs" (1.3.3, 6) does not hold for this scheme.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ocptune.mpc import Discretization, OcpProblem, transcribe


def _one_interval(lam: float, h: float, n_nodes: int) -> tuple[np.ndarray, object]:
    """States ``(x_1, x_2, ..., x_end)`` of one LGR-LOC* interval from ``x_1 = 1``."""
    x = ca.SX.sym("x")
    u = ca.SX.sym("u")
    f = ca.Function("f", [x, u], [lam * x], ["x", "u"], ["xdot"])
    problem = OcpProblem(dynamics=f, Q=[0.0], R=[0.0], P=[0.0], u_min=0.0, u_max=0.0)
    disc = Discretization(
        method="lgr_loc_star", borders=(0.0, h), control_period=h, n_nodes=n_nodes
    )
    nlp = transcribe(problem, disc)
    eq = np.flatnonzero(nlp.equality)
    g = ca.Function("g", [nlp.x, nlp.p], [nlp.g[eq.tolist()]])
    jac = ca.Function("J", [nlp.x, nlp.p], [ca.jacobian(nlp.g[eq.tolist()], nlp.x)])
    p = nlp.parameters(np.array([1.0]), np.array([0.0]))
    free = [i for i in range(nlp.n_x) if i not in set(nlp.control_var.tolist())]
    A = np.asarray(jac(np.zeros(nlp.n_x), p))[:, free]
    b = -np.asarray(g(np.zeros(nlp.n_x), p)).ravel()
    assert A.shape[0] == A.shape[1]  # every state is determined by the constraints
    values = np.zeros(nlp.n_x)
    values[free] = np.linalg.solve(A, b)
    states = values[[int(v) for v in nlp.point_var if v >= 0]]
    return states, nlp


def R_from_nlp(z: float, n_nodes: int, h: float = 0.5) -> float:
    states, _ = _one_interval(z / h, h, n_nodes)
    return float(states[-1] / states[0])


@pytest.mark.parametrize("z", [-100.0, -10.0, -2.0, -0.3, 0.1, 1.0])
def test_stability_function_of_n2(z: float) -> None:
    expected = (1 + 2 * z / 3 + z**2 / 6) / (1 - z / 3)
    assert R_from_nlp(z, 2) == pytest.approx(expected, rel=1e-12)


def test_n2_is_not_a_stable() -> None:
    # |R| > 1 on the negative real axis beyond z ≈ −6: a stiff decay is amplified
    assert R_from_nlp(-10.0, 2) == pytest.approx(2.5384615384615, rel=1e-12)
    assert abs(R_from_nlp(-1e4, 2)) > 500
    # and it is the third-order approximation of e^z (2 N_l − 1 = 3, seed B.1.2)
    for z in (1e-1, 5e-2):
        err = abs(R_from_nlp(-z, 2) - np.exp(-z))
        assert err == pytest.approx(z**4 / 72, rel=0.1)  # leading term of R(z) − e^z


def test_n1_is_explicit_euler() -> None:
    for z in (-3.0, -0.5, 0.7):
        assert R_from_nlp(z, 1) == pytest.approx(1 + z, rel=1e-14)


def test_interior_node_of_n2_has_the_plus_sign_the_seed_drops() -> None:
    # seed B.1.2 solves B.4 as x11 = −(2h/9) f1 + (4/9) x2 + (5/9) x1; from the correct row
    # (−5/4, 9/4, −1) of D the sign of 2h/9 is +
    lam, h = -1.3, 0.4
    states, _ = _one_interval(lam, h, 2)
    x1, x11, x2 = states[:3]  # x_1, the interior node, x_end (x_final follows)
    f1 = lam * x1
    assert x11 == pytest.approx(2 * h / 9 * f1 + 4 / 9 * x2 + 5 / 9 * x1, rel=1e-12)
    assert x11 != pytest.approx(-2 * h / 9 * f1 + 4 / 9 * x2 + 5 / 9 * x1, rel=1e-3)
