"""A separately bounded, linear feed-forward path on the announced setpoint change.

Beside the network, ``Uf(k) = clip(W @ phi(k), -bound, bound)`` with
phi(k) = [dR(k), dR(k-1), ..., dR(k-taps+1)] (every loop's announced change
dR = R(k+1) - R(k), scaled by the setpoint span): a learned FIR filter from setpoint steps
to the outputs, so loop i's answer to a step of setpoint j is the sum of the taps W[i, j, m]
over the step's age m. It is learned by the same rule as the network (the credited error,
T - O, in place of dL/dO), as a least-mean-squares step W += eta * e phi^T.

Why a second path when the network already sees dR: the answer to a step must grow with
the step's size, and the network's tanh units (slope beta 10) answer a small step and a
large one almost alike; a linear path is proportional to the step by construction. Its bound is its own
(a fraction of the network's output bound), so the kick on an announced change is no longer
capped by what the network may add, and the network keeps its bound for the rest
(docs/neural/round5-servo.md).

Pure numpy on tiny arrays, preallocated; no clock, no I/O.
"""

from __future__ import annotations

import numpy as np


class FeedForward:
    """Linear FIR on the scaled announced setpoint changes of ``n_loops`` loops, ``taps`` samples long."""

    def __init__(self, n_loops: int, taps: int, bound: np.ndarray, inv_span: np.ndarray) -> None:
        if n_loops < 1 or taps < 1:
            raise ValueError("the feed-forward path needs at least one loop and one tap")
        self.n_loops, self.taps = n_loops, taps
        self.bound = np.asarray(bound, dtype=float).copy()
        self.inv_span = np.broadcast_to(np.asarray(inv_span, dtype=float), (n_loops,)).copy()
        if self.bound.shape != (n_loops,) or np.any(~(self.bound > 0)):
            raise ValueError(f"feed-forward bound needs {n_loops} values > 0")
        self.w = np.zeros((n_loops, taps * n_loops))  # starts silent: the controller is plain PI + network
        self.hist = np.zeros((taps, n_loops))  # row m = scaled dR(k-m)
        self.out = np.zeros(n_loops)
        self._dr = np.zeros(n_loops)
        self._step = np.zeros_like(self.w)
        self.zero = np.zeros(taps * n_loops)  # the tap vector between steps (shared, never written)
        self._age = taps  # samples since the last announced change: >= taps, every tap is zero

    @property
    def phi(self) -> np.ndarray:
        """The current tap vector (a view, valid until the next push)."""
        return self.hist.reshape(-1)

    @property
    def idle(self) -> bool:
        """No announced change within the taps: phi is zero, and so is Uf."""
        return self._age >= self.taps

    def push(self, r: np.ndarray, r_next: np.ndarray) -> np.ndarray:
        """Store sample k's announced change; returns the tap vector (a view, or ``zero``
        while idle: most samples, so they cost a subtraction and a test)."""
        np.subtract(r_next, r, out=self._dr)
        if self._dr.any():
            self._age = 0
        elif self._age >= self.taps:
            return self.zero  # the history is all zeros already
        else:
            self._age += 1
        self._dr *= self.inv_span
        self.hist[1:] = self.hist[:-1]
        self.hist[0] = self._dr
        return self.phi

    def forward(self, phi: np.ndarray) -> np.ndarray:
        """Uf for the tap vector phi, clipped to +/- bound (the returned array is reused)."""
        if phi is self.zero:
            self.out.fill(0.0)  # non-finite weights are found when the next step reaches them
            return self.out
        np.dot(self.w, phi, out=self.out)
        np.minimum(self.out, self.bound, out=self.out)
        np.maximum(self.out, -self.bound, out=self.out)
        return self.out

    def descend(self, eta: float, error: np.ndarray, phi: np.ndarray) -> None:
        """W += eta * error phi^T (the LMS step for the error T - O)."""
        if phi.any():  # else no announced change in the credited window: nothing to learn
            self.w += np.multiply.outer(eta * error, phi, out=self._step)

    def reset(self) -> None:
        """Forget the history (after a fault or a long OFF period)."""
        self.hist[:] = 0.0
        self._age = self.taps

    def weights_finite(self) -> bool:
        return bool(np.isfinite(self.w.sum()))
