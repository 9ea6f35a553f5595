"""`python -m evadrive.train_demo`: the demo's training chain (evadrive.train.demo)."""
from evadrive.train.demo import main

if __name__ == "__main__":
    main()
