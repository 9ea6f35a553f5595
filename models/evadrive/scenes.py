"""`python -m evadrive.scenes`: the held-out scene files (evadrive.world.scenes)."""
from evadrive.world.scenes import main

if __name__ == "__main__":
    main()
