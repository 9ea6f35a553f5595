"""`python -m evadrive.precision_eval`: the bf16/f32 evaluation (evadrive.evaluate.precision)."""
from evadrive.evaluate.precision import main

if __name__ == "__main__":
    main()
