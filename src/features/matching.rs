//! Brute-force Hamming matching of binary descriptors with Lowe's ratio test and a mutual (cross) check.

use super::orb::Features;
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
}

impl Default for MatchParams {
    fn default() -> Self {
        Self { ratio: 0.8, max_distance: 80, mutual: true }
    }
}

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
/// the nearest query (`(distance, query index)`, merged into `column_best`).
#[inline(always)]
fn scan_rows(
    queries: &[[u64; 4]],
    first_query: usize,
    train: &[[u64; 4]],
    rows: &mut Vec<RowBest>,
    column_best: &mut [(u32, u32)],
) {
    for (qi, q) in queries.iter().enumerate() {
        let query_index = (first_query + qi) as u32;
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
        rows.push(RowBest { best, best_index, second });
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
pub fn match_features(a: &Features, b: &Features, params: &MatchParams) -> Vec<(u32, u32)> {
    match_descriptors(&a.descriptors, &b.descriptors, params)
}

/// [`match_features`] on bare descriptor slices.
pub fn match_descriptors(a: &[[u64; 4]], b: &[[u64; 4]], params: &MatchParams) -> Vec<(u32, u32)> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    const CHUNK: usize = 256;
    let chunks: Vec<(Vec<RowBest>, Vec<(u32, u32)>)> = a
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
