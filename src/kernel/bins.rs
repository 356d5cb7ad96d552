//! Checkpoint Φ binned on a device: the layout of the words the binning kernel
//! (`shaders/bin_checkpoints.wgsl`, CPU twin `src/cpu/bin_checkpoints.rs`) fills per
//! checkpoint, and their decoding into the accumulator's [`CheckpointStats`].
//!
//! Each checkpoint has one block of `u32` words: the histogram's slots (underflow, the
//! regular bins, overflow), the fixed-point sum Σ round(Φ·2³²) as four 32-bit limbs, one
//! count per ε of Φ < ε, the smallest and largest Φ as order keys, and a count of values
//! outside the range where the sum term is exact (negative, or 2⁶⁴ and above). Every
//! word is a sum, a carry-propagated sum or a min/max, so the words do not depend on the
//! order in which invocations add to them, and decoded they are exactly what
//! [`crate::stats::Accumulator::add_checkpoints`] gives for the same `f32` values.

use super::types::{BinParams, PathStats};
use crate::scenario::Resolved;
use crate::stats::{f32_below_threshold, CheckpointStats, FixedSum, LogHistogram};

/// Limbs of the fixed-point sum (128 bits: values below 2⁹⁶ each, up to 2³² of them).
pub const SUM_LIMBS: usize = 4;

/// Invocations per workgroup of the binning kernel.
pub const BIN_WORKGROUP: u32 = 64;

/// Paths one workgroup bins at one checkpoint: enough that adding its block of words to
/// the batch's (one atomic per non-empty word) costs little per value.
pub const BIN_PATHS_PER_GROUP: u32 = 4096;

/// [`PathStats`] in 32-bit words, and the words of `failed` and `final_step` (the
/// binning kernel reads the statistics as words).
pub const PATH_STATS_WORDS: usize = std::mem::size_of::<PathStats>() / 4;
/// See [`PATH_STATS_WORDS`].
pub const FAILED_WORD: usize = std::mem::offset_of!(PathStats, failed) / 4;
/// See [`PATH_STATS_WORDS`].
pub const FINAL_STEP_WORD: usize = std::mem::offset_of!(PathStats, final_step) / 4;

/// The binning kernel's parameters for a batch of `n_cells` cells of `n_paths` paths each
/// (of `res`'s grid and thresholds), and its grid of workgroups (`x` at most
/// `max_per_dimension`).
pub fn bin_params(
    res: &Resolved,
    n_paths: u32,
    n_cells: u32,
    max_per_dimension: u32,
) -> (BinParams, (u32, u32)) {
    let n_ck = res.grid.n_checkpoints() as u32;
    let groups_per_checkpoint = n_paths.div_ceil(BIN_PATHS_PER_GROUP).max(1);
    let total = groups_per_checkpoint as u64 * n_ck as u64 * n_cells.max(1) as u64;
    let x = total.clamp(1, max_per_dimension.max(1) as u64) as u32;
    let y = total.div_ceil(x as u64).max(1) as u32;
    let mut below = [[0f32; 4]; 2];
    for (k, &e) in res.record.eps.iter().enumerate() {
        below[k / 4][k % 4] = f32_below_threshold(e);
    }
    let params = BinParams {
        n_paths,
        n_checkpoints: n_ck,
        checkpoint_every: res.grid.checkpoint_every,
        n_eps: res.record.eps.len() as u32,
        paths_per_group: BIN_PATHS_PER_GROUP,
        groups_per_checkpoint,
        groups_per_row: x,
        n_cells: n_cells.max(1),
        below,
    };
    (params, (x, y))
}

/// The words of one checkpoint, for histograms of `n_slots` slots
/// ([`LogHistogram::n_slots`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BinLayout {
    /// Histogram slots: underflow, the regular bins, overflow.
    pub n_slots: usize,
}

/// Slots a device bins a checkpoint into at most (the underflow bin, the default's
/// bins below 1e8, and the last for every value from there up): 9.7 KB of workgroup
/// memory with the other words, within the 16 KiB every adapter offers, where all the
/// default's 5402 slots would not be. Φ of 1e8 and more is rare (a blown-up path or a
/// very large formation); a batch that has one is reduced on the host.
pub const DEVICE_SLOTS: usize = 2402;

impl BinLayout {
    /// The layout for histograms with `h`'s bins, all of them.
    pub fn of(h: &LogHistogram) -> Self {
        BinLayout { n_slots: h.n_slots() }
    }

    /// The layout a device bins `h`'s values into: its first [`DEVICE_SLOTS`] slots, the
    /// last of them counting every value above (see [`BinLayout::decode`]).
    pub fn device(h: &LogHistogram) -> Self {
        BinLayout { n_slots: h.n_slots().min(DEVICE_SLOTS) }
    }

    /// The thresholds of this layout's slots in `h` ([`LogHistogram::f32_thresholds`],
    /// the first `n_slots − 1`): below the last, a value's slot is `h`'s.
    pub fn thresholds(&self, h: &LogHistogram) -> Vec<f32> {
        let mut t = h.f32_thresholds();
        t.truncate(self.n_slots - 1);
        t
    }

    /// First word of the fixed-point sum (low limb first).
    pub fn sum(&self) -> usize {
        self.n_slots
    }

    /// First of the eight below-ε counts.
    pub fn below(&self) -> usize {
        self.sum() + SUM_LIMBS
    }

    /// The smallest Φ's order key ([`order_key`]; `u32::MAX` while empty).
    pub fn min(&self) -> usize {
        self.below() + 8
    }

    /// The largest Φ's order key (0 while empty).
    pub fn max(&self) -> usize {
        self.min() + 1
    }

    /// Values outside the exact range of the sum: when non-zero the words are not used.
    pub fn out_of_range(&self) -> usize {
        self.max() + 1
    }

    /// Words per checkpoint.
    pub fn stride(&self) -> usize {
        self.out_of_range() + 1
    }

    /// The words of `n_checkpoints` empty checkpoints.
    pub fn empty(&self, n_checkpoints: usize) -> Vec<u32> {
        let mut w = vec![0u32; n_checkpoints * self.stride()];
        for c in 0..n_checkpoints {
            w[c * self.stride() + self.min()] = u32::MAX;
        }
        w
    }

    /// The checkpoints' statistics from their words, in `template`'s bins with `n_eps`
    /// thresholds; None when a value was outside the exact range, or, where the layout
    /// holds fewer slots than `template` ([`BinLayout::device`]), in its last slot (then
    /// the caller reduces the per-path values itself).
    pub fn decode(
        &self,
        words: &[u32],
        template: &LogHistogram,
        n_eps: usize,
    ) -> Option<Vec<CheckpointStats>> {
        assert!(template.n_slots() >= self.n_slots, "histogram bins differ from the layout");
        let truncated = template.n_slots() > self.n_slots;
        assert_eq!(words.len() % self.stride(), 0, "not a whole number of checkpoints");
        words
            .chunks(self.stride())
            .map(|w| {
                if w[self.out_of_range()] != 0 {
                    return None;
                }
                if truncated && w[self.n_slots - 1] != 0 {
                    return None;
                }
                let mut phi = template.cleared();
                for (slot, &c) in w[..self.n_slots].iter().enumerate() {
                    phi.add_to_slot(slot, c as u64);
                }
                let sum = w[self.sum()..self.below()]
                    .iter()
                    .rev()
                    .fold(0u128, |acc, &limb| (acc << 32) | limb as u128);
                let empty = phi.total() == 0;
                Some(CheckpointStats {
                    phi,
                    sum: FixedSum::from_units(sum),
                    below: w[self.below()..self.below() + n_eps]
                        .iter()
                        .map(|&c| c as u64)
                        .collect(),
                    min: if empty {
                        f64::INFINITY
                    } else {
                        f32::from_bits(value_of_order_key(w[self.min()])) as f64
                    },
                    max: if empty {
                        f64::NEG_INFINITY
                    } else {
                        f32::from_bits(value_of_order_key(w[self.max()])) as f64
                    },
                })
            })
            .collect()
    }
}

/// A `u32` that orders as the `f32` with these bits does (−0 just below +0), for min and
/// max by integer atomics.
pub fn order_key(bits: u32) -> u32 {
    if bits & 0x8000_0000 != 0 {
        !bits
    } else {
        bits | 0x8000_0000
    }
}

/// The `f32` bits of an [`order_key`].
pub fn value_of_order_key(key: u32) -> u32 {
    if key & 0x8000_0000 != 0 {
        key & 0x7fff_ffff
    } else {
        !key
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_keys_order_as_the_values_and_invert() {
        let xs = [
            f32::NEG_INFINITY,
            -3.5,
            -1e-40,
            -0.0,
            0.0,
            1e-40,
            1e-16,
            0.5,
            1.0,
            3e38,
            f32::INFINITY,
        ];
        for w in xs.windows(2) {
            assert!(order_key(w[0].to_bits()) < order_key(w[1].to_bits()), "{} vs {}", w[0], w[1]);
        }
        for x in xs {
            assert_eq!(value_of_order_key(order_key(x.to_bits())), x.to_bits());
        }
    }

    #[test]
    fn an_empty_block_decodes_to_an_empty_checkpoint() {
        let h = LogHistogram::default();
        let l = BinLayout::of(&h);
        let d = l.decode(&l.empty(3), &h, 2).unwrap();
        assert_eq!(d, vec![CheckpointStats::empty(2); 3]);
        let mut w = l.empty(1);
        w[l.out_of_range()] = 1;
        assert_eq!(l.decode(&w, &h, 2), None);
    }
}
