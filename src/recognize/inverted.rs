//! Inverted lists over the coarse codes: the sublinear first step of the compact scan.
//!
//! The coarse prefix scan reads every stored frame's first `coarse_dim` codes for every query,
//! which is linear in the map (113 MB a query at 100,000 places x 4 conditions x 3 frames). Here
//! the frames are grouped by direction into `lists` lists, trained by spherical k-means
//! ([`crate::solve::kmeans`]) on a sample, and a query reads only the `probe` lists whose
//! centroids are nearest to its own coarse codes. The places found there go on to the full
//! compact rows and the exact re-rank as before, so what the lists can cost is a right place
//! whose frames all sit in lists the query did not probe (measured in docs/eval, "Inverted lists").
//! A list holds segment numbers only; the scoring reads the coarse codes where the coarse scan
//! does.

use rand::SeedableRng;
use rayon::prelude::*;

use super::compact::quantise_into;
use super::kernels::dot_i8_symmetric;
use super::IndexError;
use crate::solve::kmeans::spherical_kmeans;

/// k-means is trained on at most this many frames per list.
const SAMPLE_PER_LIST: usize = 32;
/// Lloyd rounds of the training.
const TRAIN_ROUNDS: usize = 8;

#[derive(Clone, Debug)]
pub(crate) struct InvertedLists {
    dim: usize,
    /// Unit centroids quantised to int8, with their scales.
    centroid_codes: Vec<i8>,
    centroid_scales: Vec<f32>,
    /// `starts[l]..starts[l + 1]` are list `l`'s entries.
    starts: Vec<usize>,
    /// The segment (frame) number of every entry, in list order.
    segments: Vec<u32>,
}

impl InvertedLists {
    /// Groups the `dim`-long rows of `coarse` (one per segment) into `lists` lists.
    pub(crate) fn build(
        coarse: &[i8],
        dim: usize,
        lists: usize,
        seed: u64,
    ) -> Result<Self, IndexError> {
        let invalid = |why: String| IndexError::InvalidCompact(why);
        if dim == 0 || coarse.is_empty() || coarse.len() % dim != 0 || lists == 0 {
            return Err(invalid(format!(
                "inverted lists need codes, a dimension and lists ({} codes, dim {dim}, {lists} lists)",
                coarse.len()
            )));
        }
        let n = coarse.len() / dim;
        let segments_u32 = u32::try_from(n).map_err(|_| invalid("too many segments".into()))?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut picked =
            rand::seq::index::sample(&mut rng, n, (lists * SAMPLE_PER_LIST).min(n)).into_vec();
        picked.sort_unstable();
        let sample: Vec<f32> = picked
            .iter()
            .flat_map(|&s| coarse[s * dim..(s + 1) * dim].iter().map(|&c| f32::from(c)))
            .collect();
        let fit = spherical_kmeans(&sample, dim, lists, TRAIN_ROUNDS, seed)
            .map_err(|e| invalid(format!("training the inverted lists: {e}")))?;
        let k = fit.k();
        let mut centroid_codes = vec![0i8; k * dim];
        let centroid_scales: Vec<f32> = centroid_codes
            .chunks_mut(dim)
            .zip(fit.centroids.chunks(dim))
            .map(|(codes, centroid)| quantise_into(centroid, codes))
            .collect();
        let mut lists = Self {
            dim,
            centroid_codes,
            centroid_scales,
            starts: Vec::new(),
            segments: Vec::new(),
        };
        let assignment: Vec<usize> = coarse
            .par_chunks(dim)
            .map(|code| lists.nearest_list(code))
            .collect();
        let mut starts = vec![0usize; k + 1];
        for &l in &assignment {
            starts[l + 1] += 1;
        }
        for l in 0..k {
            starts[l + 1] += starts[l];
        }
        let mut next = starts.clone();
        let mut segments = vec![0u32; n];
        for (s, &l) in (0..segments_u32).zip(&assignment) {
            segments[next[l]] = s;
            next[l] += 1;
        }
        lists.starts = starts;
        lists.segments = segments;
        Ok(lists)
    }

    fn centroid_score(&self, l: usize, code: &[i8]) -> f32 {
        dot_i8_symmetric(&self.centroid_codes[l * self.dim..(l + 1) * self.dim], code) as f32
            * self.centroid_scales[l]
    }

    fn nearest_list(&self, code: &[i8]) -> usize {
        let mut best = (0, f32::NEG_INFINITY);
        for l in 0..self.centroid_scales.len() {
            let score = self.centroid_score(l, code);
            if score > best.1 {
                best = (l, score);
            }
        }
        best.0
    }

    pub(crate) fn lists(&self) -> usize {
        self.centroid_scales.len()
    }

    /// The `probe` lists nearest to the query's coarse codes, nearest first.
    pub(crate) fn probe(&self, query: &[i8], probe: usize) -> Vec<usize> {
        let mut scored: Vec<(usize, f32)> = (0..self.lists())
            .map(|l| (l, self.centroid_score(l, query)))
            .collect();
        scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        scored.truncate(probe);
        scored.into_iter().map(|(l, _)| l).collect()
    }

    /// The segment numbers of list `l`.
    pub(crate) fn list(&self, l: usize) -> &[u32] {
        &self.segments[self.starts[l]..self.starts[l + 1]]
    }

    pub(crate) fn bytes(&self) -> usize {
        self.centroid_codes.len()
            + std::mem::size_of_val(self.segments.as_slice())
            + std::mem::size_of_val(self.starts.as_slice())
            + std::mem::size_of_val(self.centroid_scales.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_segment_is_in_exactly_one_list_and_a_query_finds_its_own_list(
    ) -> Result<(), IndexError> {
        let dim = 32;
        // Three directions; each segment is one of them with a little noise.
        let mut coarse = Vec::new();
        for s in 0..300usize {
            for d in 0..dim {
                let base = if d % 3 == s % 3 { 90i32 } else { -20 };
                coarse.push((base + ((s * 7 + d * 13) % 11) as i32 - 5) as i8);
            }
        }
        let lists = InvertedLists::build(&coarse, dim, 3, 5)?;
        let mut seen: Vec<u32> = (0..lists.lists())
            .flat_map(|l| lists.list(l).to_vec())
            .collect();
        seen.sort_unstable();
        assert_eq!(seen, (0..300).collect::<Vec<u32>>());
        // Each direction is one list: segments of the same direction share a list.
        for l in 0..lists.lists() {
            let kinds: std::collections::HashSet<u32> =
                lists.list(l).iter().map(|s| s % 3).collect();
            assert_eq!(kinds.len(), 1, "list {l} mixes directions {kinds:?}");
        }
        // A segment's own list is the one probed first.
        for s in [0usize, 1, 2, 150, 299] {
            let query = &coarse[s * dim..(s + 1) * dim];
            let first = lists.probe(query, 1)[0];
            assert!(lists.list(first).contains(&(s as u32)), "segment {s}");
        }
        assert!(InvertedLists::build(&coarse, dim, 0, 5).is_err());
        assert!(InvertedLists::build(&coarse[..31], dim, 3, 5).is_err());
        Ok(())
    }
}
