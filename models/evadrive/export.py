"""`python -m evadrive.export`: a model's tensor table (evadrive.contract.export)."""
from evadrive.contract.export import main

if __name__ == "__main__":
    main()
