//! The AVX-512 VNNI kernels of the int8 screen ([`super`]): the 4-query x 64-point
//! micro-kernel, its epilogue and the candidate scan.

use std::arch::x86_64::*;

use super::{MR, PackedPoints, TILE, TILES_PER_BLOCK};

/// See [`super::score_block`].
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) unsafe fn score_block(
    q8: &[u8],
    d4: usize,
    packed: &PackedPoints,
    inv_sq: &[f32],
    scores: &mut [f32],
    stride: usize,
    row_max: &mut [f32],
) {
    let rows = q8.len() / d4;
    assert!(rows.is_multiple_of(MR) && inv_sq.len() >= rows && row_max.len() >= rows * TILE);
    assert!(stride >= packed.n_tiles * TILE && scores.len() >= rows * stride);
    assert!(d4 == packed.groups * 4 && packed.bytes.len() >= packed.n_tiles * packed.groups * 64);
    let tile_bytes = packed.groups * 64;
    let mut t0 = 0;
    while t0 < packed.n_tiles {
        let t_end = (t0 + TILES_PER_BLOCK).min(packed.n_tiles);
        for r in (0..rows).step_by(MR) {
            let q: [*const u8; MR] = std::array::from_fn(|m| q8[(r + m) * d4..].as_ptr());
            let mut t = t0;
            while t + 4 <= t_end {
                // SAFETY: tiles t..t + 4 lie inside `bytes`, rows r..r + MR inside `q8`
                // (asserted above); `store` writes inside `scores` and `row_max`.
                unsafe {
                    let tiles = packed.bytes.as_ptr().add(t * tile_bytes);
                    let acc = micro::<4>(q, tiles, tile_bytes, packed.groups);
                    store::<4>(&acc, packed, t, inv_sq, r, scores, stride, row_max);
                }
                t += 4;
            }
            while t < t_end {
                // SAFETY: as above, one tile.
                unsafe {
                    let tiles = packed.bytes.as_ptr().add(t * tile_bytes);
                    let acc = micro::<1>(q, tiles, tile_bytes, packed.groups);
                    store::<1>(&acc, packed, t, inv_sq, r, scores, stride, row_max);
                }
                t += 1;
            }
        }
        t0 = t_end;
    }
}

/// `acc[m][c]`: the i32 dot products (query bytes offset by 128) of query row `m` with the
/// 16 points of tile `c`. Reads `groups * 4` bytes of each query and `NR` tiles.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn micro<const NR: usize>(
    q: [*const u8; MR],
    tiles: *const u8,
    tile_bytes: usize,
    groups: usize,
) -> [[__m512i; NR]; MR] {
    let mut acc = [[_mm512_setzero_si512(); NR]; MR];
    for g in 0..groups {
        let mut p = [_mm512_setzero_si512(); NR];
        for (c, v) in p.iter_mut().enumerate() {
            // SAFETY: the caller's tiles hold `groups` 64-byte vectors each.
            *v = unsafe { _mm512_loadu_si512(tiles.add(c * tile_bytes + g * 64).cast()) };
        }
        for m in 0..MR {
            // SAFETY: each query row holds `groups * 4` bytes.
            let word = unsafe { q[m].add(4 * g).cast::<i32>().read_unaligned() };
            let qb = _mm512_set1_epi32(word);
            for c in 0..NR {
                acc[m][c] = _mm512_dpbusd_epi32(acc[m][c], qb, p[c]);
            }
        }
    }
    acc
}

/// Scores of tiles `t..t + NR` for query rows `r..r + MR`: the offset's share removed,
/// rescaled to f32, stored, and folded into the rows' running maxima (real points only).
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
#[allow(clippy::too_many_arguments)]
unsafe fn store<const NR: usize>(
    acc: &[[__m512i; NR]; MR],
    packed: &PackedPoints,
    t: usize,
    inv_sq: &[f32],
    r: usize,
    scores: &mut [f32],
    stride: usize,
    row_max: &mut [f32],
) {
    for c in 0..NR {
        let at = (t + c) * TILE;
        let valid: __mmask16 = match packed.n - at {
            n if n >= TILE => 0xFFFF,
            n => (1u16 << n) - 1,
        };
        // SAFETY: `at + 16 <= n_tiles * 16`, the length of both per-point arrays.
        let share = unsafe { _mm512_loadu_si512(packed.offset_share.as_ptr().add(at).cast()) };
        let isp = unsafe { _mm512_loadu_ps(packed.inv_scale.as_ptr().add(at)) };
        for m in 0..MR {
            let v = _mm512_cvtepi32_ps(_mm512_sub_epi32(acc[m][c], share));
            let v = _mm512_mul_ps(_mm512_mul_ps(v, isp), _mm512_set1_ps(inv_sq[r + m]));
            // SAFETY: `(r + m) * stride + at + 16 <= scores.len()` and
            // `(r + m + 1) * 16 <= row_max.len()` (the caller's asserts).
            unsafe {
                _mm512_storeu_ps(scores.as_mut_ptr().add((r + m) * stride + at), v);
                let slot = row_max.as_mut_ptr().add((r + m) * TILE);
                let best = _mm512_loadu_ps(slot);
                _mm512_storeu_ps(slot, _mm512_mask_max_ps(best, valid, best, v));
            }
        }
    }
}

/// See [`super::points_at_least`].
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn points_at_least(scores: &[f32], threshold: f32, out: &mut Vec<u32>) {
    let th = _mm512_set1_ps(threshold);
    let mut chunks = scores.chunks_exact(TILE);
    let mut base = 0u32;
    for chunk in &mut chunks {
        // SAFETY: a chunk holds 16 f32.
        let v = unsafe { _mm512_loadu_ps(chunk.as_ptr()) };
        let mut hits = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(v, th);
        while hits != 0 {
            out.push(base + hits.trailing_zeros());
            hits &= hits - 1;
        }
        base += TILE as u32;
    }
    for (i, &v) in chunks.remainder().iter().enumerate() {
        if v >= threshold {
            out.push(base + i as u32);
        }
    }
}
