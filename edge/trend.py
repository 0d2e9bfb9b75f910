"""The trend of a run, streamed to disk as it happens: one CSV row per sample, a PNG at the end.

A run of months must hold constant memory, so rows are not kept: ``TrendWriter`` is an
observer of the per-sample ``Snapshot`` that appends each row to a buffered CSV file,
flushed when ``flush_every`` of wall time has passed since the last flush (a row waits
at most that plus one sample period: a crash loses seconds, not the run) and at
``close``. The file rolls over by size or by run time and only the newest
``keep`` files stay on disk. Use::

    trend = TrendWriter(out_dir, TrendOptions.model_validate({"rotate_size": "50 MB", "keep": 5}))
    trend.on_snapshot(snap)            # once per sample (the runtime's ObserverSet does it)
    trend.close()                      # flush and close the CSV
    trend.plot(out_dir / "trend.png", title="woodberry-sim")   # read back, decimated
    columns = trend.as_arrays()        # {"t_min": array, "y1": array, ...}

``out_dir`` None writes no file (tests, ``edge train``): then ``keep_in_memory`` rows
are all there is. ``keep_in_memory`` (0 by default) keeps the newest N rows in a
preallocated ring as well, so ``as_arrays`` of a short run costs no file read and keeps
full float precision (the CSV has 9 significant digits).

Files: the file being written is always ``trend.csv`` (``tail -F`` follows it); a full
one is renamed ``trend-000001.csv``, ``trend-000002.csv``, ... (oldest first) and the
oldest are deleted beyond ``keep``. Each file starts with the header line. A run owns
its folder's trend files: those of an earlier run there are removed at the first sample.

Columns (names kept from the first trend so scripts keep working): ``t_min`` (run time
in minutes); per loop, named after its PV tag ``PV`` and output tag ``OUT``: ``r_PV``
(setpoint), ``PV``, ``OUT``, its parts ``OUT_p``, ``OUT_i``, ``OUT_d``, ``OUT_n``, the
loop state ``state_PV`` (AUTO | MAN | FAILSAFE | INIT), the PV quality ``q_PV``, why the
loop is in fail-safe or what it waits for in INIT ``failsafe_PV`` ('' otherwise; in INIT
the output and its parts are nan: nothing was written) and the PV's status detail ``status_PV``
(an OPC UA status name, a Modbus exception, ``rx timeout``); per disturbance ``D``,
``q_D`` and ``status_D``; then ``network`` (NONE | OFF | FROZEN | LEARNING).
"""

from __future__ import annotations

import csv
import logging
import math
import re
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from itertools import islice
from operator import itemgetter
from pathlib import Path
from typing import IO, Annotated, Any

import numpy as np
from pydantic import BeforeValidator, Field

from edge.errors import EdgeError
from edge.schema import StrictModel
from edge.snapshot import Snapshot
from edge.units import Duration

log = logging.getLogger("edge.trend")

CURRENT = "trend.csv"
_ROTATED = re.compile(r"^trend-(\d{6,})\.csv$")
_BLOCK = 4096  # rows converted at a time when reading back: bounds the memory of plot and as_arrays

_SIZE_UNITS = {"b": 1, "kb": 1000, "mb": 1000**2, "gb": 1000**3, "kib": 1024, "mib": 1024**2, "gib": 1024**3}
_SIZE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([A-Za-z]+)\s*$")


def parse_size(value: object) -> int:
    """A size in bytes: an integer, or a string with a unit ('50 MB', '1.5 GiB', '800 kB')."""
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise ValueError("a size is a number of bytes or a string such as '50 MB'")
    if isinstance(value, int):
        return value
    match = _SIZE.match(value)
    if not match:
        raise ValueError(f"cannot read size {value!r}; write e.g. '50 MB' or '2 GiB'")
    number, unit = match.groups()
    factor = _SIZE_UNITS.get(unit.lower())
    if factor is None:
        raise ValueError(f"unknown size unit {unit!r} in {value!r}; known: B, kB, MB, GB, KiB, MiB, GiB")
    return int(float(number) * factor)


ByteSize = Annotated[int, BeforeValidator(parse_size)]


class TrendOptions(StrictModel):
    """The ``run.trend`` block: how the streamed CSV rolls over and how the PNG is drawn."""

    rotate_size: ByteSize | None = Field(
        default=100_000_000, ge=1024, description="start a new file when the current one reaches this size"
    )
    rotate_every: Duration | None = Field(
        default=None, gt=0, description="start a new file after this much run time (wall time in a deployment)"
    )
    keep: int = Field(default=10, ge=1, description="trend files kept on disk, the current one included")
    flush_every: Duration = Field(default=2.0, gt=0, le=3600, description="longest wall time a row waits in the buffer")
    plot_points: int = Field(default=4000, ge=100, description="points per curve in trend.png (min-max band beyond)")


class _Layout:
    """The columns, fixed by the first snapshot: numeric ones and text ones, in file order."""

    def __init__(self, snap: Snapshot) -> None:
        cols: list[str] = ["t_min"]
        text: set[str] = set()
        for lp in snap.loops:
            pv, out = lp.pv_tag, lp.out_tag
            cols += [f"r_{pv}", pv, out, f"{out}_p", f"{out}_i", f"{out}_d", f"{out}_n"]
            loop_text = [f"state_{pv}", f"q_{pv}", f"failsafe_{pv}", f"status_{pv}"]
            cols += loop_text
            text.update(loop_text)
        for d in snap.disturbances:
            cols += [d, f"q_{d}", f"status_{d}"]
            text.update((f"q_{d}", f"status_{d}"))
        cols.append("network")
        text.add("network")
        self.columns = cols
        self.pvs = [lp.pv_tag for lp in snap.loops]
        self.outs = [lp.out_tag for lp in snap.loops]
        self.loops = [lp.name for lp in snap.loops]
        self.dists = list(snap.disturbances)
        self.is_text = [c in text for c in cols]
        self.numeric = [c for c, t in zip(cols, self.is_text) if not t]
        self.text = [c for c, t in zip(cols, self.is_text) if t]


def _row(snap: Snapshot) -> tuple[list[float], list[str]]:
    """One sample as (numeric values, text values), each in the layout's order."""
    nums: list[float] = [snap.t / 60.0]
    texts: list[str] = []
    tags = snap.tags
    for lp in snap.loops:
        tag = tags.get(lp.pv_tag)  # for its status detail; value and quality as the loop saw them
        nums += [lp.sp, lp.pv, lp.out, lp.up, lp.ui, lp.ud, lp.un]
        texts += [lp.mode, lp.pv_quality.value, lp.failsafe_reason, tag.status if tag is not None else ""]
    for d in snap.disturbances:
        tag = tags.get(d)
        if tag is None:
            nums.append(math.nan)
            texts += ["bad", "not in snapshot"]
        else:
            nums.append(tag.value)
            texts += [tag.quality.value, tag.status]
    texts.append(snap.network.state)
    return nums, texts


def _merge(layout: _Layout, nums: Sequence[Any], texts: Sequence[Any]) -> list[str]:
    """Numeric and text values back in file order, formatted for the CSV."""
    it_n, it_t = iter(nums), iter(texts)
    return [next(it_t) if t else f"{next(it_n):.9g}" for t in layout.is_text]


def _picker(idx: Sequence[int]) -> Callable[[Sequence[str]], tuple[str, ...]]:
    if len(idx) == 1:
        i = idx[0]
        return lambda row: (row[i],)
    return itemgetter(*idx)


class _Ring:
    """The newest ``capacity`` rows: floats in one array, texts (few distinct values,
    interned) in an object array. Grows by doubling up to ``capacity``."""

    def __init__(self, capacity: int, n_num: int, n_text: int) -> None:
        self.capacity = capacity
        size = min(capacity, 4096)
        self._num = np.empty((size, n_num))
        self._txt = np.empty((size, n_text), dtype=object)
        self._next = 0  # rows ever appended
        self._intern: dict[str, str] = {}

    def __len__(self) -> int:
        return min(self._next, self.capacity)

    def append(self, nums: list[float], texts: list[str]) -> None:
        if self._next == len(self._num) and len(self._num) < self.capacity:
            size = min(2 * len(self._num), self.capacity)
            num, txt = np.empty((size, self._num.shape[1])), np.empty((size, self._txt.shape[1]), dtype=object)
            num[: self._next], txt[: self._next] = self._num, self._txt
            self._num, self._txt = num, txt
        i = self._next % self.capacity
        self._num[i] = nums
        intern = self._intern
        if len(intern) < 4096:  # status texts could vary without end: bound the table
            texts = [intern.setdefault(s, s) for s in texts]
        self._txt[i] = texts
        self._next += 1

    def ordered(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self)
        if self._next <= self.capacity:
            return self._num[:n], self._txt[:n]
        cut = self._next % self.capacity
        return np.roll(self._num, -cut, axis=0), np.roll(self._txt, -cut, axis=0)


def ensure_out_dir(path: Path) -> None:
    """Create a run's output folder before anything starts: a folder that cannot be made
    is one line at start, not a traceback after the run."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EdgeError(f"out_dir {path}: cannot create it: {exc.strerror or exc}") from None


SUMMARY = "summary.json"  # written by the runtime when a run ends (after the trend is closed)


def keep_unfinished(out_dir: Path) -> Path | None:
    """Move the trend files of a run that did not finish (killed, power lost: its trend.csv
    is newer than its summary.json, or there is none) out of the way, into
    ``unfinished-YYYYmmddTHHMMSSZ/``, before a new run in the same folder starts a new trend
    and deletes the rotated files. The history up to a crash is what an operator needs
    most; a new run would otherwise overwrite it. Returns that folder, or None."""
    current = out_dir / CURRENT
    if not current.exists():
        return None
    summary = out_dir / SUMMARY
    written = current.stat().st_mtime
    if summary.exists() and summary.stat().st_mtime >= written:
        return None  # the previous run ended and wrote its summary
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(written))
    keep = out_dir / f"unfinished-{stamp}"
    n = 1
    while keep.exists():  # bounded by the folders already there
        n += 1
        keep = out_dir / f"unfinished-{stamp}-{n}"
    try:
        keep.mkdir()
        for old in sorted(out_dir.iterdir()):
            if old.name == CURRENT or _ROTATED.match(old.name):
                old.replace(keep / old.name)
    except OSError as exc:
        raise EdgeError(f"out_dir {out_dir}: cannot keep the unfinished run's trend: {exc.strerror or exc}") from None
    return keep


class TrendWriter:
    """Observer of the Snapshot: streams the trend to a rolling CSV (see the module doc)."""

    def __init__(
        self,
        out_dir: Path | None,
        options: TrendOptions | None = None,
        *,
        keep_in_memory: int = 0,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        if keep_in_memory < 0:
            raise ValueError("keep_in_memory must be >= 0")
        self.out_dir = out_dir
        self.options = options or TrendOptions()
        self.keep_in_memory = keep_in_memory
        self.samples = 0  # rows received
        self._wall = wall
        self._layout: _Layout | None = None
        self._ring: _Ring | None = None
        self._fh: IO[str] | None = None
        self._writer: Any = None
        self._seq = 0
        self._rotated: deque[tuple[Path, int]] = deque()  # (file, rows), oldest first
        self._size = 0  # characters in the current file (ASCII: bytes)
        self._rows = 0  # rows in the current file
        self._t_first = 0.0  # run time of the current file's first row
        self._flushed = 0.0
        self._closed = False
        self.error: str | None = None  # why the files stopped being written (a full disk, ...)

    # ------------------------------------------------------------------ writing

    @property
    def columns(self) -> list[str]:
        return [] if self._layout is None else list(self._layout.columns)

    def on_snapshot(self, snap: Snapshot) -> None:
        if self._closed:
            raise RuntimeError("TrendWriter.on_snapshot after close")
        if self._layout is None:
            try:
                self._start(snap)
            except OSError as exc:
                self._fail(snap.k, exc)
        assert self._layout is not None
        nums, texts = _row(snap)
        self.samples += 1
        if self._ring is not None:
            self._ring.append(nums, texts)
        if self._writer is None:
            return
        try:
            self._write(snap, nums, texts)
        except OSError as exc:
            self._fail(snap.k, exc)

    def _write(self, snap: Snapshot, nums: list[float], texts: list[str]) -> None:
        assert self._layout is not None
        opts = self.options
        if self._rows and (
            (opts.rotate_size is not None and self._size >= opts.rotate_size)
            or (opts.rotate_every is not None and snap.t - self._t_first >= opts.rotate_every)
        ):
            self._rotate()
        if self._rows == 0:
            self._t_first = snap.t
        self._size += self._writer.writerow(_merge(self._layout, nums, texts))
        self._rows += 1
        now = self._wall()
        if now - self._flushed >= opts.flush_every:
            assert self._fh is not None
            self._fh.flush()
            self._flushed = now

    def _fail(self, k: int, exc: OSError) -> None:
        """A file that cannot be written (disk full, RLIMIT_FSIZE, a folder gone): one line,
        the files stop, the rows stay counted (and in memory, if kept); control goes on."""
        where = exc.filename or (self.out_dir / CURRENT if self.out_dir is not None else "trend")
        self.error = f"cannot write {where}: {exc.strerror or exc}; no trend rows from sample {k} on"
        log.error("trend: %s (the control goes on)", self.error)
        fh, self._fh, self._writer = self._fh, None, None
        if fh is not None:
            try:
                fh.close()
            except OSError:
                pass  # the buffered rows are what could not be written

    def close(self) -> None:
        """Flush and close the current file (idempotent); the trend stays readable."""
        if self._fh is not None:
            fh, self._fh, self._writer = self._fh, None, None
            try:
                fh.close()
            except OSError as exc:
                self._fail(self.samples, exc)
        self._closed = True

    def _start(self, snap: Snapshot) -> None:
        self._layout = layout = _Layout(snap)
        if self.keep_in_memory:
            self._ring = _Ring(self.keep_in_memory, len(layout.numeric), len(layout.text))
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for old in self.out_dir.iterdir():
            if _ROTATED.match(old.name):
                old.unlink()
        self._open()

    def _open(self) -> None:
        assert self.out_dir is not None and self._layout is not None
        self._fh = (self.out_dir / CURRENT).open("w", newline="", encoding="utf-8", buffering=1 << 16)
        self._writer = csv.writer(self._fh)
        self._size = self._writer.writerow(self._layout.columns)
        self._rows = 0
        self._flushed = self._wall()

    def _rotate(self) -> None:
        assert self.out_dir is not None and self._fh is not None
        self._fh.close()
        self._seq += 1
        done = self.out_dir / f"trend-{self._seq:06d}.csv"
        (self.out_dir / CURRENT).replace(done)
        self._rotated.append((done, self._rows))
        while len(self._rotated) > self.options.keep - 1:
            self._rotated.popleft()[0].unlink(missing_ok=True)
        self._open()

    # ------------------------------------------------------------------ reading back

    def files(self) -> list[Path]:
        """The trend files on disk, oldest first (the current one last)."""
        if self.out_dir is None or self._layout is None:
            return []
        return [p for p, _ in self._rotated] + [self.out_dir / CURRENT]

    @property
    def _from_memory(self) -> bool:
        """Read back from the ring: it holds every row, or there is no file to read."""
        return self._ring is not None and (len(self._ring) == self.samples or self.out_dir is None)

    def _rows_available(self) -> int:
        if self._from_memory:
            assert self._ring is not None
            return len(self._ring)
        if self.out_dir is None:
            return 0
        return sum(n for _, n in self._rotated) + self._rows

    def _blocks(self, numeric: Sequence[str], text: Sequence[str]) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The rows, oldest first, a block at a time: (floats, texts) of the asked columns."""
        assert self._layout is not None
        layout = self._layout
        if self._from_memory:
            assert self._ring is not None
            num, txt = self._ring.ordered()
            ni = [layout.numeric.index(c) for c in numeric]
            ti = [layout.text.index(c) for c in text]
            for start in range(0, len(num), _BLOCK):
                yield num[start : start + _BLOCK, ni], txt[start : start + _BLOCK, ti]
            return
        if self._fh is not None:
            self._fh.flush()
        pick_n = _picker([layout.columns.index(c) for c in numeric]) if numeric else None
        pick_t = _picker([layout.columns.index(c) for c in text]) if text else None
        intern: dict[str, str] = {}
        rows = _file_rows(self.files(), layout.columns)
        while block := list(islice(rows, _BLOCK)):
            num = np.array([pick_n(r) for r in block], dtype=float) if pick_n else np.empty((len(block), 0))
            txt = np.empty((len(block), len(text)), dtype=object)
            if pick_t:
                txt[:] = [[intern.setdefault(s, s) for s in pick_t(r)] for r in block]
            yield num, txt

    def as_arrays(self, columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The trend's columns (all, or those named): floats, or object arrays of text.

        From memory when the ring holds the whole run, else read back from the files on
        disk (all of them: only the newest ``keep`` files, if the run rotated). Without
        a file and with a partial ring: its newest rows.
        """
        if self._layout is None:
            return {}
        layout = self._layout
        wanted = layout.columns if columns is None else list(columns)
        unknown = [c for c in wanted if c not in layout.columns]
        if unknown:
            raise KeyError(f"no trend column {', '.join(unknown)}")
        numeric = [c for c in wanted if c in layout.numeric]
        text = [c for c in wanted if c in layout.text]
        nums, txts = [], []
        for num, txt in self._blocks(numeric, text):
            nums.append(num)
            txts.append(txt)
        num_all = np.concatenate(nums) if nums else np.empty((0, len(numeric)))
        txt_all = np.concatenate(txts) if txts else np.empty((0, len(text)), dtype=object)
        out = {c: num_all[:, i].copy() for i, c in enumerate(numeric)}
        out.update({c: txt_all[:, i].copy() for i, c in enumerate(text)})
        return {c: out[c] for c in wanted}

    def view(self) -> TrendView:
        """The columns as a read-only mapping that reads each one back when first asked
        for (``RunResult.trend``: a long run's trend is not loaded unless looked at)."""
        return TrendView(self)

    # ------------------------------------------------------------------ picture

    def plot(self, path: Path, title: str = "") -> None:
        """Y and R per loop on top, U with its parts below, read back from the trend.

        At most ``plot_points`` points per curve: a longer run is cut into equal runs of
        samples, each drawn as its first value with its min-max as a band, so a spike
        still shows and memory stays bounded (matplotlib, no display).
        """
        if self._layout is None or self._rows_available() == 0:
            raise ValueError("the trend has no samples to plot")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        layout = self._layout
        cols = ["t_min"]
        for pv, out in zip(layout.pvs, layout.outs):
            cols += [f"r_{pv}", pv, out, f"{out}_p", f"{out}_i", f"{out}_d", f"{out}_n"]
        total = self._rows_available()
        stride = max(1, math.ceil(total / self.options.plot_points))
        first, lo, hi = _decimate((num for num, _ in self._blocks(cols, [])), stride)
        c = {name: i for i, name in enumerate(cols)}
        t = first[:, 0]
        n = len(layout.pvs)
        fig, axes = plt.subplots(2, n, figsize=(6 * n, 6), sharex=True, squeeze=False)
        for i, (pv, out) in enumerate(zip(layout.pvs, layout.outs)):
            ax = axes[0][i]
            ax.step(t, first[:, c[f"r_{pv}"]], where="post", color="k", lw=1, label="setpoint")
            (line,) = ax.plot(t, first[:, c[pv]], lw=1.2, label=pv)
            if stride > 1:
                ax.fill_between(
                    t, lo[:, c[pv]], hi[:, c[pv]], color=line.get_color(), alpha=0.25, lw=0, label="min-max"
                )
            ax.set_title(f"{layout.loops[i]}: {pv}")
            ax.legend(loc="best", fontsize=8)
            ax.grid(alpha=0.3)
            ax = axes[1][i]
            (line,) = ax.step(t, first[:, c[out]], where="post", lw=1.2, label=f"{out} (total)")
            if stride > 1:
                ax.fill_between(t, lo[:, c[out]], hi[:, c[out]], step="post", color=line.get_color(), alpha=0.25, lw=0)
            uc = first[:, c[f"{out}_p"]] + first[:, c[f"{out}_i"]] + first[:, c[f"{out}_d"]]
            ax.step(t, uc, where="post", lw=0.8, label="PI part Uc")
            ax.step(t, first[:, c[f"{out}_n"]], where="post", lw=0.8, label="network part Un")
            ax.set_xlabel("time [min]")
            ax.legend(loc="best", fontsize=8)
            ax.grid(alpha=0.3)
        notes = [f"last {total} of {self.samples} samples (older files rotated away)"] if total < self.samples else []
        notes += [f"1 point per {stride} samples, band: their min-max"] if stride > 1 else []
        note = ", ".join(notes)
        if title or note:
            fig.suptitle(" - ".join(s for s in (title, note) if s))
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


class TrendView(Mapping[str, np.ndarray]):
    """The trend's columns, each read back (``TrendWriter.as_arrays``) on first access and
    then kept. Valid while the trend files stay on disk."""

    def __init__(self, trend: TrendWriter) -> None:
        self._trend = trend
        self._loaded: dict[str, np.ndarray] = {}

    def __getitem__(self, column: str) -> np.ndarray:
        if column not in self._loaded:
            if column not in self._trend.columns:
                raise KeyError(column)
            self._loaded[column] = self._trend.as_arrays([column])[column]
        return self._loaded[column]

    def __iter__(self) -> Iterator[str]:
        return iter(self._trend.columns)

    def __len__(self) -> int:
        return len(self._trend.columns)


def _decimate(blocks: Iterator[np.ndarray], stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows cut into runs of ``stride``: each run's first row, and its min and max per
    column (NaN ignored). Runs may cross block boundaries."""
    first: list[np.ndarray] = []
    lo: list[np.ndarray] = []
    hi: list[np.ndarray] = []
    seen = 0
    for block in blocks:
        n = len(block)
        if n == 0:
            continue
        head = (-seen) % stride  # rows that finish the run begun in the previous block
        if head:
            part = block[:head]
            lo[-1] = np.fmin(lo[-1], np.fmin.reduce(part, axis=0))
            hi[-1] = np.fmax(hi[-1], np.fmax.reduce(part, axis=0))
        starts = np.arange(head, n, stride)
        if len(starts):
            first.extend(block[starts])
            lo.extend(np.fmin.reduceat(block, starts, axis=0))
            hi.extend(np.fmax.reduceat(block, starts, axis=0))
        seen += n
    return np.array(first), np.array(lo), np.array(hi)


def _file_rows(files: Sequence[Path], columns: Sequence[str]) -> Iterator[list[str]]:
    """The data rows of the trend files in order, each file's header checked and skipped."""
    for path in files:
        try:
            fh = path.open(newline="", encoding="utf-8")
        except FileNotFoundError:  # removed by hand meanwhile: the rest is still worth reading
            continue
        with fh:
            reader = csv.reader(fh)
            if next(reader, None) != list(columns):
                raise ValueError(f"{path}: not a trend file of this run (its header differs)")
            yield from reader
