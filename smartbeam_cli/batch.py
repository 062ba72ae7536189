"""The batch engine: many independent runs of one or more loops, in one compiled loop.

A *run* is one loop (its blocks and disturbance) with one noise seed. Runs of
loops that share the number of states, sensors and samples are packed into
arrays and simulated together by the compiled loop of their shape
(:func:`smartbeam_cli._kernel.kernel`):
runs of one loop side by side in blocks of ``LANES``, blocks on threads over
the cores. Each run's noise is the stream of
``numpy.random.default_rng(seed).standard_normal`` exactly, as the reference
loop (:func:`smartbeam_cli.engine.simulate`) draws it, so any run of a batch
can be rerun alone, by the reference loop or by ``smartbeam run --seed``. The
compiled loop draws it itself (:mod:`smartbeam_cli._noise`); where that module
cannot reproduce numpy's stream, numpy draws it, in threads beside the loop.

Only the metrics are kept for a batch; :func:`simulate_one` also records every
signal of a single run.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from smartbeam_cli import _kernel as K
from smartbeam_cli import _noise
from smartbeam_cli.baseline import DIVERGED, attenuation, baseline, open_loop_stable
from smartbeam_cli.engine import LoopCase, SimulationResult
from smartbeam_cli.errors import DesignError, SimulationError
from smartbeam_cli.faults import fault_table
from smartbeam_cli.fusion import MinimumVarianceFusion
from smartbeam_cli.metrics import BASE_METRICS, metric_names, rejected_metric

#: Runs simulated per call of the kernel: bounds the memory of the noise draws where
#: numpy draws them (chunk x (N + 1) x m doubles: 16 MB for 1000 samples and 2
#: sensors) and the time a call cannot be interrupted. Where the loop draws its own
#: noise, 8192 ran no faster than 1024 (three process pairs, within 3 %).
CHUNK = 1024
#: Noise draws (runs x samples x sensors) from which the compiled loop draws its own
#: noise (:mod:`smartbeam_cli._noise`); below, numpy draws it, in threads beside the
#: loop. The compiled draw must first compile its seeding and checking functions (~4 s
#: on a fresh install, once); numpy's draw costs the batch ~2-3x the loop's time (1000
#: samples, 2 sensors: 1,000 runs ~40 ms more; benchmarks/bench_loop.py times both). The
#: numbers are the same either way (tests/test_batch.py).
DRAW_IN_LOOP_FROM = 2 * 10**6

_FF = {"none": K.FF_NONE, "estimated": K.FF_ESTIMATED, "measured": K.FF_MEASURED}
_BLOCKS = {K.FAIL_OBSERVER: "observer (state estimate)", K.FAIL_CONTROLLER:
           "controller (control input)", K.FAIL_PLANT: "plant (state)"}


#: The metrics of every run, in file order: the kernel's, then the attenuation against
#: the open-loop baseline; a batch adds one ``segment_<i>_attenuation_db`` per segment.
METRICS = BASE_METRICS
assert METRICS[:len(K.METRICS)] == K.METRICS, "the kernel writes the first metrics in order"


@dataclass
class BatchResult:
    """Metrics of every run of a batch.

    Attributes
    ----------
    metrics : ndarray (B, len(names))
        One row per run, columns ``names`` (NaN for a failed run).
    failed_sample : ndarray (B,) of int
        Sample at which a run stopped, -1 if it finished.
    messages : list of str or None
        Why each failed run stopped (``None`` for a finished run).
    names : tuple of str
        :data:`METRICS`, then ``segment_<i>_attenuation_db`` for the most segments of
        the batch's loops (NaN for a loop with fewer).
    """

    metrics: np.ndarray
    failed_sample: np.ndarray
    messages: list
    names: tuple = METRICS

    def column(self, name: str) -> np.ndarray:
        """The metric ``name`` of every run."""
        return self.metrics[:, self.names.index(name)]

    def as_dicts(self) -> list[dict[str, float]]:
        """One ``{metric: value}`` per run."""
        return [dict(zip(self.names, map(float, row), strict=True)) for row in self.metrics]


def _shape(case: LoopCase) -> tuple[int, int, int, int, int]:
    """``(n, m, N, NO, NV)``: the compiled loop a case needs (see :func:`_kernel.kernel`)."""
    loop = case.loop
    pack = loop.observer.packing()
    # With a design model other than the plant, the smaller of the two is padded with
    # zeros to the larger: a padded plant state stays 0, a padded estimate reaches
    # neither the control nor y_hat.
    n = max(loop.plant.n, loop.model.n)
    no = pack["Aw"].shape[0]
    # Observers with a disturbance model share one shape (n + 2): padding w with zeros
    # changes no number, and each unrolled shape costs ~15 s of compiling on first use. The
    # estimate x_hat is w's first n entries, so w has at least n.
    no = n if no <= n else n + 2 * ((no - n + 1) // 2)
    return n, len(loop.sensors), len(case.disturbance), no, pack["H"].shape[0]


def _padded(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` in the top-left corner of zeros of ``shape`` (``a`` itself if it has the shape)."""
    a = np.asarray(a)
    if a.shape == shape:
        return a  # the common case; the caller copies it into its packed array
    out = np.zeros(shape)
    out[tuple(slice(0, k) for k in a.shape)] = a
    return out


#: The kernel arguments that depend on the loop alone (:func:`_loop_row`).
_LOOP_ROW = tuple(name for name in K.LOOP_ARGS if name not in ("x0", "wh0", "bound", "d",
                                                               "seg_end"))
_FAULT_TABLES = ("f_offset", "f_scale", "f_stuck", "f_present")
#: (id of the loop, shape) -> (loop, row) of the loops packed lately (the loop kept so
#: that its id is not reused while the entry lives).
_ROWS: dict = {}


def _loop_row(case: LoopCase, shape: tuple[int, int, int, int, int]) -> dict:
    """The loop-level kernel arguments of ``case``'s loop, each with a leading axis of 1."""
    loop = case.loop
    key = (id(loop), shape)
    hit = _ROWS.get(key)
    if hit is not None and hit[0] is loop:
        return hit[1]
    n, m, N, no, nv = shape
    p = loop.plant
    row = {
        "Phi": _padded(p.Phi, (n, n)), "Cy": _padded(p.C[0], (n,)),
        "Gam": _padded(p.Gamma[:, 0], (n,)), "Ed": _padded(p.E_d[:, 0], (n,)),
        "rows": _padded(loop.sensors.rows, (m, n)), "Cyh": _padded(loop.model.C[0], (n,)),
        "obs_rows": _padded(loop.model_rows, (m, n)),
        "std": np.sqrt(loop.sensors.variances), "weights": loop.observer_input.weights,
        "obs_row": _padded(np.asarray(loop.observer_input.row), (no,)),
    }
    obs = loop.observer.packing()
    row.update(obs_step=np.int64(obs["step"]), vector=np.bool_(obs["vector"]),
               has_dh=np.bool_(obs["has_estimate"]), H=_padded(obs["H"], (nv, no)),
               Aw=_padded(obs["Aw"], (no, no)), Bw=_padded(obs["Bw"], (no,)),
               M=_padded(obs["M"], (no, nv)), G=_padded(obs["G"], (no, nv)),
               Dprev=_padded(obs["Dprev"], (no,)), Dff=_padded(obs["Dff"], (no,)),
               st=obs["st"])
    ctrl = loop.controller.packing(loop.model.n)
    row.update(ctrl_step=np.int64(ctrl["step"]), sliding=np.bool_(ctrl["sliding"]),
               c=_padded(ctrl["c"], (n,)), F=_padded(ctrl["F"], (n,)),
               gamma=float(ctrl["gamma"]), d_gain=float(ctrl["d_gain"]),
               ff=np.int64(_FF[loop.controller.feedforward]),
               adc_step=loop.sensors.adc_step, adc_range=loop.sensors.adc_range)
    # A loop without faults builds no table (one row of "no fault"): a run's packing is
    # on its path.
    table = (fault_table(loop.sensors.faults, p.tau, N + 1) if any(loop.sensors.faults)
             else None)
    faulty = table is not None and table.any
    row.update(faulty=np.bool_(faulty),
               f_offset=table.offset if faulty else np.zeros((1, m)),
               f_scale=table.noise_scale if faulty else np.ones((1, m)),
               f_stuck=table.stuck if faulty else np.zeros((1, m)),
               f_present=table.present if faulty else np.ones((1, m)))
    gating = loop.gating
    row.update(gated=np.bool_(gating is not None),
               gate_thr=0.0 if gating is None else float(gating.threshold),
               gate_var=np.zeros(m) if gating is None else gating.variances)
    act = loop.actuation
    row.update(delay=np.int64(act.delay), du_max=float(act.step_bound),
               u_max=float(act.u_max))
    dtypes = {"obs_step": np.int64, "ctrl_step": np.int64, "ff": np.int64, "delay": np.int64,
              "vector": np.bool_, "has_dh": np.bool_, "sliding": np.bool_, "faulty": np.bool_,
              "gated": np.bool_}
    # C order whatever the block built (a transposed gain is Fortran-ordered): numba
    # compiles the loop once per argument layout, and a second layout cost a second
    # compile (~18 s) wherever a Kalman filter's loop ran after the paper's.
    row = {name: np.array(row[name], dtype=dtypes.get(name, float), order="C")[None]
           for name in _LOOP_ROW}
    if len(_ROWS) >= 64:
        _ROWS.pop(next(iter(_ROWS)))
    _ROWS[key] = (loop, row)
    return row


class _Packed:
    """Loop-level arrays of a list of LoopCases of one shape, first axis the loop.

    Each block describes its compiled step (``packing()`` of the observer and the
    controller); this class only lays the steps out as the kernel's arguments
    (:data:`smartbeam_cli._kernel.LOOP_ARGS`). What depends on the loop alone is
    packed once per loop (:func:`_loop_row`, remembered: a stepped-sine FRF runs one
    loop at every frequency); the run's start, bound, disturbance and segments per case.
    """

    def __init__(self, cases: Sequence[LoopCase]):
        if any(c.control_drive is not None for c in cases):
            raise DesignError("loop.control_drive runs in the reference loop only (smartbeam "
                              "run with --engine reference or auto)", key="loop.control_drive")
        if not cases:
            raise DesignError("a batch needs at least one loop")
        shapes = {_shape(c) for c in cases}
        if len(shapes) != 1:
            raise DesignError("loops packed together must share the number of states, "
                              f"sensors, samples and the observer's shape; got {sorted(shapes)}")
        shape, = shapes
        n, m, N, no, nv = shape
        L = len(cases)
        self.n, self.m, self.N, self.no, self.nv = n, m, N, no, nv
        rows = [_loop_row(c, shape) for c in cases]
        if L == 1:  # read only: the kernel writes none of its inputs
            self.__dict__.update(rows[0])
        else:
            # Fault tables over the N + 1 readings where any loop has a fault, else one row.
            F = max(row["f_offset"].shape[1] for row in rows)
            for name in _LOOP_ROW:
                parts = [row[name] for row in rows]
                if name in _FAULT_TABLES:
                    parts = [np.broadcast_to(a, (1, F, m)) for a in parts]
                setattr(self, name, np.concatenate(parts))
        self.n_segments = max(len(c.segments) for c in cases)
        self.seg_end = np.full((L, self.n_segments), -1, dtype=np.int64)
        self.x0, self.wh0, self.bound, self.d = (np.zeros((L, n)), np.zeros((L, no)),
                                                 np.zeros(L), np.zeros((L, N)))
        for j, case in enumerate(cases):
            self.x0[j] = _padded(np.asarray(case.x0, dtype=float), (n,))
            self.wh0[j] = _padded(np.asarray(case.x_hat0), (no,))
            self.bound[j] = case.bound
            self.d[j] = case.disturbance
            ends = case.segments  # a few ints: checked in Python (numpy's diff took ~15 us)
            if (len(ends) == 0 or ends[-1] != N or ends[0] < 1
                    or any(b <= a for a, b in itertools.pairwise(ends))):
                raise DesignError(f"segment ends {case.segments} do not cover the {N} samples")
            self.seg_end[j, :len(ends)] = ends

    def loop_args(self):
        return tuple(getattr(self, name) for name in K.LOOP_ARGS)

    def one(self, j: int):
        return tuple(a[j] for a in self.loop_args())

    def kernel(self, work: int) -> K.Kernel:
        """The compiled loop for ``work`` sample-steps of this shape (:func:`kernel_for`)."""
        return kernel_for(self.n, self.m, self.no, self.nv, work)


#: Sample-steps of one call above which the unrolled loop of its shape is compiled even
#: where the looped one is compiled already: compiling it costs ~15 s once (cached by
#: numba), and it saves ~100 ns a sample-step at 4 states (benchmarks/last_run.md, "Model
#: size"): 2e7 sample-steps are ~2.7 s of the looped loop.
UNROLL_WORK = 20_000_000


def _kernel_key(shape: tuple[int, int, int, int] | None) -> dict:
    """What numba's cache of a loop depends on (``shape`` None: the looped loop, every shape).

    Its index checks _kernel.py's time stamp and size, numba's version and the CPU it
    compiled for; a different NUMBA_CACHE_DIR is another cache.
    """
    src = os.stat(K.__file__)
    return {"shape": "looped" if shape is None else list(shape), **_target(),
            "source": [src.st_mtime_ns, src.st_size],
            "numba_cache": os.environ.get("NUMBA_CACHE_DIR", "")}


#: (cache folder, shape or None) of the loops known compiled, in this process: each
#: look-up in smartbeam's cache costs ~0.2 ms (a stat, a file, a SHA-256), and
#: kernel_for runs for every batch and every recorded run (a stepped-sine FRF: one a
#: frequency). A loop once compiled stays so for the process.
_KNOWN: set = set()


def _compiled(shape: tuple[int, int, int, int] | None, folder: Path | None) -> bool:
    """Whether smartbeam's cache says the loop of ``shape`` (None: looped) is compiled.

    ``folder`` is the cache's (:func:`smartbeam_cli.cache.cache_dir`; None: it is off).
    """
    from smartbeam_cli import cache

    where = (folder, shape)
    if folder is None:  # the cache off: nothing is remembered
        return False
    if where not in _KNOWN and cache.marked("kernel", _kernel_key(shape)):
        _KNOWN.add(where)
    return where in _KNOWN


def _remember(shape: tuple[int, int, int, int] | None, folder: Path | None) -> None:
    """Mark the loop of ``shape`` (None: looped) compiled, in smartbeam's cache in ``folder``."""
    from smartbeam_cli import cache

    where = (folder, shape)
    if folder is not None and where not in _KNOWN:
        cache.mark("kernel", _kernel_key(shape))
        _KNOWN.add(where)


@functools.cache
def _target() -> dict:
    """The version of numba and the CPU it compiles for."""
    import llvmlite.binding as llvm
    import numba

    return {"numba": numba.__version__, "cpu": numba.config.CPU_NAME or llvm.get_host_cpu_name(),
            "features": numba.config.CPU_FEATURES or llvm.get_host_cpu_features().flatten()}


def kernel_for(n: int, m: int, no: int, nv: int, work: int) -> K.Kernel:
    """The compiled loop to run ``work`` sample-steps of a shape: the one that waits least.

    Up to :data:`_kernel.WIDE_STATES` states there are two loops of the same source,
    giving the same numbers bit for bit (tests/test_batch.py): the unrolled one,
    compiled per shape (~15 s on a 2-core machine), and the looped one, ~4x slower per
    sample-step and slower to compile (~19 s), but one compile serves every shape.
    smartbeam's cache remembers which are compiled on this machine
    (:func:`smartbeam_cli.cache.mark`). In order:

    1. beyond ``WIDE_STATES`` states, the looped one (the only one);
    2. this shape's unrolled one, if it is compiled;
    3. the unrolled one, if the call's work pays for compiling it (:data:`UNROLL_WORK`);
    4. the looped one, if it is compiled (a small run of a new shape waits for no compile);
    5. else the unrolled one, the quicker to compile.
    """
    from smartbeam_cli import cache

    folder = cache.cache_dir()  # read once: kernel_for is on every recorded run's path
    if n > K.WIDE_STATES:
        _remember(None, folder)
        return K.kernel(n, m, no, nv)
    shape = (n, m, no, nv)
    if _compiled(shape, folder) or work >= UNROLL_WORK or not _compiled(None, folder):
        _remember(shape, folder)
        return K.kernel(n, m, no, nv)
    return K.kernel(n, m, no, nv, unrolled=False)


def expect_looped() -> None:
    """Say that this process will compile the looped loop anyway.

    Called where a beam beyond :data:`_kernel.WIDE_STATES` states is to run (reproduce's
    physical beams): small runs of every other shape then take the looped loop too
    (:func:`kernel_for`'s rule 4), one compile instead of one per shape
    (benchmarks/last_run.md, "First use").
    """
    from smartbeam_cli import cache

    _remember(None, cache.cache_dir())


def _draw(seeds, N: int, m: int, out: np.ndarray) -> None:
    """Standard-normal noise of each seed's run, as ``SensorArray.draw_noise`` draws it.

    ``out`` has shape (blocks, LANES, N + 1, m); seed ``b`` fills block ``b // LANES``,
    lane ``b % LANES``, in place (contiguous: no temporary, no strided copy).
    """
    for b, seed in enumerate(seeds):
        np.random.default_rng(seed).standard_normal(out=out[b // K.LANES, b % K.LANES])


def _seed_array(seeds) -> np.ndarray:
    """``seeds`` as uint64 if they all lie in [0, 2**64) (the usual case), else Python ints.

    An array, not a list, so that reordering 10^5 seeds is one indexing operation
    (a list comprehension over them took ~10 ms of a 1e5-run batch's ~0.8 s).
    """
    if not hasattr(seeds, "__len__"):
        seeds = list(seeds)
    try:
        return np.fromiter(seeds, dtype=np.uint64, count=len(seeds))
    except (OverflowError, ValueError, TypeError):
        return np.array([int(s) for s in seeds], dtype=object)


def _generator_states(seeds) -> np.ndarray:
    """PCG64 state of ``default_rng(seed)`` for each seed, shape (STATE_ROWS, len(seeds))."""
    if not isinstance(seeds, np.ndarray):
        seeds = _seed_array(seeds)
    state = np.empty((_noise.STATE_ROWS, len(seeds)), dtype=np.uint64)
    if seeds.dtype == np.uint64:
        _noise.seed_lanes(seeds, state)
        return state
    for b, seed in enumerate(seeds):  # numba's seeding covers 64-bit seeds only
        pcg = np.random.default_rng(seed).bit_generator.state["state"]
        for row, word in enumerate((pcg["state"] >> 64, pcg["state"], pcg["inc"] >> 64,
                                    pcg["inc"])):
            state[row, b] = word & (2**64 - 1)
    return state


_NO_STATE = np.empty((_noise.STATE_ROWS, 0), dtype=np.uint64)
_NO_TABLES = (np.zeros(256), np.zeros(256, dtype=np.int64), np.zeros(256))
#: The record flag and empty signal arrays of a batch (only a single run records).
_NO_RECORD = (False, np.empty((0, 0)), np.empty((0, 0)), np.empty((0, 0)), *(np.empty(0),) * 6)


def _message(k: int, block: int, reason: int, tau: float, bound: float) -> str:
    what = ("became non-finite" if reason == K.NONFINITE
            else f"exceeds the bound {bound:g}: {DIVERGED}")
    return f"sample {k} (t = {k * tau:.6g} s): {_BLOCKS[block]} {what}"


def simulate_batch(cases: Sequence[LoopCase], seeds: Sequence[int],
                   loop_index: Sequence[int] | None = None, jobs: int | None = None) -> BatchResult:
    """Simulate run ``b`` = loop ``cases[loop_index[b]]`` with noise seed ``seeds[b]``.

    Parameters
    ----------
    cases : sequence of LoopCase
        The distinct loops. Loops of one shape (states, sensors, samples, observer
        states and channels) run together; each shape has its own compiled loop.
    seeds : sequence of int
        One noise seed per run.
    loop_index : sequence of int, optional
        Which case each run simulates (default: run ``b`` uses ``cases[0]``).
    jobs : int, optional
        Threads drawing the noise through numpy while the compiled loop runs,
        where the loop cannot draw it itself (default: one per core); the loop
        runs on numba's thread pool (``NUMBA_NUM_THREADS``,
        see :func:`set_threads`). The numbers do not depend on either.

    Returns
    -------
    BatchResult
        A failed run (non-finite or out-of-bound signal) has NaN metrics and a
        message; the others are unaffected.
    """
    if not cases:
        raise DesignError("a batch needs at least one loop")
    jobs = (os.cpu_count() or 1) if jobs is None else jobs
    seeds = _seed_array(seeds)
    B = len(seeds)
    index = np.zeros(B, dtype=np.int64) if loop_index is None else np.asarray(
        loop_index, dtype=np.int64)
    if index.shape != (B,) or (B and (index.min() < 0 or index.max() >= len(cases))):
        raise DesignError("loop_index must give one valid case per seed")
    shapes = [_shape(c) for c in cases]
    if len(set(shapes)) == 1:
        return _simulate_shape(cases, seeds, index, jobs)
    # Loops of different shapes run through their own compiled loops, one after another.
    names = metric_names(max(len(c.segments) for c in cases), _gated_names(cases))
    metrics = np.full((B, len(names)), np.nan)
    failed = np.full(B, -1, dtype=np.int64)
    messages = [None] * B
    for shape in dict.fromkeys(shapes):
        members = [j for j, sh in enumerate(shapes) if sh == shape]
        runs = np.flatnonzero(np.isin(index, members))
        if not len(runs):
            continue
        local = np.searchsorted(members, index[runs])
        part = _simulate_shape([cases[j] for j in members], seeds[runs], local, jobs)
        metrics[np.ix_(runs, [names.index(x) for x in part.names])] = part.metrics
        failed[runs] = part.failed_sample
        for r, message in zip(runs, part.messages, strict=True):
            messages[r] = message
    return BatchResult(metrics, failed, messages, names)


def _simulate_shape(cases, seeds, index, jobs) -> BatchResult:
    """:func:`simulate_batch` of loops that share one compiled loop (:func:`_shape`)."""
    packed = _Packed(cases)
    B = len(seeds)
    # Runs of one loop are simulated side by side in blocks of LANES; a block
    # never mixes loops, so runs are grouped by loop first (order restores them).
    order = np.argsort(index, kind="stable")
    sorted_index = index[order]
    sorted_seeds = seeds[order]
    blocks = []  # (loop, start, size) over the sorted runs
    for j in np.unique(sorted_index):
        first, last = np.searchsorted(sorted_index, [j, j + 1])
        blocks += [(j, s, min(K.LANES, last - s)) for s in range(first, last, K.LANES)]
    metrics = np.empty((B, len(K.METRICS)))
    seg_ise = np.full((B, packed.n_segments), np.nan)
    status = np.empty((B, 3), dtype=np.int64)
    N, m = packed.N, packed.m
    rej = np.zeros((B, m))
    per_chunk = max(1, CHUNK // K.LANES)
    chunks = [blocks[i: i + per_chunk] for i in range(0, len(blocks), per_chunk)]
    tables = _noise.tables() if B * (N + 1) * m >= DRAW_IN_LOOP_FROM else None
    run_blocks = packed.kernel(B * packed.N).run_blocks
    if tables is not None:
        state = _generator_states(sorted_seeds)
        for chunk in chunks:
            loops, starts, sizes = (np.array(col, dtype=np.int64)
                                    for col in zip(*chunk, strict=True))
            rng = np.zeros((len(chunk), _noise.STATE_ROWS, K.LANES), dtype=np.uint64)
            for bi, (_, start, size) in enumerate(chunk):
                rng[bi, :, :size] = state[:, start: start + size]
            run_blocks(loops, starts, sizes, *packed.loop_args(),
                       np.empty((len(chunk), 0, 0, 0)), rng, *tables, metrics, seg_ise, rej,
                       status, *_NO_RECORD)
        return _result(metrics, seg_ise, rej, status, order, index, cases)
    buffers = [np.zeros((min(per_chunk, len(blocks)), K.LANES, N + 1, m)) for _ in range(2)]

    def draw_block(i, bi):
        _, start, size = chunks[i][bi]
        _draw(sorted_seeds[start: start + size], N, m, buffers[i % 2][bi: bi + 1])

    # Double buffering: chunk i + 1's noise is drawn by `jobs` threads (numpy
    # releases the GIL while it fills) while the compiled loop runs chunk i.
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        def submit(i):
            return [pool.submit(draw_block, i, bi) for bi in range(len(chunks[i]))]

        pending = submit(0) if chunks else []
        for i, chunk in enumerate(chunks):
            for f in pending:
                f.result()
            noise = buffers[i % 2]
            pending = submit(i + 1) if i + 1 < len(chunks) else []
            loops, starts, sizes = (np.array(col, dtype=np.int64)
                                    for col in zip(*chunk, strict=True))
            run_blocks(loops, starts, sizes, *packed.loop_args(), noise,
                       np.empty((len(chunk), _noise.STATE_ROWS, 0), dtype=np.uint64),
                       *_NO_TABLES, metrics, seg_ise, rej, status, *_NO_RECORD)
    return _result(metrics, seg_ise, rej, status, order, index, cases)


def _gated_names(cases) -> tuple[str, ...]:
    """The sensor names of the loops with gating, in order of first appearance."""
    names: dict[str, None] = {}
    for c in cases:
        if c.loop.gating is not None:
            names.update(dict.fromkeys(c.loop.sensors.names))
    return tuple(names)


def _with_attenuation(metrics, seg_ise, rej, index, cases) -> tuple[np.ndarray, tuple]:
    """The kernel's metrics with the attenuation against each loop's open-loop baseline.

    Loops with gating add each sensor's rejected fraction.
    """
    gated = _gated_names(cases)
    names = metric_names(seg_ise.shape[1], gated)
    out = np.full((len(metrics), len(names)), np.nan)
    out[:, :metrics.shape[1]] = metrics
    col = {name: c for c, name in enumerate(names)}
    ise, iae, peak = (metrics[:, K.METRICS.index(name)]
                      for name in ("output_ise", "output_iae", "max_abs_output"))
    for j in np.unique(index):
        runs = np.flatnonzero(index == j)
        S = len(cases[j].segments)
        versus = attenuation(ise[runs], iae[runs], peak[runs], seg_ise[runs, :S],
                             baseline(cases[j]), cases[j].open_loop)
        for name, values in versus.items():
            out[runs, col[name]] = values
        loop = cases[j].loop
        if loop.design is not None:  # x_hat and x in different coordinates: no state error
            out[runs, col["state_error_rms"]] = np.nan
        if loop.gating is not None:
            for i, sensor in enumerate(loop.sensors.names):
                out[runs, col[rejected_metric(sensor)]] = rej[runs, i]
    return out, names


def _result(metrics, seg_ise, rej, status, order, index, cases) -> BatchResult:
    """The BatchResult of runs simulated in ``order``, put back in the caller's order."""
    if np.any(order != np.arange(len(order))):  # runs were regrouped by loop
        inverse = np.empty(len(order), dtype=np.int64)
        inverse[order] = np.arange(len(order))
        metrics, seg_ise, status = metrics[inverse], seg_ise[inverse], status[inverse]
        rej = rej[inverse]
    metrics, names = _with_attenuation(metrics, seg_ise, rej, index, cases)
    messages = [None] * len(order)
    for b in np.flatnonzero(status[:, 0] >= 0):  # only failed runs have a message
        k, block, reason = map(int, status[b])
        loop_case = cases[index[b]]
        messages[b] = _message(k, block, reason, loop_case.loop.plant.tau, loop_case.bound)
    return BatchResult(metrics, status[:, 0].copy(), messages, names)


def simulate_product(cases: Sequence[LoopCase], seeds: Sequence[int],
                     jobs: int | None = None) -> BatchResult:
    """Every case with every seed: run ``j * len(seeds) + r`` is case j with ``seeds[r]``.

    The same seed for every case pairs the realisations (common random numbers).
    """
    seeds = list(seeds)
    return simulate_batch(cases, seeds * len(cases),
                          np.repeat(np.arange(len(cases)), len(seeds)), jobs=jobs)


def prepare(case: LoopCase, work: int = 0) -> None:
    """Compile, or load from numba's cache, the loop that ``work`` sample-steps will use.

    The loop of ``case``'s shape that :func:`kernel_for` chooses for that work. Runs
    ``case`` for two samples through the batch engine. The first call after installing
    compiles (15-25 s on 2 cores); later ones load the cached code (~0.3 s). Call it
    before starting worker processes, so that they load the code instead of each
    compiling it.
    """
    kernel_for(*_shape(case)[:2], *_shape(case)[3:], work)  # marks the unrolled one's use
    short = dataclasses.replace(case, disturbance=np.asarray(case.disturbance)[:2],
                                segment_ends=())
    simulate_batch([short], [0])


def simulate_one(case: LoopCase, seed: int, with_baseline: bool = True) -> SimulationResult:
    """Simulate one run with the compiled loop and record every signal.

    Same interface and numbers as :func:`smartbeam_cli.engine.simulate` with
    ``numpy.random.default_rng(seed)``. Without ``with_baseline`` the open-loop
    baseline ``y_open_loop`` is left NaN (the frequency response simulates its own).

    Raises
    ------
    SimulationError
        Naming the sample, time and block that failed.
    """
    packed = _Packed([case])
    n, m, N = packed.n, packed.m, packed.N
    noise = np.random.default_rng(seed).standard_normal((1, N + 1, m))
    metrics = np.empty((1, len(K.METRICS)))
    seg_ise = np.full((1, packed.n_segments), np.nan)
    status = np.empty((1, 3), dtype=np.int64)
    x, x_hat, z = np.zeros((N, n)), np.zeros((N, n)), np.zeros((N, m))
    y_meas, u, s = np.zeros(N), np.zeros(N), np.full(N, np.nan)
    u_cmd, rej = np.zeros(N), np.zeros((1, m))
    d_hat, innovation = np.full(N, np.nan), np.zeros(N)
    one = np.zeros(1, dtype=np.int64)
    packed.kernel(N).run_blocks(one, one, np.ones(1, dtype=np.int64), *packed.loop_args(),
                               noise[None], _NO_STATE[None], *_NO_TABLES, metrics, seg_ise, rej,
                               status, True, x, x_hat, z, y_meas, u, u_cmd, s, d_hat,
                               innovation)
    status = status[0]
    if status[0] >= 0:
        raise SimulationError(_message(int(status[0]), int(status[1]), int(status[2]),
                                       case.loop.plant.tau, case.bound))
    loop = case.loop
    x, x_hat = x[:, :loop.plant.n], x_hat[:, :loop.model.n]  # the padding of _shape
    base = baseline(case) if with_baseline else None
    return SimulationResult(
        t=np.arange(N) * loop.plant.tau, d=np.asarray(case.disturbance, dtype=float), x=x,
        x_hat=x_hat, y=x @ loop.plant.C[0], y_hat=x_hat @ loop.model.C[0], y_meas=y_meas, z=z,
        u=u, s=s, d_hat=d_hat,
        innovation=innovation, u_command=u_cmd,
        actuated=loop.actuation.limited or loop.actuation.delay > 0,
        saturation_fraction=float(metrics[0, K.METRICS.index("saturation_fraction")]),
        rejected_fraction=rej[0] if loop.gating is not None else None,
        y_open_loop=base.y if with_baseline else np.full(N, np.nan),
        segment_ends=case.segments, open_loop=case.open_loop,
        open_loop_stable=base.stable if with_baseline else open_loop_stable(loop.plant.Phi),
        sensor_names=list(loop.sensors.names),
        fused=isinstance(loop.observer_input, MinimumVarianceFusion),
        separate_design=loop.design is not None)
