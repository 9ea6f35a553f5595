import sys

from evadrive.train.apo import main

if __name__ == "__main__":
    sys.argv[0] = "python -m evadrive.train"      # usage: names the command, not __main__.py
    main()
