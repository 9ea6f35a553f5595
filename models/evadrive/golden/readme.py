"""`python -m evadrive.readme` rewrites the generated tables of models/README.md (§10, §11).

The tables sit between `<!-- BEGIN name -->` / `<!-- END name -->` markers; a test checks that
the committed README equals what this writes.
"""
from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def tables() -> dict:
    from evadrive.contract.export import tensor_table
    from evadrive.contract.rng import vector_table
    return {"TENSOR_TABLE": tensor_table(), "RNG_TABLE": vector_table()}


def render(text: str) -> str:
    for name, table in tables().items():
        block = f"<!-- BEGIN {name} -->\n{table}\n<!-- END {name} -->"
        pattern = re.compile(rf"<!-- BEGIN {name} -->.*?<!-- END {name} -->", re.S)
        if pattern.search(text):
            text = pattern.sub(lambda _: block, text)
        else:
            text = re.sub(rf"^{name}$", lambda _: block, text, count=1, flags=re.M)
    return text


def main():
    README.write_text(render(README.read_text()))
    print(README)


if __name__ == "__main__":
    main()
