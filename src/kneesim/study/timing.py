"""CPU time of one simulation per contact model, measured so that two models compare fairly on
a shared machine (the study's speed-up; ``benchmarks/bench_speedup.py`` uses the same function).

Why the minimum over rounds: the simulations are deterministic, so their CPU time varies only
with the state of the machine - here a shared 2-core one whose speed drifts by up to ~2x over
seconds (other tenants; docs/performance.md, "Study timing"). Runs of one model in a row all
land in one state, so two models timed one after the other can be compared in two different
states; taking turns, in rounds, gives each model samples of the same mixture of states, and
the least-disturbed sample is the minimum (as ``timeit`` reports it). Each turn is a block of
runs long enough (``block_s``) that the first run's cold caches (the other model's data just
evicted them) do not decide the block.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["simulation_cpu"]


def simulation_cpu(models: dict, run: dict, rounds: int = 3, block_s: float = 0.25,
                   max_block: int = 20) -> dict:
    """CPU seconds (integration + output recording; JIT set-up and static start excluded) of
    one simulation with each of ``models`` {name: ContactModel}, timed in ``rounds`` rounds in
    which every model in turn runs a block of simulations lasting about ``block_s`` seconds
    (at least 1, at most ``max_block`` runs; sized by its first run). ``run``: keyword
    arguments of :func:`kneesim.dynamics.simulate.simulate` (``progress`` is set off).

    Returns {name: {"best": minimum s, "median": s, "runs": [s, ...] in order}}."""
    from kneesim.dynamics.simulate import simulate

    if rounds < 1 or block_s < 0 or max_block < 1:
        raise ValueError(f"simulation_cpu: rounds >= 1, block_s >= 0, max_block >= 1; got {rounds}, {block_s}, {max_block}")
    kwargs = {**run, "progress": False}
    runs: dict = {name: [] for name in models}
    block: dict = {}
    for _ in range(rounds):
        for name, model in models.items():
            n = block.get(name, 1)
            for _ in range(n):
                runs[name].append(float(simulate(model, **kwargs).cpu_s))
            if name not in block:  # sized by the first run (after it, the later blocks)
                block[name] = int(min(max_block, max(1, math.ceil(block_s / max(runs[name][0], 1e-9)))))
    return {name: {"best": float(min(v)), "median": float(np.median(v)), "runs": v} for name, v in runs.items()}
