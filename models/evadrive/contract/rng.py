"""Philox4x32-10 counter-based generator (README §7), numpy, vectorised over index arrays.

32x32 -> 64-bit products are done in uint64 (exact: both factors < 2^32), so every word is
reproduced bit for bit by any backend with 32-bit integer multiply-high.
"""
from __future__ import annotations

import numpy as np

M0, M1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
W0, W1 = 0x9E3779B9, 0xBB67AE85
MASK = np.uint64(0xFFFFFFFF)
SHIFT = np.uint64(32)
NOISE, GUMBEL = 1, 2


def philox4x32(counter, key):
    """counter: 4 uint32 arrays (broadcastable), key: 2 ints -> 4 uint32 arrays."""
    c0, c1, c2, c3 = (np.asarray(c, dtype=np.uint64) & MASK for c in counter)
    c0, c1, c2, c3 = np.broadcast_arrays(c0, c1, c2, c3)
    k0, k1 = int(key[0]) & 0xFFFFFFFF, int(key[1]) & 0xFFFFFFFF
    for r in range(10):
        if r:  # the key is bumped between rounds, not before the first
            k0, k1 = (k0 + W0) & 0xFFFFFFFF, (k1 + W1) & 0xFFFFFFFF
        p0 = M0 * c0
        p1 = M1 * c2
        c0, c1, c2, c3 = ((p1 >> SHIFT) ^ c1 ^ np.uint64(k0), p1 & MASK,
                          (p0 >> SHIFT) ^ c3 ^ np.uint64(k1), p0 & MASK)
    return tuple(c.astype(np.uint32) for c in (c0, c1, c2, c3))


def words(seed: int, rnd: int, purpose: int, index):
    """The four output words of draw (seed, round, purpose, index); index may be an array."""
    seed = int(seed) & 0xFFFFFFFFFFFFFFFF
    index = np.asarray(index, dtype=np.uint64)
    return philox4x32((index, rnd, purpose, 0), (seed & 0xFFFFFFFF, seed >> 32))


def uniform_from_word(w):
    """((w >> 9) + 0.5) * 2^-23 in (0, 1): 23 bits, exact in float32 and float64."""
    return ((np.asarray(w, dtype=np.uint32) >> np.uint32(9)).astype(np.float64) + 0.5) * 2.0 ** -23


def uniform(seed, rnd, purpose, index):
    return uniform_from_word(words(seed, rnd, purpose, index)[0])


def normal(seed, rnd, index):
    """Box-Muller of (w0, w1) of purpose NOISE, float64."""
    w = words(seed, rnd, NOISE, index)
    u0, u1 = uniform_from_word(w[0]), uniform_from_word(w[1])
    return np.sqrt(-2.0 * np.log(u0)) * np.cos(2.0 * np.pi * u1)


def gumbel(seed, rnd, index):
    """G = -ln(-ln u), u = uniform(w0) of purpose GUMBEL, float64."""
    return -np.log(-np.log(uniform(seed, rnd, GUMBEL, index)))


def diffusion_noise(seed, rnd, n_candidates, n_poses):
    """eps [N, P, 3] of round rnd: element (n, p, c) has index (n P + p) 3 + c."""
    idx = np.arange(n_candidates * n_poses * 3, dtype=np.uint64)
    return normal(seed, rnd, idx).reshape(n_candidates, n_poses, 3)


def gumbel_noise(seed, rnd, n_draws, n_candidates):
    """G [M, N] of round rnd: element (m, n) has index m N + n."""
    idx = np.arange(n_draws * n_candidates, dtype=np.uint64)
    return gumbel(seed, rnd, idx).reshape(n_draws, n_candidates)


# --- README §11 project test vectors ------------------------------------------------------

VECTORS = [  # (seed, round, purpose, index)
    (0, 0, NOISE, 0),
    (0, 0, GUMBEL, 0),
    (1, 0, NOISE, 0),
    (42, 1, NOISE, 5),
    (42, 3, GUMBEL, 17),
    (2 ** 32, 0, NOISE, 7),
    (0x123456789ABCDEF0, 2, NOISE, 1535),
    (0xFFFFFFFFFFFFFFFF, 3, GUMBEL, 4095),
]


def vector_rows():
    """[(seed, round, purpose, index, (w0..w3), uniform(w0), normal(w0, w1), gumbel(w0))]"""
    rows = []
    for seed, rnd, purpose, index in VECTORS:
        w = [int(x) for x in words(seed, rnd, purpose, index)]
        u0, u1 = float(uniform_from_word(w[0])), float(uniform_from_word(w[1]))
        n = float(np.sqrt(-2.0 * np.log(u0)) * np.cos(2.0 * np.pi * u1))
        g = float(-np.log(-np.log(u0)))
        rows.append((seed, rnd, purpose, index, w, u0, n, g))
    return rows


def vector_table() -> str:
    out = ["| seed | round | purpose | index | w0 | w1 | w2 | w3 | uniform(w0) | normal(w0, w1) | gumbel(w0) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for seed, rnd, purpose, index, w, u, n, g in vector_rows():
        out.append(f"| `{seed:#x}` | {rnd} | {purpose} | {index} | " + " | ".join(f"`{x:08x}`" for x in w)
                   + f" | `{u!r}` | `{n!r}` | `{g!r}` |")
    return "\n".join(out)


def main():
    print(vector_table())


if __name__ == "__main__":
    main()
