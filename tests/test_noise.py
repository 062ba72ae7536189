"""The compiled copy of numpy's normal stream (smartbeam_cli._noise) against numpy itself."""

import numpy as np
import pytest

from smartbeam_cli import _noise
from smartbeam_cli.batch import _generator_states, simulate_batch
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario

from .conftest import SCENARIOS

EDGE_SEEDS = [0, 1, 2, 2**31, 2**32 - 1, 2**32, 2**32 + 1, 2**63, 2**64 - 2, 2**64 - 1,
              12345678901234567890]


def _numpy_state(seed):
    pcg = np.random.default_rng(seed).bit_generator.state["state"]
    mask = 2**64 - 1
    return [pcg["state"] >> 64, pcg["state"] & mask, pcg["inc"] >> 64, pcg["inc"] & mask]


def test_seeding_matches_numpy_on_edge_and_random_seeds():
    seeds = EDGE_SEEDS + [int(s) for s in np.random.default_rng(7).integers(0, 2**63, 200)]
    state = np.empty((_noise.STATE_ROWS, len(seeds)), dtype=np.uint64)
    _noise.seed_lanes(np.array(seeds, dtype=np.uint64), state)
    for b, seed in enumerate(seeds):
        assert [int(w) for w in state[:, b]] == _numpy_state(seed), seed


def test_seeds_beyond_64_bits_take_numpys_seeding():
    seeds = [2**64, 2**70 + 3, 5]
    state = _generator_states(seeds)
    for b, seed in enumerate(seeds):
        assert [int(w) for w in state[:, b]] == _numpy_state(seed)


def test_tables_are_found_and_reproduce_numpy():
    assert _noise.tables() is not None, "this numpy's ziggurat was not reproduced"


def test_long_streams_equal_numpys_draw_for_draw():
    tables = _noise.tables()
    seeds = EDGE_SEEDS + list(range(100, 153))  # 64 runs side by side
    state = _generator_states(seeds)
    ours = np.empty((len(seeds), 20_000))
    _noise.fill_normal(state, *tables, ours)
    for b, seed in enumerate(seeds):
        np.testing.assert_array_equal(ours[b], np.random.default_rng(seed).standard_normal(20_000))
    # The draws went through every path of the ziggurat: the tail beyond its last
    # layer (|x| > R, about 1 in 3,900) and the wedges' rejection test.
    assert np.sum(np.abs(ours) > _noise.ZIGGURAT_R) > 100
    wi, ki, _ = tables
    assert ki[1] == 0  # layer 1 always takes the wedge test


def test_stream_continues_across_calls_like_one_generator():
    tables = _noise.tables()
    state = _generator_states([42, 43])
    first, second = np.empty((2, 3, 7)), np.empty((2, 1001))
    _noise.fill_normal(state, *tables, first)
    _noise.fill_normal(state, *tables, second)
    for b, seed in enumerate([42, 43]):
        g = np.random.default_rng(seed)
        np.testing.assert_array_equal(first[b], g.standard_normal((3, 7)))
        np.testing.assert_array_equal(second[b], g.standard_normal(1001))


def test_locate_refuses_missing_or_ambiguous_tables():
    approx = _noise._approximate_tables()[0]
    rng = np.random.default_rng(0)
    assert _noise._locate(rng.bytes(1 << 16), approx, "<f8") is None
    once = approx.astype("<f8").tobytes()
    assert _noise._locate(b"\0" * 24 + once + b"\0" * 8, approx, "<f8") is not None
    assert _noise._locate(once + b"\1" * 8 + once, approx, "<f8") is None


@pytest.fixture(scope="module")
def fused_case():
    return case(build(load_scenario(SCENARIOS / "fused_hosm.yaml")))


def test_batch_without_the_compiled_generator_gives_the_same_numbers(fused_case, monkeypatch):
    # numpy draws the noise where _noise cannot; seeds beyond 64 bits are seeded by numpy.
    seeds = list(range(70)) + [2**64 - 1, 2**70]
    in_loop = simulate_batch([fused_case], seeds).metrics
    monkeypatch.setattr(_noise, "tables", lambda: None)
    by_numpy = simulate_batch([fused_case], seeds).metrics
    np.testing.assert_array_equal(in_loop, by_numpy)



def test_seed_types_do_not_change_the_numbers(fused_case):
    # 64-bit seeds take the uint64 fast path; a batch with a larger seed holds them as
    # Python ints and seeds every run through numpy; the numbers must not depend on that.
    alone = simulate_batch([fused_case], [5, 2**64 - 1]).metrics
    mixed = simulate_batch([fused_case], [5, 2**64 + 1, 2**64 - 1]).metrics
    from_array = simulate_batch([fused_case], np.array([5, 2**64 - 1], dtype=np.uint64)).metrics
    from_range = simulate_batch([fused_case], range(5, 6)).metrics
    np.testing.assert_array_equal(mixed[[0, 2]], alone)
    np.testing.assert_array_equal(from_array, alone)
    np.testing.assert_array_equal(from_range, alone[:1])


def test_negative_seed_is_refused_as_numpy_refuses_it(fused_case):
    with pytest.raises(ValueError):
        np.random.default_rng(-1)
    with pytest.raises(ValueError):
        simulate_batch([fused_case], [3, -1])
