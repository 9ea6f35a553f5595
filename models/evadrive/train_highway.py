"""`python -m evadrive.train_highway`: the highway model's training chain (evadrive.train.highway_chain),
re-run first with the numeric pins (evadrive.train.reproducible)."""
from evadrive.train import reproducible
from evadrive.train.highway_chain import main

if __name__ == "__main__":
    reproducible.ensure("evadrive.train_highway")       # before anything heavy runs: re-exec pinned
    main()
