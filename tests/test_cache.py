"""The on-disk cache of scipy results: same bits, recomputed when missing or corrupt."""

import numpy as np
import pytest
import scipy.signal

from smartbeam_cli import cache
from smartbeam_cli.plant import paper_beam


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("SMARTBEAM_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.delenv("SMARTBEAM_NO_CACHE", raising=False)
    monkeypatch.setattr(cache, "_MEMORY", {})  # as in a new process
    return tmp_path / "c"


def counting(result):
    calls = []

    def compute():
        calls.append(1)
        return result
    return compute, calls


def test_hit_returns_the_same_bits_and_skips_the_computation(store):
    value = {"x": np.array([[1.0, np.pi], [np.e, -0.0]]), "z": np.array([1 + 2j])}
    compute, calls = counting(value)
    first = cache.cached("k", {"a": np.arange(3.0), "t": 0.01}, compute)
    second = cache.cached("k", {"a": np.arange(3.0), "t": 0.01}, compute)
    assert len(calls) == 1
    for name in value:
        assert second[name].tobytes() == value[name].tobytes() == first[name].tobytes()
    cache.cached("k", {"a": np.arange(3.0), "t": 0.02}, compute)  # other input, other entry
    assert len(calls) == 2 and len(list(store.glob("k-*.npz"))) == 2


def test_corrupt_entry_is_recomputed(store):
    compute, calls = counting({"x": np.ones(2)})
    cache.cached("k", {"a": 1}, compute)
    (entry,) = store.glob("k-*.npz")
    entry.write_bytes(b"not an npz")
    cache._MEMORY.clear()  # a later process reads the corrupt file
    np.testing.assert_array_equal(cache.cached("k", {"a": 1}, compute)["x"], np.ones(2))
    assert len(calls) == 2


def _shape(entry):
    with np.load(entry) as data:
        return data["x"].shape


def _truncate(entry):
    entry.write_bytes(entry.read_bytes()[:-40])


def _wrong_shape(entry):
    np.savez(entry, x=np.ones((3, 3)))  # a well-formed npz, but not what was stored


def _other_key(entry):
    other = sorted(entry.parent.glob("k-*.npz"))
    other = [o for o in other if o != entry][0]
    entry.write_bytes(other.read_bytes())  # another input's entry under this key


@pytest.mark.parametrize("damage", [_truncate, _wrong_shape, _other_key],
                         ids=["truncated", "wrong-shape", "other-key"])
def test_a_damaged_or_mismatched_entry_is_recomputed_and_rewritten(store, damage):
    compute, calls = counting({"x": np.ones(2)})
    cache.cached("k", {"a": 1}, compute)
    cache.cached("k", {"a": 2}, lambda: {"x": np.zeros(5)})
    entry = [e for e in store.glob("k-*.npz") if _shape(e) == (2,)][0]
    good = entry.read_bytes()
    damage(entry)
    cache._MEMORY.clear()
    got = cache.cached("k", {"a": 1}, compute)["x"]
    np.testing.assert_array_equal(got, np.ones(2))
    assert len(calls) == 2 and entry.read_bytes() == good  # rewritten whole


def test_memory_layer_serves_read_only_copies(store):
    original = np.arange(3.0)
    got = cache.cached("m", {"a": 1}, lambda: {"x": original})
    again = cache.cached("m", {"a": 1}, lambda: {"x": np.zeros(3)})
    assert again["x"] is got["x"] and np.array_equal(got["x"], original)
    with pytest.raises(ValueError):
        got["x"][0] = 5.0  # shared between callers: must not be changed
    original[0] = 7.0  # the computed array stays the caller's
    assert got["x"][0] == 0.0


def test_cache_can_be_turned_off_and_an_unwritable_one_costs_only_time(tmp_path, monkeypatch):
    monkeypatch.setenv("SMARTBEAM_NO_CACHE", "1")
    compute, calls = counting({"x": np.ones(1)})
    cache.cached("k", {}, compute)
    cache.cached("k", {}, compute)
    assert len(calls) == 2
    monkeypatch.delenv("SMARTBEAM_NO_CACHE")
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("SMARTBEAM_CACHE_DIR", str(blocker / "sub"))  # cannot be created
    assert cache.cached("k", {}, compute)["x"][0] == 1.0


def test_cached_discretisation_equals_scipy(store):
    plant = paper_beam()
    A, BE = plant.A, np.hstack([plant.B, plant.E])
    expected = scipy.signal.cont2discrete((A, BE, plant.C, np.zeros((1, 2))), 0.01, method="zoh")
    for _ in range(2):  # computed, then read back
        d = plant.discretize(0.01)
        assert d.Phi.tobytes() == expected[0].tobytes()
        assert np.hstack([d.Gamma, d.E_d]).tobytes() == expected[1].tobytes()
    assert list(store.glob("cont2discrete-zoh-*.npz"))


def test_auto_engine_uses_the_plain_loop_for_short_runs(monkeypatch):
    from smartbeam_cli import batch, experiment
    from smartbeam_cli.scenario import load_scenario

    used = []
    monkeypatch.setattr(experiment, "simulate",
                        lambda *a, **k: used.append("reference") or real_ref(*a, **k))
    real_ref = __import__("smartbeam_cli.engine", fromlist=["simulate"]).simulate
    real_one = batch.simulate_one
    monkeypatch.setattr(batch, "simulate_one",
                        lambda *a, **k: used.append("compiled") or real_one(*a, **k))
    short = experiment.build(load_scenario("scenarios/fused_hosm.yaml"))
    experiment.run(short)
    long = experiment.build(load_scenario("scenarios/fused_hosm.yaml",
                                          ["excitation.1.duration=60"]))
    experiment.run(long)
    assert used == ["reference", "compiled"]
