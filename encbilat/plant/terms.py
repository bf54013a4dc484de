"""External torque terms that environments and operators contribute to a simulated joint.

Anything attached to a :class:`~encbilat.plant.SimulatedArm` joint implements
:class:`ExternalTorque`: once per :meth:`~encbilat.plant.SimulatedArm.advance` call it
returns a term that the integrator evaluates at every sub-step:

- :class:`SpringTerm` — a bilateral spring-damper toward a (held) target plus a feed-forward
  push, e.g. an operator's hand. It *applies* ``k (θ_t − θ) + c (ω_t − ω) + τ_ff``.
- :class:`WallTerm` — a unilateral spring-damper wall (a block or an end stop); it only
  pushes, never pulls.

Sign convention (DESIGN §2): τ_e is the *reaction* torque from outside in
``J θ̈ = K i − f − τ_e``; a push with +θ is a negative τ_e.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = ["ExternalTorque", "SpringTerm", "WallTerm"]


@dataclass(frozen=True, slots=True)
class SpringTerm:
    """Applied torque ``k (θ_t − θ) + c (ω_t − ω) + τ_ff`` (Nm), held over one advance."""

    k: float
    c: float
    theta_target: float
    omega_target: float = 0.0
    tau_ff: float = 0.0


@dataclass(frozen=True, slots=True)
class WallTerm:
    """Unilateral wall at ``theta_c``; ``direction`` +1 blocks motion above it, −1 below.

    Reaction ``max(0, k·pen + c·direction·ω)`` along −direction, pen = direction (θ − θ_c) > 0.
    """

    theta_c: float
    k: float
    c: float
    direction: int = 1


@runtime_checkable
class ExternalTorque(Protocol):
    """Something that pushes on a joint (environment, operator)."""

    def terms(self, t: float) -> SpringTerm | WallTerm | None:
        """The term to apply from plant time t over the next advance (None: nothing)."""
        ...
