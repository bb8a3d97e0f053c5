//! Which image pairs to match: all of them for small sets, a bag-of-binary-words similarity (plus a short
//! sequence window) for large ones.

use super::matching::hamming;
use super::orb::Features;
use rayon::prelude::*;

/// How [`select_pairs`] chooses the pairs to match.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PairStrategy {
    /// Every pair `(i, j)`, `i < j`.
    Exhaustive,
    /// Each image with the next `window` images in the given order (video or sorted captures).
    Sequential { window: usize },
    /// Each image with its `neighbors` most similar images by bag-of-binary-words (tf-idf, cosine).
    Similarity { neighbors: usize },
    /// [`PairStrategy::Exhaustive`] up to [`AUTO_EXHAUSTIVE_MAX_IMAGES`] images, else
    /// `Similarity { neighbors: 30 }` united with `Sequential { window: 3 }`.
    Auto,
}

/// Largest image count for which [`PairStrategy::Auto`] matches exhaustively.
pub const AUTO_EXHAUSTIVE_MAX_IMAGES: usize = 120;

/// Chooses the image pairs to match. Returns sorted, unique `(i, j)` with `i < j`.
pub fn select_pairs(features: &[Features], strategy: PairStrategy) -> Vec<(usize, usize)> {
    let n = features.len();
    let mut pairs: Vec<(usize, usize)> = match strategy {
        PairStrategy::Exhaustive => (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect(),
        PairStrategy::Sequential { window } => {
            (0..n).flat_map(|i| (i + 1..n.min(i + 1 + window)).map(move |j| (i, j))).collect()
        }
        PairStrategy::Similarity { neighbors } => similar_pairs(features, neighbors),
        PairStrategy::Auto => {
            if n <= AUTO_EXHAUSTIVE_MAX_IMAGES {
                return select_pairs(features, PairStrategy::Exhaustive);
            }
            let mut p = similar_pairs(features, 30);
            p.extend(select_pairs(features, PairStrategy::Sequential { window: 3 }));
            p
        }
    };
    pairs.sort_unstable();
    pairs.dedup();
    pairs
}

/// Number of visual words in the vocabulary of [`global_descriptors`].
const VOCABULARY_SIZE: usize = 256;
/// Descriptors used to build the vocabulary (an even subsample of all images').
const VOCABULARY_SAMPLES: usize = 40_000;
/// k-majority iterations (binary k-means: each word becomes the bitwise majority of its members).
const VOCABULARY_ITERATIONS: usize = 3;

fn nearest_word(words: &[[u64; 4]], d: &[u64; 4]) -> usize {
    let mut best = (u32::MAX, 0usize);
    for (wi, w) in words.iter().enumerate() {
        let dist = hamming(w, d);
        if dist < best.0 {
            best = (dist, wi);
        }
    }
    best.1
}

/// One L2-normalised tf-idf bag-of-words vector per image (all zeros for an image without features).
///
/// The vocabulary is built from the images themselves by k-majority clustering of an even subsample of
/// their descriptors, seeded by evenly spaced descriptors, so the result is deterministic.
pub fn global_descriptors(features: &[Features]) -> Vec<Vec<f32>> {
    let all: Vec<&[u64; 4]> = features.iter().flat_map(|f| f.descriptors.iter()).collect();
    if all.is_empty() {
        return vec![vec![0.0; VOCABULARY_SIZE]; features.len()];
    }
    let step = (all.len() / VOCABULARY_SAMPLES).max(1);
    let samples: Vec<[u64; 4]> = all.iter().step_by(step).map(|d| **d).collect();
    let k = VOCABULARY_SIZE.min(samples.len());
    let mut words: Vec<[u64; 4]> = (0..k).map(|i| samples[i * samples.len() / k]).collect();
    for _ in 0..VOCABULARY_ITERATIONS {
        let assignment: Vec<usize> = samples.par_iter().map(|d| nearest_word(&words, d)).collect();
        let mut counts = vec![[0u32; 256]; k];
        let mut members = vec![0u32; k];
        for (d, &w) in samples.iter().zip(&assignment) {
            members[w] += 1;
            for bit in 0..256 {
                counts[w][bit] += ((d[bit / 64] >> (bit % 64)) & 1) as u32;
            }
        }
        for w in 0..k {
            if members[w] == 0 {
                continue; // keep the old word: empty clusters are rare and harmless here
            }
            let mut word = [0u64; 4];
            for bit in 0..256 {
                if 2 * counts[w][bit] > members[w] {
                    word[bit / 64] |= 1u64 << (bit % 64);
                }
            }
            words[w] = word;
        }
    }
    let histograms: Vec<Vec<f32>> = features
        .par_iter()
        .map(|f| {
            let mut h = vec![0.0f32; VOCABULARY_SIZE];
            for d in &f.descriptors {
                h[nearest_word(&words, d)] += 1.0;
            }
            h
        })
        .collect();
    let n_images = features.len() as f32;
    let idf: Vec<f32> = (0..VOCABULARY_SIZE)
        .map(|w| {
            let df = histograms.iter().filter(|h| h[w] > 0.0).count() as f32;
            if df > 0.0 { (n_images / df).ln() + 1e-3 } else { 0.0 }
        })
        .collect();
    histograms
        .into_iter()
        .map(|mut h| {
            let total: f32 = h.iter().sum::<f32>().max(1.0);
            for (v, w) in h.iter_mut().zip(&idf) {
                *v = *v / total * w;
            }
            let norm = h.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 0.0 {
                h.iter_mut().for_each(|v| *v /= norm);
            }
            h
        })
        .collect()
}

fn similar_pairs(features: &[Features], neighbors: usize) -> Vec<(usize, usize)> {
    let n = features.len();
    if n < 2 || neighbors == 0 {
        return Vec::new();
    }
    let descriptors = global_descriptors(features);
    (0..n)
        .into_par_iter()
        .flat_map_iter(|i| {
            let mut scores: Vec<(f32, usize)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (descriptors[i].iter().zip(&descriptors[j]).map(|(a, b)| a * b).sum::<f32>(), j))
                .collect();
            scores.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            scores.truncate(neighbors);
            scores.into_iter().map(move |(_, j)| (i.min(j), i.max(j))).collect::<Vec<_>>()
        })
        .collect()
}
