"""Three-layer feed-forward network with Lee & Park's activation and plain back-propagation.

    h   = a_h * tanh(beta * (W1 @ [x, 1]))        hidden layer
    Un  = alpha * tanh(beta * (W2 @ [h, 1]))      output layer, |Un| <= alpha

Lee & Park write every non-input neuron's activation as alpha*(e^{beta x} - e^{-beta x}) /
(e^{beta x} + e^{-beta x}) = alpha*tanh(beta x) (the transcription lost the Greek
letters but kept the gaps where they stood). alpha bounds the output to the actuator
constraint; beta is the slope. ``hidden_scale`` (a_h) is 1 by default: scaling the
hidden layer by alpha too would only rescale W2.

``learn(target)`` is one step of steepest descent on L = 0.5*sum(w_j*(T_j - O_j)^2)
for the *last* forward pass (the paper's eqs. 1-3: delta_out = (T-O) F'(net_out),
delta_hidden = (W2^T delta_out) F'(net_hidden), dW = eta * delta (x) input), so the
caller does forward at k-1, then learn with T(k) at k. ``gradient`` returns dL/dW
without changing anything, for the gradient check and for clipping.

Pure numpy on tiny arrays: all work buffers are preallocated, and the hot path uses
``out=`` arguments so one controller step allocates next to nothing.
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
        hidden_scale: float = 1.0,
        init_scale: float = 0.01,
        init_hidden_scale: float | None = None,
        seed: int = 0,
    ) -> None:
        if min(n_in, n_hidden, n_out) < 1:
            raise ValueError("every layer needs at least one neuron")
        self.n_in, self.n_hidden, self.n_out = n_in, n_hidden, n_out
        self.alpha = np.broadcast_to(np.asarray(alpha, dtype=float), (n_out,)).copy()
        self.beta = float(beta)
        self.hidden_scale = float(hidden_scale)
        rng = np.random.default_rng(seed)
        s1 = init_scale if init_hidden_scale is None else init_hidden_scale
        self.w1 = rng.uniform(-s1, s1, size=(n_hidden, n_in + 1))
        self.w2 = rng.uniform(-init_scale, init_scale, size=(n_out, n_hidden + 1))
        # preallocated work buffers
        self.xb = np.ones(n_in + 1)  # [x, 1] of the last forward pass
        self.th = np.zeros(n_hidden)  # tanh(beta*net_hidden)
        self.hb = np.ones(n_hidden + 1)  # [h, 1]
        self.to = np.zeros(n_out)  # tanh(beta*net_out)
        self.out = np.zeros(n_out)  # alpha * to
        self._dh = np.zeros(n_hidden)
        self._fh = np.zeros(n_hidden)
        self._do = np.zeros(n_out)
        self._g1 = np.zeros_like(self.w1)
        self._g2 = np.zeros_like(self.w2)
        self._tmp_o = np.zeros(n_out)
        self._make_views()

    _VIEWS = ("_ab", "_w2h", "_th_in", "_dh_col", "_do_col")

    def _make_views(self) -> None:
        """Views made once (a slice or [:, None] per call costs as much as the arithmetic).
        They must share memory with their base, so copies rebuild them (``__setstate__``)."""
        self._ab = self.alpha * self.beta  # F'(net_out) / (1 - tanh^2)
        self._w2h = self.w2[:, :-1]  # output weights without the bias, for back-propagation
        self._th_in = self.hb[:-1]  # hidden outputs inside [h, 1]
        self._dh_col = self._dh[:, None]
        self._do_col = self._do[:, None]

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_views()

    # -- inference ---------------------------------------------------------------------
    def forward(self, x: np.ndarray) -> np.ndarray:
        """Output for input x (length n_in); the returned array is reused by the next call."""
        self.xb[:-1] = x
        np.dot(self.w1, self.xb, out=self.th)
        self.th *= self.beta
        np.tanh(self.th, out=self.th)
        np.multiply(self.th, self.hidden_scale, out=self._th_in)
        np.dot(self.w2, self.hb, out=self.to)
        self.to *= self.beta
        np.tanh(self.to, out=self.to)
        np.multiply(self.to, self.alpha, out=self.out)
        return self.out

    # -- learning ----------------------------------------------------------------------
    def deltas(self, error: np.ndarray, weight: np.ndarray | float = 1.0, *, hidden_scaled: bool = True) -> None:
        """Back-propagate the output error (T - O) of the last forward pass into _do, _dh.

        F'(net) = alpha*beta*(1 - tanh^2) at the output, a_h*beta*(1 - tanh^2) hidden.
        """
        do = self._do
        np.multiply(self.to, self.to, out=do)
        np.subtract(1.0, do, out=do)
        do *= self._ab
        do *= error
        if not (isinstance(weight, float) and weight == 1.0):
            do *= weight
        dh = self._dh
        np.dot(do, self._w2h, out=dh)
        fh = self._fh
        np.multiply(self.th, self.th, out=fh)
        np.subtract(1.0, fh, out=fh)
        dh *= fh
        if hidden_scaled:  # else the caller folds a_h*beta into its own scaling
            dh *= self.hidden_scale * self.beta

    def sensitivity(self) -> np.ndarray:
        """||dO_j/dW||^2 per output j at the last forward pass (W1 and W2 together).

        Used by the normalised learning rule (NLMS generalised to the network): a step
        eta * e_j / ||dO_j/dW||^2 moves output j by about eta * e_j, whatever the scale
        of the inputs and of the error, so eta < 1 can never overshoot the target.
        """
        fo = self.alpha * self.beta * (1.0 - self.to * self.to)
        fh = self.hidden_scale * self.beta * (1.0 - self.th * self.th)
        back = self.w2[:, :-1] * fh  # dO_j/dh_net before F'_o
        return fo * fo * (np.dot(self.hb, self.hb) + (back * back).sum(axis=1) * np.dot(self.xb, self.xb))

    def gradient(self, error: np.ndarray, weight: np.ndarray | float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """dL/dW1, dL/dW2 of L = 0.5*sum(weight*(T-O)^2) at the last forward pass (copies)."""
        self.deltas(np.asarray(error, dtype=float), weight)
        return -np.outer(self._dh, self.xb), -np.outer(self._do, self.hb)

    def descend(
        self, eta: float, error: np.ndarray, weight: np.ndarray | float = 1.0, clip: float | None = None
    ) -> float:
        """W <- W - eta*dL/dW (the paper's update), optionally with the gradient norm
        clipped to ``clip``. Returns the gradient norm before clipping."""
        self.deltas(error, weight, hidden_scaled=False)  # a_h*beta is folded into the step below
        g1, g2 = self._g1, self._g2
        d = self._dh
        o = self._do
        hsb = self.hidden_scale * self.beta
        # ||dh (x) xb||^2 = ||dh||^2 ||xb||^2: no pass over the outer products needed
        norm = math.sqrt(hsb * hsb * float(d @ d) * float(self.xb @ self.xb) + float(o @ o) * float(self.hb @ self.hb))
        step = eta
        if clip is not None and norm > clip:
            step = eta * clip / norm
        # scale the short delta vectors, not the outer products
        d *= step * hsb
        o *= step
        np.multiply(self._dh_col, self.xb, out=g1)
        np.multiply(self._do_col, self.hb, out=g2)
        self.w1 += g1
        self.w2 += g2
        return norm

    def descend_rows(
        self,
        eta: float,
        x_rows: np.ndarray,
        errors: np.ndarray,
        weight: np.ndarray | float = 1.0,
        clip: float | None = None,
    ) -> float:
        """One step on the summed gradient of several (input, error) pairs at today's weights.

        Row j of ``x_rows`` is an input vector [x, 1] (bias last), row j of ``errors`` its
        output error T - O; used when each loop's error is credited to inputs of a
        different age (per-loop learning delay: errors masked to one loop per row). One
        batched pass costs less than one ``forward`` + ``descend`` per row. The gradient
        norm (returned, before clipping) is that of the summed step.
        """
        th = np.tanh(self.beta * (x_rows @ self.w1.T))
        hb = np.empty((th.shape[0], self.n_hidden + 1))
        np.multiply(th, self.hidden_scale, out=hb[:, :-1])
        hb[:, -1] = 1.0
        to = np.tanh(self.beta * (hb @ self.w2.T))
        do = (1.0 - to * to) * self._ab * errors
        if not (isinstance(weight, float) and weight == 1.0):
            do *= weight
        dh = (do @ self._w2h) * (1.0 - th * th)
        g1 = dh.T @ x_rows
        g1 *= self.hidden_scale * self.beta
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
        """max |w| over both layers; NaN or inf when a weight is not finite."""
        return max(float(np.abs(self.w1).max()), float(np.abs(self.w2).max()))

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
