"""`python -m evadrive.make_models`: the random-weight models (evadrive.golden.make_models)."""
from evadrive.golden.make_models import main

if __name__ == "__main__":
    main()
