"""Checkpoints of the neural controller: weights, last good weights, BPP, supervisor.

Format: one numpy ``.npz`` (no pickle: ``allow_pickle=False`` on load) holding the
arrays plus a JSON ``meta`` string (format version, config fingerprint, counters).
Writing is atomic: a temporary file in the same directory, flushed and fsync'ed, then
renamed over the old checkpoint (and the directory fsync'ed), so a crash or power loss
leaves either the old or the new checkpoint, never half of one.

Loading never crashes the controller: a missing file is a fresh start; an unreadable,
truncated or corrupt file, a different config fingerprint (structure, scaling, sample
period) or different array shapes give a clear warning on the ``edge.neural`` logger
and a fresh start (``load_checkpoint`` returns False, the augment is not touched).
Everything is validated before anything is applied.

The meta record's ``trained_patterns`` (pattern seed -> pattern blocks trained on) tells
``edge train`` where a continued training's pattern stream goes on; a checkpoint older than
it loads as none trained on, and an invalid one is ignored with a warning here (the weights
do not depend on it; ``edge train`` refuses to continue from it, see ``trained_patterns``).

The operating state (LEARNING / FROZEN / OFF) is not restored: at start-up the
configuration and the operator decide it; the saved state and reason are only logged.
"""

from __future__ import annotations

import io
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from edge.errors import CheckpointError
from edge.neural.augment import NeuralController

log = logging.getLogger("edge.neural")

FORMAT = "edge.neural.checkpoint"
_OPTIONAL = frozenset({"sup_cal_count"})  # added later; older checkpoints load without it
VERSION = 1


def _arrays(augment: NeuralController, fingerprint: str) -> dict[str, np.ndarray]:
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "fingerprint": fingerprint,
        "state": augment.state.value,
        "reason": augment.reason,
        "updates": augment.updates,
        "rollbacks": augment.rollbacks,
        # how far `edge train` got in each pattern seed's stream (JSON keys are strings)
        "trained_patterns": {str(seed): blocks for seed, blocks in sorted(augment.trained_patterns.items())},
    }
    sup = augment.supervisor
    if sup is not None and sup.baseline is not None:
        # the PI-only reference travels with the weights it judges (e.g. computed by train())
        meta["baseline"] = sup.baseline.tolist()
        meta["baseline_source"] = sup.baseline_source
    arrays: dict[str, np.ndarray] = {
        "meta": np.array(json.dumps(meta)),
        "w1": augment.net.w1,
        "w2": augment.net.w2,
        "good_w1": augment.good_w1,
        "good_w2": augment.good_w2,
    }
    arrays.update({f"bpp_{k}": v for k, v in augment.bpp.state().items()})
    if augment.ff is not None:
        # the feed-forward path (ff_horizon > 0; in the fingerprint, so a checkpoint without it is refused)
        arrays.update({"ff_w": augment.ff.w, "good_ff_w": augment.good_ff})
    guard = augment.perf_guard
    if guard is not None and guard.responses is not None:
        # the PI-only step responses the guard predicts with (recorded by train())
        arrays["guard_responses"] = guard.responses
    if augment.adapt is not None and augment.adapt.responses is not None:
        # the plant-change detector's recorded step responses (setpoints, disturbances, Un)
        arrays["adapt_responses"] = augment.adapt.responses
    if augment.adapter is not None and augment.adapter.used:
        # the residual adapter learned after a plant change (adapt.py): part of the weights
        arrays["adapter"] = augment.adapter.a
    if augment.credit_responses is not None:
        # stored normalised and sign-flipped; loading undoes the flip (the norm is 1 already)
        arrays["credit_responses"] = -augment.credit_responses
    if augment.credit_raw is not None and augment.credit_energy is not None:
        # credit "coupled": the recorded matrix and the P + D energies it is weighted with
        arrays["credit_matrix"] = augment.credit_raw
        arrays["credit_energy"] = augment.credit_energy
    if augment.u_span is not None:
        arrays["u_span"] = augment.u_span  # output_range "pattern": the bounds' recorded U spans
    if augment.supervisor is not None:
        arrays.update({f"sup_{k}": v for k, v in augment.supervisor.state().items()})
    return arrays


def save_checkpoint(path: str | Path, augment: NeuralController, fingerprint: str | None = None) -> None:
    """Write the checkpoint atomically. Raises CheckpointError when it cannot be written."""
    path = Path(path)
    fingerprint = fingerprint or augment.fingerprint
    buffer = io.BytesIO()
    np.savez(buffer, **_arrays(augment, fingerprint))  # type: ignore[arg-type]  # numpy stub: **kwds vs allow_pickle
    directory = path.parent if str(path.parent) else Path(".")
    tmp_name = None
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=f".{path.name}.", suffix=".tmp", delete=False) as f:
            tmp_name = f.name
            f.write(buffer.getvalue())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
        tmp_name = None
        try:
            fd = os.open(directory, os.O_RDONLY)
        except OSError:
            return  # directories cannot be opened on some platforms: the rename is done
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot write checkpoint: {exc.strerror or exc}") from exc
    finally:
        if tmp_name is not None:
            try:
                os.unlink(tmp_name)
            except OSError:
                pass


def read_checkpoint(path: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Read and parse a checkpoint file; CheckpointError for anything unreadable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise
    except Exception as exc:  # zipfile, numpy and OS errors all mean: not a usable checkpoint
        raise CheckpointError(f"{path}: unreadable or truncated checkpoint ({type(exc).__name__}: {exc})") from exc
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: checkpoint has no valid meta record") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an edge.neural checkpoint")
    if meta.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {meta.get('version')} (this build reads {VERSION})")
    return meta, arrays


def trained_patterns(meta: dict, path: str | Path = "checkpoint") -> dict[int, int]:
    """The meta record's ``trained_patterns``: pattern seed -> blocks 0..N-1 of that seed's
    stream the weights have trained on (``edge train``). Missing (a checkpoint older than the
    record) is none; anything but whole numbers >= 0 keyed by whole-number seeds is a
    CheckpointError naming the value."""
    raw = meta.get("trained_patterns", {})

    def whole(key: object) -> bool:  # a seed as JSON writes it: "7", "-3"; not "07", "x" or 7.0
        return isinstance(key, str) and key.lstrip("-").isdigit() and str(int(key)) == key

    # type(v) is int: a bool is an int too, and JSON's true must not count as one block
    if not isinstance(raw, dict) or not all(whole(k) and type(v) is int and v >= 0 for k, v in raw.items()):
        raise CheckpointError(
            f"{path}: trained_patterns {json.dumps(raw)[:80]} is not a map of pattern seed to pattern blocks "
            "trained on (whole numbers >= 0)"
        )
    return {int(k): v for k, v in raw.items()}


def _usable_span(span: np.ndarray, n_loops: int) -> bool:
    return span.shape == (n_loops,) and bool(np.all(np.isfinite(span))) and not bool(np.any(span < 0))


def _check_compatible(
    path: Path, augment: NeuralController, fingerprint: str, meta: dict, arrays: dict[str, np.ndarray]
) -> None:
    if meta.get("fingerprint") != fingerprint:
        raise CheckpointError(
            f"{path}: checkpoint was made for another configuration (fingerprint {meta.get('fingerprint')}, "
            f"this one {fingerprint}: network size, signals, scaling, alpha/beta or sample period differ)"
        )
    expected = _arrays(augment, fingerprint)
    expected.pop("meta")
    expected.pop("guard_responses", None)  # optional, checked when loaded
    expected.pop("credit_responses", None)
    expected.pop("adapt_responses", None)
    expected.pop("adapter", None)  # checked when loaded
    expected.pop("credit_matrix", None)
    expected.pop("credit_energy", None)
    expected.pop("u_span", None)
    # the bounds the weights were trained with (none recorded: they ran with alpha, and still do)
    span = arrays.get("u_span")
    uses_span = augment.cfg.output_range != "alpha" and augment.safe
    if uses_span and span is not None and not _usable_span(span, augment.n_loops):
        raise CheckpointError(f"{path}: u_span has shape {span.shape} or values not finite and >= 0")
    for key, ref in expected.items():
        if key not in arrays:
            if key in _OPTIONAL:
                continue
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
        if key == "sup_strikes":  # a list of rollback times: any length, one dimension
            if arrays[key].ndim != 1:
                raise CheckpointError(f"{path}: {key} has shape {arrays[key].shape}, expected one dimension")
            continue
        if arrays[key].shape != np.asarray(ref).shape:
            raise CheckpointError(f"{path}: {key} has shape {arrays[key].shape}, expected {np.asarray(ref).shape}")
    for key in ("w1", "w2", "good_w1", "good_w2", "ff_w", "good_ff_w"):
        if key in expected and not np.all(np.isfinite(arrays[key])):
            raise CheckpointError(f"{path}: {key} holds non-finite weights")


def _checkpoint_baseline(path: Path, augment: NeuralController, meta: dict) -> np.ndarray | None:
    """The checkpoint's supervisor baseline, when it should be used: the configuration's
    ``supervisor.baseline`` wins; a missing one is fine; an invalid one is ignored (with a
    warning) rather than costing the trained weights."""
    sup = augment.supervisor
    raw = meta.get("baseline")
    if raw is None or sup is None:
        return None
    if sup.baseline_source == "config":
        log.info("%s: checkpoint has a PI reference; the configuration's supervisor.baseline is used instead", path)
        return None
    try:
        return sup.check_baseline(raw)
    except ValueError as exc:
        log.warning("%s: checkpoint PI reference ignored (%s); the supervisor only watches for divergence", path, exc)
        return None


def load_checkpoint(path: str | Path, augment: NeuralController, fingerprint: str | None = None) -> bool:
    """Load a compatible checkpoint into ``augment``; False (fresh start, warning logged) otherwise."""
    path = Path(path)
    fingerprint = fingerprint or augment.fingerprint
    try:
        meta, arrays = read_checkpoint(path)
        _check_compatible(path, augment, fingerprint, meta, arrays)
    except FileNotFoundError:
        log.info("no checkpoint at %s: starting from fresh weights", path)
        return False
    except CheckpointError as exc:
        log.warning("%s; starting from fresh weights", exc)
        return False
    # The input history (BPP, feed-forward taps) is not restored: it belongs to the plant and
    # the time that wrote the file (`edge train`'s last pattern minutes, or a run up to
    # checkpoint_interval ago), and a history that does not match the plant now is a step the
    # plant never took: the network answered it at once and the guard, which takes the first
    # sample as a plant at rest at its measurement, tripped on the README's own demo. The
    # first sample is taken as a plant at rest at its measurement, as the guard takes it.
    augment.reset_history()
    try:
        if augment.supervisor is not None:
            augment.supervisor.load_state({k[4:]: v for k, v in arrays.items() if k.startswith("sup_")})
    except (KeyError, ValueError) as exc:  # shapes were checked; this is a defect guard
        log.warning("%s: checkpoint state not usable (%s); starting from fresh weights", path, exc)
        augment.reset_history()
        if augment.supervisor is not None:
            augment.supervisor.restart()
        return False
    baseline = _checkpoint_baseline(path, augment, meta)
    augment.net.set_weights(arrays["w1"], arrays["w2"])
    augment.good_w1[...] = arrays["good_w1"]
    augment.good_w2[...] = arrays["good_w2"]
    if augment.ff is not None:
        augment.ff.w[...] = arrays["ff_w"]
        augment.good_ff[...] = arrays["good_ff_w"]
    augment.updates = int(meta.get("updates", 0))
    augment.rollbacks = int(meta.get("rollbacks", 0))
    try:
        augment.trained_patterns = trained_patterns(meta, path)
    except CheckpointError as exc:
        # the weights do not depend on it (only `edge train`'s next pattern does, and it refuses)
        log.warning("%s; the weights load, with no patterns counted as trained on", exc)
        augment.trained_patterns = {}
    if baseline is not None and augment.supervisor is not None:
        # restored together with the calibration that was made against it
        augment.supervisor.set_baseline(baseline, "checkpoint", keep_calibration=True)
        log.info("supervisor PI reference taken from the checkpoint (no supervisor.baseline in the configuration)")
    guard = augment.perf_guard
    if guard is not None and "guard_responses" in arrays and guard.responses is None:
        try:
            guard.set_responses(arrays["guard_responses"], "checkpoint")
        except ValueError as exc:
            log.warning("%s: checkpoint guard responses ignored (%s); the performance guard is inactive", path, exc)
    if augment.cfg.output_range != "alpha" and augment.safe and "u_span" in arrays:
        augment.set_output_range(arrays["u_span"], "checkpoint")  # checked in _check_compatible
    coupled = augment.cfg.credit == "coupled"
    if coupled and "credit_matrix" in arrays and augment.safe and augment.credit_responses is None:
        try:
            augment.set_credit_responses(arrays["credit_matrix"], "checkpoint", energy=arrays.get("credit_energy"))
        except ValueError as exc:
            log.warning("%s: checkpoint credit matrix ignored (%s)", path, exc)
    elif coupled and "credit_responses" in arrays:
        log.warning(
            "%s: credit 'coupled' but the checkpoint has only each loop's own pulse response (made with "
            "credit 'response'): credited loop by loop; retrain to record the matrix",
            path,
        )
    if "credit_responses" in arrays and augment.safe and augment.credit_responses is None:
        try:
            augment.set_credit_responses(arrays["credit_responses"], "checkpoint")
        except ValueError as exc:
            log.warning("%s: checkpoint credit responses ignored (%s); the learning delay is used", path, exc)
    if "adapt_responses" in arrays and augment.adapt is not None and augment.adapt.responses is None:
        try:
            augment.adapt.set_responses(arrays["adapt_responses"], "checkpoint")
        except ValueError as exc:
            log.warning("%s: checkpoint adapt responses ignored (%s); the plant-change detector is inactive", path, exc)
    if augment.adapter is not None:
        augment.adapter.reset()
        if "adapter" in arrays:
            try:
                augment.adapter.load(arrays["adapter"])
            except ValueError as exc:
                log.warning("%s: checkpoint adapter ignored (%s); the network's own output is used", path, exc)
    elif "adapter" in arrays and np.any(arrays["adapter"] != 0.0):
        log.warning("%s: checkpoint has a residual adapter but adapt.adapter_rate is 0: it is not used", path)
    augment.mark_discontinuity()
    log.info(
        "loaded checkpoint %s (%d updates, saved in state %s: %s)",
        path,
        augment.updates,
        meta.get("state"),
        meta.get("reason"),
    )
    return True
