"""EvaDrive planning head: the reference implementation of models/README.md (the contract) and
the tooling that trains and judges the models.

Subpackages, from the bottom up; each may import only the ones below it (never the reverse,
never a circle; `farm-studio look models` draws it):

    contract/  what the Rust backends must match: config, rng, pareto, actor, critic, planner,
               weights, export, st_io. Imports nothing else of the package.
    golden/    the contract's fixtures: golden vectors, the random-weight models they run on,
               the README's generated tables, the reference benchmark. Imports contract.
    world/     the synthetic world: scenes, scorer (PDMS), expert, features, labelled splits,
               the held-out scene sets. Imports contract.
    evaluate/  the demo's evaluation against the served model (scores, serving, report,
               precision). Imports world, contract.
    highway/   highway-env: the simulator adapter, its training scenes, the closed loop and its
               report, the headway search. Imports evaluate, world, contract.
    train/     APO training and the chains built on it (the demo, the gather critic, the
               highway model), their benchmarks and probes. Imports everything below.

The top level holds only the documented commands (`python -m evadrive.train_demo`,
`evadrive.closed_loop`, ...): each a three-line alias of the module that implements it, so
nothing imports them. `python -m evadrive.train`, `evadrive.evaluate` and `evadrive.golden` run
their subpackage's `__main__`. numpy-only modules: contract.config, contract.rng,
contract.pareto, contract.st_io.
"""
