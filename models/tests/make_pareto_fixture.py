"""Writes server/engine/tests/fixtures/pareto_cases.json: adversarial reward sets with pymoo 0.6.2's
non-dominated ranks and crowding distances, so the Rust Pareto functions are checked against pymoo.

Rewards are maximised (models/README.md §6), pymoo minimises: ranks come from sorting -F.
Crowding is pymoo's calc_crowding_distance behind its duplicate filter (README §6.3), applied to
each case's points as given (whether or not they are mutually non-dominated) and to its front.
Infinity is written as the string "inf" (JSON has none).

    .venv/bin/python models/tests/make_pareto_fixture.py
"""

import json
import pathlib

import numpy as np
import pymoo
from pymoo.operators.survival.rank_and_crowding.metrics import (
    FunctionalDiversity,
    calc_crowding_distance,
)
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting

assert pymoo.__version__ == "0.6.2", pymoo.__version__

OUT = pathlib.Path(__file__).resolve().parents[2] / "server/engine/tests/fixtures/pareto_cases.json"
CROWDING = FunctionalDiversity(calc_crowding_distance, filter_out_duplicates=True)


def enc(x):
    return [("inf" if np.isinf(v) else float(v)) for v in x]


def case(name, F):
    F = np.asarray(F, dtype=np.float64).reshape(-1, 5)
    _, rank = NonDominatedSorting().do(-F, return_rank=True)
    front = np.where(rank == 0)[0]
    return {
        "name": name,
        "points": F.tolist(),
        "ranks": (np.asarray(rank) + 1).astype(int).tolist(),
        "front": front.tolist(),
        "crowding_points": enc(CROWDING.do(F)),
        "crowding_front": enc(CROWDING.do(F[front])),
    }


def main():
    rng = np.random.default_rng(20261214)
    a = [0.9, 0.1, 0.5, 0.3, 0.7]
    b = [0.1, 0.9, 0.5, 0.7, 0.3]
    c = [0.5, 0.5, 0.9, 0.1, 0.5]
    cases = [
        case("one point", [a]),
        case("two points", [a, b]),
        case("two duplicates", [a, a]),
        case("three, two duplicates", [a, a, b]),
        case("three, all equal", [a, a, a]),
        case("all equal", [a] * 7),
        case("three incomparable", [a, b, c]),
        case("duplicate later", [a, b, c, b, a]),
        case("zero-range objective", [[0.9, 0.1, 0.5, 0.3, 0.2], [0.1, 0.9, 0.5, 0.7, 0.2],
                                      [0.5, 0.5, 0.5, 0.1, 0.2], [0.3, 0.6, 0.5, 0.5, 0.2]]),
        case("all objectives zero-range but one", [[0.1, 0.5, 0.5, 0.5, 0.5], [0.3, 0.5, 0.5, 0.5, 0.5],
                                                   [0.2, 0.5, 0.5, 0.5, 0.5], [0.3, 0.5, 0.5, 0.5, 0.5]]),
        case("ties in sort", [[0.2, 0.8, 0.5, 0.5, 0.1], [0.2, 0.7, 0.6, 0.4, 0.3],
                              [0.4, 0.7, 0.4, 0.6, 0.2], [0.4, 0.6, 0.5, 0.4, 0.9],
                              [0.6, 0.5, 0.6, 0.4, 0.1]]),
        case("chain (one per front)", [[0.1 * i] * 5 for i in range(6)]),
        case("weak dominance (equal but one)", [[0.5, 0.5, 0.5, 0.5, 0.5], [0.5, 0.5, 0.5, 0.5, 0.6],
                                               [0.5, 0.5, 0.5, 0.6, 0.5]]),
        case("extremes 0 and 1", [[0, 1, 0, 1, 0], [1, 0, 1, 0, 1], [0.5, 0.5, 0.5, 0.5, 0.5],
                                 [1, 1, 0, 0, 0.5]]),
    ]
    for i in range(6):
        # Quantised rewards: many ties and duplicates, several fronts.
        n = [16, 24, 40, 64, 64, 9][i]
        cases.append(case(f"quantised random {i}", rng.integers(0, 4, size=(n, 5)) / 4.0))
    for i in range(4):
        cases.append(case(f"continuous random {i}", rng.random((64, 5))))
    # A mostly non-dominated set (on a simplex) with some duplicates.
    s = rng.dirichlet(np.ones(5), size=30)
    cases.append(case("simplex with duplicates", np.vstack([s, s[[3, 7, 7, 12]]])))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    lines = ",\n".join(json.dumps(c) for c in cases)
    OUT.write_text(f"{{\"pymoo\": \"{pymoo.__version__}\", \"cases\": [\n{lines}\n]}}\n")
    print(f"wrote {len(cases)} cases to {OUT}")


if __name__ == "__main__":
    main()
