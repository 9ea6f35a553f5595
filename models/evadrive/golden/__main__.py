import sys

from evadrive.golden.vectors import main

if __name__ == "__main__":
    sys.argv[0] = "python -m evadrive.golden"      # usage: names the command, not __main__.py
    main()
