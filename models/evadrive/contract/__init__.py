"""The contract's reference (models/README.md §1-§12): what every Rust backend must match.

config (manifests, presets), rng (the counter RNG), pareto (the front and its crowding), actor
and critic (the torch modules), planner (the multi-round loop), weights (random weights),
export (model folders), st_io (safetensors). Imports nothing else of the package: tooling
imports the contract, never the reverse.
"""
