"""Network and learning rule: back-propagation equals the finite-difference gradient."""

from __future__ import annotations

import numpy as np
import pytest

from edge.controller import NeuralInputs
from edge.neural.augment import NeuralController
from edge.neural.bpp import BPP
from edge.neural.config import NeuralConfig
from edge.neural.network import Network


def _loss(net: Network, x: np.ndarray, target: np.ndarray) -> float:
    out = net.forward(x)
    return 0.5 * float(np.sum((target - out) ** 2))


def _numeric_gradient(
    net: Network, x: np.ndarray, target: np.ndarray, h: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    grads = []
    for w in (net.w1, net.w2):
        g = np.zeros_like(w)
        for idx in np.ndindex(w.shape):
            keep = w[idx]
            w[idx] = keep + h
            up = _loss(net, x, target)
            w[idx] = keep - h
            down = _loss(net, x, target)
            w[idx] = keep
            g[idx] = (up - down) / (2 * h)
        grads.append(g)
    return grads[0], grads[1]


@pytest.mark.parametrize("beta", [1.0, 10.0])
def test_backprop_equals_finite_difference_gradient(beta: float) -> None:
    rng = np.random.default_rng(3)
    net = Network(27, 10, 2, alpha=np.array([0.2, 0.3]), beta=beta, init_scale=0.3 / beta, seed=5)
    x = rng.normal(size=27) * 0.5
    target = np.array([0.05, -0.12])
    out = net.forward(x).copy()
    g1, g2 = net.gradient(target - out)
    n1, n2 = _numeric_gradient(net, x, target)
    scale = max(np.abs(n1).max(), np.abs(n2).max())
    assert scale > 1e-3  # the check is not vacuous
    assert np.abs(g1 - n1).max() < 1e-6
    assert np.abs(g2 - n2).max() < 1e-6


def test_augment_update_is_eta_times_target_signal_gradient() -> None:
    """One learning step of the augment moves the weights by -eta * dL/dW with
    L = 0.5 * sum((T(k) - O(k-1))^2), T(k) = Un(k-1) + Up(k-1) + Ud(k-1) (literal scheme)."""
    cfg = NeuralConfig.preset_config("lee-park-2000", beta=1.0, eta=0.3, init_scale=0.2)
    aug = NeuralController(cfg, 2, 1, 180.0)
    rng = np.random.default_rng(0)

    def inputs(un_prev: np.ndarray) -> NeuralInputs:
        return NeuralInputs(
            y=rng.normal(size=2),
            r=rng.normal(size=2),
            r_next=rng.normal(size=2),
            d=rng.normal(size=1),
            u_prev=rng.normal(size=2) * 0.2,
            up_prev=np.array([0.07, -0.02]),
            ud_prev=np.array([0.01, 0.003]),
            un_prev=un_prev,
            inputs_good=True,
            all_auto=True,
        )

    un0 = aug.step(inputs(np.zeros(2)))
    assert un0 is not None
    x_prev = aug.bpp.x.copy()
    w1, w2 = aug.net.get_weights()
    second = inputs(un0)
    target = second.un_prev + second.up_prev + second.ud_prev
    # finite-difference gradient of the target-signal loss at the k-1 inputs, old weights
    probe = Network(aug.bpp.n_inputs, cfg.hidden, 2, alpha=cfg.alpha, beta=cfg.beta)
    probe.set_weights(w1, w2)
    n1, n2 = _numeric_gradient(probe, x_prev, target)
    aug.step(second)
    eta = aug.eta_sample
    assert eta == pytest.approx(0.3)  # eta per 3-minute period at a 3-minute sample
    assert np.abs((aug.net.w1 - w1) - (-eta * n1)).max() < 1e-6
    assert np.abs((aug.net.w2 - w2) - (-eta * n2)).max() < 1e-6
    assert np.abs(aug.net.w2 - w2).max() > 1e-3


def test_eta_is_per_period_so_one_minute_learns_a_third_per_sample() -> None:
    cfg = NeuralConfig.preset_config("lee-park-2000")
    assert NeuralController(cfg, 2, 1, 60.0).eta_sample == pytest.approx(0.4 / 3)
    assert NeuralController(cfg, 2, 1, 180.0).eta_sample == pytest.approx(0.4)


@pytest.mark.parametrize("layer", ["w1", "w2"])
def test_largest_weight_sees_a_nan_in_either_layer(layer: str) -> None:
    net = Network(4, 3, 2, alpha=0.2, beta=10.0, init_scale=0.05, seed=1)
    assert 0 < net.largest_weight() <= 0.05
    getattr(net, layer)[1, 2] = np.nan
    assert np.isnan(net.largest_weight())
    assert not net.weights_finite()


def test_bpp_holds_lagged_scaled_signals_in_paper_order() -> None:
    bpp = BPP(2, 1, lags=3, center={"y": np.array([1.0, 0.0])}, span={"u": np.array([0.5, 0.5])})
    assert bpp.n_inputs == 27
    for k in range(4):
        x = bpp.push(
            y=np.array([k + 1.0, 10.0 * k]),
            u_prev=np.array([k, -k]),
            r=np.array([2.0 * k, 0.0]),
            r_next=np.array([2.0 * k + 2, 0.0]),
            d=np.array([-k]),
        )
    rows = x.reshape(3, 9)  # row n = sample k-n: [y1 y2 u1 u2 r1 r2 rn1 rn2 d]
    assert rows[0].tolist() == [3.0, 30.0, 6.0, -6.0, 6.0, 0.0, 8.0, 0.0, -3.0]
    assert rows[2].tolist() == [1.0, 10.0, 2.0, -2.0, 2.0, 0.0, 4.0, 0.0, -1.0]


def test_bpp_spacing_reads_lags_further_apart() -> None:
    bpp = BPP(1, 0, lags=3, spacing=3, groups=["y"])
    for k in range(10):
        x = bpp.push(y=np.array([float(k)]), u_prev=np.zeros(1), r=np.zeros(1), r_next=np.zeros(1), d=np.zeros(0))
    assert x.tolist() == [9.0, 6.0, 3.0]


def test_bpp_rejects_bad_setup() -> None:
    with pytest.raises(ValueError, match="unknown BPP signal group"):
        BPP(2, 1, groups=["y", "q"])
    with pytest.raises(ValueError, match="spans > 0"):
        BPP(2, 1, span={"y": np.array([1.0, 0.0])})


def test_a_copy_learns_on_its_own() -> None:
    """deepcopy (used to branch a trained controller) gives an independent network."""
    import copy

    net = Network(5, 4, 2, alpha=0.2, beta=10.0, init_scale=0.05, seed=3)
    w1, w2 = net.get_weights()
    twin = copy.deepcopy(net)
    x = np.linspace(-1, 1, 5)
    twin.forward(x)
    twin.descend(0.1, np.array([0.1, -0.1]))
    assert np.array_equal(net.w1, w1) and np.array_equal(net.w2, w2)
    assert not np.array_equal(twin.w2, net.w2)
    fresh = Network(5, 4, 2, alpha=0.2, beta=10.0, init_scale=0.05, seed=3)
    fresh.set_weights(twin.w1, twin.w2)
    assert np.allclose(fresh.forward(x), twin.forward(x), atol=0, rtol=0)


def test_bpp_explicit_offsets_read_non_uniform_lags() -> None:
    bpp = BPP(1, 0, offsets=[0, 1, 2, 5, 9], groups=["y"])
    assert bpp.lags == 5 and bpp.n_inputs == 5
    for k in range(12):
        x = bpp.push(y=np.array([float(k)]), u_prev=np.zeros(1), r=np.zeros(1), r_next=np.zeros(1), d=np.zeros(0))
    assert x.tolist() == [11.0, 10.0, 9.0, 6.0, 2.0]
    state = bpp.state()
    twin = BPP(1, 0, offsets=[0, 1, 2, 5, 9], groups=["y"])
    twin.load_state(state)
    assert twin.x.tolist() == x.tolist()
    with pytest.raises(ValueError, match="start at 0 and increase"):
        BPP(1, 0, offsets=[0, 2, 2], groups=["y"])
    with pytest.raises(ValueError, match="start at 0 and increase"):
        BPP(1, 0, offsets=[1, 2], groups=["y"])


def test_bpp_setpoint_change_marks_the_step_onset_by_age() -> None:
    """dr = R(k+1) - R(k): non-zero only in the sample before a step, so each lag tells
    how long ago the step began; it is scaled by its own span (else r's), never centred."""
    bpp = BPP(1, 0, offsets=[0, 1, 3], groups=["r", "dr"], center={"r": np.array([1.0])}, span={"r": np.array([2.0])})
    r_of = [0.0, 0.0, 4.0, 4.0, 4.0, 4.0]  # step of 4 at k = 2, announced at k = 1
    for k in range(5):
        x = bpp.push(
            y=np.zeros(1), u_prev=np.zeros(1), r=np.array([r_of[k]]), r_next=np.array([r_of[k + 1]]), d=np.zeros(0)
        )
        if k == 1:
            assert x.reshape(3, 2)[0].tolist() == [-0.5, 2.0]  # r (0 - 1) / 2, dr 4 / 2
    rows = x.reshape(3, 2)  # k = 4: lags 0, 1, 3 -> samples 4, 3, 1
    assert rows[:, 1].tolist() == [0.0, 0.0, 2.0]
    own = BPP(1, 0, offsets=[0], groups=["dr"], span={"r": np.array([2.0]), "dr": np.array([0.5])})
    x = own.push(y=np.zeros(1), u_prev=np.zeros(1), r=np.zeros(1), r_next=np.array([1.0]), d=np.zeros(0))
    assert x.tolist() == [2.0]


def test_lag_times_set_the_network_inputs_and_the_fingerprint() -> None:
    uniform = NeuralConfig.preset_config("lee-park-2000-ff")
    dense = NeuralConfig.preset_config("lee-park-2000-ff", lag_times=["0 min", "1 min", "2 min", "5 min", "9 min"])
    assert dense.lag_offsets(60.0) == [0, 1, 2, 5, 9]
    assert dense.lag_offsets(180.0) == [0, 1, 2, 3]  # rounded to samples, duplicates dropped
    assert uniform.lag_offsets(60.0) == [3 * n for n in range(8)]
    assert NeuralController(dense, 2, 1, 60.0).bpp.n_inputs == 5 * 5
    assert dense.fingerprint(2, 1, 60.0) != uniform.fingerprint(2, 1, 60.0)
    with pytest.raises(ValueError, match="lag_times"):
        NeuralConfig.preset_config("lee-park-2000-ff", lag_times=["1 min", "2 min"])


def test_descend_rows_is_one_step_on_the_summed_gradient_and_clips_it() -> None:
    net = Network(4, 3, 2, alpha=0.2, beta=10.0, init_scale=0.05, init_hidden_scale=0.1, seed=1)
    rng = np.random.default_rng(2)
    xs = rng.normal(size=(2, 4))
    errs = np.array([[0.05, 0.0], [0.0, -0.03]])
    g1 = np.zeros_like(net.w1)
    g2 = np.zeros_like(net.w2)
    for x, e in zip(xs, errs):
        net.forward(x)
        a, b = net.gradient(e)
        g1 += a
        g2 += b
    norm = float(np.sqrt((g1**2).sum() + (g2**2).sum()))
    rows = np.hstack([xs, np.ones((2, 1))])
    twin = Network(4, 3, 2, alpha=0.2, beta=10.0, init_scale=0.05, init_hidden_scale=0.1, seed=1)
    w1, w2 = twin.get_weights()
    assert twin.descend_rows(0.1, rows, errs) == pytest.approx(norm, rel=1e-12)
    assert np.allclose(twin.w1, w1 - 0.1 * g1, rtol=0, atol=1e-15)
    assert np.allclose(twin.w2, w2 - 0.1 * g2, rtol=0, atol=1e-15)
    clipped = Network(4, 3, 2, alpha=0.2, beta=10.0, init_scale=0.05, init_hidden_scale=0.1, seed=1)
    clipped.descend_rows(0.1, rows, errs, clip=norm / 2)
    assert np.allclose(clipped.w1, w1 - 0.05 * g1, rtol=0, atol=1e-15)
