"""numpy's ``default_rng(seed).standard_normal`` stream, drawn inside compiled code.

The batch engine gives run ``b`` the noise ``default_rng(seeds[b])`` would
draw, so that any run of a batch can be rerun alone by the reference loop or by
``smartbeam run --seed``. Drawing it through numpy costs a Python call per run
(about 10 us to build the generator) and 10-20 ns per normal under the GIL:
more than the compiled loop itself. Here the same stream is computed in numba,
for many runs side by side:

- :func:`seed_lanes`: ``SeedSequence(seed)`` (numpy's hash-mixing entropy pool)
  and PCG64's seeding, for seeds below 2**64;
- :func:`normal_lanes`: one PCG64 step per run (128-bit LCG, XSL-RR output)
  and numpy's 256-layer ziggurat on it (the fast path across runs, the rare
  rejection and tail paths run by run).

numpy does not expose its ziggurat tables and they cannot be recomputed bit for
bit (they were generated once, by a method that is not documented). Rather than
copy them, :func:`tables` reads them from the installed numpy's own compiled
module, locating each table by its approximate values, and then checks the
whole construction against numpy on 131,072 draws. If anything differs (another
numpy, another algorithm) it returns ``None`` and the batch engine draws the
noise through numpy as before: slower, never different.
``tests/test_noise.py`` compares the streams over 1.3 million draws.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba as nb
import numpy as np

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")
_inline = nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")

_U32 = np.uint32
_U64 = np.uint64
# SeedSequence's hash constants (numpy.random.bit_generator).
_INIT_A, _MULT_A = _U32(0x43B0D7E5), _U32(0x931E8875)
_INIT_B, _MULT_B = _U32(0x8B51F9DD), _U32(0x58F38DED)
_MIX_L, _MIX_R = _U32(0xCA01F9DD), _U32(0x4973F715)
_SHIFT16 = _U32(16)
# PCG64's 128-bit multiplier, as high and low words.
_MUL_HI, _MUL_LO = _U64(0x2360ED051FC65DA4), _U64(0x4385DF649FCCF645)
_MASK32 = _U64(0xFFFFFFFF)
_MASK52 = _U64(0x000FFFFFFFFFFFFF)
#: Start of the ziggurat's tail, and its inverse (Marsaglia & Tsang's 256-layer constant).
ZIGGURAT_R = 3.6541528853610088
_INV_R = 1.0 / ZIGGURAT_R
_TO_DOUBLE = 1.0 / 9007199254740992.0  # 2**-53

#: Rows of the generator state array: PCG64 state (high, low word) and increment.
STATE_ROWS = 4


@_inline
def _hashmix(value, mult):
    value ^= mult
    mult = _U32(mult * _MULT_A)
    value = _U32(value * mult)
    return value ^ (value >> _SHIFT16), mult


@_jit
def _seed_words(seed):
    """``SeedSequence(seed).generate_state(4, np.uint64)`` for 0 <= seed < 2**64."""
    entropy = np.zeros(4, np.uint32)
    entropy[0] = _U32(seed & _MASK32)
    entropy[1] = _U32(seed >> _U64(32))
    pool = np.zeros(4, np.uint32)
    mult = _INIT_A
    # The pool takes the entropy words (one for seeds below 2**32, else two)
    # then hashed zeros; numpy's int-to-words conversion drops the zero high word.
    for i in range(4):
        pool[i], mult = _hashmix(entropy[i], mult)
    for src in range(4):
        for dst in range(4):
            if src != dst:
                h, mult = _hashmix(pool[src], mult)
                mixed = _U32(_U32(_MIX_L * pool[dst]) - _U32(_MIX_R * h))
                pool[dst] = mixed ^ (mixed >> _SHIFT16)
    words = np.zeros(4, np.uint64)
    mult = _INIT_B
    for i in range(8):
        v = pool[i % 4] ^ mult
        mult = _U32(mult * _MULT_B)
        v = _U32(v * mult)
        v ^= v >> _SHIFT16
        words[i // 2] |= _U64(v) << _U64(32 * (i % 2))
    return words


@_inline
def _mulhi(a, b):
    """High 64 bits of the 128-bit product a * b."""
    a_lo, a_hi = a & _MASK32, a >> _U64(32)
    b_lo, b_hi = b & _MASK32, b >> _U64(32)
    p1, p2 = a_lo * b_hi, a_hi * b_lo
    mid = ((a_lo * b_lo) >> _U64(32)) + (p1 & _MASK32) + (p2 & _MASK32)
    return a_hi * b_hi + (p1 >> _U64(32)) + (p2 >> _U64(32)) + (mid >> _U64(32))


@_inline
def _lcg(hi, lo, inc_hi, inc_lo):
    """(hi, lo) * multiplier + inc, modulo 2**128."""
    new_lo = lo * _MUL_LO
    new_hi = hi * _MUL_LO + lo * _MUL_HI + _mulhi(lo, _MUL_LO)
    out_lo = new_lo + inc_lo
    return new_hi + inc_hi + (_U64(1) if out_lo < new_lo else _U64(0)), out_lo


@_inline
def _next(state, ln):
    """Step run ``ln``'s PCG64 and return its 64-bit output."""
    hi, lo = _lcg(state[0, ln], state[1, ln], state[2, ln], state[3, ln])
    state[0, ln], state[1, ln] = hi, lo
    rot = hi >> _U64(58)
    x = hi ^ lo
    return (x >> rot) | (x << ((_U64(64) - rot) & _U64(63)))


@_inline
def _next_double(state, ln):
    return float(np.int64(_next(state, ln) >> _U64(11))) * _TO_DOUBLE


@_jit
def seed_lanes(seeds, state):
    """Seed run ``ln``'s PCG64 as ``default_rng(seeds[ln])`` does (seeds < 2**64).

    ``state`` has shape (STATE_ROWS, len(seeds)), dtype uint64.
    """
    for ln in range(seeds.shape[0]):
        w = _seed_words(seeds[ln])
        inc_hi = (w[2] << _U64(1)) | (w[3] >> _U64(63))
        inc_lo = (w[3] << _U64(1)) | _U64(1)
        hi, lo = _lcg(_U64(0), _U64(0), inc_hi, inc_lo)
        lo2 = lo + w[1]
        hi = hi + w[0] + (_U64(1) if lo2 < lo else _U64(0))
        hi, lo = _lcg(hi, lo2, inc_hi, inc_lo)
        state[0, ln], state[1, ln], state[2, ln], state[3, ln] = hi, lo, inc_hi, inc_lo


@_jit
def _normal_slow(state, ln, r, wi, ki, fi):
    """Finish one ziggurat draw whose first word ``r`` missed the fast path."""
    first = True
    while True:
        if not first:
            r = _next(state, ln)
        first = False
        idx = np.int64(r & _U64(0xFF))
        r >>= _U64(8)
        rabs = np.int64((r >> _U64(1)) & _MASK52)
        x = float(rabs) * wi[idx]
        if r & _U64(1):
            x = -x
        if rabs < ki[idx]:
            return x
        if idx == 0:
            while True:  # the tail beyond ZIGGURAT_R
                xx = -_INV_R * math.log1p(-_next_double(state, ln))
                yy = -math.log1p(-_next_double(state, ln))
                if yy + yy > xx * xx:
                    return -(ZIGGURAT_R + xx) if (rabs >> 8) & 1 else ZIGGURAT_R + xx
        elif (fi[idx - 1] - fi[idx]) * _next_double(state, ln) + fi[idx] < math.exp(-0.5 * x * x):
            return x


@_jit
def normal_lanes(state, wi, ki, fi, out, scratch, fast):
    """``out[ln]`` = next standard normal of run ``ln``, for every run.

    ``scratch`` (uint64) and ``fast`` (bool) are work arrays of the same length.
    """
    L = out.shape[0]
    # The generator step, in a loop of its own so that it vectorises across runs.
    for ln in range(L):
        scratch[ln] = _next(state, ln)
    for ln in range(L):
        r = scratch[ln]
        idx = r & _U64(0xFF)
        r >>= _U64(8)
        rabs = np.int64((r >> _U64(1)) & _MASK52)
        x = float(rabs) * wi[idx]
        out[ln] = -x if r & _U64(1) else x
        fast[ln] = rabs < ki[idx]
    for ln in range(L):
        if not fast[ln]:  # 1.5 % of draws (the mean of 1 - ki / 2**52)
            out[ln] = _normal_slow(state, ln, scratch[ln], wi, ki, fi)


@_jit
def fill_normal(state, wi, ki, fi, out):
    """``out[ln, ...]`` = run ``ln``'s next ``out[ln].size`` standard normals, in C order."""
    L = out.shape[0]
    flat = out.reshape((L, -1))
    draws = np.empty(L)
    scratch = np.empty(L, np.uint64)
    fast = np.empty(L, np.bool_)
    for j in range(flat.shape[1]):
        normal_lanes(state, wi, ki, fi, draws, scratch, fast)
        for ln in range(L):
            flat[ln, j] = draws[ln]


def _approximate_tables():
    """The ziggurat's tables from its definition, in double precision (locates numpy's)."""
    r = ZIGGURAT_R

    def f(x):
        return math.exp(-0.5 * x * x)

    area = r * f(r) + math.sqrt(math.pi / 2) * math.erfc(r / math.sqrt(2))
    x = np.zeros(256)
    x[255] = r
    for i in range(255, 1, -1):
        x[i - 1] = math.sqrt(-2 * math.log(f(x[i]) + area / x[i]))
    scale = 2.0**52
    wi = np.concatenate([[area / f(r)], x[1:]]) / scale
    fi = np.concatenate([[1.0], np.exp(-0.5 * x[1:] ** 2)])
    ki = np.concatenate([[r * f(r) / area], x[:-1] / x[1:]]) * scale
    return wi, ki, fi


def _locate(data: bytes, approx: np.ndarray, dtype: str, rtol: float = 1e-9):
    """The one 256-entry run of ``dtype`` words in ``data`` within ``rtol`` of ``approx``."""
    found = []
    for offset in range(8):
        count = (len(data) - offset) // 8
        words = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        with np.errstate(invalid="ignore", over="ignore"):
            values = words.astype(float)
            starts = np.flatnonzero(np.abs(values[: count - 255] - approx[0])
                                    <= rtol * abs(approx[0]))
            found += [words[s: s + 256].copy() for s in starts
                      if np.all(np.abs(values[s: s + 256] - approx) <= rtol * np.abs(approx))]
    return found[0] if len(found) == 1 else None


def _agrees_with_numpy(wi, ki, fi) -> bool:
    seeds = np.array([0, 1, 2**32 - 1, 2**32, 2**63 + 1, 2**64 - 1] + list(range(7, 33)),
                     dtype=np.uint64)
    state = np.empty((STATE_ROWS, seeds.size), np.uint64)
    seed_lanes(seeds, state)
    ours = np.empty((seeds.size, 4096))
    fill_normal(state, wi, ki, fi, ours)
    return all(np.array_equal(ours[i], np.random.default_rng(int(s)).standard_normal(4096))
               for i, s in enumerate(seeds))


@lru_cache(maxsize=1)
def tables():
    """The ziggurat tables ``(wi, ki, fi)`` of numpy's, or ``None`` if they cannot be found.

    Not ``None`` only if :func:`fill_normal` then reproduces
    ``default_rng(seed).standard_normal`` exactly for a set of test seeds.
    """
    try:
        from numpy.random import _generator

        with open(_generator.__file__, "rb") as fh:
            data = fh.read()
    except (ImportError, OSError):
        return None
    approx_wi, approx_ki, approx_fi = _approximate_tables()
    wi, fi = _locate(data, approx_wi, "<f8"), _locate(data, approx_fi, "<f8")
    ki = _locate(data, approx_ki, "<u8")
    if wi is None or ki is None or fi is None:
        return None
    found = (wi.astype(np.float64), ki.astype(np.int64), fi.astype(np.float64))
    return found if _agrees_with_numpy(*found) else None
