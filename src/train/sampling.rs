//! Seeded sampling for training: seed mixing, permutations of the pair order, and vertex
//! subsets (uniform, or by area with exact inclusion probabilities) for the soft maps.

use crate::features::dropout::SplitMix64;

/// Mixes a seed with a counter (SplitMix64 finalizer over both).
pub fn mix(seed: u64, n: u64) -> u64 {
    SplitMix64::new(seed ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15)).next_u64()
}

/// Seeded permutation of `0..n` (Fisher-Yates).
pub fn permutation(n: usize, seed: u64) -> Vec<usize> {
    let mut rng = SplitMix64::new(seed);
    let mut p: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        p.swap(i, j);
    }
    p
}

/// `m` distinct sorted vertices of `0..n` (all when `m == 0` or `m >= n`).
pub fn sample_vertices(n: usize, m: usize, seed: u64) -> Vec<u32> {
    if m == 0 || m >= n {
        return (0..n as u32).collect();
    }
    let mut rng = SplitMix64::new(seed);
    let mut idx: Vec<u32> = (0..n as u32).collect();
    for i in 0..m {
        let j = i + (rng.next_u64() % (n - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx.truncate(m);
    idx.sort_unstable();
    idx
}

/// Inclusion probabilities `[n]` proportional to `weights` with `m` expected draws, capped at
/// 1 (a vertex heavier than `total / m` is always drawn and the rest share the remainder).
pub fn inclusion_probabilities(weights: &[f64], m: usize) -> Vec<f64> {
    let n = weights.len();
    let mut pi = vec![0.0; n];
    if m >= n {
        return vec![1.0; n];
    }
    let mut certain = vec![false; n];
    loop {
        let left = m as f64 - certain.iter().filter(|&&c| c).count() as f64;
        let free: f64 = (0..n)
            .filter(|&i| !certain[i])
            .map(|i| weights[i].max(0.0))
            .sum();
        let mut capped = false;
        for i in 0..n {
            pi[i] = if certain[i] {
                1.0
            } else if free > 0.0 {
                left * weights[i].max(0.0) / free
            } else {
                0.0
            };
            if pi[i] > 1.0 {
                certain[i] = true;
                capped = true;
            }
        }
        if !capped {
            return pi;
        }
    }
}

/// About `m` distinct sorted vertices, vertex `i` drawn with probability
/// [`inclusion_probabilities`]`(weights, m)[i]` exactly: systematic sampling (one uniform
/// offset, unit steps along the cumulative probabilities) over a seeded random order. All
/// vertices when `m == 0` or `m >= n`.
pub fn sample_vertices_weighted(weights: &[f64], m: usize, seed: u64) -> Vec<u32> {
    let n = weights.len();
    if m == 0 || m >= n {
        return (0..n as u32).collect();
    }
    let pi = inclusion_probabilities(weights, m);
    let order = permutation(n, seed);
    let mut rng = SplitMix64::new(mix(seed, 1));
    let mut next = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let mut cumulative = 0.0;
    let mut idx = Vec::with_capacity(m + 1);
    for &i in &order {
        cumulative += pi[i];
        // Each interval [C - pi_i, C) holds at most one of the points next, next + 1, ...
        if cumulative > next {
            idx.push(i as u32);
            next += 1.0;
        }
    }
    idx.sort_unstable();
    idx
}
