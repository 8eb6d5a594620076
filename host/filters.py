# SPDX-License-Identifier: MIT
"""Smoothing filters with time as an argument: the 1€ (One Euro) filter.

Reference: G. Casiez, N. Roussel, D. Vogel, "1€ Filter: A Simple Speed-based Low-pass Filter for
Noisy Input in Interactive Systems", CHI 2012, doi 10.1145/2207676.2208639; the authors' code and
ground truth in repo ``casiez/OneEuroFilter`` (shared/data/oneeuro). Per scalar channel, with the
sample period Te taken from the timestamps (never from a clock read here):

    alpha(fc) = 1 / (1 + tau / Te),  tau = 1 / (2·pi·fc)
    dx_i   = (x_i − x̂_{i−1}) / Te                      (0 on the first sample)
    dx̂_i   = alpha(d_cutoff)·dx_i + (1 − alpha(d_cutoff))·dx̂_{i−1}
    fc_i   = min_cutoff + beta·|dx̂_i|
    x̂_i    = alpha(fc_i)·x_i + (1 − alpha(fc_i))·x̂_{i−1}   (the first sample passes through)

The derivative is taken against the previous *filtered* value, as in the paper's pseudo-code and
the authors' ground truth (against the previous raw value the output differs from their CSV by up
to 0.08). Parameters: min_cutoff (Hz, > 0): lower = less jitter when slow, more lag; beta (per unit
of the signal's speed): higher = less lag when fast; d_cutoff (Hz, > 0): the derivative's cutoff.

`OneEuroFilter` filters an array of any fixed shape channel by channel in one vectorised step (e.g.
N joint angles in radians), so one filter object serves a whole robot. Timestamps are integer
nanoseconds (the pose's ``t_capture_ns``); a sample whose timestamp does not advance past the
previous one is not a new sample: the previous output is returned and the state is unchanged (a
repeated frame must not be filtered twice, robot.md §7.3). Non-finite inputs are the caller's
business (the robot relay rejects them before filtering); a NaN would stay in the state of its
channel until `reset`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["OneEuroConfig", "OneEuroFilter", "alpha"]


def alpha(cutoff_hz: np.ndarray | float, te_s: float) -> np.ndarray | float:
    """The exponential smoothing factor of a first-order low-pass at `cutoff_hz` for period `te_s`."""
    tau_s = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau_s / te_s)


@dataclass(frozen=True)
class OneEuroConfig:
    """The 1€ filter's parameters (module docstring). Code defaults of the reference: 1.0, 0.0, 1.0."""

    min_cutoff: float = 1.0
    beta: float = 0.0
    d_cutoff: float = 1.0

    def __post_init__(self) -> None:
        for name in ("min_cutoff", "beta", "d_cutoff"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, not {v!r}")
        if not self.min_cutoff > 0:
            raise ValueError(f"min_cutoff must be > 0 Hz, not {self.min_cutoff!r}")
        if not self.d_cutoff > 0:
            raise ValueError(f"d_cutoff must be > 0 Hz, not {self.d_cutoff!r}")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0, not {self.beta!r}")


class OneEuroFilter:
    """The 1€ filter over an array of channels. ``y = f(x, t_ns)``: x of the filter's shape (any
    units; beta is per unit/s of x), t_ns the sample's timestamp in integer ns (monotonic). The
    config may be one `OneEuroConfig` or arrays of per-channel parameters of the filter's shape."""

    def __init__(self, shape: int | tuple[int, ...] = (), config: OneEuroConfig = OneEuroConfig(), *,
                 min_cutoff: np.ndarray | None = None, beta: np.ndarray | None = None) -> None:
        self.shape = (shape,) if isinstance(shape, int) else tuple(shape)
        self.config = config
        # Per-channel overrides, e.g. a stiffer filter on one joint; broadcast to the shape.
        self._min_cutoff = np.broadcast_to(np.asarray(config.min_cutoff if min_cutoff is None else min_cutoff,
                                                      dtype=np.float64), self.shape).copy()
        self._beta = np.broadcast_to(np.asarray(config.beta if beta is None else beta, dtype=np.float64),
                                     self.shape).copy()
        if not (np.isfinite(self._min_cutoff).all() and (self._min_cutoff > 0).all()):
            raise ValueError("min_cutoff must be > 0 Hz for every channel")
        if not (np.isfinite(self._beta).all() and (self._beta >= 0).all()):
            raise ValueError("beta must be >= 0 for every channel")
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next sample passes through unchanged."""
        self._x: np.ndarray | None = None      # x̂_{i−1}, the last output
        self._dx = np.zeros(self.shape)        # dx̂_{i−1}
        self._t_ns: int | None = None

    @property
    def last(self) -> np.ndarray | None:
        """The last output (a copy), None before the first sample."""
        return None if self._x is None else self._x.copy()

    def __call__(self, x: np.ndarray | float, t_ns: int) -> np.ndarray:
        """Filter one sample taken at `t_ns` (integer ns). Returns the filtered array (a new one)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != self.shape:
            raise ValueError(f"sample shape {x.shape} is not the filter's {self.shape}")
        t_ns = int(t_ns)
        if self._x is None or self._t_ns is None:
            self._x, self._t_ns = x.copy(), t_ns
            self._dx = np.zeros(self.shape)
            return x.copy()
        if t_ns <= self._t_ns:
            return self._x.copy()   # not a new sample (see the module docstring)
        te_s = (t_ns - self._t_ns) * 1e-9
        dx = (x - self._x) / te_s
        a_d = alpha(self.config.d_cutoff, te_s)
        self._dx = a_d * dx + (1.0 - a_d) * self._dx
        cutoff = self._min_cutoff + self._beta * np.abs(self._dx)
        a = alpha(cutoff, te_s)
        self._x = a * x + (1.0 - a) * self._x
        self._t_ns = t_ns
        return self._x.copy()
