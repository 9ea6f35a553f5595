"""Philox4x32-10 known-answer tests and the project's vectors (README §7, §11). numpy only."""
import numpy as np
import pytest

from evadrive.contract import rng

# Random123's kat_vectors for philox4x32_10
KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
]

# (seed, round, purpose, index, (w0, w1, w2, w3), uniform(w0), normal(w0, w1), gumbel(w0));
# the same table is README §11 and the Rust tests.
VECTORS = [
    (0, 0, 1, 0, [0x844515E1, 0xF08D6EAA, 0x0F19C053, 0x83F875F0], 0.5166791081428528, 1.0675902759232407, 0.4150106051257674),
    (0, 0, 2, 0, [0x0661D677, 0xB6826759, 0x262148C6, 0x773C5FF0], 0.02493041753768921, -0.627228866596595, -1.3060780181932456),
    (1, 0, 1, 0, [0x07071C12, 0x428264B6, 0x3909104B, 0x6DA2BDA2], 0.027452290058135986, -0.16504793205975907, -1.279629018985163),
    (42, 1, 1, 5, [0x18F94853, 0x143F41F3, 0xE082DEBB, 0x1278574F], 0.0975537896156311, 1.8965213678529595, -0.8447308676517082),
    (42, 3, 2, 17, [0x405609B0, 0x27F1E957, 0x6BE71333, 0xCFD4745F], 0.251312792301178, 0.9252018276022692, -0.3228490982167447),
    (0x100000000, 0, 1, 7, [0xFEE27C7B, 0x03D8A8B2, 0x574572FC, 0x5CB4D08F], 0.9956434369087219, 0.09302994933543415, 5.4338895682906685),
    (0x123456789abcdef0, 2, 1, 1535, [0x0CD1692D, 0xA9F94921, 0x01E55239, 0x63F4FD8B], 0.050070345401763916, -1.25944907607641, -1.096719282824778),
    (0xffffffffffffffff, 3, 2, 4095, [0x327F6EA6, 0x75AB71C0, 0x6458B0F5, 0x23699893], 0.19725698232650757, -1.7441990636003428, -0.4844290319637314),
]


@pytest.mark.parametrize("counter,key,expected", KAT)
def test_known_answers(counter, key, expected):
    assert tuple(int(w) for w in rng.philox4x32(counter, key)) == expected


@pytest.mark.parametrize("seed,rnd,purpose,index,w,u,n,g", VECTORS)
def test_project_vectors(seed, rnd, purpose, index, w, u, n, g):
    assert [int(x) for x in rng.words(seed, rnd, purpose, index)] == w
    assert float(rng.uniform(seed, rnd, purpose, index)) == u            # exact
    if purpose == rng.NOISE:
        assert float(rng.normal(seed, rnd, index)) == pytest.approx(n, rel=1e-15, abs=1e-15)
    if purpose == rng.GUMBEL:
        assert float(rng.gumbel(seed, rnd, index)) == pytest.approx(g, rel=1e-15, abs=1e-15)


def test_table_matches_code():
    assert [tuple(r[:4]) + (list(r[4]), r[5], r[6], r[7]) for r in rng.vector_rows()] == \
        [tuple(v[:4]) + (list(v[4]), v[5], v[6], v[7]) for v in VECTORS]


def test_vectorised_equals_scalar():
    idx = np.array([0, 1, 5, 1535, 2 ** 32 - 1], dtype=np.uint64)
    many = np.stack(rng.words(0xDEADBEEF12345678, 2, rng.NOISE, idx))
    for j, i in enumerate(idx):
        assert [int(x) for x in rng.words(0xDEADBEEF12345678, 2, rng.NOISE, int(i))] == list(many[:, j])


def test_uniform_range_and_exactness():
    u = rng.uniform_from_word(np.array([0, 511, 512, 0xFFFFFFFF], dtype=np.uint32))
    assert u[0] == 0.5 * 2 ** -23 and u[1] == u[0] and u[2] == 1.5 * 2 ** -23
    assert u[3] == 1 - 0.5 * 2 ** -23
    assert (u.astype(np.float32).astype(np.float64) == u).all()       # exact in float32


def test_noise_layout_and_statistics():
    eps = rng.diffusion_noise(7, 1, 64, 8)
    assert eps.shape == (64, 8, 3)
    assert eps[3, 5, 2] == rng.normal(7, 1, (3 * 8 + 5) * 3 + 2)
    assert abs(eps.mean()) < 0.1 and abs(eps.std() - 1) < 0.1
    G = rng.gumbel_noise(7, 0, 4, 64)
    assert G[2, 9] == rng.gumbel(7, 0, 2 * 64 + 9)
    # seed high word is part of the key; purposes and rounds are separate streams
    assert rng.words(1, 0, 1, 0) != rng.words(1 + 2 ** 32, 0, 1, 0)
    assert rng.words(1, 0, 1, 0) != rng.words(1, 0, 2, 0) != rng.words(1, 1, 1, 0)
