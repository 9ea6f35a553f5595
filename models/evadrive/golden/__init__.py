"""The contract's fixtures (models/README.md §10-§12): golden vectors (`python -m
evadrive.golden`), the random-weight models they run on (make_models), the README's generated
tables (readme) and the reference benchmark (bench_reference). Imports contract only.
"""
