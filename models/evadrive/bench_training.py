"""`python -m evadrive.bench_training`: the training benchmark (evadrive.train.bench)."""
from evadrive.train.bench import main

if __name__ == "__main__":
    main()
