"""Scalar recursive least squares for the controller's two parameter uncertainties.

The controller estimates dA = alpha_n - alpha and dP = pi_n - pi, one scalar each, from a
regression y = phi * delta. Both estimated parameters (alpha^ = alpha_n - dA^, pi^ = pi_n - dP^)
are later divided by, so the update is projected to keep them at or above a positive floor.

Plain floats only: this runs inside the real-time controller step.
"""

from __future__ import annotations

import math

__all__ = ["ScalarRLS"]


class ScalarRLS:
    """Exponentially weighted scalar RLS on an uncertainty ``delta`` of a nominal parameter.

    The estimated parameter is ``nominal - delta``. ``p0 == 0`` disables adaptation (the gain is
    then always zero and the estimate stays at ``delta0``). ``p_max`` caps the covariance, which
    otherwise grows as ``1/lam`` per step whenever the regressor vanishes (covariance wind-up).
    """

    __slots__ = ("nominal", "p0", "lam", "p_max", "floor", "delta0", "delta", "p", "updates", "projections")

    def __init__(
        self,
        nominal: float,
        *,
        p0: float,
        lam: float = 1.0,
        p_max: float = math.inf,
        floor: float,
        delta0: float = 0.0,
    ) -> None:
        if not nominal > 0.0:
            raise ValueError(f"nominal must be > 0, got {nominal!r}")
        if not p0 >= 0.0:
            raise ValueError(f"p0 must be >= 0, got {p0!r}")
        if not 0.0 < lam <= 1.0:
            raise ValueError(f"lam must be in (0, 1], got {lam!r}")
        if not p_max > 0.0:
            raise ValueError(f"p_max must be > 0, got {p_max!r}")
        if not 0.0 < floor < nominal:
            raise ValueError(f"floor must be in (0, nominal={nominal}), got {floor!r}")
        if not nominal - delta0 >= floor:
            raise ValueError(f"delta0={delta0!r} puts the estimate below the floor {floor!r}")
        self.nominal = float(nominal)
        self.p0 = float(p0)
        self.lam = float(lam)
        self.p_max = float(p_max)
        self.floor = float(floor)
        self.delta0 = float(delta0)
        self.delta = self.delta0
        self.p = min(self.p0, self.p_max)
        self.updates = 0
        self.projections = 0

    def reset(self) -> None:
        """Back to the initial estimate and covariance."""
        self.delta = self.delta0
        self.p = min(self.p0, self.p_max)
        self.updates = 0
        self.projections = 0

    @property
    def estimate(self) -> float:
        """The estimated parameter ``nominal - delta`` (always >= floor)."""
        return self.nominal - self.delta

    def update(self, phi: float, eps: float) -> float:
        """One step with regressor ``phi`` and innovation ``eps = y - phi * delta_prev``.

        Taking the innovation (rather than y) lets the caller write the controller's corrected
        equations (9)/(43) literally. Returns the new ``delta``.
        """
        p = self.p
        if p == 0.0:
            return self.delta
        lam = self.lam
        gain = p * phi / (lam + phi * phi * p)
        p = (p - gain * phi * p) / lam
        self.p = p if p < self.p_max else self.p_max
        delta = self.delta + gain * eps
        top = self.nominal - self.floor
        if delta > top:
            delta = top
            self.projections += 1
        self.delta = delta
        self.updates += 1
        return delta

    def update_y(self, phi: float, y: float) -> float:
        """Same as :meth:`update` with a measurement ``y = phi * delta + noise``."""
        return self.update(phi, y - phi * self.delta)
