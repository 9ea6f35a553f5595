"""`python -m evadrive.bench_reference`: the reference benchmark (evadrive.golden.bench_reference)."""
from evadrive.golden.bench_reference import main

if __name__ == "__main__":
    main()
