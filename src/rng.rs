//! The one noise stream: Philox4x32-10 and the normals drawn from it.
//!
//! `shaders/philox.wgsl` mirrors this file function for function; keep the two in step.
//!
//! # Generator
//! Philox4x32-10 (Salmon, Moraes, Dror, Shaw, "Parallel random numbers: as easy as
//! 1, 2, 3", SC'11; the Random123 reference): a 128-bit counter and a 64-bit key give
//! four 32-bit words through ten rounds. It is counter based, so every number below is a
//! pure function of its coordinates and never of the order in which it was drawn.
//!
//! # Layout (a public contract)
//! * key = `[seed & 0xffff_ffff, seed >> 32]` (the seed's two 32-bit halves);
//! * counter = `[path, step, block, stream]`.
//!
//! | stream | what | step | block |
//! |---|---|---|---|
//! | [`STREAM_NOISE`] = 0 | the per-edge Wiener increments of a group of steps | group index | block within the group |
//! | [`STREAM_INIT`] = 1 | path `path`'s random initial condition | block (high word) | block (low word) |
//! | [`STREAM_TARGETS`] = 2 | random targets (shared by all paths; path = 0) | block (high word) | block (low word) |
//! | [`STREAM_GRAPH`] = 3 | random tree graphs (path = 0) | block (high word) | block (low word) |
//!
//! For the noise, one counter gives four words `w0..w3` and Box–Muller turns them into
//! four normals (`(w0, w1)` the first two, `(w2, w3)` the last two). A graph with E
//! edges consumes them contiguously, in groups of G = 4 / gcd(E, 4) steps
//! ([`noise_group_steps`]) that use exactly B = E·G/4 whole blocks: the normal of edge
//! `e` at step `s` is number `k = (s mod G)·E + e` of group `s / G`, i.e. normal `k mod 4`
//! of block `k / 4` (counter `[path, s / G, k / 4, 0]`). No word is drawn and thrown
//! away; when 4 divides E (G = 1) this is counter `[path, s, e / 4, 0]`, the layout of
//! stream versions 1 and 2. Kernels that draw a whole group at once must start their
//! dispatches on group boundaries (a multiple of [`NOISE_GROUP_ALIGN`] steps).
//! The host-side streams 1–3 are read as a [`PhiloxRng`] (words in counter order, blocks
//! 0, 1, 2, …) through `rand`'s distributions: `rand_distr::StandardNormal` for Gaussian
//! initial conditions and random targets (coordinate `agent · dim + axis` in order),
//! `rand::distr::Uniform` for box initial conditions and the parents of a random tree.
//! [`STREAM_VERSION`] names this layout.
//!
//! Results therefore never depend on batch size, thread count, backend or sharding:
//! path `p`, step `s`, edge `e` of a graph with E edges always sees the same standard
//! normal.
//!
//! # Arithmetic
//! Uniforms and normals are computed in `f32` with only additions, multiplications,
//! one `sqrt` and bit manipulation (the logarithm and the sine/cosine are the Cephes
//! single-precision polynomials, written out here and in WGSL), so the GPU computes the
//! same numbers. The raw words are bit-identical on every backend; the normals agree to
//! a few ulp (WGSL does not require `sqrt` to be correctly rounded and lets drivers fuse
//! a multiply and an add).

/// Philox4x32 round multiplier for counter word 0.
pub const PHILOX_M0: u32 = 0xD251_1F53;
/// Philox4x32 round multiplier for counter word 2.
pub const PHILOX_M1: u32 = 0xCD9E_8D57;
/// Weyl key increment for key word 0 (golden ratio).
pub const PHILOX_W0: u32 = 0x9E37_79B9;
/// Weyl key increment for key word 1 (sqrt(3) − 1).
pub const PHILOX_W1: u32 = 0xBB67_AE85;

/// Stream of the per-edge Wiener increments.
pub const STREAM_NOISE: u32 = 0;
/// Stream of the random initial conditions, one per path.
pub const STREAM_INIT: u32 = 1;
/// Stream of random target formations.
pub const STREAM_TARGETS: u32 = 2;
/// Stream of random graphs.
pub const STREAM_GRAPH: u32 = 3;

/// High and low 32 bits of the 64-bit product `a·b`, built from 16-bit halves exactly as
/// WGSL must (it has no 32×32→64 multiply; Hacker's Delight, `mulhu`). No partial sum
/// overflows 32 bits, and the low word is put together from the same partial products.
/// Returns `(hi, lo)`.
#[inline]
pub fn mulhilo32(a: u32, b: u32) -> (u32, u32) {
    let a_lo = a & 0xffff;
    let a_hi = a >> 16;
    let b_lo = b & 0xffff;
    let b_hi = b >> 16;
    let ll = a_lo * b_lo;
    let t = a_hi * b_lo + (ll >> 16);
    let w1 = a_lo * b_hi + (t & 0xffff);
    let hi = a_hi * b_hi + (t >> 16) + (w1 >> 16);
    let lo = (w1 << 16) | (ll & 0xffff);
    (hi, lo)
}

/// One Philox4x32 round: two multiplications, then the words are mixed with the key.
#[inline]
pub fn philox_round(ctr: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let (hi0, lo0) = mulhilo32(PHILOX_M0, ctr[0]);
    let (hi1, lo1) = mulhilo32(PHILOX_M1, ctr[2]);
    [hi1 ^ ctr[1] ^ key[0], lo1, hi0 ^ ctr[3] ^ key[1], lo0]
}

/// Philox4x32-10: ten rounds, the key bumped by the Weyl constants between rounds.
#[inline]
pub fn philox4x32_10(ctr: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = ctr;
    let mut k = key;
    for round in 0..10 {
        if round > 0 {
            k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
        }
        c = philox_round(c, k);
    }
    c
}

/// The Philox key of a 64-bit seed: its low and high 32-bit halves.
#[inline]
pub fn seed_key(seed: u64) -> [u32; 2] {
    [seed as u32, (seed >> 32) as u32]
}

/// A uniform in the open interval (0, 1): the top 23 bits k, (k + ½)·2^-23. Built as
/// the float 1 + k·2^-23 (k as its mantissa) minus 1 − 2^-24: the difference
/// (2k + 1)·2^-24 has at most 24 significant bits, so the subtraction is exact; the
/// result lies in [2^-24, 1 − 2^-24], so `ln` never sees zero.
#[inline]
pub fn uniform_open01(word: u32) -> f32 {
    f32::from_bits((word >> 9) | 0x3f80_0000) - ONE_MINUS_HALF_ULP
}

/// 1 − 2^-24, the largest `f32` below one.
const ONE_MINUS_HALF_ULP: f32 = f32::from_bits(0x3f7f_ffff);

/// Natural logarithm of a positive, normal `f32` (Cephes `logf`): split off the binary
/// exponent, then a degree-9 polynomial on [√½ − 1, √2 − 1].
#[inline]
#[allow(clippy::excessive_precision)]
pub fn ln_f32(x: f32) -> f32 {
    let bits = x.to_bits();
    // Exponent such that the mantissa m lies in [0.5, 1).
    let mut e = ((bits >> 23) & 0xff) as i32 - 126;
    let mut m = f32::from_bits((bits & 0x807f_ffff) | 0x3f00_0000);
    if m < core::f32::consts::FRAC_1_SQRT_2 {
        e -= 1;
        m = m + m - 1.0;
    } else {
        m -= 1.0;
    }
    let z = m * m;
    let mut y = 7.037_683_629_2e-2_f32;
    y = y * m - 1.151_461_031_0e-1;
    y = y * m + 1.167_699_874_0e-1;
    y = y * m - 1.242_014_084_6e-1;
    y = y * m + 1.424_932_278_7e-1;
    y = y * m - 1.666_805_766_5e-1;
    y = y * m + 2.000_071_476_5e-1;
    y = y * m - 2.499_999_399_3e-1;
    y = y * m + 3.333_333_117_4e-1;
    y = y * m * z;
    let fe = e as f32;
    y += -2.121_944_40e-4 * fe;
    y += -0.5 * z;
    let mut r = m + y;
    r += 0.693_359_375 * fe;
    r
}

/// Sine and cosine of `2π·v` for `v` in [0, 1] (Cephes `sinf`/`cosf` polynomials on
/// [−π/4, π/4] after an exact reduction to the nearest quarter turn). Returns `(sin, cos)`.
#[inline]
#[allow(clippy::excessive_precision)]
pub fn sincos_2pi(v: f32) -> (f32, f32) {
    // The nearest quarter turn q = round(4v) in {0, …, 4} (ties to even, as WGSL's
    // round() does), as a float and as an integer read off the same sum's bits (its low
    // mantissa bits around 1.5·2^23): no float-to-int conversion. r = v − q/4 is exact
    // in f32 (Sterbenz: q/4 and v are within a factor of two, or q = 0).
    let q_magic = v * 4.0 + ROUND_MAGIC;
    let q = q_magic - ROUND_MAGIC;
    let r = v - q * 0.25;
    let x = r * core::f32::consts::TAU;
    let z = x * x;
    let mut s = -1.951_529_589_1e-4_f32;
    s = s * z + 8.332_160_873_6e-3;
    s = s * z - 1.666_665_461_1e-1;
    s = s * z * x + x;
    let mut c = 2.443_315_711_809_948e-5_f32;
    c = c * z - 1.388_731_625_493_765e-3;
    c = c * z + 4.166_664_568_298_827e-2;
    c = c * z * z - 0.5 * z + 1.0;
    // Rotate by q quarter turns (q mod 4 is all that counts) without branches (so that loops over
    // many normals vectorize): q odd swaps sin and cos; q = 0: (s, c), 1: (c, −s),
    // 2: (−s, −c), 3: (−c, s).
    let qi = q_magic.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    let swap = qi & 1 == 1;
    let (bs, bc) = if swap { (c, s) } else { (s, c) };
    let sin = f32::from_bits(bs.to_bits() ^ (((qi >> 1) & 1) << 31));
    let cos = f32::from_bits(bc.to_bits() ^ (((qi.wrapping_add(1) >> 1) & 1) << 31));
    (sin, cos)
}

/// 1.5·2^23: adding it rounds an `f32` below 2^22 in magnitude to an integer (ties to even).
const ROUND_MAGIC: f32 = 12_582_912.0;

/// Box–Muller: two words give two independent standard normals, both used.
#[inline]
pub fn box_muller(w0: u32, w1: u32) -> (f32, f32) {
    let u1 = uniform_open01(w0);
    let u2 = uniform_open01(w1);
    let r = (-2.0 * ln_f32(u1)).sqrt();
    let (s, c) = sincos_2pi(u2);
    (r * c, r * s)
}

/// Four standard normals from one Philox block: indices `4·block .. 4·block + 3`.
#[inline]
pub fn normal4(seed: u64, path: u32, step: u32, block: u32, stream: u32) -> [f32; 4] {
    let w = philox4x32_10([path, step, block, stream], seed_key(seed));
    let (z0, z1) = box_muller(w[0], w[1]);
    let (z2, z3) = box_muller(w[2], w[3]);
    [z0, z1, z2, z3]
}

/// Four uniforms in (0, 1) from one Philox block: indices `4·block .. 4·block + 3`.
#[inline]
pub fn uniform4(seed: u64, path: u32, step: u32, block: u32, stream: u32) -> [f32; 4] {
    let w = philox4x32_10([path, step, block, stream], seed_key(seed));
    w.map(uniform_open01)
}

/// Steps per noise group of a graph with `n_edges` edges: G = 4 / gcd(E, 4), the fewest
/// steps whose normals fill whole Philox blocks (1, 2 or 4).
#[inline]
pub const fn noise_group_steps(n_edges: usize) -> u32 {
    match n_edges % 4 {
        0 => 1,
        2 => 2,
        _ => 4,
    }
}

/// Philox blocks per noise group: B = E·G/4.
#[inline]
pub const fn noise_group_blocks(n_edges: usize) -> u32 {
    (n_edges as u32 * noise_group_steps(n_edges)) / 4
}

/// Every dispatch or chunk of steps starts at a multiple of this (the largest
/// [`noise_group_steps`]), so that it starts on a group boundary for every graph.
pub const NOISE_GROUP_ALIGN: u32 = 4;

/// Fills `out` (E·G normals, whole blocks) with the normals of noise group `group` of
/// path `path`, in consumption order.
pub fn group_normals(seed: u64, path: u32, group: u32, out: &mut [f32]) {
    for (block, chunk) in out.chunks_mut(4).enumerate() {
        let z = normal4(seed, path, group, block as u32, STREAM_NOISE);
        chunk.copy_from_slice(&z[..chunk.len()]);
    }
}

/// The standard normal ξ of edge `edge` at Euler–Maruyama step `step` of path `path`, for
/// a graph of `n_edges` edges.
#[inline]
pub fn edge_normal(seed: u64, path: u32, step: u32, edge: u32, n_edges: usize) -> f32 {
    let g = noise_group_steps(n_edges);
    let k = (step % g) * n_edges as u32 + edge;
    normal4(seed, path, step / g, k / 4, STREAM_NOISE)[(k % 4) as usize]
}

/// Fills `out[e]` with the normals of edges `0..out.len()` (the graph's E edges) at one
/// step of one path, computing each Philox block it touches once.
pub fn edge_normals(seed: u64, path: u32, step: u32, out: &mut [f32]) {
    let n = out.len();
    if n == 0 {
        return;
    }
    let g = noise_group_steps(n);
    let k0 = (step % g) as usize * n;
    for block in k0 / 4..=(k0 + n - 1) / 4 {
        let z = normal4(seed, path, step / g, block as u32, STREAM_NOISE);
        for (q, &zq) in z.iter().enumerate() {
            let k = 4 * block + q;
            if (k0..k0 + n).contains(&k) {
                out[k - k0] = zq;
            }
        }
    }
}

/// Fills `out` with normals of a given stream (indices `0..out.len()`), e.g. a path's
/// initial-condition perturbation.
pub fn stream_normals(seed: u64, path: u32, stream: u32, out: &mut [f32]) {
    for (block, chunk) in out.chunks_mut(4).enumerate() {
        let z = normal4(seed, path, 0, block as u32, stream);
        chunk.copy_from_slice(&z[..chunk.len()]);
    }
}

/// Fills `out` with uniforms in (0, 1) of a given stream (indices `0..out.len()`).
pub fn stream_uniforms(seed: u64, path: u32, stream: u32, out: &mut [f32]) {
    for (block, chunk) in out.chunks_mut(4).enumerate() {
        let u = uniform4(seed, path, 0, block as u32, stream);
        chunk.copy_from_slice(&u[..chunk.len()]);
    }
}

/// The version of the stream layout, recorded in `summary.json` and `shard.json` so
/// that results of different layouts are never mixed silently. 1: the first release
/// (initial conditions, random targets and trees from `f32` Box–Muller/uniform words);
/// 2: those host-side draws through [`PhiloxRng`] and `rand_distr` (the per-step edge
/// noise is unchanged); 3: the edge noise consumed contiguously in groups of steps
/// ([`noise_group_steps`]; unchanged for graphs whose edge count 4 divides).
pub const STREAM_VERSION: u32 = 3;

/// The stream version of files that do not record one (serde's default).
pub fn stream_version_1() -> u32 {
    1
}

/// A Philox4x32-10 stream as a [`rand_core::RngCore`], for the host-side draws
/// (initial conditions, random targets, random trees): keyed by the seed, its counter
/// `[path, block_hi, block_lo, stream]` runs through the blocks of one (path, stream),
/// four words each, in order. A pure function of (seed, path, stream) like every other
/// number here: path p's initial condition never depends on the batch it runs in.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PhiloxRng {
    key: [u32; 2],
    path: u32,
    stream: u32,
    block: u64,
    words: [u32; 4],
    used: usize,
}

impl PhiloxRng {
    /// The stream `stream` of path `path` under `seed`.
    pub fn new(seed: u64, path: u32, stream: u32) -> Self {
        PhiloxRng { key: seed_key(seed), path, stream, block: 0, words: [0; 4], used: 4 }
    }

    fn refill(&mut self) {
        let ctr = [self.path, (self.block >> 32) as u32, self.block as u32, self.stream];
        self.words = philox4x32_10(ctr, self.key);
        self.block = self.block.wrapping_add(1);
        self.used = 0;
    }
}

impl rand_core::RngCore for PhiloxRng {
    fn next_u32(&mut self) -> u32 {
        if self.used == 4 {
            self.refill();
        }
        self.used += 1;
        self.words[self.used - 1]
    }

    fn next_u64(&mut self) -> u64 {
        let lo = self.next_u32() as u64;
        (self.next_u32() as u64) << 32 | lo
    }

    fn fill_bytes(&mut self, dst: &mut [u8]) {
        for chunk in dst.chunks_mut(4) {
            let w = self.next_u32().to_le_bytes();
            chunk.copy_from_slice(&w[..chunk.len()]);
        }
    }
}

impl rand_core::SeedableRng for PhiloxRng {
    /// 16 little-endian bytes: the seed (8), the path (4), the stream (4).
    type Seed = [u8; 16];

    fn from_seed(s: Self::Seed) -> Self {
        let word = |k: usize| u32::from_le_bytes([s[k], s[k + 1], s[k + 2], s[k + 3]]);
        PhiloxRng::new(word(0) as u64 | (word(4) as u64) << 32, word(8), word(12))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mulhilo_matches_u64_product() {
        let cases = [
            (0u32, 0u32),
            (u32::MAX, u32::MAX),
            (PHILOX_M0, 0x1234_5678),
            (PHILOX_M1, 0xffff_0001),
            (0x8000_0000, 2),
            (0xdead_beef, 0xcafe_babe),
        ];
        for (a, b) in cases {
            let p = a as u64 * b as u64;
            assert_eq!(mulhilo32(a, b), ((p >> 32) as u32, p as u32), "{a:#x}·{b:#x}");
        }
        // A sweep of pseudo-random pairs drawn from Philox itself.
        for i in 0..10_000u32 {
            let w = philox4x32_10([i, 0, 0, 0], [1, 2]);
            let p = w[0] as u64 * w[1] as u64;
            assert_eq!(mulhilo32(w[0], w[1]), ((p >> 32) as u32, p as u32));
        }
    }

    #[test]
    fn uniform_is_open_and_exact() {
        assert_eq!(uniform_open01(0), 2f32.powi(-24));
        assert_eq!(uniform_open01(u32::MAX), 1.0 - 2f32.powi(-24));
        assert!(uniform_open01(u32::MAX) < 1.0);
    }

    #[test]
    fn ln_matches_std_to_float_precision() {
        let mut worst = 0f64;
        for k in 1..200_000u32 {
            let x = uniform_open01(k.wrapping_mul(2_654_435_761));
            let err = (ln_f32(x) as f64 - (x as f64).ln()).abs();
            worst = worst.max(err / (x as f64).ln().abs().max(1e-3));
        }
        assert!(worst < 4e-7, "relative error {worst}");
    }

    #[test]
    fn sincos_matches_std_to_float_precision() {
        let mut worst = 0f64;
        for k in 0..=100_000u32 {
            let v = k as f32 / 100_000.0;
            let (s, c) = sincos_2pi(v);
            let a = std::f64::consts::TAU * v as f64;
            worst = worst.max((s as f64 - a.sin()).abs());
            worst = worst.max((c as f64 - a.cos()).abs());
        }
        assert!(worst < 3e-7, "absolute error {worst}");
    }

    #[test]
    fn edge_normals_agree_with_single_lookups() {
        for n in 1..=13 {
            let mut z = vec![0f32; n];
            for step in 0..9 {
                edge_normals(42, 7, step, &mut z);
                for (e, &ze) in z.iter().enumerate() {
                    assert_eq!(
                        ze.to_bits(),
                        edge_normal(42, 7, step, e as u32, n).to_bits(),
                        "E = {n}, step {step}, edge {e}"
                    );
                }
            }
        }
    }

    #[test]
    fn noise_groups_use_every_normal_of_whole_blocks_once() {
        for n in 1..=13usize {
            let g = noise_group_steps(n);
            assert_eq!((n * g as usize) % 4, 0, "E = {n}");
            assert!(g <= NOISE_GROUP_ALIGN && NOISE_GROUP_ALIGN.is_multiple_of(g));
            // Steps 0..2G read groups 0 and 1 in order, each normal once.
            let mut group = vec![0f32; 2 * n * g as usize];
            let half = n * g as usize;
            group_normals(5, 3, 0, &mut group[..half]);
            group_normals(5, 3, 1, &mut group[half..]);
            let mut seen = Vec::new();
            for step in 0..2 * g {
                let mut z = vec![0f32; n];
                edge_normals(5, 3, step, &mut z);
                seen.extend(z);
            }
            assert_eq!(
                seen.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                group.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(noise_group_blocks(n) as usize * 4, half);
        }
        // Edge counts that 4 divides keep the counter (path, step, edge / 4, 0).
        let mut z = [0f32; 8];
        edge_normals(9, 2, 6, &mut z);
        assert_eq!(z[5].to_bits(), normal4(9, 2, 6, 1, STREAM_NOISE)[1].to_bits());
        // The circle (E = 5): step 1 starts at the second normal of group 0's block 1.
        let mut c = [0f32; 5];
        edge_normals(9, 2, 1, &mut c);
        assert_eq!(c[0].to_bits(), normal4(9, 2, 0, 1, STREAM_NOISE)[1].to_bits());
        assert_eq!(c[4].to_bits(), normal4(9, 2, 0, 2, STREAM_NOISE)[1].to_bits());
    }

    #[test]
    fn philox_rng_reads_the_counter_blocks_in_order() {
        use rand_core::{RngCore, SeedableRng};
        let (seed, path, stream) = (0x0123_4567_89ab_cdefu64, 77u32, STREAM_INIT);
        let mut r = PhiloxRng::new(seed, path, stream);
        let want: Vec<u32> =
            (0..3u32).flat_map(|b| philox4x32_10([path, 0, b, stream], seed_key(seed))).collect();
        let got: Vec<u32> = (0..12).map(|_| r.next_u32()).collect();
        assert_eq!(got, want);
        // The seed bytes give the same stream, and next_u64 is two words, low first.
        let mut bytes = [0u8; 16];
        bytes[..8].copy_from_slice(&seed.to_le_bytes());
        bytes[8..12].copy_from_slice(&path.to_le_bytes());
        bytes[12..].copy_from_slice(&stream.to_le_bytes());
        let mut s = PhiloxRng::from_seed(bytes);
        assert_eq!(s.next_u64(), want[0] as u64 | (want[1] as u64) << 32);
        let mut buf = [0u8; 6];
        s.fill_bytes(&mut buf);
        assert_eq!(buf[..4], want[2].to_le_bytes());
        assert_eq!(buf[4..], want[3].to_le_bytes()[..2]);
        // Another path or stream is another sequence.
        assert_ne!(PhiloxRng::new(seed, path + 1, stream).next_u32(), want[0]);
        assert_ne!(PhiloxRng::new(seed, path, STREAM_GRAPH).next_u32(), want[0]);
    }
}
