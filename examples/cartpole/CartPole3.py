"""A cart-pole plant as an FMI 3.0 Co-Simulation FMU, exported by pythonfmu3.

``pythonfmu3 build -f CartPole3.py`` builds ``CartPole3.fmu``. The physics is written here
and nowhere else of ocptune: a cart of mass ``m_cart`` on a frictionless rail pushed by
``force``, a point mass ``m_pole`` at distance ``l`` on a frictionless hinge, ``phi`` the
pole's angle from upright. ``do_step`` integrates with classic RK4 at a step of at most
``h_max`` seconds. The FMU's names differ from the prediction model's on purpose (the
package maps them): outputs ``x, phi, x_dot, phi_dot``, input ``force``, the initial state
from the parameters ``x0, phi0, v0, w0``. A step that would end past ``fail_after`` seconds
fails with an error logged to the FMU's logger (for the tests of error messages).
"""

import math

from pythonfmu3 import Float64, Fmi3Causality, Fmi3Slave, Fmi3Status, Fmi3Variability

STATES = ("x", "phi", "x_dot", "phi_dot")
INITIAL = ("x0", "phi0", "v0", "w0")
PARAMETERS = {"m_cart": 1.0, "m_pole": 0.1, "l": 0.5, "g": 9.81, "h_max": 0.001, "fail_after": 1e9}


class CartPole3(Fmi3Slave):
    description = "cart-pole, force input, RK4 inside doStep"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.time = 0.0  # FMI 3.0 wants one independent variable
        self.register_variable(
            Float64(
                "time",
                causality=Fmi3Causality.independent,
                variability=Fmi3Variability.continuous,
            )
        )
        for name in STATES:
            setattr(self, name, 0.0)
            self.register_variable(Float64(name, causality=Fmi3Causality.output))
        self.force = 0.0
        self.register_variable(Float64("force", causality=Fmi3Causality.input))
        for name, value in [*zip(INITIAL, (0.0,) * 4, strict=True), *PARAMETERS.items()]:
            setattr(self, name, value)
            self.register_variable(
                Float64(
                    name, causality=Fmi3Causality.parameter, variability=Fmi3Variability.tunable
                )
            )

    def exit_initialization_mode(self):
        self.x, self.phi, self.x_dot, self.phi_dot = self.x0, self.phi0, self.v0, self.w0

    def _rhs(self, s, f):
        _, th, v, w = s
        sin, cos = math.sin(th), math.cos(th)
        m, l = self.m_pole, self.l
        a = (f + m * sin * (l * w * w - self.g * cos)) / (self.m_cart + m * sin * sin)
        return (v, w, a, (self.g * sin - a * cos) / l)

    def do_step(self, current_time, step_size):
        if current_time + step_size > self.fail_after:
            self.log(f"the cart left its rail at t={current_time:g} s", status=Fmi3Status.error)
            return False
        n = max(1, math.ceil(step_size / self.h_max - 1e-9))
        h = step_size / n
        s = (self.x, self.phi, self.x_dot, self.phi_dot)
        f = self.force
        for _ in range(n):
            k1 = self._rhs(s, f)
            k2 = self._rhs([a + h / 2 * b for a, b in zip(s, k1, strict=True)], f)
            k3 = self._rhs([a + h / 2 * b for a, b in zip(s, k2, strict=True)], f)
            k4 = self._rhs([a + h * b for a, b in zip(s, k3, strict=True)], f)
            s = tuple(
                a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4, strict=True)
            )
        self.x, self.phi, self.x_dot, self.phi_dot = s
        self.time = current_time + step_size
        return True
