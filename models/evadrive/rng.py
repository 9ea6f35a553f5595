"""`python -m evadrive.rng`: the RNG's vector table (evadrive.contract.rng)."""
from evadrive.contract.rng import main

if __name__ == "__main__":
    main()
