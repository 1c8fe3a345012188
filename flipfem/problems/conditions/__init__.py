"""Initial conditions: one "problem generator" per scene, as in Athena++.

A scene's ``[initial]`` table names one registered condition with ``kind`` and gives its
parameters; each condition declares its parameters as :class:`~flipfem.options.Option` rows, so
they are validated, documented and overridable like every other scene key.

The registry and the shared machinery live in :mod:`~flipfem.problems.conditions.base`; each family
of conditions is one module that registers its members on import:

- :mod:`~flipfem.problems.conditions.hydro`: ``uniform``, ``uniform_flow``, ``confined_eddy``,
  ``contact``, ``shock_tube``;
- :mod:`~flipfem.problems.conditions.waves`: ``sound_wave``, ``alfven_wave``, ``fast_wave``,
  ``slow_wave``;
- :mod:`~flipfem.problems.conditions.instabilities`: ``rayleigh_taylor``, ``kelvin_helmholtz``,
  ``tearing``;
- :mod:`~flipfem.problems.conditions.magnetopause`: ``magnetopause`` (3D shear layer across a field
  along the vortex axis, drive falling off with latitude);
- :mod:`~flipfem.problems.conditions.fields`: ``field_loop``, ``orszag_tang``, ``field_sine``,
  ``field_helix``;
- :mod:`~flipfem.problems.conditions.rotation`: ``axial_field`` (the kinematic differential
  rotation).

Conditions from outside the package (:mod:`~flipfem.problems.conditions.user`,
docs/extending.md): a scene names a Python file's or module's condition,
``initial.kind = "blast.py:blast"``, and the plugins of the entry-point group
``flipfem.conditions`` are registered by name when this package is imported.

:func:`~flipfem.problems.conditions.seeding.seed` turns a condition's state into particles (masses,
velocities, internal energies, moments).
"""

from flipfem.problems.conditions import (  # noqa: F401
    fields,
    hydro,
    instabilities,
    magnetopause,
    rotation,
    user,
    waves,
)
from flipfem.problems.conditions.base import (
    INITIAL_CONDITIONS,
    ConditionError,
    Context,
    InitialCondition,
    State,
    check_box_state,
    context,
    get,
    inadmissible,
    position_noise,
    register,
    trial,
)
from flipfem.problems.conditions.fields import (
    LOOP_AXIS,
    LOOP_MAX_WINDING,
    loop_axis,
    loop_field_magnitude,
    loop_potential_magnitude,
)
from flipfem.problems.conditions.seeding import seed
from flipfem.problems.conditions.waves import LinearWave, linear_wave, wave_frame, wave_speeds

__all__ = [
    "INITIAL_CONDITIONS", "LOOP_AXIS", "LOOP_MAX_WINDING", "ConditionError", "Context",
    "InitialCondition", "LinearWave", "State", "check_box_state", "context", "get",
    "inadmissible", "linear_wave", "loop_axis", "loop_field_magnitude",
    "loop_potential_magnitude", "position_noise", "register", "seed", "trial", "wave_frame",
    "wave_speeds",
]

user.load_plugins()
