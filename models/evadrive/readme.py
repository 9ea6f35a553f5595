"""`python -m evadrive.readme`: the README's generated tables (evadrive.golden.readme)."""
from evadrive.golden.readme import main

if __name__ == "__main__":
    main()
