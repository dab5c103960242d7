"""The servicer plant as an FMI 2.0 FMU: C source and variable table here, driven by fmpy.

The public surface::

    path = build_servicer_fmu()                 # compiled once, cached by content hash
    with FmuPlant(path, parameters={"orbital": False}) as plant:
        plant.reset(x0)
        x = plant.step(u, dt)                   # measured state (13,)
        u_applied = plant.applied_input()       # saturated, lagged actuators (6,)

:data:`VARIABLES` is the one table both ``modelDescription.xml`` and the C header with the
value references are generated from.
"""

from ocptune.sim.fmu.build import (
    ServicerSources,
    build_servicer_fmu,
    default_cache_dir,
    export_servicer_fmu,
    servicer_sources,
)
from ocptune.sim.fmu.plant import FmuPlant
from ocptune.sim.fmu.variables import (
    MODEL_IDENTIFIER,
    VARIABLES,
    Variable,
    header_text,
    model_description_xml,
    variable,
)

__all__ = [
    "MODEL_IDENTIFIER",
    "VARIABLES",
    "FmuPlant",
    "ServicerSources",
    "Variable",
    "build_servicer_fmu",
    "default_cache_dir",
    "export_servicer_fmu",
    "header_text",
    "model_description_xml",
    "servicer_sources",
    "variable",
]
