"""The study's CPU timing (kneesim.study.timing): models take turns in rounds, blocks sized by
the first run, the best (minimum) reported."""
from types import SimpleNamespace

import pytest

import kneesim.dynamics.simulate as sim
from kneesim.study.timing import simulation_cpu


def test_models_take_turns_in_blocks_and_the_minimum_is_reported(monkeypatch):
    calls = []
    times = {"ef": iter([2.0, 1.5, 1.8]), "sur": iter([0.05, 0.04, 0.03, 0.06, 0.02, 0.05, 0.07, 0.05, 0.04, 0.05, 0.05])}

    def fake(model, progress=True, **kw):
        assert progress is False and kw == {"solver": "radau5"}
        calls.append(model)
        return SimpleNamespace(cpu_s=next(times[model]))

    monkeypatch.setattr(sim, "simulate", fake)
    out = simulation_cpu({"EF": "ef", "surrogate": "sur"}, {"solver": "radau5"}, rounds=3, block_s=0.25)
    # round 1: one run each (sizes the blocks: EF 1, surrogate ceil(0.25 / 0.05) = 5); then 1 + 5 twice
    assert calls == ["ef", "sur"] + (["ef"] + ["sur"] * 5) * 2
    assert out["EF"]["best"] == 1.5 and out["EF"]["runs"] == [2.0, 1.5, 1.8]
    assert out["surrogate"]["best"] == 0.02 and len(out["surrogate"]["runs"]) == 11
    assert out["surrogate"]["median"] == 0.05


def test_bad_timing_settings_are_refused():
    with pytest.raises(ValueError, match="rounds >= 1"):
        simulation_cpu({}, {}, rounds=0)
