"""Three-layer feed-forward network with Lee & Park's activation and plain back-propagation.

    h   = tanh(beta * (W1 @ [x, 1]))              hidden layer
    Un  = alpha * tanh(beta * (W2 @ [h, 1]))      output layer, |Un| <= alpha

Lee & Park write every non-input neuron's activation as alpha*(e^{beta x} - e^{-beta x}) /
(e^{beta x} + e^{-beta x}) = alpha*tanh(beta x) (the transcription lost the Greek
letters but kept the gaps where they stood). alpha bounds the output to the actuator
constraint; beta is the slope. The hidden layer is not scaled by alpha: that would only
rescale W2.

``descend(eta, T - O)`` is one step of steepest descent on L = 0.5*sum((T_j - O_j)^2)
for the *last* forward pass (the paper's eqs. 1-3: delta_out = (T-O) F'(net_out),
delta_hidden = (W2^T delta_out) F'(net_hidden), dW = eta * delta (x) input), so the
caller does forward at k-1, then learn with T(k) at k. ``gradient`` returns dL/dW
without changing anything, for the gradient check and for clipping.

Pure numpy on tiny arrays; the forward pass and the step write into buffers made once.
"""

from __future__ import annotations

import math

import numpy as np


class Network:
    """n_in -> n_hidden (tanh) -> n_out (alpha * tanh), biases folded into the weights."""

    def __init__(
        self,
        n_in: int,
        n_hidden: int,
        n_out: int,
        *,
        alpha: np.ndarray | float,
        beta: float,
        init_scale: float = 0.01,
        init_hidden_scale: float | None = None,
        seed: int = 0,
    ) -> None:
        if min(n_in, n_hidden, n_out) < 1:
            raise ValueError("every layer needs at least one neuron")
        self.n_in, self.n_hidden, self.n_out = n_in, n_hidden, n_out
        self.alpha = np.broadcast_to(np.asarray(alpha, dtype=float), (n_out,)).copy()
        self.beta = float(beta)
        rng = np.random.default_rng(seed)
        s1 = init_scale if init_hidden_scale is None else init_hidden_scale
        self.w1 = rng.uniform(-s1, s1, size=(n_hidden, n_in + 1))
        self.w2 = rng.uniform(-init_scale, init_scale, size=(n_out, n_hidden + 1))
        # the last forward pass, kept for the learning step that follows it
        self.xb = np.ones(n_in + 1)  # [x, 1]
        self.hb = np.ones(n_hidden + 1)  # [h, 1], h = tanh(beta * net_hidden)
        self.to = np.zeros(n_out)  # tanh(beta * net_out)
        self.out = np.zeros(n_out)  # alpha * to
        self._g1 = np.zeros_like(self.w1)
        self._g2 = np.zeros_like(self.w2)

    # -- inference ---------------------------------------------------------------------
    def forward(self, x: np.ndarray) -> np.ndarray:
        """Output for input x (length n_in); the returned array is reused by the next call."""
        self.xb[:-1] = x
        self.hb[:-1] = np.tanh(self.beta * (self.w1 @ self.xb))
        np.tanh(self.beta * (self.w2 @ self.hb), out=self.to)
        np.multiply(self.to, self.alpha, out=self.out)
        return self.out

    # -- learning ----------------------------------------------------------------------
    def _deltas(self, error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back-propagated deltas of the output error (T - O) at the last forward pass:
        output (T - O) F'(net_out), F' = alpha*beta*(1 - tanh^2), and hidden
        (W2^T delta_out) (1 - tanh^2), *without* the hidden layer's slope beta."""
        h = self.hb[:-1]
        do = (1.0 - self.to * self.to) * (self.alpha * self.beta) * error
        dh = (do @ self.w2[:, :-1]) * (1.0 - h * h)
        return do, dh

    def gradient(self, error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """dL/dW1, dL/dW2 of L = 0.5*sum((T-O)^2) at the last forward pass."""
        do, dh = self._deltas(np.asarray(error, dtype=float))
        return -np.outer(dh * self.beta, self.xb), -np.outer(do, self.hb)

    def descend(self, eta: float, error: np.ndarray, clip: float | None = None) -> float:
        """W <- W - eta*dL/dW (the paper's update), optionally with the gradient norm
        clipped to ``clip``. Returns the gradient norm before clipping."""
        do, dh = self._deltas(error)
        b = self.beta
        # ||dh (x) xb||^2 = ||dh||^2 ||xb||^2: the norm needs no pass over the outer products
        norm = math.sqrt(b * b * float(dh @ dh) * float(self.xb @ self.xb) + float(do @ do) * float(self.hb @ self.hb))
        step = eta
        if clip is not None and norm > clip:
            step = eta * clip / norm
        # scale the short delta vectors, not the outer products
        dh *= step * b
        do *= step
        self.w1 += np.multiply(dh[:, None], self.xb, out=self._g1)  # the outer products
        self.w2 += np.multiply(do[:, None], self.hb, out=self._g2)
        return norm

    def descend_rows(self, eta: float, x_rows: np.ndarray, errors: np.ndarray, clip: float | None = None) -> float:
        """One step on the summed gradient of several (input, error) pairs at today's weights.

        Row j of ``x_rows`` is an input vector [x, 1] (bias last), row j of ``errors`` its
        output error T - O; used when each loop's error is credited to inputs of a
        different age (per-loop learning delay: errors masked to one loop per row). One
        batched pass costs less than one ``forward`` + ``descend`` per row. The gradient
        norm (returned, before clipping) is that of the summed step.
        """
        th = np.tanh(self.beta * (x_rows @ self.w1.T))
        hb = np.ones((th.shape[0], self.n_hidden + 1))
        hb[:, :-1] = th
        to = np.tanh(self.beta * (hb @ self.w2.T))
        do = (1.0 - to * to) * (self.alpha * self.beta) * errors
        dh = (do @ self.w2[:, :-1]) * (1.0 - th * th)
        g1 = dh.T @ x_rows
        g1 *= self.beta
        g2 = do.T @ hb
        norm = math.sqrt(float(np.vdot(g1, g1)) + float(np.vdot(g2, g2)))
        step = eta
        if clip is not None and norm > clip:
            step = eta * clip / norm
        g1 *= step
        g2 *= step
        self.w1 += g1
        self.w2 += g2
        return norm

    # -- state -------------------------------------------------------------------------
    def largest_weight(self) -> float:
        """max |w| over both layers; NaN when a weight in either layer is NaN."""
        return float(np.max([np.abs(self.w1).max(), np.abs(self.w2).max()]))

    def weights_finite(self) -> bool:
        # one sum per matrix: any NaN or inf makes the sum non-finite (inf - inf is NaN)
        return math.isfinite(float(self.w1.sum())) and math.isfinite(float(self.w2.sum()))

    def get_weights(self) -> tuple[np.ndarray, np.ndarray]:
        return self.w1.copy(), self.w2.copy()

    def set_weights(self, w1: np.ndarray, w2: np.ndarray) -> None:
        if w1.shape != self.w1.shape or w2.shape != self.w2.shape:
            raise ValueError(f"weight shapes {w1.shape}, {w2.shape} do not match {self.w1.shape}, {self.w2.shape}")
        self.w1[...] = w1
        self.w2[...] = w2
