//! The Pareto machinery of the multi-round loop (models/README.md §6): Deb's fast
//! non-dominated sort, pymoo 0.6.2's crowding distance, Gumbel-max guidance and the final
//! preference-weighted pick. All objectives are maximised.

use crate::manifest::O;
use crate::rng;

/// A reward vector `r_n` (NC, DAC, EP, TTC, C).
pub type Reward = [f64; O];

/// `a` dominates `b`: no worse on every objective, better on one.
pub fn dominates(a: &Reward, b: &Reward) -> bool {
    let mut better = false;
    for k in 0..O {
        if a[k] < b[k] {
            return false;
        }
        better |= a[k] > b[k];
    }
    better
}

/// Deb's fast non-dominated sort: the 1-based front rank of every point.
pub fn non_dominated_ranks(r: &[Reward]) -> Vec<u32> {
    let n = r.len();
    let mut dominated_by: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut count = vec![0usize; n];
    for a in 0..n {
        for b in (a + 1)..n {
            if dominates(&r[a], &r[b]) {
                dominated_by[a].push(b);
                count[b] += 1;
            } else if dominates(&r[b], &r[a]) {
                dominated_by[b].push(a);
                count[a] += 1;
            }
        }
    }
    let mut rank = vec![0u32; n];
    let mut current: Vec<usize> = (0..n).filter(|&i| count[i] == 0).collect();
    let mut level = 1;
    while !current.is_empty() {
        let mut next = Vec::new();
        for &a in &current {
            rank[a] = level;
            for &b in &dominated_by[a] {
                count[b] -= 1;
                if count[b] == 0 {
                    next.push(b);
                }
            }
        }
        level += 1;
        current = next;
    }
    rank
}

/// The Pareto front `P_t`: the rank-1 points in ascending index.
pub fn front(ranks: &[u32]) -> Vec<usize> {
    (0..ranks.len()).filter(|&i| ranks[i] == 1).collect()
}

/// Crowding distance of the points `f` (a front), as pymoo 0.6.2's `calc_crowding_distance`
/// behind its duplicate filter: `<= 2` points are all infinite; later copies of a point get 0
/// and are left out; per objective a stable sort, infinite ends, two-term interior sum, and a
/// zero-range objective adds 0 everywhere (pymoo divides by NaN, then zeroes NaN).
pub fn crowding_distance(f: &[Reward]) -> Vec<f64> {
    let n = f.len();
    if n <= 2 {
        return vec![f64::INFINITY; n];
    }
    let unique: Vec<usize> = (0..n).filter(|&i| !f[..i].contains(&f[i])).collect();
    let m = unique.len();
    // terms[u][k] = (dist to last, dist to next) of unique point u on objective k.
    let mut terms = vec![[(0.0f64, 0.0f64); O]; m];
    for k in 0..O {
        // Stable, and -0 == 0 as in numpy's mergesort.
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| {
            f[unique[a]][k]
                .partial_cmp(&f[unique[b]][k])
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        let s = |pos: usize| f[unique[order[pos]]][k];
        let range = s(m - 1) - s(0);
        if range == 0.0 {
            continue;
        }
        for pos in 0..m {
            let last = if pos == 0 {
                f64::INFINITY
            } else {
                s(pos) - s(pos - 1)
            };
            let next = if pos == m - 1 {
                f64::INFINITY
            } else {
                s(pos + 1) - s(pos)
            };
            terms[order[pos]][k] = (last / range, next / range);
        }
    }
    let mut d = vec![0.0; n];
    for (u, &i) in unique.iter().enumerate() {
        let mut sum = 0.0;
        for &(last, next) in &terms[u] {
            sum += last + next;
        }
        d[i] = sum / O as f64;
    }
    d
}

/// Gumbel-max guidance of round `t`: `M` draws over the front with logits
/// `clip(d, 0, 1) / tau`; draw `m` picks `argmax_n (l_n + G(t, m, n))`, lowest `n` on a tie.
pub fn guidance(
    front: &[usize],
    crowding: &[f64],
    tau: f64,
    n_candidates: usize,
    draws: usize,
    seed: u64,
    round: u32,
) -> Vec<usize> {
    let logits: Vec<f64> = crowding.iter().map(|d| d.clamp(0.0, 1.0) / tau).collect();
    (0..draws)
        .map(|m| {
            let mut best = (f64::NEG_INFINITY, usize::MAX);
            for (j, &n) in front.iter().enumerate() {
                let g = rng::gumbel(seed, round, (m * n_candidates + n) as u32);
                let v = logits[j] + g;
                if v > best.0 {
                    best = (v, n);
                }
            }
            best.1
        })
        .collect()
}

/// The answer: the front member maximising `w . r_n`, lowest `n` on a tie.
pub fn select_final(front: &[usize], rewards: &[Reward], preference: &[f64; O]) -> usize {
    let mut best = (f64::NEG_INFINITY, usize::MAX);
    for &n in front {
        let mut score = 0.0;
        for k in 0..O {
            score += preference[k] * rewards[n][k];
        }
        if score > best.0 {
            best = (score, n);
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dominance_needs_one_strict() {
        let a = [1.0, 1.0, 1.0, 1.0, 1.0];
        assert!(!dominates(&a, &a));
        let mut b = a;
        b[3] = 0.5;
        assert!(dominates(&a, &b) && !dominates(&b, &a));
    }

    #[test]
    fn small_fronts_are_infinite() {
        let p = [[0.1, 0.2, 0.3, 0.4, 0.5], [0.5, 0.4, 0.3, 0.2, 0.1]];
        assert!(crowding_distance(&p).iter().all(|d| d.is_infinite()));
        assert!(crowding_distance(&p[..1])[0].is_infinite());
    }
}
