"""`python -m evadrive.train_generator`: the demo's stage 5, the refinement rounds (evadrive.train.generator)."""
from evadrive.train.generator import main

if __name__ == "__main__":
    main()
