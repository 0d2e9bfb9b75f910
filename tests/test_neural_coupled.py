"""Credit through the whole pulse-response matrix (``credit: coupled``) and each output's
bound from the PI's U span on the training pattern (``output_range: pattern`` / ``wider``)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from edge.neural import NeuralConfig, NeuralController
from edge.neural.checkpoint import load_checkpoint, save_checkpoint
from edge.training import pi_action_energy, pi_pulse_responses, pi_u_span, train, wood_berry_loops
from sim.plant_config import PlantOptions
from sim.scenarios import training_pattern

DT = 60.0


def _cfg(**extra: object) -> NeuralConfig:
    return NeuralConfig.preset_config(
        "lee-park-2000-ff2", credit_horizon="4 min", weight_decay=0.0, decay_by_signal={}, **extra
    )


def _one_step(aug: NeuralController, errors: np.ndarray) -> None:
    """Feed four samples of errors after four input vectors 0, 1, 2, 3: one learning step
    at the oldest inputs (zeros)."""
    aug._credit_x.extend(np.full(aug.bpp.n_inputs, float(i)) for i in range(4))
    aug._credit_count = 0
    for e in errors:
        aug._learn_by_response(e.copy())


def test_full_pulse_responses_hold_the_diagonal_and_the_interaction() -> None:
    """Wood-Berry at 1 min: the matrix's diagonal is each loop's own response; a pulse of Un2
    reaches y1 through G12 (dead time 3 min), so loop 1's P action answers it, with the sign
    of -Kc1 G12 > 0."""
    loops = wood_berry_loops(DT)
    full = pi_pulse_responses(PlantOptions(), loops, dt=DT, horizon=30 * 60.0, full=True)
    own = pi_pulse_responses(PlantOptions(), loops, dt=DT, horizon=30 * 60.0)
    assert full.shape == (2, 2, 30)
    np.testing.assert_array_equal(full[[0, 1], [0, 1]], own)
    assert np.all(full[0, 1, :4] == 0.0) and full[0, 1, 4] > 0.0
    np.testing.assert_allclose(full[0, 1, 4], 0.2 * 18.9 * (1 - np.exp(-1 / 21.0)), rtol=1e-9)


def test_coupled_credit_is_the_diagonal_rule_without_interaction() -> None:
    """With zero off-diagonal responses the coupled step equals credit 'response' exactly,
    whatever the energies (the per-output rescaling makes it so)."""
    diag = np.zeros((2, 4))
    diag[0, 2], diag[1, 1] = -3.0, -0.5
    matrix = np.zeros((2, 2, 4))
    matrix[0, 0], matrix[1, 1] = diag
    errors = np.array([[0.01, -0.02], [0.03, 0.07], [0.05, 0.04], [0.0, 0.0]])
    a = NeuralController(_cfg(), 2, 1, DT)
    a.set_credit_responses(diag, "test")
    b = NeuralController(_cfg(credit="coupled"), 2, 1, DT)
    b.set_credit_responses(matrix, "test", energy=[4.0, 0.01])
    _one_step(a, errors)
    _one_step(b, errors)
    assert a.updates == b.updates == 1
    np.testing.assert_allclose(b.net.w2, a.net.w2, rtol=1e-12)
    np.testing.assert_allclose(b.net.w1, a.net.w1, rtol=1e-12)


def test_coupled_credit_carries_loop_i_error_to_un_j_and_is_scale_free() -> None:
    """Output 1's credited error is the weighted sum over every loop: here loop 2's error
    through H_21 alone (loop 1's own response sees no error), with the weights
    sqrt(E_1) / (E_2 ||column 1||). Scaling loop 2's P action (its responses and errors by c,
    its energy by c^2) changes nothing: the step descends sum_i ISE_i / ISE_PI,i."""
    h = np.zeros((2, 2, 4))
    h[0, 0, 2] = -1.0
    h[1, 0, 1] = -2.0  # Un1 moves loop 2's P action one sample later
    h[1, 1, 3] = -1.5
    e = np.array([1.0, 0.5])
    errors = np.zeros((4, 2))
    errors[1, 1] = 0.02  # loop 2's error one sample after the credited inputs
    aug = NeuralController(_cfg(credit="coupled"), 2, 1, DT)
    aug.set_credit_responses(h, "test", energy=e)
    col1 = np.sqrt(1.0 / e[0] + 4.0 / e[1])
    expected_g1 = np.sqrt(e[0]) / (e[1] * col1) * 2.0 * 0.02
    m = aug.credit_matrix
    assert m is not None
    g = np.tensordot(errors, m, axes=([0, 1], [0, 1]))
    np.testing.assert_allclose(g[0], expected_g1, rtol=1e-12)
    assert g[1] == 0.0  # loop 2's own response is at lag 3, where there is no error
    c = 7.0
    scaled = h.copy()
    scaled[1] *= c
    aug2 = NeuralController(_cfg(credit="coupled"), 2, 1, DT)
    aug2.set_credit_responses(scaled, "test", energy=e * np.array([1.0, c * c]))
    errors2 = errors * np.array([1.0, c])
    assert aug2.credit_matrix is not None
    np.testing.assert_allclose(np.tensordot(errors2, aug2.credit_matrix, axes=([0, 1], [0, 1])), g, rtol=1e-12)
    # and through the learning step itself
    w1, w2 = aug.net.get_weights()
    aug2.net.set_weights(w1, w2)
    _one_step(aug, errors)
    _one_step(aug2, errors2)
    np.testing.assert_allclose(aug2.net.w2, aug.net.w2, rtol=1e-12)


def test_coupled_credit_rejects_a_matrix_without_energies_and_bad_options() -> None:
    aug = NeuralController(_cfg(credit="coupled"), 2, 1, DT)
    h = np.ones((2, 2, 4))
    with pytest.raises(ValueError, match="P \\+ D energies"):
        aug.set_credit_responses(h, "test")
    with pytest.raises(ValueError, match="P \\+ D energies"):
        aug.set_credit_responses(h, "test", energy=[1.0, 0.0])
    with pytest.raises(ValueError, match="credit responses must be"):
        aug.set_credit_responses(np.ones((2, 3, 4)), "test", energy=[1.0, 1.0])
    with pytest.raises(ValidationError, match="credit"):
        NeuralConfig.preset_config("lee-park-2000-ff2", credit="full")
    with pytest.raises(ValidationError, match="output_range"):
        NeuralConfig.preset_config("lee-park-2000-ff2", output_range="data")
    with pytest.raises(ValidationError, match="output_fraction"):
        NeuralConfig.preset_config("lee-park-2000-ff2", output_fraction=0.0)


def _credited(aug: NeuralController, errors: np.ndarray) -> np.ndarray:
    assert aug.credit_matrix is not None
    return np.asarray(np.tensordot(errors, aug.credit_matrix, axes=([0, 1], [0, 1])))


def test_decoupled_credit_gives_back_the_pulse_that_caused_the_errors() -> None:
    """credit_decouple 0: errors caused by a Un pulse u (Up_i(m) = sum_j H_ij(m) u_j) are credited
    as -sqrt(E_j) ||column j|| u_j, output by output: the pulse itself, however the responses
    overlap. Plain 'coupled' mixes the outputs there (its credit is the Gram matrix times u)."""
    rng = np.random.default_rng(3)
    h = rng.normal(size=(3, 3, 4))
    h[:, 1] = 0.9 * h[:, 0] + 0.1 * h[:, 1]  # Un1 and Un2 move the loops nearly alike
    e = np.array([2.0, 0.5, 30.0])
    u = np.array([0.3, -0.2, 0.05])
    errors = np.einsum("ijm,j->mi", h, u)
    col = np.sqrt(((h * h).sum(axis=2) / e[:, None]).sum(axis=0))
    dec = NeuralController(_cfg(credit="coupled", credit_decouple=0.0), 3, 1, DT)
    dec.set_credit_responses(h, "test", energy=e)
    np.testing.assert_allclose(_credited(dec, errors), -np.sqrt(e) * col * u, rtol=1e-9)
    plain = NeuralController(_cfg(credit="coupled"), 3, 1, DT)
    plain.set_credit_responses(h, "test", energy=e)
    g = _credited(plain, errors)
    assert not np.allclose(g / (-np.sqrt(e) * col * u), g[0] / (-np.sqrt(e[0]) * col[0] * u[0]), rtol=0.05)
    # a large damping is plain 'coupled'
    damped = NeuralController(_cfg(credit="coupled", credit_decouple=1e9), 3, 1, DT)
    damped.set_credit_responses(h, "test", energy=e)
    np.testing.assert_allclose(_credited(damped, errors), g, rtol=1e-6)


def test_decoupled_credit_is_the_diagonal_rule_without_interaction_and_needs_coupled() -> None:
    """No off-diagonal responses: the decoupling changes nothing, whatever the damping."""
    matrix = np.zeros((2, 2, 4))
    matrix[0, 0, 2], matrix[1, 1, 1] = -3.0, -0.5
    errors = np.array([[0.01, -0.02], [0.03, 0.07], [0.05, 0.04], [0.0, 0.0]])
    plain = NeuralController(_cfg(credit="coupled"), 2, 1, DT)
    plain.set_credit_responses(matrix, "test", energy=[4.0, 0.01])
    for lam in (0.0, 3.0):
        dec = NeuralController(_cfg(credit="coupled", credit_decouple=lam), 2, 1, DT)
        dec.set_credit_responses(matrix, "test", energy=[4.0, 0.01])
        np.testing.assert_allclose(_credited(dec, errors), _credited(plain, errors), rtol=1e-12)
    with pytest.raises(ValidationError, match="credit_decouple needs credit 'coupled'"):
        NeuralConfig.preset_config("lee-park-2000-ff2", credit_decouple=1.0)
    with pytest.raises(ValidationError, match="credit_decouple"):
        NeuralConfig.preset_config("lee-park-2000-ff2", credit="coupled", credit_decouple=-1.0)


def test_output_range_from_the_u_span_keeps_the_step_in_units_of_the_bound() -> None:
    """'pattern': bound = fraction x span; 'wider': never below alpha. A step with the error
    scaled to the bound moves the output by the same fraction of its bound as alpha did."""
    span = np.array([1.0, 0.1])
    p = NeuralController(_cfg(output_range="pattern", output_fraction=0.5), 2, 1, DT)
    w = NeuralController(_cfg(output_range="wider", output_fraction=0.5), 2, 1, DT)
    ref = NeuralController(_cfg(), 2, 1, DT)
    p.set_output_range(span, "test")
    w.set_output_range(span, "test")
    np.testing.assert_allclose(p.alpha, [0.5, 0.05])
    np.testing.assert_allclose(w.alpha, [0.5, 0.2])
    np.testing.assert_allclose(p.net.alpha, p.alpha)
    x = np.linspace(-0.5, 0.5, p.bpp.n_inputs)
    for net in (p.net, ref.net):
        net.forward(x)
    before_p, before_r = p.net.out / p.alpha, ref.net.out / ref.alpha
    np.testing.assert_allclose(before_p, before_r, rtol=1e-12)  # same weights, same fraction of the bound
    err = np.array([0.01, 0.002])
    p.net.descend(p.eta_sample, err * (p.alpha / 0.2) * p._out_scale)  # an error of the same size in bounds
    ref.net.descend(ref.eta_sample, err)
    np.testing.assert_allclose(p.net.forward(x) / p.alpha, ref.net.forward(x) / ref.alpha, rtol=1e-9)
    with pytest.raises(ValueError, match="output range"):
        p.set_output_range([1.0, -0.1], "test")
    p.set_output_range([1.0, 0.0], "test")  # a loop the pattern never moved keeps alpha
    np.testing.assert_allclose(p.alpha, [0.5, 0.2])


def test_train_records_matrix_energies_and_spans_and_the_checkpoint_carries_them(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = NeuralConfig.preset_config("lee-park-2000-ff2", credit="coupled", output_range="wider")
    plant = PlantOptions().build(DT)
    loops = wood_berry_loops(DT)
    res = train(plant, loops, cfg, 1)
    aug = res.augment
    assert aug is not None and aug.credit_source == "simulator" and aug.output_range_source == "simulator"
    assert aug.credit_raw is not None and aug.credit_raw.shape == (2, 2, 90)
    pattern = training_pattern(["r_y1", "r_y2"], ["d"], seed=0, dt=DT)
    np.testing.assert_allclose(aug.credit_energy, pi_action_energy(plant, loops, pattern))  # type: ignore[arg-type]
    span = pi_u_span(plant, loops, pattern)
    np.testing.assert_allclose(aug.u_span, span)  # type: ignore[arg-type]
    np.testing.assert_allclose(aug.alpha, np.maximum(0.6 * span, 0.2))
    path = tmp_path / "c.npz"
    save_checkpoint(path, aug)
    fresh = NeuralController(cfg, 2, 1, DT)
    assert load_checkpoint(path, fresh)
    assert fresh.credit_source == "checkpoint" and fresh.output_range_source == "checkpoint"
    np.testing.assert_allclose(fresh.credit_matrix, aug.credit_matrix)  # type: ignore[arg-type]
    np.testing.assert_allclose(fresh.alpha, aug.alpha)
    # a checkpoint of credit 'response' under credit 'coupled': loop by loop, with a warning
    old_cfg = NeuralConfig.preset_config("lee-park-2000-ff2", output_range="wider")
    old = train(plant, loops, old_cfg, 0).augment
    assert old is not None
    save_checkpoint(tmp_path / "old.npz", old)
    again = NeuralController(cfg, 2, 1, DT)
    with caplog.at_level(logging.WARNING, logger="edge.neural"):
        assert load_checkpoint(tmp_path / "old.npz", again)
    assert again.credit_matrix is None and again.credit_responses is not None
    assert "only each loop's own pulse response" in caplog.text
    # a network that never had its spans recorded (edge run without training) ran with alpha
    # and loads with alpha; recorded spans that are not usable are refused
    arrays = dict(np.load(path))
    del arrays["u_span"]
    np.savez(tmp_path / "nospan.npz", **arrays)  # type: ignore[arg-type]
    plain = NeuralController(cfg, 2, 1, DT)
    assert load_checkpoint(tmp_path / "nospan.npz", plain)
    np.testing.assert_array_equal(plain.alpha, [0.2, 0.2])
    assert plain.output_range_source == "configuration"
    arrays["u_span"] = np.array([1.0, -1.0])
    np.savez(tmp_path / "badspan.npz", **arrays)  # type: ignore[arg-type]
    with caplog.at_level(logging.WARNING, logger="edge.neural"):
        assert not load_checkpoint(tmp_path / "badspan.npz", NeuralController(cfg, 2, 1, DT))
    assert "u_span" in caplog.text
