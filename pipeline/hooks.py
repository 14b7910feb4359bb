"""Physics hooks: named points where a caller (``diagnosis.effects``) changes one patient's mechanics.

``pipeline.mechanics`` calls the four methods of every hook in order, at fixed points of each load case:

- ``ligament_laws(laws)``: once per patient, the ligament force-length laws (``musclemodel.passive``) before
  any case is posed;
- ``required_loads(pm, case, posture, required)``: the joint loads the tissues must carry
  (``musclemodel.dynamics.RequiredLoads``, standing world frame and joint frames), after inverse dynamics;
- ``disc_moments(moments)``: the disc restoring moments per joint (N m, components flexion, lateral, axial of
  ``musclemodel.types``) at the case's joint angles;
- ``muscle_force_floor_n(pm, case, posture)``: a force per muscle (N, model order) imposed before the
  optimiser balances the rest, or ``None`` for no floor. The floors of all hooks add up.

``NoChange`` implements every method as the identity; a hook subclasses it and overrides what it changes.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray


@runtime_checkable
class MechanicsHook(Protocol):
    """What ``pipeline.mechanics`` calls on each hook (see the module docstring for where)."""

    def ligament_laws(self, laws: tuple) -> tuple: ...

    def required_loads(self, pm, case, posture, required): ...

    def disc_moments(self, moments: dict[str, NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]: ...

    def muscle_force_floor_n(self, pm, case, posture) -> NDArray[np.float64] | None: ...


class NoChange:
    """A hook that changes nothing: every method returns its input (and no force floor)."""

    def ligament_laws(self, laws: tuple) -> tuple:
        return laws

    def required_loads(self, pm, case, posture, required):
        return required

    def disc_moments(self, moments: dict[str, NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]:
        return moments

    def muscle_force_floor_n(self, pm, case, posture) -> NDArray[np.float64] | None:
        return None


def checked_hooks(hooks) -> tuple[MechanicsHook, ...]:
    """``hooks`` as a tuple, each one checked to implement ``MechanicsHook`` (TypeError naming the first that
    does not: subclass ``NoChange`` and override what the hook changes)."""
    out = tuple(hooks)
    for hook in out:
        if not isinstance(hook, MechanicsHook):
            missing = [m for m in ("ligament_laws", "required_loads", "disc_moments", "muscle_force_floor_n")
                       if not callable(getattr(hook, m, None))]
            raise TypeError(f"{type(hook).__name__} is not a pipeline.hooks.MechanicsHook (missing "
                            f"{', '.join(missing)}): subclass pipeline.hooks.NoChange")
    return out
