//! Brute-force Hamming matching of binary descriptors with Lowe's ratio test and a mutual (cross) check.

use super::orb::{Descriptors, Features};
use rayon::prelude::*;

/// Parameters of [`match_features`].
#[derive(Clone, Debug)]
pub struct MatchParams {
    /// Lowe's ratio: a match is kept when its distance is below `ratio` times the second-best distance.
    pub ratio: f32,
    /// Largest Hamming distance (of 256 bits) accepted for a match.
    pub max_distance: u32,
    /// Keep only matches that are each other's nearest neighbour in both directions.
    pub mutual: bool,
    /// Largest angle (radians) between unit SIFT descriptors of a match (COLMAP's `max_distance`).
    pub max_sift_angle: f32,
}

impl Default for MatchParams {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            max_distance: 80,
            mutual: true,
            max_sift_angle: 0.7,
        }
    }
}

/// Matches `(keypoint in i, keypoint in j)` of the image pair `(i, j)`.
pub type PairMatches = (usize, usize, Vec<(u32, u32)>);

/// Hamming distance between two 256-bit descriptors.
#[inline(always)]
pub fn hamming(a: &[u64; 4], b: &[u64; 4]) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

/// Nearest and second-nearest distances of one query row, and the column-wise nearest rows.
#[derive(Clone, Copy)]
struct RowBest {
    best: u32,
    best_index: u32,
    second: u32,
}

/// Scans `queries` against all of `train`: per query the two nearest distances, and per train descriptor
/// the nearest query (`(distance, query index)`, merged into `column_best`). Four queries at a time, so each
/// train descriptor is loaded and its column minimum updated once per four distances.
#[inline(always)]
fn scan_rows(
    queries: &[[u64; 4]],
    first_query: usize,
    train: &[[u64; 4]],
    rows: &mut Vec<RowBest>,
    column_best: &mut [(u32, u32)],
) {
    let mut blocks = queries.chunks_exact(4);
    let mut block_start = first_query;
    for block in &mut blocks {
        let q = [block[0], block[1], block[2], block[3]];
        let mut best = [u32::MAX; 4];
        let mut second = [u32::MAX; 4];
        let mut best_index = [0u32; 4];
        for (ti, t) in train.iter().enumerate() {
            let d = [
                hamming(&q[0], t),
                hamming(&q[1], t),
                hamming(&q[2], t),
                hamming(&q[3], t),
            ];
            for k in 0..4 {
                if d[k] < second[k] {
                    if d[k] < best[k] {
                        second[k] = best[k];
                        best[k] = d[k];
                        best_index[k] = ti as u32;
                    } else {
                        second[k] = d[k];
                    }
                }
            }
            // Column minimum over the block; on ties the lower query index wins.
            let (mut dmin, mut kmin) = (d[0], 0);
            for (k, &dk) in d.iter().enumerate().skip(1) {
                if dk < dmin {
                    dmin = dk;
                    kmin = k;
                }
            }
            let col = &mut column_best[ti];
            if dmin < col.0 {
                *col = (dmin, (block_start + kmin) as u32);
            }
        }
        for k in 0..4 {
            rows.push(RowBest {
                best: best[k],
                best_index: best_index[k],
                second: second[k],
            });
        }
        block_start += 4;
    }
    for (qi, q) in blocks.remainder().iter().enumerate() {
        let query_index = (block_start + qi) as u32;
        let (mut best, mut second, mut best_index) = (u32::MAX, u32::MAX, 0u32);
        for (ti, t) in train.iter().enumerate() {
            let d = hamming(q, t);
            if d < second {
                if d < best {
                    second = best;
                    best = d;
                    best_index = ti as u32;
                } else {
                    second = d;
                }
            }
            let col = &mut column_best[ti];
            if d < col.0 {
                *col = (d, query_index);
            }
        }
        rows.push(RowBest {
            best,
            best_index,
            second,
        });
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
fn scan_rows_popcnt(
    queries: &[[u64; 4]],
    first_query: usize,
    train: &[[u64; 4]],
    rows: &mut Vec<RowBest>,
    column_best: &mut [(u32, u32)],
) {
    scan_rows(queries, first_query, train, rows, column_best)
}

fn scan_rows_fastest(
    queries: &[[u64; 4]],
    first_query: usize,
    train: &[[u64; 4]],
    rows: &mut Vec<RowBest>,
    column_best: &mut [(u32, u32)],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU supports popcnt, checked just above.
        unsafe { scan_rows_popcnt(queries, first_query, train, rows, column_best) };
        return;
    }
    scan_rows(queries, first_query, train, rows, column_best)
}

/// Matches the descriptors of `a` against those of `b` by exhaustive Hamming distance.
///
/// Returns `(index in a, index in b)` pairs, sorted by the index in `a`, that pass the ratio test, the
/// distance limit and (when `params.mutual`) the mutual nearest-neighbour check. One pass over the distance
/// matrix, split over rows with rayon. Either side empty gives no matches.
/// SIFT descriptors are matched by [`crate::features::sift::match_sift`] with the ratio and mutual rule of
/// `params` and its angle limit; descriptors of different kinds never match.
pub fn match_features(a: &Features, b: &Features, params: &MatchParams) -> Vec<(u32, u32)> {
    match (&a.descriptors, &b.descriptors) {
        (Descriptors::Orb(da), Descriptors::Orb(db)) => match_descriptors(da, db, params),
        (Descriptors::Sift(da), Descriptors::Sift(db)) => {
            crate::features::sift::match_sift(da, db, params.ratio, params.max_sift_angle, params.mutual)
        }
        _ => Vec::new(),
    }
}

/// [`match_features`] on bare descriptor slices.
pub fn match_descriptors(a: &[[u64; 4]], b: &[[u64; 4]], params: &MatchParams) -> Vec<(u32, u32)> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    const CHUNK: usize = 256;
    // Per chunk of queries: their row results and the chunk's column minima.
    type ChunkResult = (Vec<RowBest>, Vec<(u32, u32)>);
    let chunks: Vec<ChunkResult> = a
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(ci, queries)| {
            let mut rows = Vec::with_capacity(queries.len());
            let mut column_best = vec![(u32::MAX, 0u32); b.len()];
            scan_rows_fastest(queries, ci * CHUNK, b, &mut rows, &mut column_best);
            (rows, column_best)
        })
        .collect();
    let mut column_best = vec![(u32::MAX, 0u32); b.len()];
    for (_, cols) in &chunks {
        for (merged, c) in column_best.iter_mut().zip(cols) {
            // Chunks come in query order, so on equal distances the lower query index stays.
            if c.0 < merged.0 {
                *merged = *c;
            }
        }
    }
    let mut matches = Vec::new();
    for (qi, row) in chunks.iter().flat_map(|(rows, _)| rows.iter()).enumerate() {
        if row.best > params.max_distance {
            continue;
        }
        if row.second != u32::MAX && row.best as f32 >= params.ratio * row.second as f32 {
            continue;
        }
        if params.mutual && column_best[row.best_index as usize].1 != qi as u32 {
            continue;
        }
        matches.push((qi as u32, row.best_index));
    }
    matches
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::orb::tests::Lcg;

    fn random_descriptors(n: usize, seed: u64) -> Vec<[u64; 4]> {
        let mut rng = Lcg(seed);
        let mut word =
            move || (rng.next() * u32::MAX as f64) as u64 | (((rng.next() * u32::MAX as f64) as u64) << 32);
        (0..n).map(|_| [word(), word(), word(), word()]).collect()
    }

    fn flip(d: &[u64; 4], bits: &[usize]) -> [u64; 4] {
        let mut out = *d;
        for &b in bits {
            out[b / 64] ^= 1u64 << (b % 64);
        }
        out
    }

    /// Straightforward O(n²) reference of the same rules.
    fn reference(a: &[[u64; 4]], b: &[[u64; 4]], p: &MatchParams) -> Vec<(u32, u32)> {
        let mut out = Vec::new();
        for (i, da) in a.iter().enumerate() {
            let mut dists: Vec<(u32, usize)> =
                b.iter().enumerate().map(|(j, db)| (hamming(da, db), j)).collect();
            dists.sort();
            let (best, j) = dists[0];
            let second = dists.get(1).map_or(u32::MAX, |d| d.0);
            if best > p.max_distance || (second != u32::MAX && best as f32 >= p.ratio * second as f32) {
                continue;
            }
            if p.mutual {
                let back = a
                    .iter()
                    .enumerate()
                    .map(|(k, dk)| (hamming(dk, &b[j]), k))
                    .min()
                    .unwrap();
                if back.1 != i {
                    continue;
                }
            }
            out.push((i as u32, j as u32));
        }
        out
    }

    #[test]
    fn hamming_counts_differing_bits() {
        let d = [0u64, u64::MAX, 0x0f0f, 1 << 63];
        assert_eq!(hamming(&d, &d), 0);
        assert_eq!(hamming(&d, &flip(&d, &[0, 70, 200, 255])), 4);
        assert_eq!(hamming(&[0; 4], &[u64::MAX; 4]), 256);
    }

    #[test]
    fn ratio_test_rejects_ambiguous_matches() {
        let base = random_descriptors(1, 1)[0];
        let a = vec![base];
        // Nearest at 4 bits, second at 5: 4 ≥ 0.8 × 5, ambiguous.
        let b = vec![flip(&base, &[1, 2, 3, 4]), flip(&base, &[10, 11, 12, 13, 14])];
        assert!(match_descriptors(&a, &b, &MatchParams::default()).is_empty());
        // Second at 6 bits: 4 < 4.8, accepted.
        let b = vec![flip(&base, &[1, 2, 3, 4]), flip(&base, &[10, 11, 12, 13, 14, 15])];
        assert_eq!(match_descriptors(&a, &b, &MatchParams::default()), vec![(0, 0)]);
        // Beyond the distance limit.
        let far: Vec<usize> = (0..100).collect();
        let b = vec![flip(&base, &far)];
        assert!(match_descriptors(&a, &b, &MatchParams::default()).is_empty());
    }

    #[test]
    fn mutual_check_keeps_only_the_closer_query() {
        let base = random_descriptors(1, 2)[0];
        let a = vec![flip(&base, &[1, 2]), flip(&base, &[5])];
        let b = vec![base, random_descriptors(1, 3)[0]];
        // Both queries' nearest is b[0]; only a[1] (1 bit) is b[0]'s nearest.
        assert_eq!(match_descriptors(&a, &b, &MatchParams::default()), vec![(1, 0)]);
        let one_way = MatchParams {
            mutual: false,
            ..Default::default()
        };
        assert_eq!(match_descriptors(&a, &b, &one_way), vec![(0, 0), (1, 0)]);
    }

    #[test]
    fn agrees_with_the_reference_across_chunks() {
        // More than one 256-row chunk, with planted near-duplicates among random descriptors.
        let b = random_descriptors(700, 4);
        let mut a = random_descriptors(900, 5);
        for (k, i) in (0..900).step_by(3).enumerate() {
            a[i] = flip(
                &b[(k * 3) % 700],
                &[(k * 13) % 256, (k * 29 + 5) % 256, (k * 31 + 9) % 256],
            );
        }
        for params in [
            MatchParams::default(),
            MatchParams {
                mutual: false,
                ..Default::default()
            },
            MatchParams {
                ratio: 0.6,
                max_distance: 40,
                mutual: true,
                ..Default::default()
            },
        ] {
            let fast = match_descriptors(&a, &b, &params);
            assert_eq!(fast, reference(&a, &b, &params), "{params:?}");
            assert!(fast.len() > 200);
        }
        assert!(match_descriptors(&a, &[], &MatchParams::default()).is_empty());
        assert!(match_descriptors(&[], &b, &MatchParams::default()).is_empty());
    }
}
