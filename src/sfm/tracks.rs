//! Feature tracks: connected components of the match graph over (image, keypoint) nodes, by union-find.

use crate::features::matching::PairMatches;

/// One track: the keypoints, one per image, that show the same scene point.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Track {
    /// `(image, keypoint)` pairs, sorted by image.
    pub observations: Vec<(usize, usize)>,
}

struct UnionFind {
    parent: Vec<usize>,
    rank: Vec<u8>,
}

impl UnionFind {
    fn new(n: usize) -> UnionFind {
        UnionFind {
            parent: (0..n).collect(),
            rank: vec![0; n],
        }
    }

    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] != x {
            self.parent[x] = self.parent[self.parent[x]];
            x = self.parent[x];
        }
        x
    }

    fn union(&mut self, a: usize, b: usize) {
        let (a, b) = (self.find(a), self.find(b));
        if a == b {
            return;
        }
        match self.rank[a].cmp(&self.rank[b]) {
            std::cmp::Ordering::Less => self.parent[a] = b,
            std::cmp::Ordering::Greater => self.parent[b] = a,
            std::cmp::Ordering::Equal => {
                self.parent[b] = a;
                self.rank[a] += 1;
            }
        }
    }
}

/// Builds tracks from pairwise matches. `keypoint_counts[i]` is the number of keypoints of image `i`;
/// `pairs` holds `(i, j, matches)` with matches `(keypoint in i, keypoint in j)`. A track that reaches two
/// different keypoints of one image is inconsistent there: all its observations in that image are dropped.
/// Tracks left with fewer than two images are discarded. Out-of-range indices are ignored.
pub fn build_tracks(keypoint_counts: &[usize], pairs: &[PairMatches]) -> Vec<Track> {
    let mut offsets = Vec::with_capacity(keypoint_counts.len() + 1);
    let mut total = 0;
    for &c in keypoint_counts {
        offsets.push(total);
        total += c;
    }
    offsets.push(total);
    let mut uf = UnionFind::new(total);
    let mut used = vec![false; total];
    for (i, j, matches) in pairs {
        if *i >= keypoint_counts.len() || *j >= keypoint_counts.len() || i == j {
            continue;
        }
        for &(a, b) in matches {
            let (a, b) = (a as usize, b as usize);
            if a >= keypoint_counts[*i] || b >= keypoint_counts[*j] {
                continue;
            }
            let (na, nb) = (offsets[*i] + a, offsets[*j] + b);
            used[na] = true;
            used[nb] = true;
            uf.union(na, nb);
        }
    }
    let mut groups: std::collections::HashMap<usize, Vec<(usize, usize)>> = std::collections::HashMap::new();
    let mut image = 0;
    for (node, &is_used) in used.iter().enumerate() {
        while node >= offsets[image + 1] {
            image += 1;
        }
        if is_used {
            groups
                .entry(uf.find(node))
                .or_default()
                .push((image, node - offsets[image]));
        }
    }
    let mut tracks: Vec<Track> = groups
        .into_values()
        .filter_map(|mut obs| {
            obs.sort_unstable();
            let mut kept = Vec::with_capacity(obs.len());
            let mut k = 0;
            while k < obs.len() {
                let mut end = k + 1;
                while end < obs.len() && obs[end].0 == obs[k].0 {
                    end += 1;
                }
                if end == k + 1 {
                    kept.push(obs[k]);
                }
                k = end;
            }
            (kept.len() >= 2).then_some(Track { observations: kept })
        })
        .collect();
    // Deterministic order regardless of hashing.
    tracks.sort_unstable_by(|a, b| a.observations.cmp(&b.observations));
    tracks
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joins_matches_into_tracks_and_drops_conflicts() {
        // Image 0 kp 0 ↔ image 1 kp 2 ↔ image 2 kp 1: one track of three.
        // Image 0 kp 1 ↔ image 1 kp 0 and image 1 kp 0 ↔ image 2 kp 0, image 2 kp 0 ↔ image 0 kp 3:
        // the track reaches keypoints 1 and 3 of image 0, so image 0 is dropped from it.
        let pairs = vec![
            (0, 1, vec![(0, 2), (1, 0)]),
            (1, 2, vec![(2, 1), (0, 0)]),
            (0, 2, vec![(3, 0), (9, 9)]),
        ];
        let tracks = build_tracks(&[4, 3, 2], &pairs);
        assert_eq!(tracks.len(), 2);
        assert!(tracks.contains(&Track {
            observations: vec![(0, 0), (1, 2), (2, 1)]
        }));
        assert!(tracks.contains(&Track {
            observations: vec![(1, 0), (2, 0)]
        }));
    }
}
