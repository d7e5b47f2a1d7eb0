"""Signal filters of the paper's pipeline (§IV-D): second-order Butterworth low-pass and a deadband.

Both are pure functions over an explicit state so the environment (and the deployment runtime,
with numpy arrays) can carry them step by step. The Butterworth coefficients come from
``scipy.signal.butter``; the step is the direct-form-II-transposed recursion of
``scipy.signal.lfilter``, so the two agree sample for sample.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bruce_rl.env.observation import array_module


@dataclasses.dataclass(frozen=True)
class Butterworth:
    """Second-order low-pass at ``cutoff_hz`` for a signal sampled at ``rate_hz``."""

    b: tuple[float, float, float]
    a: tuple[float, float, float]

    @classmethod
    def design(cls, cutoff_hz: float | None, rate_hz: float, order: int = 2) -> "Butterworth":
        """``scipy.signal.butter`` coefficients; ``cutoff_hz=None`` gives the identity (filter off)."""
        if cutoff_hz is None:
            return cls((1.0, 0.0, 0.0), (1.0, 0.0, 0.0))
        if not 0.0 < cutoff_hz < 0.5 * rate_hz:
            raise ValueError(f"Butterworth cutoff must be in (0, {0.5 * rate_hz}) Hz (below Nyquist), got {cutoff_hz}")
        if order != 2:
            raise ValueError(f"only the paper's second-order filter is implemented, got order {order}")
        from scipy import signal

        b, a = signal.butter(order, cutoff_hz, btype="low", fs=rate_hz)
        return cls(tuple(float(x) for x in b), tuple(float(x) for x in a))

    def init(self, x0, xp=None):
        """Filter state ``[2, ...]`` at rest on the constant input ``x0`` (no start-up transient).

        ``xp``: the array module (default ``jax.numpy``; ``numpy`` in the deployment runtime)."""
        xp = array_module(xp)
        # The recursion at rest on x = 1 with unit DC gain (y = 1): z2 = b2 - a2, z1 = b1 - a1 + z2
        # (scipy.signal.lfilter_zi's values, by hand so the runtime needs no scipy).
        _, b1, b2 = self.b
        _, a1, a2 = self.a
        z2 = b2 - a2
        z1 = b1 - a1 + z2
        zi = np.array([z1, z2])
        x0 = xp.asarray(x0)
        return xp.stack([zi[0] * x0, zi[1] * x0])

    def step(self, state, x, xp=None):
        """One sample: ``(state, x) -> (state', y)`` (scipy.signal.lfilter's recursion, a[0] = 1)."""
        xp = array_module(xp)
        b0, b1, b2 = self.b
        _, a1, a2 = self.a
        y = b0 * x + state[0]
        z1 = b1 * x - a1 * y + state[1]
        z2 = b2 * x - a2 * y
        return xp.stack([z1, z2]), y


def deadband(previous, x, width: float, xp=None):
    """Play operator: the output follows the input only once it moves more than ``width`` away.

    ``y_t = y_{t-1}`` while ``|x_t - y_{t-1}| <= width``, else ``x_t - sign(x_t - y_{t-1}) width``:
    small jitter is suppressed without the jumps of a plain threshold. ``width = 0`` is identity.
    """
    xp = array_module(xp)
    d = x - previous
    return xp.where(xp.abs(d) <= width, previous, x - xp.sign(d) * width)
