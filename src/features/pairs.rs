//! Which image pairs to match: all of them for small sets, a bag-of-binary-words similarity (plus a short
//! sequence window) for large ones.

use super::matching::{MatchParams, hamming, match_descriptors};
use super::orb::{Descriptors, Features};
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
    /// Each image with its `neighbors` partners of most [`quick_match_count`] matches (every pair is
    /// scored, at about an eighth of the cost of matching it).
    QuickMatches { neighbors: usize },
    /// [`PairStrategy::Exhaustive`] up to [`AUTO_EXHAUSTIVE_MAX_IMAGES`] images; up to
    /// [`AUTO_QUICK_MAX_IMAGES`], `QuickMatches { neighbors: 20 }` united with `Sequential { window: 3 }`;
    /// beyond, `Similarity { neighbors: 30 }` united with `Sequential { window: 3 }`.
    Auto,
}

/// Largest image count for which [`PairStrategy::Auto`] matches exhaustively.
pub const AUTO_EXHAUSTIVE_MAX_IMAGES: usize = 40;
/// Largest image count for which [`PairStrategy::Auto`] scores every pair by quick matches.
pub const AUTO_QUICK_MAX_IMAGES: usize = 200;

/// Chooses the image pairs to match. Returns sorted, unique `(i, j)` with `i < j`.
pub fn select_pairs(features: &[Features], strategy: PairStrategy) -> Vec<(usize, usize)> {
    let n = features.len();
    let mut pairs: Vec<(usize, usize)> = match strategy {
        PairStrategy::Exhaustive => (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect(),
        PairStrategy::Sequential { window } => (0..n)
            .flat_map(|i| (i + 1..n.min(i + 1 + window)).map(move |j| (i, j)))
            .collect(),
        PairStrategy::Similarity { neighbors } => similar_pairs(features, neighbors),
        PairStrategy::QuickMatches { neighbors } => quick_match_pairs(features, neighbors),
        PairStrategy::Auto => {
            if n <= AUTO_EXHAUSTIVE_MAX_IMAGES {
                return select_pairs(features, PairStrategy::Exhaustive);
            }
            let mut p = if n <= AUTO_QUICK_MAX_IMAGES {
                quick_match_pairs(features, 20)
            } else {
                similar_pairs(features, 30)
            };
            p.extend(select_pairs(features, PairStrategy::Sequential { window: 3 }));
            p
        }
    };
    pairs.sort_unstable();
    pairs.dedup();
    pairs
}

/// Descriptors of the first image of a pair used by [`quick_match_count`].
pub const QUICK_MATCH_SAMPLES: usize = 256;

/// A cheap overlap test for a pair: an evenly spaced sample of [`QUICK_MATCH_SAMPLES`] descriptors of `a`
/// (all levels and the whole image, since keypoints are stored level by level) matched against all of `b`
/// with the ratio test of `params` (no mutual check). About `QUICK_MATCH_SAMPLES / a.len()` of the cost of
/// [`crate::features::match_features`]; the count scales with the full match count by roughly that fraction.
pub fn quick_match_count(a: &Features, b: &Features, params: &MatchParams) -> usize {
    if a.descriptors.is_empty() || b.descriptors.is_empty() {
        return 0;
    }
    let step = (a.descriptors.len() / QUICK_MATCH_SAMPLES).max(1);
    let one_way = MatchParams {
        mutual: false,
        ..params.clone()
    };
    match (&a.descriptors, &b.descriptors) {
        (Descriptors::Orb(da), Descriptors::Orb(db)) => {
            let sample: Vec<[u64; 4]> = da.iter().step_by(step).copied().collect();
            match_descriptors(&sample, db, &one_way).len()
        }
        (Descriptors::Sift(da), Descriptors::Sift(db)) => {
            let sample: Vec<_> = da.iter().step_by(step).copied().collect();
            super::sift::match_sift(&sample, db, params.ratio, params.max_sift_angle, false).len()
        }
        _ => 0,
    }
}

/// Keeps the pairs whose [`quick_match_count`] reaches `min_quick_matches` (in parallel over pairs).
///
/// Use it before full matching of large exhaustive sets. The threshold depends on the images: unrelated
/// pictures with generic corners (man-made objects, silhouettes on a plain background) still give tens of
/// quick matches, so set it from the distribution of counts rather than as a constant.
pub fn filter_pairs_by_quick_matches(
    features: &[Features],
    pairs: &[(usize, usize)],
    min_quick_matches: usize,
    params: &MatchParams,
) -> Vec<(usize, usize)> {
    pairs
        .par_iter()
        .filter(|&&(i, j)| quick_match_count(&features[i], &features[j], params) >= min_quick_matches)
        .copied()
        .collect()
}

/// Each image with its `neighbors` partners of highest [`quick_match_count`] (ties to the lower index), as
/// sorted `(i, j)` with `i < j` (unsorted, possibly repeated; [`select_pairs`] sorts and dedups).
fn quick_match_pairs(features: &[Features], neighbors: usize) -> Vec<(usize, usize)> {
    let n = features.len();
    if n < 2 || neighbors == 0 {
        return Vec::new();
    }
    let params = MatchParams::default();
    let all: Vec<(usize, usize)> = (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect();
    best_partners(n, &all, features, &params, neighbors, 0)
}

/// Each of the `n` images with its `neighbors` partners of highest [`quick_match_count`] among the
/// candidate `pairs` (scored in parallel; ties to the lower index), leaving out partners with fewer than
/// `min_score` quick matches, as `(i, j)` with `i < j` (unsorted, possibly repeated).
pub fn best_partners(
    n: usize,
    pairs: &[(usize, usize)],
    features: &[Features],
    params: &MatchParams,
    neighbors: usize,
    min_score: usize,
) -> Vec<(usize, usize)> {
    let counts: Vec<usize> = pairs
        .par_iter()
        .map(|&(i, j)| quick_match_count(&features[i], &features[j], params))
        .collect();
    let mut scores: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
    for (&(i, j), &c) in pairs.iter().zip(&counts).filter(|(_, c)| **c >= min_score) {
        scores[i].push((c, j));
        scores[j].push((c, i));
    }
    let mut best = Vec::new();
    for (i, mut s) in scores.into_iter().enumerate() {
        s.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        best.extend(s.into_iter().take(neighbors).map(|(_, j)| (i.min(j), i.max(j))));
    }
    best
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
pub fn global_descriptors<'a>(features: &'a [Features]) -> Vec<Vec<f32>> {
    let binary = |f: &'a Features| -> &'a [[u64; 4]] {
        match &f.descriptors {
            Descriptors::Orb(d) => d,
            Descriptors::Sift(_) => &[],
        }
    };
    let all: Vec<&[u64; 4]> = features.iter().flat_map(|f| binary(f).iter()).collect();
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
            for d in binary(f) {
                h[nearest_word(&words, d)] += 1.0;
            }
            h
        })
        .collect();
    let n_images = features.len() as f32;
    let idf: Vec<f32> = (0..VOCABULARY_SIZE)
        .map(|w| {
            let df = histograms.iter().filter(|h| h[w] > 0.0).count() as f32;
            if df > 0.0 {
                (n_images / df).ln() + 1e-3
            } else {
                0.0
            }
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
    // The vocabulary is binary: SIFT features are scored by quick matches instead.
    if features
        .iter()
        .any(|f| matches!(f.descriptors, Descriptors::Sift(_)))
    {
        return quick_match_pairs(features, neighbors);
    }
    let descriptors = global_descriptors(features);
    (0..n)
        .into_par_iter()
        .flat_map_iter(|i| {
            let mut scores: Vec<(f32, usize)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| {
                    (
                        descriptors[i]
                            .iter()
                            .zip(&descriptors[j])
                            .map(|(a, b)| a * b)
                            .sum::<f32>(),
                        j,
                    )
                })
                .collect();
            scores.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            scores.truncate(neighbors);
            scores
                .into_iter()
                .map(move |(_, j)| (i.min(j), i.max(j)))
                .collect::<Vec<_>>()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::orb::{Keypoint, tests::Lcg};

    /// Images whose descriptors are noisy copies of one of two groups' descriptor pools.
    pub(super) fn grouped_features(n: usize) -> Vec<Features> {
        let mut rng = Lcg(17);
        let mut word =
            || (rng.next() * u32::MAX as f64) as u64 | (((rng.next() * u32::MAX as f64) as u64) << 32);
        let pools: Vec<Vec<[u64; 4]>> = (0..2)
            .map(|_| (0..300).map(|_| [word(), word(), word(), word()]).collect())
            .collect();
        let mut rng = Lcg(23);
        (0..n)
            .map(|i| {
                let pool = &pools[i % 2];
                let descriptors: Vec<[u64; 4]> = (0..200)
                    .map(|_| {
                        let mut d = pool[(rng.next() * pool.len() as f64) as usize];
                        for _ in 0..8 {
                            let bit = (rng.next() * 256.0) as usize;
                            d[bit / 64] ^= 1 << (bit % 64);
                        }
                        d
                    })
                    .collect();
                let kp = Keypoint {
                    x: 1.0,
                    y: 1.0,
                    octave: 0,
                    angle: 0.0,
                    response: 1.0,
                };
                Features {
                    width: 100,
                    height: 100,
                    keypoints: vec![kp; descriptors.len()],
                    colors: vec![[0; 3]; descriptors.len()],
                    descriptors: Descriptors::Orb(descriptors),
                }
            })
            .collect()
    }

    #[test]
    fn exhaustive_and_sequential_pairs() {
        let f = vec![Features::default(); 5];
        let all = select_pairs(&f, PairStrategy::Exhaustive);
        assert_eq!(all.len(), 10);
        assert!(all.iter().all(|&(i, j)| i < j && j < 5));
        assert_eq!(
            select_pairs(&f, PairStrategy::Sequential { window: 2 }),
            vec![(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
        );
        assert_eq!(select_pairs(&f, PairStrategy::Auto), all);
        assert!(select_pairs(&f[..1], PairStrategy::Exhaustive).is_empty());
        assert!(select_pairs(&[], PairStrategy::Similarity { neighbors: 3 }).is_empty());
    }

    #[test]
    fn similarity_pairs_images_of_the_same_group() {
        let f = grouped_features(12);
        let pairs = select_pairs(&f, PairStrategy::Similarity { neighbors: 3 });
        assert!(pairs.len() >= 12 * 3 / 2);
        for &(i, j) in &pairs {
            assert_eq!(i % 2, j % 2, "pair ({i}, {j}) crosses the groups");
        }
        let g = global_descriptors(&f);
        let dot = |a: &Vec<f32>, b: &Vec<f32>| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        assert!((dot(&g[0], &g[0]) - 1.0).abs() < 1e-4);
        assert!(dot(&g[0], &g[2]) > dot(&g[0], &g[1]));
        // Images without features get a zero vector and no panic.
        let empty = vec![Features::default(); 3];
        assert!(
            global_descriptors(&empty)
                .iter()
                .all(|v| v.iter().all(|x| *x == 0.0))
        );
        assert_eq!(
            select_pairs(&empty, PairStrategy::Similarity { neighbors: 1 }).len(),
            2
        );
    }
}

#[cfg(test)]
mod quick_tests {
    use super::*;
    use crate::features::orb::tests::{similarity, synthetic_scene, warp};
    use crate::features::{OrbParams, detect_orb};
    use image::DynamicImage;

    #[test]
    fn quick_match_pairs_keep_each_images_best_partners() {
        let features = super::tests::grouped_features(12);
        let pairs = select_pairs(&features, PairStrategy::QuickMatches { neighbors: 3 });
        assert!(pairs.windows(2).all(|w| w[0] < w[1]) && pairs.iter().all(|&(i, j)| i < j && j < 12));
        // Every image keeps its 3 best partners, all from its own group (even/odd).
        for i in 0..12 {
            let partners: Vec<usize> = pairs
                .iter()
                .filter_map(|&(a, b)| (a == i).then_some(b).or((b == i).then_some(a)))
                .collect();
            assert!(partners.len() >= 3, "image {i}: {partners:?}");
        }
        let same_group = pairs.iter().filter(|&&(a, b)| a % 2 == b % 2).count();
        assert!(
            same_group * 10 >= pairs.len() * 9,
            "{same_group} of {} in-group",
            pairs.len()
        );
        assert!(select_pairs(&features[..1], PairStrategy::QuickMatches { neighbors: 3 }).is_empty());
        assert!(select_pairs(&features, PairStrategy::QuickMatches { neighbors: 0 }).is_empty());
    }

    #[test]
    fn quick_matches_separate_overlapping_from_unrelated_images() {
        let base = synthetic_scene(400, 300, 11);
        let t = similarity(400.0, 300.0, 20.0, 0.9, 400.0, 300.0);
        let moved = warp(&base, &t.try_inverse().unwrap(), 400, 300);
        let other = synthetic_scene(400, 300, 12);
        let params = OrbParams {
            n_features: 2000,
            ..Default::default()
        };
        let f: Vec<Features> = [base, moved, other]
            .into_iter()
            .map(|im| detect_orb(&DynamicImage::ImageRgb8(im), &params))
            .collect();
        let m = MatchParams::default();
        let overlap = quick_match_count(&f[0], &f[1], &m);
        let unrelated = quick_match_count(&f[0], &f[2], &m);
        crate::errln!("quick matches: overlapping {overlap}, unrelated {unrelated}");
        // The synthetic scenes share their shape vocabulary (generic corners), so unrelated pictures still
        // give some ratio-test matches; overlapping ones give several times more.
        assert!(
            overlap >= 80 && overlap >= 3 * unrelated,
            "overlapping {overlap}, unrelated {unrelated}"
        );
        let kept = filter_pairs_by_quick_matches(&f, &[(0, 1), (0, 2), (1, 2)], 2 * unrelated.max(5), &m);
        assert_eq!(kept, vec![(0, 1)]);
        assert_eq!(quick_match_count(&Features::default(), &f[0], &m), 0);
    }
}
