import sys
from pathlib import Path

# importable without `pip install -e models` too
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
MODELS = Path(__file__).resolve().parents[1]
