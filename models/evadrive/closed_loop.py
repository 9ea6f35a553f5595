"""`python -m evadrive.closed_loop`: the closed loop on highway-env (evadrive.highway.closed_loop)."""
from evadrive.highway.closed_loop import main

if __name__ == "__main__":
    main()
