"""Exceptions raised by the constitutive models."""

from __future__ import annotations

__all__ = ["NoSteadyFlowError"]


class NoSteadyFlowError(ValueError):
    """The requested friction (inclination) admits no steady flow.

    Raised by ``inertial_number(mu)`` when ``mu`` is at or above the maximum friction
    ``friction_bounds[1]`` of the model: the flow accelerates without bound. It is a
    ``ValueError`` so that the ``chute`` command line reports it as one clear line.
    """
