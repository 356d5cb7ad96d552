//! The fast CPU backend, for formations of every size: the small kernel's step
//! (`em_small`) laid out across `L` paths at a time (structure of arrays: [`LANES`] = 8
//! on portable code and AVX2, [`LANES_512`] = 16 in AVX-512's 512-bit registers), so that
//! every loop runs over lanes and the compiler vectorizes it; in `f32` (as the GPU) or
//! `f64`. A formation too large for the small GPU kernel runs the same step over its
//! edge list held at run time (each edge's increment added to both ends in edge order,
//! as for any graph that is not compiled in).
//!
//! The noise is the same Philox stream, lane by lane (`normal4_lanes` is `rng::normal4`
//! for `L` consecutive paths; its 32×32→64 multiplies are 64-bit products, which give the
//! same bits as the 16-bit halves the shader needs and which the compiler turns into
//! `vpmuludq`; on AVX-512 and AVX2 the generator is written in intrinsics,
//! `philox16_avx512` and `philox8_avx2`, each word in two registers of 64-bit lanes).
//! Each noise group's normals are drawn at the group's first step into a noise window
//! (with averaged noise the next group's too). The instruction set is chosen at run time
//! ([`Isa`]); Rust never fuses a multiply and an add on its own and every operation used
//! is correctly rounded, so a path's numbers are the same whatever the lane, lane count,
//! instruction set, batch, thread count or CPU.

// Indexed loops over lanes are what the vectorizer wants here.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

use super::em_common::{
    control_law_u_of_dot, edge_coefficient, heun_corrector, noise_amplitude_lambda, Real,
};
use super::em_small::shift_window;
use crate::kernel::shape::target_edge_padded;
use crate::kernel::{EmParams, PathStats, Progress, NEVER};
use crate::model::scheme::averaged_normal;
use crate::model::Scheme;
use crate::rng::{self, PHILOX_M0, PHILOX_M1, PHILOX_W0, PHILOX_W1, STREAM_NOISE};

use crate::scenario::Resolved;

/// Paths advanced together by the portable and AVX2 code (a 256-bit register of `f32`).
pub const LANES: usize = 8;
/// Paths advanced together by the AVX-512 code.
pub const LANES_512: usize = 16;

/// `mulhilo32` of one multiplier and `L` words, by 64-bit products (same bits).
#[inline(always)]
fn mulhilo_lanes<const L: usize>(m: u32, b: &[u32; L]) -> ([u32; L], [u32; L]) {
    let mut hi = [0u32; L];
    let mut lo = [0u32; L];
    for l in 0..L {
        let p = m as u64 * b[l] as u64;
        hi[l] = (p >> 32) as u32;
        lo[l] = p as u32;
    }
    (hi, lo)
}

/// `rng::philox4x32_10` for `L` counters that differ only in their first word.
#[inline(always)]
fn philox_lanes<const L: usize>(
    c0: [u32; L],
    c1: u32,
    c2: u32,
    c3: u32,
    key: [u32; 2],
) -> [[u32; L]; 4] {
    let mut c = [c0, [c1; L], [c2; L], [c3; L]];
    let mut k = key;
    for round in 0..10 {
        if round > 0 {
            k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
        }
        let (hi0, lo0) = mulhilo_lanes(PHILOX_M0, &c[0]);
        let (hi1, lo1) = mulhilo_lanes(PHILOX_M1, &c[2]);
        let mut n = [[0u32; L]; 4];
        for l in 0..L {
            n[0][l] = hi1[l] ^ c[1][l] ^ k[0];
            n[1][l] = lo1[l];
            n[2][l] = hi0[l] ^ c[3][l] ^ k[1];
            n[3][l] = lo0[l];
        }
        c = n;
    }
    c
}

/// [`philox_lanes`], by [`philox16_avx512`] where `L` = 16 and the CPU has AVX-512F, and
/// by [`philox8_avx2`] where `L` = 8, `SIMD` (the caller runs an instruction set with
/// vectors, not the portable code) and the CPU has AVX2 (same bits; the compiler's own
/// code for the 32×32→64 multiplies widens, multiplies and packs back each round).
#[inline(always)]
fn philox_any_lanes<const L: usize, const SIMD: bool>(
    c0: [u32; L],
    c1: u32,
    c2: u32,
    c3: u32,
    key: [u32; 2],
) -> [[u32; L]; 4] {
    #[cfg(target_arch = "x86_64")]
    {
        if L == LANES_512 && is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F was detected on this CPU just above.
            return as_lanes(&c0, |c| unsafe { philox16_avx512(c, c1, c2, c3, key) });
        }
        if SIMD && L == LANES && is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 was detected on this CPU just above.
            return as_lanes(&c0, |c| unsafe { philox8_avx2(c, c1, c2, c3, key) });
        }
    }
    philox_lanes(c0, c1, c2, c3, key)
}

/// A generator written for exactly `M` lanes, run on `L` (= `M`, which the caller has
/// checked) lanes: the counters copied in and the words out, copies the compiler removes.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn as_lanes<const L: usize, const M: usize>(
    c0: &[u32; L],
    generate: impl FnOnce(&[u32; M]) -> [[u32; M]; 4],
) -> [[u32; L]; 4] {
    let mut c = [0u32; M];
    c.copy_from_slice(c0);
    let w = generate(&c);
    let mut out = [[0u32; L]; 4];
    for (o, wq) in out.iter_mut().zip(&w) {
        o.copy_from_slice(wq);
    }
    out
}

/// [`philox16_avx512`] for 8 lanes in AVX2 registers: each word as two registers of four
/// 64-bit lanes (lanes 0–3 and 4–7), the same rounds, packed back once at the end.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn philox8_avx2(c0: &[u32; LANES], c1: u32, c2: u32, c3: u32, key: [u32; 2]) -> [[u32; LANES]; 4] {
    use std::arch::x86_64::*;
    let scalar = |m: u32, x: u32| {
        let p = m as u64 * x as u64;
        ((p >> 32) as u32, p as u32)
    };
    let set1 = |x: u32| _mm256_set1_epi32(x as i32);
    let (m0, m1) = (set1(PHILOX_M0), set1(PHILOX_M1));
    let mut k = key;
    let x0: __m256i = bytemuck::cast(*c0);
    let x = [
        _mm256_cvtepu32_epi64(_mm256_castsi256_si128(x0)),
        _mm256_cvtepu32_epi64(_mm256_extracti128_si256::<1>(x0)),
    ];
    // Rounds 0 and 1 as in `philox16_avx512`.
    let (h1, l1) = scalar(PHILOX_M1, c2);
    let r0_0 = h1 ^ c1 ^ k[0];
    let r0_2x = set1(c3 ^ k[1]);
    k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
    let (h0, l0) = scalar(PHILOX_M0, r0_0);
    let mut c = [[_mm256_setzero_si256(); 4]; 2];
    for (c, &x) in c.iter_mut().zip(&x) {
        let p0 = _mm256_mul_epu32(m0, x);
        let r0_2 = _mm256_xor_si256(_mm256_srli_epi64::<32>(p0), r0_2x);
        let p1 = _mm256_mul_epu32(m1, r0_2);
        *c = [
            _mm256_xor_si256(_mm256_srli_epi64::<32>(p1), set1(l1 ^ k[0])),
            p1,
            _mm256_xor_si256(set1(h0 ^ k[1]), p0),
            set1(l0),
        ];
    }
    for _ in 2..10 {
        k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
        let (k0, k1) = (set1(k[0]), set1(k[1]));
        for c in c.iter_mut() {
            let p0 = _mm256_mul_epu32(m0, c[0]);
            let p1 = _mm256_mul_epu32(m1, c[2]);
            *c = [
                _mm256_xor_si256(_mm256_xor_si256(_mm256_srli_epi64::<32>(p1), c[1]), k0),
                p1,
                _mm256_xor_si256(_mm256_xor_si256(_mm256_srli_epi64::<32>(p0), c[3]), k1),
                p0,
            ];
        }
    }
    // The low halves of the two registers back into 8 lanes, in order: the even 32-bit
    // elements of each register, then the two registers' 128-bit halves in order.
    let pick = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
    let mut out = [[0u32; LANES]; 4];
    for (o, q) in out.iter_mut().zip(0..4) {
        let a = _mm256_permutevar8x32_epi32(c[0][q], pick);
        let b = _mm256_permutevar8x32_epi32(c[1][q], pick);
        *o = bytemuck::cast(_mm256_permute2x128_si256::<0x20>(a, b));
    }
    out
}

/// `rng::philox4x32_10` for 16 counters that differ only in their first word, in
/// AVX-512 registers. Each word is kept as two registers of eight 64-bit lanes (lanes
/// 0–7 and 8–15, the word in each lane's low half), so that a 32×32→64 multiply is one
/// `vpmuludq` per register whose product is the next round's low word as it stands
/// (`vpmuludq` reads only the low halves, so what the high halves hold never matters)
/// and whose high word is one shift; the words are packed back into 16 lanes at the end.
/// Rounds 0 and 1 multiply one lane-uniform word, done once as a scalar.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn philox16_avx512(
    c0: &[u32; LANES_512],
    c1: u32,
    c2: u32,
    c3: u32,
    key: [u32; 2],
) -> [[u32; LANES_512]; 4] {
    use std::arch::x86_64::*;
    let scalar = |m: u32, x: u32| {
        let p = m as u64 * x as u64;
        ((p >> 32) as u32, p as u32)
    };
    let set1 = |x: u32| _mm512_set1_epi32(x as i32);
    let (m0, m1) = (set1(PHILOX_M0), set1(PHILOX_M1));
    let mut k = key;
    // Word 0 widened into its two halves.
    let x0: __m512i = bytemuck::cast(*c0);
    let x = [
        _mm512_cvtepu32_epi64(_mm512_castsi512_si256(x0)),
        _mm512_cvtepu32_epi64(_mm512_extracti64x4_epi64::<1>(x0)),
    ];
    // Round 0: words 1–3 are lane-uniform.
    let (h1, l1) = scalar(PHILOX_M1, c2);
    let r0_0 = h1 ^ c1 ^ k[0];
    let r0_2x = set1(c3 ^ k[1]);
    // Round 1: word 0 (r0_0) is lane-uniform.
    k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
    let (h0, l0) = scalar(PHILOX_M0, r0_0);
    let mut c = [[_mm512_setzero_si512(); 4]; 2];
    for (c, &x) in c.iter_mut().zip(&x) {
        let p0 = _mm512_mul_epu32(m0, x);
        let r0_2 = _mm512_xor_si512(_mm512_srli_epi64::<32>(p0), r0_2x);
        let p1 = _mm512_mul_epu32(m1, r0_2);
        *c = [
            _mm512_xor_si512(_mm512_srli_epi64::<32>(p1), set1(l1 ^ k[0])),
            p1,
            _mm512_xor_si512(set1(h0 ^ k[1]), p0),
            set1(l0),
        ];
    }
    for _ in 2..10 {
        k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
        // hi ^ word ^ key in one ternary-logic instruction (0x96: three-way xor).
        let (k0, k1) = (set1(k[0]), set1(k[1]));
        for c in c.iter_mut() {
            let p0 = _mm512_mul_epu32(m0, c[0]);
            let p1 = _mm512_mul_epu32(m1, c[2]);
            *c = [
                _mm512_ternarylogic_epi32::<0x96>(_mm512_srli_epi64::<32>(p1), c[1], k0),
                p1,
                _mm512_ternarylogic_epi32::<0x96>(_mm512_srli_epi64::<32>(p0), c[3], k1),
                p0,
            ];
        }
    }
    // The low halves of the two registers back into 16 lanes, in order.
    let pack = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let mut out = [[0u32; LANES_512]; 4];
    for (o, q) in out.iter_mut().zip(0..4) {
        *o = bytemuck::cast(_mm512_permutex2var_epi32(c[0][q], pack, c[1][q]));
    }
    out
}

/// `rng::box_muller` on lanes (its functions are branch-free, so this loop vectorizes).
#[inline(always)]
fn box_muller_lanes<const L: usize>(w0: &[u32; L], w1: &[u32; L]) -> ([f32; L], [f32; L]) {
    let mut z0 = [0f32; L];
    let mut z1 = [0f32; L];
    for l in 0..L {
        (z0[l], z1[l]) = crate::rng::box_muller(w0[l], w1[l]);
    }
    (z0, z1)
}

/// The Philox words of noise block `block` of group `group` for paths `path0 .. path0 + L`
/// (the words `rng::normal4` transforms): `[q][lane]`.
#[inline(always)]
fn block_words_lanes<const L: usize, const SIMD: bool>(
    key: [u32; 2],
    path0: u32,
    group: u32,
    block: u32,
) -> [[u32; L]; 4] {
    let mut c0 = [0u32; L];
    for (l, c) in c0.iter_mut().enumerate() {
        *c = path0.wrapping_add(l as u32);
    }
    philox_any_lanes::<L, SIMD>(c0, group, block, STREAM_NOISE, key)
}

/// `rng::normal4` for paths `path0 .. path0 + L`: `[q][lane]`.
#[inline(always)]
fn normal4_lanes<const L: usize, const SIMD: bool>(
    key: [u32; 2],
    path0: u32,
    group: u32,
    block: u32,
) -> [[f32; L]; 4] {
    let w = block_words_lanes::<L, SIMD>(key, path0, group, block);
    let (z0, z1) = box_muller_lanes(&w[0], &w[1]);
    let (z2, z3) = box_muller_lanes(&w[2], &w[3]);
    [z0, z1, z2, z3]
}

/// `rng::group_normals` for paths `path0 .. path0 + L`: noise group `group`'s normals in
/// consumption order, `out[k][lane]`.
#[inline(always)]
fn group_normals_lanes<const L: usize, const SIMD: bool>(
    key: [u32; 2],
    path0: u32,
    group: u32,
    out: &mut [[f32; L]],
) {
    if out.len() == 4 || L != LANES {
        // Block by block: with one block (the star) 1.2× faster than the split below on
        // AVX2; the 16-lane AVX-512 code keeps the form it was measured in.
        for (b, chunk) in out.chunks_exact_mut(4).enumerate() {
            chunk.copy_from_slice(&normal4_lanes::<L, SIMD>(key, path0, group, b as u32));
        }
        return;
    }
    // Every block's words first (kept in `out` as bits), then Box–Muller over all the
    // pairs: independent chains back to back, which the CPU overlaps (the circle's five
    // blocks in 8 lanes: measured 1.06× on AVX2, AMD EPYC Zen 3). `from_bits`/`to_bits`
    // carry every pattern through unchanged.
    for (b, chunk) in out.chunks_exact_mut(4).enumerate() {
        let w = block_words_lanes::<L, SIMD>(key, path0, group, b as u32);
        for (o, wq) in chunk.iter_mut().zip(&w) {
            *o = wq.map(f32::from_bits);
        }
    }
    for pair in out.chunks_exact_mut(2) {
        let (z0, z1) = box_muller_lanes(&pair[0].map(f32::to_bits), &pair[1].map(f32::to_bits));
        (pair[0], pair[1]) = (z0, z1);
    }
}

/// The formation constants, in the backend's precision.
#[derive(Clone, Debug)]
pub struct LaneShape<T> {
    dim: usize,
    n_coords: usize,
    edges: Vec<(usize, usize)>,
    target: Vec<T>,
    target_edge: Vec<[T; 3]>,
    n_eps: usize,
    eps: Vec<T>,
    dt: T,
    collision_threshold: T,
    preset: Option<Preset>,
    scheme: Scheme,
}

impl<T: Real> LaneShape<T> {
    /// The compiled-in graph this is, if any (same edges in the same order, in 2-D).
    fn preset(dim: usize, edges: &[(u32, u32)]) -> Option<Preset> {
        let same = |p: &[(usize, usize)]| {
            dim == 2
                && edges.len() == p.len()
                && edges.iter().zip(p).all(|(a, b)| (a.0 as usize, a.1 as usize) == *b)
        };
        if same(&PAPER_STAR) {
            Some(Preset::PaperStar)
        } else if same(&PAPER_CIRCLE) {
            Some(Preset::PaperCircle)
        } else {
            None
        }
    }

    fn dynamic(&self) -> Dynamic<'_> {
        Dynamic::new(self.dim, self.n_coords, &self.edges)
    }

    /// The constants of a resolved scenario.
    pub fn new(res: &Resolved) -> Self {
        let sys = &res.system;
        let dim = sys.dim();
        LaneShape {
            dim,
            n_coords: sys.n_coords(),
            edges: sys.graph.edges().iter().map(|&(i, j)| (i as usize, j as usize)).collect(),
            target: sys.targets.b.iter().map(|&v| T::from_f64(v)).collect(),
            target_edge: (0..sys.graph.n_edges())
                .map(|e| target_edge_padded(sys, e, T::from_f64))
                .collect(),
            n_eps: res.record.eps.len(),
            eps: res.record.eps.iter().map(|&e| T::below_threshold(e)).collect(),
            dt: T::from_f64(res.grid.dt),
            collision_threshold: T::from_f64(res.record.collision_threshold),
            preset: Self::preset(dim, sys.graph.edges()),
            scheme: res.scenario.scheme,
        }
    }
}

pub use topology::{Dynamic, Fixed, Topology};
use topology::{CIRCLE, STAR};

/// The graph as the kernel reads it, in a module of its own so that a topology is only
/// built through the constructors that check its edges (the kernel relies on them).
mod topology {
    /// Where the kernel reads the graph: sizes and edges known at run time ([`Dynamic`]), or
    /// fixed at compile time for the preset graphs ([`Fixed`]), so that every index is a
    /// constant and the configuration can live in registers. Both run the same code.
    ///
    /// # Safety
    /// Every edge (i, j) has both ends below `n_coords() / dim()`: the kernel reads and
    /// writes agents' rows of a configuration of `n_coords()` rows without bounds checks
    /// (one check per coordinate and end had cost 5% of a circle step). Both implementations
    /// check it when they are built.
    pub unsafe trait Topology: Copy {
        /// Space dimension n.
        fn dim(&self) -> usize;
        /// Rows of the configuration, N·n.
        fn n_coords(&self) -> usize;
        /// The edges (i, j).
        fn edges(&self) -> &[(usize, usize)];
    }

    /// A graph known at run time.
    #[derive(Clone, Copy, Debug)]
    pub struct Dynamic<'a> {
        dim: usize,
        n_coords: usize,
        edges: &'a [(usize, usize)],
    }

    impl<'a> Dynamic<'a> {
        /// # Panics
        /// If an edge has an end past the `n_coords / dim` agents (a
        /// [`Graph`](crate::model::graph::Graph)'s never has).
        pub(super) fn new(dim: usize, n_coords: usize, edges: &'a [(usize, usize)]) -> Self {
            let agents = n_coords / dim.max(1);
            assert!(
                edges.iter().all(|&(i, j)| i < agents && j < agents),
                "an edge's end past the {agents} agents"
            );
            Dynamic { dim, n_coords, edges }
        }
    }

    // SAFETY: `Dynamic::new`, its only constructor (the fields are private to this
    // module), checks every edge.
    unsafe impl Topology for Dynamic<'_> {
        #[inline(always)]
        fn dim(&self) -> usize {
            self.dim
        }
        #[inline(always)]
        fn n_coords(&self) -> usize {
            self.n_coords
        }
        #[inline(always)]
        fn edges(&self) -> &[(usize, usize)] {
            self.edges
        }
    }

    /// A graph fixed at compile time: `DIM`, `NC` = N·n (the size of the arrays it runs on)
    /// and its `E` edges as constants.
    #[derive(Clone, Copy, Debug)]
    pub struct Fixed<const DIM: usize, const NC: usize, const E: usize>(
        &'static [(usize, usize); E],
    );

    impl<const DIM: usize, const NC: usize, const E: usize> Fixed<DIM, NC, E> {
        /// # Panics
        /// If an edge has an end past the `NC / DIM` agents: at compile time, since each
        /// one is a constant ([`CIRCLE`], [`STAR`]).
        const fn new(edges: &'static [(usize, usize); E]) -> Self {
            let mut e = 0;
            while e < E {
                assert!(
                    edges[e].0 < NC / DIM && edges[e].1 < NC / DIM,
                    "an edge's end past the agents"
                );
                e += 1;
            }
            Fixed(edges)
        }
    }

    // SAFETY: `Fixed::new`, its only constructor (the field is private to this module),
    // checks every edge.
    unsafe impl<const DIM: usize, const NC: usize, const E: usize> Topology for Fixed<DIM, NC, E> {
        #[inline(always)]
        fn dim(&self) -> usize {
            DIM
        }
        #[inline(always)]
        fn n_coords(&self) -> usize {
            NC
        }
        #[inline(always)]
        fn edges(&self) -> &[(usize, usize)] {
            self.0
        }
    }

    /// The paper's circle compiled in (five agents in the plane).
    pub(super) const CIRCLE: Fixed<2, 10, 5> = Fixed::new(&super::PAPER_CIRCLE);
    /// The paper's star compiled in.
    pub(super) const STAR: Fixed<2, 10, 4> = Fixed::new(&super::PAPER_STAR);
}

/// The paper's star (eq. STAR), five agents in the plane.
const PAPER_STAR: [(usize, usize); 4] = [(0, 1), (0, 2), (0, 3), (0, 4)];
/// The paper's circle (eq. CIRC), five agents in the plane.
const PAPER_CIRCLE: [(usize, usize); 5] = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)];

/// The compiled-in graphs the kernel recognizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Preset {
    PaperStar,
    PaperCircle,
}

/// Per-lane bookkeeping, lane-major so that it vectorizes.
#[derive(Clone, Debug)]
struct LaneStats<T, const L: usize> {
    /// 1 where the path failed (a word per lane rather than a `bool`: bytes in memory
    /// cost a scalar unpacking into vector masks at every use on AVX2).
    failed: [u32; L],
    min_edge: [T; L],
    near_collision_steps: [u32; L],
    final_step: [u32; L],
    hit_step: [[u32; L]; 8],
}

/// `L` paths' state: coordinates `[coord][lane]` and the per-lane bookkeeping;
/// [`LaneGroup::stats`] turns it into the GPU's per-path statistics.
pub struct LaneGroup<T, const L: usize> {
    /// Configuration, `[coord][lane]`.
    pub a: Vec<[T; L]>,
    /// Lanes in use (the last group of a batch may be partial).
    pub active: usize,
    st: LaneStats<T, L>,
}

impl<T: Real, const L: usize> LaneGroup<T, L> {
    /// Loads up to `L` initial conditions (flat, `n_coords` each).
    pub fn new(sh: &LaneShape<T>, init: &[f64], active: usize) -> Self {
        let mut a = vec![[T::ZERO; L]; sh.n_coords];
        for l in 0..active {
            for c in 0..sh.n_coords {
                // Through f32 when the GPU would: the f32 backend starts where the GPU starts.
                a[c][l] = if std::mem::size_of::<T>() == 4 {
                    T::from_f32(init[l * sh.n_coords + c] as f32)
                } else {
                    T::from_f64(init[l * sh.n_coords + c])
                };
            }
        }
        let st = LaneStats {
            failed: [0; L],
            min_edge: [T::MAX; L],
            near_collision_steps: [0; L],
            final_step: [0; L],
            hit_step: [[NEVER; L]; 8],
        };
        LaneGroup { a, active, st }
    }

    /// Lane `l`'s statistics, as the GPU kernel keeps them.
    pub fn stats(&self, l: usize) -> PathStats {
        let mut st = PathStats::fresh();
        st.min_edge = self.st.min_edge[l].to_f64() as f32;
        st.failed = self.st.failed[l];
        st.near_collision_steps = self.st.near_collision_steps[l];
        st.final_step = self.st.final_step[l];
        for k in 0..8 {
            st.hit_step[k] = self.st.hit_step[k][l];
        }
        st
    }

    /// Φ per lane (eq. PSIEQ).
    pub fn lyapunov_phi(&self, sh: &LaneShape<T>) -> [T; L] {
        lyapunov_phi(sh, &self.a)
    }
}

impl<T: Real, const L: usize> LaneStats<T, L> {
    #[inline(always)]
    fn record_hits(&mut self, sh: &LaneShape<T>, phi: &[T; L], step: u32) {
        let failed = self.failed;
        for k in 0..sh.n_eps {
            let e = sh.eps[k];
            // Branch-free, so that the lanes stay in one vector: the first hit as a
            // minimum (an earlier hit is a smaller step, none is NEVER), since a select
            // of the stored value would become a masked store, slow on AVX2
            // (microcoded on AMD Zen 1–3).
            for l in 0..L {
                let hit = (phi[l] < e) & (failed[l] == 0);
                self.hit_step[k][l] = self.hit_step[k][l].min(if hit { step } else { NEVER });
            }
        }
    }
}

/// Φ per lane (eq. PSIEQ).
#[inline(always)]
fn lyapunov_phi<T: Real, const L: usize>(sh: &LaneShape<T>, a: &[[T; L]]) -> [T; L] {
    let mut phi = [T::ZERO; L];
    for (c, ac) in a.iter().enumerate() {
        for l in 0..L {
            let r = ac[l] - sh.target[c];
            phi[l] = phi[l] + r * r;
        }
    }
    phi
}

/// The shortest edge per lane.
#[inline(always)]
fn min_edge_length<T: Real, const L: usize, G: Topology>(g: &G, a: &[[T; L]]) -> [T; L] {
    let dim = g.dim();
    let mut m = [T::MAX; L];
    for &(i, j) in g.edges() {
        let mut len2 = [T::ZERO; L];
        for k in 0..dim {
            for l in 0..L {
                let d = a[j * dim + k][l] - a[i * dim + k][l];
                len2[l] = len2[l] + d * d;
            }
        }
        for l in 0..L {
            let len = len2[l].sqrt();
            if len < m[l] {
                m[l] = len;
            }
        }
    }
    m
}

/// Per-step scratch of the configuration's size: the increments, and for the trapezoidal
/// drift the drift part at the start and the predicted point; and the noise window: the
/// normals of the current noise group and, with averaged noise, of the next (E·G each).
struct Scratch<'s, T, const L: usize> {
    inc: &'s mut [[T; L]],
    drift: &'s mut [[T; L]],
    xbar: &'s mut [[T; L]],
    zw: &'s mut [[f32; L]],
}

/// Edge (i, j)'s vector d = a_j − a_i per lane, |d|² and <b_j − b_i, d> (`te`).
///
/// # Safety
/// `(i + 1)·dim` and `(j + 1)·dim` are at most `a.len()` (an edge of a [`Topology`]
/// whose rows `a` holds).
#[inline(always)]
unsafe fn edge_geometry<T: Real, const L: usize>(
    a: &[[T; L]],
    dim: usize,
    i: usize,
    j: usize,
    te: &[T; 3],
) -> ([[T; L]; 3], [T; L], [T; L]) {
    debug_assert!((i.max(j) + 1) * dim <= a.len());
    let mut d = [[T::ZERO; L]; 3];
    let mut len2 = [T::ZERO; L];
    let mut dot = [T::ZERO; L];
    // dim ≤ 3 always: the bound lets the compiler drop d[k]'s check.
    for k in 0..dim.min(3) {
        // SAFETY: rows i·dim + k and j·dim + k (k < dim) exist, by the caller's contract.
        let (ai, aj) = unsafe { (a.get_unchecked(i * dim + k), a.get_unchecked(j * dim + k)) };
        for l in 0..L {
            let dk = aj[l] - ai[l];
            d[k][l] = dk;
            len2[l] = len2[l] + dk * dk;
            // The first term as it is (0 + x would cost an add, since it turns −0 into
            // +0); the sign of a zero <e, d> never reaches u = <e, d>/|d|² − 1.
            dot[l] = if k == 0 { te[k] * dk } else { dot[l] + te[k] * dk };
        }
    }
    (d, len2, dot)
}

/// −coef·d to agent i and +coef·d to agent j, lane by lane (the twins' order).
///
/// # Safety
/// `(i + 1)·dim` and `(j + 1)·dim` are at most `out.len()` (an edge of a [`Topology`]
/// whose rows `out` holds).
#[inline(always)]
unsafe fn add_to_edge_ends<T: Real, const L: usize>(
    out: &mut [[T; L]],
    dim: usize,
    i: usize,
    j: usize,
    coef: &[T; L],
    d: &[[T; L]; 3],
) {
    debug_assert!((i.max(j) + 1) * dim <= out.len());
    // dim ≤ 3 always: as in `edge_geometry`.
    for k in 0..dim.min(3) {
        for l in 0..L {
            let v = coef[l] * d[k][l];
            // SAFETY: rows i·dim + k and j·dim + k (k < dim) exist, by the caller's contract.
            unsafe {
                let oi = out.get_unchecked_mut(i * dim + k);
                oi[l] = oi[l] - v;
                let oj = out.get_unchecked_mut(j * dim + k);
                oj[l] = oj[l] + v;
            }
        }
    }
}

/// Whether `rows` holds a configuration of `g` (its edges' rows then exist: see
/// [`Topology`]).
#[inline(always)]
fn holds_rows<G: Topology, T>(g: &G, rows: &[T]) -> bool {
    rows.len() >= g.n_coords()
}

/// Eq. (SGS): one step's increments of every lane into `sc.inc` (and with `TRAP` the
/// drift part into `sc.drift`), the step `gs` of its noise group; returns the shortest
/// edge before the step.
#[inline(always)]
fn em_step<T: Real, const L: usize, G: Topology, const AVG: bool, const TRAP: bool>(
    sh: &LaneShape<T>,
    g: &G,
    a: &[[T; L]],
    sc: &mut Scratch<'_, T, L>,
    gs: usize,
    sigma_sqrt_dt: T,
) -> [T; L] {
    let dim = g.dim();
    let edges = g.edges();
    let n = edges.len();
    for v in sc.inc.iter_mut() {
        *v = [T::ZERO; L];
    }
    if TRAP {
        for v in sc.drift.iter_mut() {
            *v = [T::ZERO; L];
        }
    }
    // Once a step, so that the edges' rows are read and written unchecked.
    assert!(
        holds_rows(g, a) && holds_rows(g, sc.inc) && (!TRAP || holds_rows(g, sc.drift)),
        "a configuration of the topology's rows"
    );
    let mut shortest = [T::MAX; L];
    for (e, &(i, j)) in edges.iter().enumerate() {
        let k = gs * n + e;
        // With averaged noise the mean of this step's and the next step's normal (in the
        // next group after the group's last step), formed where it is used.
        let xi = if AVG {
            let mut xi = [0f32; L];
            for l in 0..L {
                xi[l] = averaged_normal(sc.zw[k][l], sc.zw[k + n][l]);
            }
            xi
        } else {
            sc.zw[k]
        };
        // SAFETY: (i, j) is an edge of `g` and `a` holds its rows (asserted above).
        let (d, len2, dot) = unsafe { edge_geometry(a, dim, i, j, &sh.target_edge[e]) };
        let mut coef = [T::ZERO; L];
        let mut ud = [T::ZERO; L];
        for l in 0..L {
            let len = len2[l].sqrt();
            if len < shortest[l] {
                shortest[l] = len;
            }
            // The twin's eq. (DEFIU) and (LAMBDA), lane by lane.
            let u = control_law_u_of_dot(dot[l], len2[l]);
            coef[l] = edge_coefficient(
                u,
                noise_amplitude_lambda(sigma_sqrt_dt, len),
                sh.dt,
                T::from_f32(xi[l]),
            );
            ud[l] = u * sh.dt;
        }
        // SAFETY: as above, for the increments and the drift part.
        unsafe { add_to_edge_ends(sc.inc, dim, i, j, &coef, &d) };
        if TRAP {
            // SAFETY: as above.
            unsafe { add_to_edge_ends(sc.drift, dim, i, j, &ud, &d) };
        }
    }
    shortest
}

/// The drift part (u dt) d of every edge at `a`, summed into `out` (Heun's second drift
/// evaluation; the twin's `drift_edges`).
#[inline(always)]
fn drift_lanes<T: Real, const L: usize, G: Topology>(
    sh: &LaneShape<T>,
    g: &G,
    a: &[[T; L]],
    out: &mut [[T; L]],
) {
    let dim = g.dim();
    for v in out.iter_mut() {
        *v = [T::ZERO; L];
    }
    assert!(holds_rows(g, a) && holds_rows(g, out), "a configuration of the topology's rows");
    for (e, &(i, j)) in g.edges().iter().enumerate() {
        // SAFETY: (i, j) is an edge of `g`, and `a` and `out` hold its rows (asserted above).
        let (d, len2, dot) = unsafe { edge_geometry(a, dim, i, j, &sh.target_edge[e]) };
        let mut ud = [T::ZERO; L];
        for l in 0..L {
            ud[l] = control_law_u_of_dot(dot[l], len2[l]) * sh.dt;
        }
        // SAFETY: as above.
        unsafe { add_to_edge_ends(out, dim, i, j, &ud, &d) };
    }
}

/// Advances lanes `a` by `params.step_count` steps from `params.step_begin`, recording Φ
/// checkpoints into `phi_ck[lane · n_checkpoints + k]` (the active lanes' rows): the
/// small kernel's main loop, for the scheme `AVG` (averaged noise) × `TRAP` (trapezoidal
/// drift).
#[inline(always)]
fn em_lanes<
    T: Real,
    const L: usize,
    G: Topology,
    const AVG: bool,
    const TRAP: bool,
    const SIMD: bool,
>(
    sh: &LaneShape<T>,
    g: &G,
    params: &EmParams,
    sigma: &Sigma<'_, T>,
    a: &mut [[T; L]],
    sc: &mut Scratch<'_, T, L>,
    st: &mut LaneStats<T, L>,
    active: usize,
    phi_ck: &mut [f32],
) {
    let key = [params.seed_lo, params.seed_hi];
    let n_ck = params.n_checkpoints as usize;
    let path0 = params.path_offset;
    if params.step_begin == 0 {
        let phi0 = lyapunov_phi(sh, a);
        for l in 0..active {
            phi_ck[l * n_ck] = phi0[l].to_f64() as f32;
        }
        st.record_hits(sh, &phi0, 0);
    }
    // A chunk starts on a noise-group boundary: each group is drawn at its first step
    // (with averaged noise the next group too, carried over, so that every group is
    // drawn once, as Euler–Maruyama draws it).
    let steps_per_group = rng::noise_group_steps(g.edges().len());
    debug_assert_eq!(
        params.step_begin % steps_per_group,
        0,
        "a chunk must start on a noise-group boundary"
    );
    let ce = params.checkpoint_every;
    for s in 0..params.step_count {
        let step = params.step_begin + s;
        if step.is_multiple_of(steps_per_group) {
            let group = step / steps_per_group;
            let per_group = sc.zw.len() / 2;
            if AVG {
                if s == 0 {
                    group_normals_lanes::<L, SIMD>(key, path0, group, &mut sc.zw[per_group..]);
                }
                shift_window(sc.zw);
                group_normals_lanes::<L, SIMD>(key, path0, group + 1, &mut sc.zw[per_group..]);
            } else {
                group_normals_lanes::<L, SIMD>(key, path0, group, &mut sc.zw[..per_group]);
            }
        }
        let gs = (step % steps_per_group) as usize;
        let shortest = em_step::<T, L, G, AVG, TRAP>(sh, g, a, sc, gs, sigma.at(step));
        // A failed path stays where it failed. Selects rather than branches, so that the
        // lanes stay in one vector.
        let failed = st.failed;
        if TRAP {
            // The twin's predicted point x̄ = a + inc, then its corrector.
            for c in 0..a.len() {
                for l in 0..L {
                    sc.xbar[c][l] = a[c][l] + sc.inc[c][l];
                }
            }
            drift_lanes(sh, g, sc.xbar, sc.inc);
            for c in 0..a.len() {
                for l in 0..L {
                    let moved = heun_corrector(sc.xbar[c][l], sc.inc[c][l], sc.drift[c][l]);
                    a[c][l] = if failed[l] != 0 { a[c][l] } else { moved };
                }
            }
        } else {
            // A failed lane adds −0, which leaves every value as it is (−0 and NaN
            // included): the same bits as keeping it, without a select of the stored
            // value (which becomes a masked store, slow on AVX2).
            for (a, inc) in a.iter_mut().zip(sc.inc.iter()) {
                for l in 0..L {
                    // Loaded before the select, so that it stays a select.
                    let d = inc[l];
                    a[l] = a[l] + if failed[l] != 0 { T::NEG_ZERO } else { d };
                }
            }
        }
        let phi = lyapunov_phi(sh, a);
        for l in 0..L {
            let live = st.failed[l] == 0;
            // A minimum, not a select of the stored value (see above): a dead lane
            // offers MAX, a NaN shortest edge is ignored as `<` would ignore it.
            st.min_edge[l] = st.min_edge[l].min(if live { shortest[l] } else { T::MAX });
            st.near_collision_steps[l] += (live & (shortest[l] < sh.collision_threshold)) as u32;
            // final_step is `step` while the lane lives, so + 1 is step + 1 (an add,
            // not a select of the stored value; see above).
            debug_assert!(!live || st.final_step[l] == step);
            st.final_step[l] += live as u32;
            st.failed[l] |= !phi[l].is_finite() as u32;
        }
        st.record_hits(sh, &phi, step + 1);
        if (step + 1).is_multiple_of(ce) {
            let k = ((step + 1) / ce) as usize;
            for l in 0..active {
                if st.failed[l] == 0 {
                    phi_ck[l * n_ck + k] = phi[l].to_f64() as f32;
                }
            }
        }
    }
    let ends_run = params.step_begin + params.step_count == params.total_steps;
    if ends_run && !params.total_steps.is_multiple_of(ce) {
        // The last step's checkpoint where the spacing does not divide the steps (the
        // twins' `checkpoint_at`), after the loop so that the loop stays as it was (a
        // test in it cost 2–12%): Φ of the final state is the last step's, bit for bit.
        let phi = lyapunov_phi(sh, a);
        for l in 0..active {
            if st.failed[l] == 0 {
                phi_ck[l * n_ck + n_ck - 1] = phi[l].to_f64() as f32;
            }
        }
    }
    if ends_run {
        let m = min_edge_length(g, a);
        for l in 0..L {
            if st.failed[l] == 0 && m[l] < st.min_edge[l] {
                st.min_edge[l] = m[l];
            }
        }
    }
}

/// Instruction sets the lane kernel can run on; every one gives the same bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// Portable Rust (whatever the compiler vectorizes for the build target), 8 lanes.
    Scalar,
    /// AVX2 (x86-64), 8 lanes in 256-bit registers.
    Avx2,
    /// AVX-512 (F, VL, DQ, BW; x86-64), 16 lanes in 512-bit registers.
    Avx512,
}

impl Isa {
    /// Every instruction set, slowest first.
    pub const ALL: [Isa; 3] = [Isa::Scalar, Isa::Avx2, Isa::Avx512];

    /// The best instruction set this CPU offers.
    pub fn detect() -> Isa {
        Isa::ALL.into_iter().rev().find(|i| i.available()).unwrap_or(Isa::Scalar)
    }

    /// True when this CPU can run `self`.
    pub fn available(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512vl")
                    && is_x86_feature_detected!("avx512dq")
                    && is_x86_feature_detected!("avx512bw")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Its name, for reports.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Paths per lane group.
    pub fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => LANES_512,
            _ => LANES,
        }
    }
}

/// σ(t)·√dt of each step: a table of the run's steps (one lookup per step instead of an
/// `exp` through a function pointer), or the function itself for runs too long to tabulate.
pub enum Sigma<'a, T> {
    /// `table[step]`.
    Table(&'a [T]),
    /// The schedule, called per step.
    Fn(&'a (dyn Fn(u32) -> T + Sync)),
}

impl<T: Copy> Sigma<'_, T> {
    /// σ(t)·√dt at `step`.
    #[inline(always)]
    pub fn at(&self, step: u32) -> T {
        match self {
            Sigma::Table(t) => t[step as usize],
            Sigma::Fn(f) => f(step),
        }
    }
}

/// Steps per progress report at most (a multiple of [`rng::NOISE_GROUP_ALIGN`], so that
/// every chunk starts on a noise-group boundary).
pub const STEPS_PER_CHUNK: u32 = 2048;
const _: () = assert!(STEPS_PER_CHUNK.is_multiple_of(rng::NOISE_GROUP_ALIGN));

/// Edge-steps per chunk at most (2^18): a large formation's chunks are shorter than
/// [`STEPS_PER_CHUNK`], so that its progress and a stop request are seen every few
/// milliseconds (2048 steps of 8 lanes of a 100 000-agent star would take about 37 s at
/// the 880 path-steps/s measured on two AMD EPYC cores).
pub const CHUNK_EDGE_STEPS: u64 = 1 << 18;

/// Steps per chunk (per progress report) for a graph of `n_edges` edges:
/// [`STEPS_PER_CHUNK`], or as many whole multiples of [`rng::NOISE_GROUP_ALIGN`] as
/// [`CHUNK_EDGE_STEPS`] holds, at least one. Chunks never change a number.
pub fn steps_per_chunk(n_edges: usize) -> u32 {
    let fit = (CHUNK_EDGE_STEPS / n_edges.max(1) as u64).min(STEPS_PER_CHUNK as u64) as u32;
    (fit / rng::NOISE_GROUP_ALIGN * rng::NOISE_GROUP_ALIGN).max(rng::NOISE_GROUP_ALIGN)
}

/// The most normals of one noise group of a compiled-in graph (the circle's: 5 edges × 4 steps).
const FIXED_GROUP_NORMALS: usize = {
    let (star, circle) = (
        4 * rng::noise_group_blocks(PAPER_STAR.len()),
        4 * rng::noise_group_blocks(PAPER_CIRCLE.len()),
    );
    if star > circle {
        star as usize
    } else {
        circle as usize
    }
};

/// What every lane group of a batch runs with: the constants, the run's parameters, σ√dt
/// per step, and the progress callback.
pub struct GroupRun<'a, T> {
    /// The formation constants.
    pub sh: &'a LaneShape<T>,
    /// The run's parameter block (the per-dispatch fields are set per chunk).
    pub base: &'a EmParams,
    /// σ(t)·√dt at each step.
    pub sigma: Sigma<'a, T>,
    /// Gets path-steps done; false stops the run.
    pub progress: &'a Progress<'a>,
    /// Steps per chunk: a multiple of [`rng::NOISE_GROUP_ALIGN`] (default for a graph:
    /// [`steps_per_chunk`]).
    pub chunk: u32,
}

/// Advances a lane group (first path `path0`) through every step of the run, in chunks
/// of `run.chunk` steps, compiled for `isa` where the CPU has it (else the portable
/// code, same bits), its active lanes' Φ checkpoints into `ph` (lane after lane,
/// `n_checkpoints` each); false when `progress` asked to stop.
pub fn advance_group<T: Real, const L: usize>(
    isa: Isa,
    run: &GroupRun<'_, T>,
    g: &mut LaneGroup<T, L>,
    ph: &mut [f32],
    path0: u32,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if isa == Isa::Avx512 && Isa::Avx512.available() {
            // SAFETY: the AVX-512 features were detected on this CPU just above.
            return unsafe { advance_group_avx512(run, g, ph, path0) };
        }
        if isa != Isa::Scalar && Isa::Avx2.available() {
            // SAFETY: AVX2 was detected on this CPU just above.
            return unsafe { advance_group_avx2(run, g, ph, path0) };
        }
    }
    let _ = isa;
    advance_group_on::<T, L, false>(run, g, ph, path0)
}

/// [`advance_group_on`] compiled with the target features `$features` (the caller
/// checks them at run time).
macro_rules! advance_group_with {
    ($name:ident, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        fn $name<T: Real, const L: usize>(
            run: &GroupRun<'_, T>,
            g: &mut LaneGroup<T, L>,
            ph: &mut [f32],
            path0: u32,
        ) -> bool {
            advance_group_on::<T, L, true>(run, g, ph, path0)
        }
    };
}
advance_group_with!(advance_group_avx2, "avx2");
advance_group_with!(advance_group_avx512, "avx512f,avx512vl,avx512dq,avx512bw");

#[inline(always)]
fn advance_group_on<T: Real, const L: usize, const SIMD: bool>(
    run: &GroupRun<'_, T>,
    g: &mut LaneGroup<T, L>,
    ph: &mut [f32],
    path0: u32,
) -> bool {
    match run.sh.preset {
        Some(Preset::PaperStar) => advance_fixed::<T, L, 10, 4, SIMD>(STAR, run, g, ph, path0),
        Some(Preset::PaperCircle) => advance_fixed::<T, L, 10, 5, SIMD>(CIRCLE, run, g, ph, path0),
        None => {
            let nc = run.sh.n_coords;
            let per_group = 4 * rng::noise_group_blocks(run.sh.edges.len()) as usize;
            let (mut inc, mut drift, mut xbar) =
                (vec![[T::ZERO; L]; nc], vec![[T::ZERO; L]; nc], vec![[T::ZERO; L]; nc]);
            let mut zw = vec![[0f32; L]; 2 * per_group];
            let mut sc = Scratch { inc: &mut inc, drift: &mut drift, xbar: &mut xbar, zw: &mut zw };
            let (a, st, active) = (&mut g.a, &mut g.st, g.active);
            advance_chunks::<T, L, _, SIMD>(
                &run.sh.dynamic(),
                run,
                a,
                &mut sc,
                st,
                active,
                ph,
                path0,
            )
        }
    }
}

/// A compiled-in graph: the configuration and its increments in arrays of constant size
/// (registers, where they fit), the same kernel code as any other graph.
#[inline(always)]
fn advance_fixed<T: Real, const L: usize, const NC: usize, const E: usize, const SIMD: bool>(
    topo: Fixed<2, NC, E>,
    run: &GroupRun<'_, T>,
    g: &mut LaneGroup<T, L>,
    ph: &mut [f32],
    path0: u32,
) -> bool {
    let mut a = [[T::ZERO; L]; NC];
    a.copy_from_slice(&g.a);
    let (mut inc, mut drift, mut xbar) =
        ([[T::ZERO; L]; NC], [[T::ZERO; L]; NC], [[T::ZERO; L]; NC]);
    let per_group = 4 * rng::noise_group_blocks(E) as usize;
    let mut zw = [[0f32; L]; 2 * FIXED_GROUP_NORMALS];
    let mut sc =
        Scratch { inc: &mut inc, drift: &mut drift, xbar: &mut xbar, zw: &mut zw[..2 * per_group] };
    let ok = advance_chunks::<T, L, _, SIMD>(
        &topo, run, &mut a, &mut sc, &mut g.st, g.active, ph, path0,
    );
    g.a.copy_from_slice(&a);
    ok
}

/// Every step of the run in chunks of `run.chunk` steps, reporting progress after each.
#[inline(always)]
fn advance_chunks<T: Real, const L: usize, G: Topology, const SIMD: bool>(
    topo: &G,
    run: &GroupRun<'_, T>,
    a: &mut [[T; L]],
    sc: &mut Scratch<'_, T, L>,
    st: &mut LaneStats<T, L>,
    active: usize,
    ph: &mut [f32],
    path0: u32,
) -> bool {
    let total = run.base.total_steps;
    let mut step = 0;
    while step < total {
        let c = run.chunk.min(total - step);
        let params = EmParams { path_offset: path0, step_begin: step, step_count: c, ..*run.base };
        match run.sh.scheme {
            Scheme::Em => em_lanes::<T, L, G, false, false, SIMD>(
                run.sh, topo, &params, &run.sigma, a, sc, st, active, ph,
            ),
            Scheme::Lm => em_lanes::<T, L, G, true, false, SIMD>(
                run.sh, topo, &params, &run.sigma, a, sc, st, active, ph,
            ),
            Scheme::Heun => em_lanes::<T, L, G, false, true, SIMD>(
                run.sh, topo, &params, &run.sigma, a, sc, st, active, ph,
            ),
            Scheme::LmHeun => em_lanes::<T, L, G, true, true, SIMD>(
                run.sh, topo, &params, &run.sigma, a, sc, st, active, ph,
            ),
        }
        step += c;
        if !(run.progress)(c as u64 * active as u64) {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lanes' thresholds are the base parameters' (the GPU's and the scalar twin's):
    /// Φ < ε as the `f64` comparison of Φ decides it, in `f32` also where ε's nearest
    /// `f32` lies below it.
    #[test]
    fn the_lane_thresholds_decide_phi_below_eps_as_f64_does() {
        let eps = vec![1.0f64.next_up(), 0.5];
        let res = crate::scenario::Scenario { eps: eps.clone(), t_end: 1.0, ..Default::default() }
            .resolve()
            .unwrap();
        let params = crate::kernel::base_params(&res).eps[0];
        assert_eq!(LaneShape::<f32>::new(&res).eps, params[..2]);
        assert!(LaneShape::<f32>::new(&res).eps[0] > 1.0);
        assert_eq!(LaneShape::<f64>::new(&res).eps, eps);
    }

    /// The kernel reads a topology's rows unchecked, so a run-time graph with an edge past
    /// its agents is refused when the topology is built.
    #[test]
    #[should_panic(expected = "an edge's end past the 3 agents")]
    fn a_run_time_topology_refuses_an_edge_past_its_agents() {
        let edges = [(0, 1), (1, 3)];
        let _ = Dynamic::new(2, 6, &edges);
    }

    #[test]
    fn a_run_time_topology_takes_edges_within_its_agents() {
        let edges = [(0, 1), (1, 2)];
        let t = Dynamic::new(2, 6, &edges);
        assert_eq!((t.dim(), t.n_coords(), t.edges()), (2, 6, &edges[..]));
    }

    /// The 8-lane generator (AVX2 intrinsics where the CPU has AVX2, with `SIMD`; the
    /// portable code without) gives the scalar stream's bits.
    #[test]
    fn eight_lane_normals_equal_the_scalar_stream() {
        for (seed, path0, step, block) in
            [(7u64, 0u32, 0u32, 0u32), (2016, 999, 78, 2), (u64::MAX, u32::MAX - 5, 9, 4)]
        {
            let (simd, portable) = (
                normal4_lanes::<LANES, true>(rng::seed_key(seed), path0, step, block),
                normal4_lanes::<LANES, false>(rng::seed_key(seed), path0, step, block),
            );
            for l in 0..LANES {
                let want = rng::normal4(
                    seed,
                    path0.wrapping_add(l as u32),
                    step,
                    block,
                    rng::STREAM_NOISE,
                );
                for q in 0..4 {
                    assert_eq!(simd[q][l].to_bits(), want[q].to_bits(), "SIMD lane {l} normal {q}");
                    assert_eq!(
                        portable[q][l].to_bits(),
                        want[q].to_bits(),
                        "portable lane {l} normal {q}"
                    );
                }
            }
        }
    }

    #[test]
    fn lane_normals_equal_the_scalar_stream() {
        for (seed, path0, step, block) in
            [(1u64, 0u32, 0u32, 0u32), (2016, 1000, 77, 3), (u64::MAX, u32::MAX - 3, 5, 1)]
        {
            let z = normal4_lanes::<LANES_512, true>(rng::seed_key(seed), path0, step, block);
            for l in 0..LANES_512 {
                let want = rng::normal4(
                    seed,
                    path0.wrapping_add(l as u32),
                    step,
                    block,
                    rng::STREAM_NOISE,
                );
                for q in 0..4 {
                    assert_eq!(z[q][l].to_bits(), want[q].to_bits(), "lane {l} normal {q}");
                }
            }
        }
    }
}
