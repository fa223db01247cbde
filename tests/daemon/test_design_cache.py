"""The UIO's designs on disk: the same design as made, read back instead of made, never a stale one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import flexserve.daemon.design_cache as design_cache
from flexserve.daemon.design_cache import DesignCache
from flexserve.estimation.uio import UIOConfig, UnknownInputObserver, design_uio
from flexserve.model import BeamModel, BeamParameters

pytestmark = pytest.mark.unit

MODEL = BeamModel(dataclasses.replace(BeamParameters(), n_elements=1))
CONFIG = UIOConfig()


def same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))


def test_a_stored_design_is_read_back_bit_for_bit_instead_of_made(tmp_path, monkeypatch):
    cache = DesignCache(tmp_path)
    made = cache(MODEL, CONFIG, 0.5)
    assert (cache.misses, cache.hits, cache.errors) == (1, 0, 0)
    assert same(made, design_uio(MODEL, CONFIG, 0.5))

    def fail(*_args):
        raise AssertionError("made again")

    monkeypatch.setattr(design_cache, "design_uio", fail)
    again = DesignCache(tmp_path)  # another process, the same directory
    read = again(MODEL, CONFIG, 0.5)
    assert (again.hits, again.misses) == (1, 0)
    assert same(read, made) and isinstance(read.p_N, float) and isinstance(read.discrete, bool)


def test_anything_that_determines_the_design_gives_another_file(tmp_path):
    keys = {DesignCache.key(MODEL, CONFIG, 0.5), DesignCache.key(MODEL, CONFIG, 0.75),
            DesignCache.key(MODEL, dataclasses.replace(CONFIG, pole_hz=41.0), 0.5),
            DesignCache.key(BeamModel(dataclasses.replace(BeamParameters(), n_elements=1, length_m=0.03)), CONFIG, 0.5)}
    assert len(keys) == 4
    assert DesignCache.key(MODEL, CONFIG, 0.5) == DesignCache.key(BeamModel(MODEL.params), UIOConfig(), 0.5)


def test_a_damaged_file_or_a_directory_that_cannot_be_written_costs_only_the_design(tmp_path):
    cache = DesignCache(tmp_path)
    cache(MODEL, CONFIG, 0.0)
    (stored,) = tmp_path.glob("*.npz")
    stored.write_bytes(b"not a design")
    again = DesignCache(tmp_path)
    assert same(again(MODEL, CONFIG, 0.0), design_uio(MODEL, CONFIG, 0.0))
    assert (again.errors, again.misses) == (1, 1)
    assert same(DesignCache(tmp_path)(MODEL, CONFIG, 0.0), design_uio(MODEL, CONFIG, 0.0))  # rewritten whole

    blocked = tmp_path / "file"
    blocked.write_text("")
    nowhere = DesignCache(blocked / "designs")  # its parent is a file: nothing can be written
    assert same(nowhere(MODEL, CONFIG, 0.0), design_uio(MODEL, CONFIG, 0.0))
    assert nowhere.errors == 1 and not list(tmp_path.glob("*.tmp"))


def test_the_observer_estimates_the_same_with_stored_designs(tmp_path):
    rng = np.random.default_rng(1)
    reaction, axial = rng.normal(size=(400, 2, 2)) * 0.05, np.linspace(0.0, 1.0, 400)
    made = UnknownInputObserver(CONFIG).update(reaction, axial)
    DesignCache(tmp_path)  # nothing stored yet
    first = UnknownInputObserver(CONFIG, design_maker=DesignCache(tmp_path)).update(reaction, axial)
    cache = DesignCache(tmp_path)
    read = UnknownInputObserver(CONFIG, design_maker=cache).update(reaction, axial)
    assert cache.misses == 0 and cache.hits > 1
    for estimate in (first, read):
        np.testing.assert_array_equal(estimate.tip_force_N, made.tip_force_N)
        np.testing.assert_array_equal(estimate.q, made.q)
