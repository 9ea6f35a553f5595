"""EvaDrive planning head: the reference implementation of models/README.md (the contract).

numpy-only modules: config, rng, pareto. torch modules: actor, critic, planner, export,
weights, make_models, golden, bench_reference.
"""
