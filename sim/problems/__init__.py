"""Problem packages: a user's own MPC problem as a directory (or ``.zip``) with ``ocptune.toml``.

::

    pkg = load_package("cartpole/")           # checked: model, OCP, terminal ingredients
    scenario = pkg.scenario()                  # a sim.scenario.Scenario; the plant is lazy
    name = install_archive(archive("cartpole/"))   # "package:<sha256>", in cache_dir()
    get_scenario(name)                         # (ocptune.sim.scenarios) in any process

Every name a scenario is given by (``--scenario``, a study's scenarios) may be a package
path or ``package:<sha256>`` (:mod:`ocptune.sim.scenarios`). :func:`validate_static` checks
a package without loading native code or running its Python (safe in an API process);
:func:`load_package` checks everything else (it loads the model and designs the terminal
ingredients). Each error is a :class:`~ocptune.sim.errors.PackageError` whose message starts
with the file and the field, e.g. ``cartpole/ocptune.toml: [plant.outputs] theta: the FMU has
no variable 'theta' (its outputs: x, phi, x_dot, phi_dot)``.

``ocptune.toml``, schema 1
--------------------------
Vectors over states or inputs are written as a list in the model's order, one number for
all, or a table by name (``{x = 2.0}``; names left out of a bound are unbounded, of a
diagonal weight weigh 0). Weights are a diagonal (list or table), a full matrix (list of
lists, symmetric) or one number times the identity. Files are paths inside the package.
Unknown keys are refused with the valid ones listed (a typo never passes silently).

.. code-block:: toml

    schema = 1                           # optional
    name = "cartpole"                    # optional: default the directory's name (a package
                                         #   unpacked in the cache: package-<sha12>)
    description = "..."                  # optional

    [model]                              # required
    function = "dynamics.casadi"         # casadi.Function.save file (x, u) -> xdot, OR
    # factory = "cartpole_model:make"    # module:function in the package -> casadi.Function
    states = ["x", "theta", "v", "omega"]
    inputs = ["F"]
    state_units = ["m", "rad", "m/s", "rad/s"]   # optional
    input_units = ["N"]                          # optional

    [ocp]                                # required
    Q = [1.0, 10.0, 0.1, 0.1]            # positive semi-definite
    R = [0.01]                           # positive definite
    u_min = [-10.0]                      # optional, default unbounded (+-inf allowed)
    u_max = [10.0]
    x_min = {x = -2.0}                   # optional, on every predicted state node
    x_max = {x = 2.0}
    # path = "path.casadi"               # saved (x, u) -> g (ng,), with
    # path_min = [...] / path_max = [...]  # bounds on g (a number or ng numbers; +-inf ok)
    # path_nodes = "all"                 # or k: imposed on k points spread over the horizon
    terminal = "lqr"                     # default: P and alpha from the LQR at (x_ref, u_ref),
                                         #   which must be an equilibrium (f ~ 0); or "none"
    # [ocp.terminal]                     # or given: P (weights) and alpha (optional)
    # terminal_penalty = 1e4             # optional: soft terminal region, exact penalty

    [plant]                              # optional: default kind = "model"
    kind = "fmu"                         # default "fmu" when `fmu` is given; "model": RK4
    fmu = "cartpole.fmu"                 # FMI 2.0 or 3.0 Co-Simulation
    inputs = {F = "force"}               # every model input -> an FMU input (real)
    outputs = {x = "x", theta = "phi", v = "x_dot", omega = "phi_dot"}  # every state -> an
                                         #   FMU output (or local) read as measured
    initial_state = {x = "x0", theta = "phi0", v = "v0", omega = "w0"}   # optional: FMU
                                         #   parameters/start values set to x0 on each reset;
                                         #   after initialisation the outputs must equal x0
    start = {}                           # optional: FMU start values
    parameters = {m_pole = 0.1}          # optional: FMU parameters
    substeps = 1                         # doStep calls per control period (kind = "model":
                                         #   RK4 steps per control period, default 10)

    [scenario]                           # required
    control_period = 0.05                # [s]
    duration = 5.0                       # [s] per run
    baseline_intervals = 10              # baseline grid: MS Euler, this many control periods
    reference = [0.0, 0.0, 0.0, 0.0]     # constant (default zeros), OR "reference.csv": a
                                         #   header "t,<every state>", t strictly increasing,
                                         #   linear in t, held beyond the ends
    reference_input = [0.0]              # u at the reference (LQR design), default 0
    initial_states = [[0.3, 0.2, 0, 0], [-0.3, -0.2, 0, 0]]   # one run each (or tables)

    [search]                             # optional: the package's own search-space bounds
    length_bounds = [0.05, 1.0]          # [s] per interval
    horizon_bounds = [0.25, 3.0]         # [s]

The scenario (:meth:`ProblemPackage.scenario`) takes the options ``plant`` (``"fmu"`` or
``"rk4"``, the prediction model integrated by RK4; only ``"rk4"`` for ``kind = "model"``),
``duration`` and ``plant_parameters`` (FMU parameters on top of ``[plant] parameters``). Its
signal ``tracking_error`` is ``sqrt(eᵀQe)``; its plant checks are ``state_bound_violation``
(with state bounds) and ``path_violation`` (with a path function), measured on the plant.
"""

from ocptune.sim.errors import PackageError
from ocptune.sim.problems._archive import (
    MAX_ARCHIVE_BYTES,
    MAX_FILES,
    MAX_UNPACKED_BYTES,
    TOML_NAME,
    archive,
    cache_dir,
    checksum,
    install_archive,
    installed,
    package_fmu_info,
)
from ocptune.sim.problems._package import (
    PLANT_CHOICES,
    ProblemPackage,
    load_package,
    validate_static,
)
from ocptune.sim.problems._schema import SCHEMA_VERSION, PackageSpec

__all__ = [
    "MAX_ARCHIVE_BYTES",
    "MAX_FILES",
    "MAX_UNPACKED_BYTES",
    "PLANT_CHOICES",
    "SCHEMA_VERSION",
    "TOML_NAME",
    "PackageError",
    "PackageSpec",
    "ProblemPackage",
    "archive",
    "cache_dir",
    "checksum",
    "install_archive",
    "installed",
    "load_package",
    "package_fmu_info",
    "validate_static",
]
