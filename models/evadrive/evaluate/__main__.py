import sys

from evadrive.evaluate.run import main

if __name__ == "__main__":
    sys.argv[0] = "python -m evadrive.evaluate"      # usage: names the command, not __main__.py
    main()
