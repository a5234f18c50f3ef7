//! Store-and-compare place recognition (Kuse & Shen): every keyframe's descriptor is kept in an
//! index in arrival order, and each new keyframe is compared with the stored ones. Two rules
//! turn scores into loop candidates for the geometric check:
//!
//! - **Loop closure** (the paper's rule): the best match among all stored keyframes except the
//!   latest `T` of the query's own world must reach an absolute cosine threshold in
//!   `consistent_queries` consecutive queries whose matches lie close together. Keyframes of
//!   other worlds are searchable however recent, so a short kidnap is recoverable at once.
//! - **Relocalisation**, while the query's world is still alone (no loop has joined it to
//!   another world since its kidnap): the best `reloc_candidates` keyframes of the other worlds
//!   above the low floor `reloc_min_score` all go to the geometric check, every keyframe, with
//!   no consistency rule. Under a large viewpoint change the true match is still near the top
//!   of the ranking, but its cosine falls to where wrong places score too (see
//!   `relocd eval viewpoint`), so no absolute score can be the gate there: the strict geometric
//!   check is, and the pose graph joins two worlds only when independent verified loops agree
//!   on their transform (`pose_graph.merge_min_loops`).

use relocd_core::params::{IndexMode, PlaceRecognitionParams};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlaceError {
    #[error("descriptor has {found} values, the index holds {expected}-D descriptors")]
    Dimension { expected: usize, found: usize },
    #[error("descriptor value {index} is {value}, expected a finite number")]
    NotFinite { index: usize, value: f32 },
    #[error("keyframe {id} has time {t_ns} ns, not after the previous keyframe's {previous_ns} ns")]
    TimeOrder {
        id: u64,
        t_ns: i64,
        previous_ns: i64,
    },
}

/// SIMD-friendly kernels: plain loops over fixed-width lane arrays that LLVM vectorises, compiled
/// twice, for the x86-64 baseline and for AVX2+FMA (picked at run time).
mod kernels {
    const LANES: usize = 16;

    #[inline(always)]
    fn dot_body<const FMA: bool>(a: &[f32], b: &[f32]) -> f32 {
        let mut acc = [0f32; LANES];
        let (ac, ar) = a.as_chunks::<LANES>();
        let (bc, br) = b.as_chunks::<LANES>();
        for (x, y) in ac.iter().zip(bc) {
            for i in 0..LANES {
                acc[i] = if FMA {
                    x[i].mul_add(y[i], acc[i])
                } else {
                    acc[i] + x[i] * y[i]
                };
            }
        }
        let tail: f32 = ar.iter().zip(br).map(|(x, y)| x * y).sum();
        acc.iter().sum::<f32>() + tail
    }

    #[inline(always)]
    fn dot_i8_body<const FMA: bool>(q: &[f32], r: &[i8]) -> f32 {
        let mut acc = [0f32; LANES];
        let (qc, qr) = q.as_chunks::<LANES>();
        let (rc, rr) = r.as_chunks::<LANES>();
        for (x, y) in qc.iter().zip(rc) {
            for i in 0..LANES {
                let yi = f32::from(y[i]);
                acc[i] = if FMA {
                    x[i].mul_add(yi, acc[i])
                } else {
                    acc[i] + x[i] * yi
                };
            }
        }
        let tail: f32 = qr.iter().zip(rr).map(|(x, &y)| x * f32::from(y)).sum();
        acc.iter().sum::<f32>() + tail
    }

    #[inline(always)]
    fn hamming_body(codes: &[u64], query: &[u64], out: &mut [u16]) {
        let w = query.len();
        for (code, o) in codes.chunks_exact(w).zip(out.iter_mut()) {
            let mut d = 0u32;
            for (a, b) in code.iter().zip(query) {
                d += (a ^ b).count_ones();
            }
            *o = d as u16;
        }
    }

    #[inline(always)]
    fn sum_body(data: &[f32]) -> f32 {
        let mut acc = [0f32; LANES];
        let (c, r) = data.as_chunks::<LANES>();
        for x in c {
            for i in 0..LANES {
                acc[i] += x[i];
            }
        }
        acc.iter().sum::<f32>() + r.iter().sum::<f32>()
    }

    #[cfg(target_arch = "x86_64")]
    mod avx2 {
        #[target_feature(enable = "avx2,fma,popcnt")]
        pub fn dot(a: &[f32], b: &[f32]) -> f32 {
            super::dot_body::<true>(a, b)
        }
        #[target_feature(enable = "avx2,fma,popcnt")]
        pub fn dot_i8(q: &[f32], r: &[i8]) -> f32 {
            super::dot_i8_body::<true>(q, r)
        }
        #[target_feature(enable = "avx2,fma,popcnt")]
        pub fn hamming(codes: &[u64], query: &[u64], out: &mut [u16]) {
            super::hamming_body(codes, query, out)
        }
        #[target_feature(enable = "avx2,fma,popcnt")]
        pub fn sum(data: &[f32]) -> f32 {
            super::sum_body(data)
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn has_avx2() -> bool {
        std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
            && std::is_x86_feature_detected!("popcnt")
    }

    macro_rules! dispatch {
        ($name:ident, $body:expr, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
            #[inline]
            pub fn $name($($arg: $ty),*) -> $ret {
                #[cfg(target_arch = "x86_64")]
                if has_avx2() {
                    // SAFETY: the CPU supports every feature the function was compiled for.
                    return unsafe { avx2::$name($($arg),*) };
                }
                $body($($arg),*)
            }
        };
    }

    dispatch!(dot, dot_body::<false>, (a: &[f32], b: &[f32]) -> f32);
    dispatch!(dot_i8, dot_i8_body::<false>, (q: &[f32], r: &[i8]) -> f32);
    dispatch!(hamming, hamming_body, (codes: &[u64], query: &[u64], out: &mut [u16]) -> ());
    dispatch!(sum, sum_body, (data: &[f32]) -> f32);
}

pub use kernels::{dot as dot_f32, sum as sum_f32};

/// One search result: row (insertion order) and cosine score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub row: usize,
    pub score: f32,
}

/// Keeps the `k` best hits, best first.
fn push_top(top: &mut Vec<Hit>, k: usize, hit: Hit) {
    if top.len() == k && top.last().is_some_and(|w| w.score >= hit.score) {
        return;
    }
    let at = top.partition_point(|h| h.score >= hit.score);
    top.insert(at, hit);
    top.truncate(k);
}

/// Contiguous descriptor storage with exact, compact (int8) or approximate (sign code) search.
pub struct DescriptorIndex {
    dim: usize,
    mode: IndexMode,
    shortlist: usize,
    len: usize,
    /// Exact and approximate modes: row-major f32 descriptors.
    rows_f32: Vec<f32>,
    /// Compact mode: row-major int8 descriptors and their scales (value = scale * code).
    rows_i8: Vec<i8>,
    scales: Vec<f32>,
    /// Approximate mode: one sign bit per dimension, `words` u64 per row.
    codes: Vec<u64>,
    words: usize,
}

impl DescriptorIndex {
    /// An empty index of `dim`-D descriptors; `shortlist` is the approximate mode's re-rank count.
    pub fn new(dim: usize, mode: IndexMode, shortlist: usize) -> DescriptorIndex {
        DescriptorIndex {
            dim,
            mode,
            shortlist: shortlist.max(1),
            len: 0,
            rows_f32: Vec::new(),
            rows_i8: Vec::new(),
            scales: Vec::new(),
            codes: Vec::new(),
            words: dim.div_ceil(64),
        }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn mode(&self) -> IndexMode {
        self.mode
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Reserves room for `additional` more rows.
    pub fn reserve(&mut self, additional: usize) {
        match self.mode {
            IndexMode::Exact => self.rows_f32.reserve(additional * self.dim),
            IndexMode::Compact => {
                self.rows_i8.reserve(additional * self.dim);
                self.scales.reserve(additional);
            }
            IndexMode::Approximate => {
                self.rows_f32.reserve(additional * self.dim);
                self.codes.reserve(additional * self.words);
            }
        }
    }

    /// Bytes held by the stored descriptors.
    pub fn memory_bytes(&self) -> usize {
        self.rows_f32.len() * 4 + self.rows_i8.len() + self.scales.len() * 4 + self.codes.len() * 8
    }

    fn check(&self, v: &[f32]) -> Result<(), PlaceError> {
        if v.len() != self.dim {
            return Err(PlaceError::Dimension {
                expected: self.dim,
                found: v.len(),
            });
        }
        match v.iter().position(|x| !x.is_finite()) {
            Some(index) => Err(PlaceError::NotFinite {
                index,
                value: v[index],
            }),
            None => Ok(()),
        }
    }

    fn sign_code(&self, v: &[f32], out: &mut Vec<u64>) {
        for chunk in v.chunks(64) {
            let mut word = 0u64;
            for (bit, &x) in chunk.iter().enumerate() {
                word |= u64::from(x > 0.0) << bit;
            }
            out.push(word);
        }
    }

    /// Appends a descriptor; returns its row.
    pub fn push(&mut self, v: &[f32]) -> Result<usize, PlaceError> {
        self.check(v)?;
        match self.mode {
            IndexMode::Exact => self.rows_f32.extend_from_slice(v),
            IndexMode::Compact => {
                let max = v.iter().fold(0f32, |m, x| m.max(x.abs()));
                let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
                self.rows_i8.extend(
                    v.iter()
                        .map(|x| (x / scale).round().clamp(-127.0, 127.0) as i8),
                );
                self.scales.push(scale);
            }
            IndexMode::Approximate => {
                self.rows_f32.extend_from_slice(v);
                let mut codes = std::mem::take(&mut self.codes);
                self.sign_code(v, &mut codes);
                self.codes = codes;
            }
        }
        self.len += 1;
        Ok(self.len - 1)
    }

    /// Row `row` at f32, in the modes that keep f32 rows (exact, approximate).
    pub fn row_f32(&self, row: usize) -> Option<&[f32]> {
        self.rows_f32.get(row * self.dim..(row + 1) * self.dim)
    }

    /// The stored descriptor's score against `query` (cosine for unit vectors).
    fn score(&self, row: usize, query: &[f32]) -> f32 {
        let span = row * self.dim..(row + 1) * self.dim;
        match self.mode {
            IndexMode::Exact | IndexMode::Approximate => kernels::dot(query, &self.rows_f32[span]),
            IndexMode::Compact => kernels::dot_i8(query, &self.rows_i8[span]) * self.scales[row],
        }
    }

    /// The `k` best rows for which `searchable(row)` holds, best first.
    pub fn search(
        &self,
        query: &[f32],
        k: usize,
        searchable: impl Fn(usize) -> bool,
    ) -> Result<Vec<Hit>, PlaceError> {
        self.check(query)?;
        let mut top = Vec::with_capacity(k + 1);
        if k == 0 {
            return Ok(top);
        }
        match self.mode {
            IndexMode::Exact | IndexMode::Compact => {
                for row in (0..self.len).filter(|&r| searchable(r)) {
                    push_top(
                        &mut top,
                        k,
                        Hit {
                            row,
                            score: self.score(row, query),
                        },
                    );
                }
            }
            IndexMode::Approximate => {
                for row in self.shortlist(query, k.max(self.shortlist), &searchable) {
                    push_top(
                        &mut top,
                        k,
                        Hit {
                            row,
                            score: self.score(row, query),
                        },
                    );
                }
            }
        }
        Ok(top)
    }

    /// The `n` searchable rows nearest to `query` in Hamming distance of the sign codes (for unit
    /// vectors of roughly isotropic spread, the fraction of differing signs grows with the angle).
    fn shortlist(
        &self,
        query: &[f32],
        n: usize,
        searchable: &impl Fn(usize) -> bool,
    ) -> Vec<usize> {
        let mut qcode = Vec::with_capacity(self.words);
        self.sign_code(query, &mut qcode);
        let mut dist = vec![0u16; self.len];
        kernels::hamming(&self.codes, &qcode, &mut dist);
        let max_d = self.words * 64;
        let mut histogram = vec![0usize; max_d + 2];
        for (row, d) in dist.iter_mut().enumerate() {
            if searchable(row) {
                histogram[*d as usize] += 1;
            } else {
                *d = u16::MAX;
            }
        }
        // Largest distance whose cumulative count still fits, plus as many ties as fit.
        let (mut cutoff, mut total) = (0usize, 0usize);
        while cutoff <= max_d && total + histogram[cutoff] <= n {
            total += histogram[cutoff];
            cutoff += 1;
        }
        let mut ties = n - total;
        let mut out = Vec::with_capacity(n);
        for (row, &d) in dist.iter().enumerate() {
            let d = d as usize;
            if d < cutoff {
                out.push(row);
            } else if d == cutoff && ties > 0 {
                out.push(row);
                ties -= 1;
            }
        }
        out
    }
}

/// What the detector stores per keyframe besides its descriptor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeyframeRef {
    pub id: u64,
    /// VIO world (frame) the keyframe was taken in; a kidnap or VIO reset starts a new one.
    pub world: u32,
    pub t_ns: i64,
}

/// Which rule proposed a loop candidate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CandidateRule {
    /// Absolute threshold and consecutive agreeing queries (the paper's).
    LoopClosure,
    /// A top-ranked keyframe of another world while the query's world is alone.
    Relocalisation,
}

/// A loop hypothesis for the geometry stage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopCandidate {
    pub query: KeyframeRef,
    pub matched: KeyframeRef,
    /// Descriptor cosine similarity.
    pub score: f32,
    pub rule: CandidateRule,
}

#[derive(Clone, Copy, Debug)]
struct AgreementRun {
    first_match_row: usize,
    queries: u32,
}

/// The store-and-compare loop-candidate detector.
pub struct LoopDetector {
    index: DescriptorIndex,
    keyframes: Vec<KeyframeRef>,
    params: PlaceRecognitionParams,
    run: Option<AgreementRun>,
    /// The reference world of every world's set, by world id, as the pose graph last reported
    /// it; a world not listed is alone.
    references: Vec<u32>,
    /// Time of the newest keyframe added live (prior-map keyframes have other flights' clocks).
    last_t_ns: Option<i64>,
}

impl LoopDetector {
    pub fn new(dim: usize, params: &PlaceRecognitionParams) -> LoopDetector {
        LoopDetector {
            index: DescriptorIndex::new(dim, params.index_mode, params.approx_shortlist as usize),
            keyframes: Vec::new(),
            params: params.clone(),
            run: None,
            references: Vec::new(),
            last_t_ns: None,
        }
    }

    /// Stores a keyframe of a map loaded at start-up: searchable like any other, never a query.
    pub fn add_prior(
        &mut self,
        keyframe: KeyframeRef,
        descriptor: &[f32],
    ) -> Result<(), PlaceError> {
        self.index.push(descriptor)?;
        self.keyframes.push(keyframe);
        Ok(())
    }

    /// Applies changed live parameters (threshold, window, agreement, relocalisation); the
    /// index mode stays.
    pub fn set_params(&mut self, params: &PlaceRecognitionParams) {
        self.params = params.clone();
    }

    /// Tells the detector which worlds the pose graph has joined: `references[w]` is the
    /// reference world of world `w`'s set.
    pub fn set_world_references(&mut self, references: impl IntoIterator<Item = u32>) {
        self.references.clear();
        self.references.extend(references);
    }

    fn reference(&self, world: u32) -> u32 {
        self.references
            .get(world as usize)
            .copied()
            .unwrap_or(world)
    }

    /// Whether `world` is alone in its set: no loop has joined it to another world.
    pub fn is_alone(&self, world: u32) -> bool {
        let r = self.reference(world);
        r == world
            && !self
                .references
                .iter()
                .enumerate()
                .any(|(w, &other)| other == r && w as u32 != world)
    }

    pub fn len(&self) -> usize {
        self.keyframes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// Heap bytes of the stored descriptors and keyframe records.
    pub fn memory_bytes(&self) -> usize {
        self.index.memory_bytes()
            + self.keyframes.capacity() * size_of::<KeyframeRef>()
            + self.references.capacity() * size_of::<u32>()
    }

    pub fn keyframe(&self, row: usize) -> Option<&KeyframeRef> {
        self.keyframes.get(row)
    }

    /// Whether stored row `row` is searchable by the loop-closure rule for `query`: keyframes
    /// of the same world more than `exclude_recent` keyframe ids older (ids count every
    /// keyframe, stored or not), and those of other worlds unless the query's world is alone
    /// and the relocalisation rule covers them.
    fn closure_searchable(&self, row: usize, query: &KeyframeRef, alone: bool) -> bool {
        let stored = &self.keyframes[row];
        if stored.world == query.world {
            query.id.saturating_sub(stored.id) > u64::from(self.params.exclude_recent)
        } else {
            !alone || self.params.reloc_candidates == 0
        }
    }

    /// The best stored keyframe for a new keyframe under the loop-closure rule's search,
    /// without storing it.
    pub fn best_match(
        &self,
        keyframe: &KeyframeRef,
        descriptor: &[f32],
    ) -> Result<Option<Hit>, PlaceError> {
        let alone = self.is_alone(keyframe.world);
        let hits = self.index.search(descriptor, 1, |row| {
            self.closure_searchable(row, keyframe, alone)
        })?;
        Ok(hits.first().copied())
    }

    /// Compares a new keyframe with the stored ones, stores it, and returns its loop candidates
    /// ([`LoopDetector::query`], then [`LoopDetector::insert`]).
    pub fn add(
        &mut self,
        keyframe: KeyframeRef,
        descriptor: &[f32],
    ) -> Result<Vec<LoopCandidate>, PlaceError> {
        let out = self.query(keyframe, descriptor)?;
        self.insert(keyframe, descriptor)?;
        Ok(out)
    }

    /// Compares a new keyframe with the stored ones and returns its loop candidates, without
    /// storing it (a keyframe the map does not admit is a query only):
    ///
    /// - loop closure: when the best score is at least `threshold` and this is the
    ///   `consistent_queries`-th consecutive such query whose match lies within
    ///   `consistency_window` stored keyframes of the first one's (while the agreement lasts,
    ///   every further agreeing query gives a candidate too);
    /// - relocalisation, while the query's world is alone: the best `reloc_candidates` keyframes
    ///   of other worlds that score at least `reloc_min_score`.
    pub fn query(
        &mut self,
        keyframe: KeyframeRef,
        descriptor: &[f32],
    ) -> Result<Vec<LoopCandidate>, PlaceError> {
        if let Some(previous_ns) = self.last_t_ns
            && keyframe.t_ns <= previous_ns
        {
            return Err(PlaceError::TimeOrder {
                id: keyframe.id,
                t_ns: keyframe.t_ns,
                previous_ns,
            });
        }
        let alone = self.is_alone(keyframe.world);
        let best = self.best_match(&keyframe, descriptor)?;
        let reloc = if alone && self.params.reloc_candidates > 0 {
            let world = self.reference(keyframe.world);
            self.index
                .search(descriptor, self.params.reloc_candidates as usize, |row| {
                    self.reference(self.keyframes[row].world) != world
                })?
        } else {
            Vec::new()
        };
        self.last_t_ns = Some(keyframe.t_ns);
        let mut out = Vec::new();
        if let Some(hit) = self.closure(best) {
            out.push(self.candidate(keyframe, hit, CandidateRule::LoopClosure));
        }
        let floor = self.params.reloc_min_score;
        for hit in reloc.into_iter().filter(|h| f64::from(h.score) >= floor) {
            out.push(self.candidate(keyframe, hit, CandidateRule::Relocalisation));
        }
        for c in &out {
            tracing::debug!(candidate = ?c, "loop candidate");
        }
        Ok(out)
    }

    /// Stores a live keyframe, searchable by the queries after it.
    pub fn insert(&mut self, keyframe: KeyframeRef, descriptor: &[f32]) -> Result<(), PlaceError> {
        self.index.push(descriptor)?;
        self.keyframes.push(keyframe);
        Ok(())
    }

    fn candidate(&self, query: KeyframeRef, hit: Hit, rule: CandidateRule) -> LoopCandidate {
        LoopCandidate {
            query,
            matched: self.keyframes[hit.row],
            score: hit.score,
            rule,
        }
    }

    /// The loop-closure rule's agreement run after this query's best hit; the hit when it makes
    /// a candidate.
    fn closure(&mut self, best: Option<Hit>) -> Option<Hit> {
        let Some(hit) = best.filter(|h| f64::from(h.score) >= self.params.threshold) else {
            self.run = None;
            return None;
        };
        let window = self.params.consistency_window as usize;
        let run = match self.run {
            Some(r) if r.first_match_row.abs_diff(hit.row) <= window => AgreementRun {
                queries: r.queries + 1,
                ..r
            },
            _ => AgreementRun {
                first_match_row: hit.row,
                queries: 1,
            },
        };
        self.run = Some(run);
        (run.queries >= self.params.consistent_queries).then_some(hit)
    }
}
