"""`python -m evadrive.select_steps`: the served steps' selection (evadrive.train.select_steps)."""
from evadrive.train.select_steps import main

if __name__ == "__main__":
    main()
