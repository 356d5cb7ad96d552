//! Ensemble statistics reduced as the run goes: fixed-bin histograms and exact integer
//! sums, so that memory does not grow with the number of paths and two partial
//! accumulations merge into exactly what one accumulation of all paths gives, in any
//! order (the bins depend only on the scenario, never on the data).

use serde::{Deserialize, Serialize};

/// Log-spaced bins: `per_decade` bins per factor of 10 from `10^lo_exp` to `10^hi_exp`,
/// plus an underflow bin (values below, zero included) and an overflow bin.
///
/// Only the regular bins from the lowest one with a count to the highest are held (and
/// written): Φ at one time spans a few decades of the 54, so a run's many checkpoint
/// histograms take a few hundred counts each instead of 5400. The span is always exactly
/// that (empty when no regular bin has a count), so two histograms of the same counts
/// are equal field by field and write the same bytes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "LogHistogramFile")]
pub struct LogHistogram {
    /// Exponent of the lowest edge (default: −16).
    pub lo_exp: i32,
    /// Exponent of the highest edge (default: 38, within a factor 3.4 of the largest
    /// `f32`: a large formation's Φ of 1e9 has its quantiles; with 8, every Φ above 1e8
    /// shared the overflow bin, and each quantile there came out as the smallest Φ).
    pub hi_exp: i32,
    /// Bins per decade (default: 100, i.e. 2.3% wide).
    pub per_decade: u32,
    /// The regular bin `counts` starts at (default: 0).
    first: usize,
    /// Counts of regular bins `first ..`, the first and the last not zero.
    counts: Vec<u64>,
    /// Values below `10^lo_exp` (and zeros).
    pub underflow: u64,
    /// Values at or above `10^hi_exp`.
    pub overflow: u64,
}

/// A [`LogHistogram`] as a file holds it: `first` may be missing (files written before
/// only the span was kept hold every bin from 0) and the ends may be zero.
#[derive(Deserialize)]
struct LogHistogramFile {
    lo_exp: i32,
    hi_exp: i32,
    per_decade: u32,
    #[serde(default)]
    first: usize,
    counts: Vec<u64>,
    underflow: u64,
    overflow: u64,
}

impl From<LogHistogramFile> for LogHistogram {
    fn from(f: LogHistogramFile) -> Self {
        let mut h = LogHistogram {
            lo_exp: f.lo_exp,
            hi_exp: f.hi_exp,
            per_decade: f.per_decade,
            first: f.first,
            counts: f.counts,
            underflow: f.underflow,
            overflow: f.overflow,
        };
        // Trim zero ends (a span past the last bin is left for `validate` to name).
        let lead = h.counts.iter().take_while(|&&c| c == 0).count();
        if lead == h.counts.len() {
            h.counts.clear();
            h.first = 0;
        } else {
            h.counts.drain(..lead);
            h.first = h.first.saturating_add(lead);
            let trail = h.counts.iter().rev().take_while(|&&c| c == 0).count();
            h.counts.truncate(h.counts.len() - trail);
        }
        h
    }
}

impl Default for LogHistogram {
    fn default() -> Self {
        LogHistogram::new(-16, 38, 100)
    }
}

impl LogHistogram {
    /// Empty bins.
    pub fn new(lo_exp: i32, hi_exp: i32, per_decade: u32) -> Self {
        LogHistogram {
            lo_exp,
            hi_exp,
            per_decade,
            first: 0,
            counts: Vec::new(),
            underflow: 0,
            overflow: 0,
        }
    }

    /// Number of regular bins, `(hi_exp − lo_exp) · per_decade` (0 for bins that make no
    /// sense, which [`Accumulator::validate`] names).
    pub fn n_bins(&self) -> usize {
        ((self.hi_exp as i64 - self.lo_exp as i64) * self.per_decade as i64).clamp(0, 1 << 40)
            as usize
    }

    /// The regular bins held: the first one's index and the counts from it on (the first
    /// and the last not zero; empty when no regular bin has a count).
    pub fn span(&self) -> (usize, &[u64]) {
        (self.first, &self.counts)
    }

    /// The count of regular bin `k`.
    pub fn count(&self, k: usize) -> u64 {
        k.checked_sub(self.first).and_then(|i| self.counts.get(i)).copied().unwrap_or(0)
    }

    /// Holds regular bins `lo .. hi` (and those it held).
    fn cover(&mut self, lo: usize, hi: usize) {
        if self.counts.is_empty() {
            self.first = lo;
            self.counts.resize(hi - lo, 0);
            return;
        }
        if lo < self.first {
            self.counts.splice(0..0, std::iter::repeat_n(0, self.first - lo));
            self.first = lo;
        }
        if hi > self.first + self.counts.len() {
            self.counts.resize(hi - self.first, 0);
        }
    }

    /// Lower edge of bin `k`.
    pub fn edge(&self, k: usize) -> f64 {
        10f64.powf(self.lo_exp as f64 + k as f64 / self.per_decade as f64)
    }

    /// Adds a finite, non-negative value.
    pub fn add(&mut self, x: f64) {
        let slot = self.slot(x);
        self.add_to_slot(slot, 1);
    }

    /// Slots: 0 the underflow bin, `1 ..= n_bins` the regular bins, then overflow.
    pub fn n_slots(&self) -> usize {
        self.n_bins() + 2
    }

    /// The slot [`LogHistogram::add`] counts `x` in (see [`LogHistogram::n_slots`]).
    pub fn slot(&self, x: f64) -> usize {
        // NaN and values below the lowest edge (zero included) underflow.
        if x.is_nan() || x < 10f64.powi(self.lo_exp) {
            return 0;
        }
        let pos = (x.log10() - self.lo_exp as f64) * self.per_decade as f64;
        let floor = pos.floor();
        let k = floor as usize;
        let n_bins = self.n_bins();
        if k >= n_bins {
            return n_bins + 1;
        }
        // log10 may round across an edge; the edges themselves decide. log10 and the
        // edges are good to a few ulp, so a position more than 1e-9 of a bin from an
        // edge (a factor 1 + 2e-11 and more) cannot be on the wrong side.
        let frac = pos - floor;
        let k = if frac > 1e-9 && frac < 1.0 - 1e-9 {
            k
        } else if x < self.edge(k) {
            k.saturating_sub(1)
        } else if k + 1 < n_bins && x >= self.edge(k + 1) {
            k + 1
        } else {
            k
        };
        k + 1
    }

    /// The same bins, empty.
    pub fn cleared(&self) -> Self {
        LogHistogram::new(self.lo_exp, self.hi_exp, self.per_decade)
    }

    /// Adds `count` values to a slot (see [`LogHistogram::n_slots`]).
    #[inline]
    pub fn add_to_slot(&mut self, slot: usize, count: u64) {
        // A bin the span already holds (most values, once a few are in): no growth, and
        // no bounds of the bins to compute.
        if let Some(c) = slot.checked_sub(1 + self.first).and_then(|i| self.counts.get_mut(i)) {
            *c += count;
            return;
        }
        match slot {
            // Nothing to add: the span stays that of the bins with counts.
            _ if count == 0 => {}
            0 => self.underflow += count,
            s if s <= self.n_bins() => {
                self.cover(s - 1, s);
                self.counts[s - 1 - self.first] += count;
            }
            _ => self.overflow += count,
        }
    }

    /// The slots of `f32` values as thresholds: element `j − 1` is the smallest
    /// non-negative `f32` that [`LogHistogram::slot`] puts in slot `j` or above, so an
    /// `f32` value's slot is the number of thresholds at or below it (`n_slots − 1`
    /// thresholds). That is exact as long as `slot` never decreases as `x` grows, which a
    /// test checks within 64 ulp of every threshold and across the whole `f32` range; so
    /// a device can bin `f32` values with compares alone and land where the host would.
    pub fn f32_thresholds(&self) -> Vec<f32> {
        let slot_of_bits = |b: u32| self.slot(f32::from_bits(b) as f64);
        (1..self.n_slots())
            .map(|j| {
                // The smallest bit pattern of 0 ..= +∞ (ordered as the values are) whose slot is ≥ j.
                let (mut lo, mut hi) = (0u32, f32::INFINITY.to_bits());
                while lo < hi {
                    let mid = lo + (hi - lo) / 2;
                    if slot_of_bits(mid) >= j {
                        hi = mid;
                    } else {
                        lo = mid + 1;
                    }
                }
                f32::from_bits(lo)
            })
            .collect()
    }

    /// The slots of `f32` values by table lookup, for adding many of them (see
    /// [`F32Slots`]); the default bins' table is built once per process.
    pub fn f32_slots(&self) -> std::sync::Arc<F32Slots> {
        static DEFAULT: std::sync::OnceLock<std::sync::Arc<F32Slots>> = std::sync::OnceLock::new();
        let bins = |h: &LogHistogram| (h.lo_exp, h.hi_exp, h.per_decade);
        if bins(self) == bins(&LogHistogram::default()) {
            DEFAULT.get_or_init(|| std::sync::Arc::new(F32Slots::of(self))).clone()
        } else {
            std::sync::Arc::new(F32Slots::of(self))
        }
    }

    /// Total count.
    pub fn total(&self) -> u64 {
        self.underflow + self.overflow + self.counts.iter().sum::<u64>()
    }

    /// Adds another histogram with the same bins.
    pub fn merge(&mut self, other: &LogHistogram) {
        assert_eq!(
            (self.lo_exp, self.hi_exp, self.per_decade),
            (other.lo_exp, other.hi_exp, other.per_decade),
            "histogram bins differ"
        );
        self.underflow += other.underflow;
        self.overflow += other.overflow;
        if other.counts.is_empty() {
            return;
        }
        self.cover(other.first, other.first + other.counts.len());
        let at = other.first - self.first;
        for (a, b) in self.counts[at..].iter_mut().zip(&other.counts) {
            *a += b;
        }
    }

    /// The `q`-quantile, interpolated geometrically inside its bin; the underflow bin
    /// reports its upper edge and the overflow bin its lower edge (clamped by `min`/`max`).
    pub fn quantile(&self, q: f64, min: f64, max: f64) -> f64 {
        let n = self.total();
        if n == 0 {
            return f64::NAN;
        }
        // Rank in [0, n): the same convention as linear interpolation of order statistics.
        let target = q.clamp(0.0, 1.0) * (n - 1) as f64;
        let mut below = self.underflow as f64;
        if target < below {
            return 10f64.powi(self.lo_exp).min(max).max(min);
        }
        for (i, &c) in self.counts.iter().enumerate() {
            let k = self.first + i;
            if c == 0 {
                continue;
            }
            if target < below + c as f64 {
                let frac = (target - below + 0.5) / c as f64;
                let lo = self.edge(k).max(min);
                let hi = self.edge(k + 1).min(max);
                return if hi > lo { lo * (hi / lo).powf(frac.clamp(0.0, 1.0)) } else { lo };
            }
            below += c as f64;
        }
        10f64.powi(self.hi_exp).max(min).min(max)
    }
}

/// [`LogHistogram::slot`] of `f32` values without a logarithm: the slot of the smallest
/// value of each run of 2¹⁶ bit patterns (a 0.8% span, a third of a bin), then the
/// [`LogHistogram::f32_thresholds`] from there, so the same slot as `slot` gives (the
/// thresholds' own test) for a compare or two. Adding a long run's checkpoints spent more
/// time in `log10` than in stepping the paths.
#[derive(Clone, Debug)]
pub struct F32Slots {
    thresholds: Vec<f32>,
    /// Per `bits >> 16` of a non-negative `f32`: how many thresholds are at or below the
    /// smallest value with those bits.
    start: Vec<u16>,
}

impl F32Slots {
    /// The table of `h`'s bins.
    pub fn of(h: &LogHistogram) -> Self {
        let thresholds = h.f32_thresholds();
        assert!(thresholds.len() < u16::MAX as usize, "too many bins for the table");
        let start = (0..=(f32::INFINITY.to_bits() >> 16))
            .map(|i| thresholds.partition_point(|&u| u <= f32::from_bits(i << 16)) as u16)
            .collect();
        F32Slots { thresholds, start }
    }

    /// The slot `x` goes in, as [`LogHistogram::slot`]`(x as f64)`.
    pub fn slot(&self, x: f32) -> usize {
        let bits = x.to_bits();
        // Negative values (−0 included) and NaN underflow, as in `slot`; −0 is 0.
        if x.is_nan() || bits >> 31 != 0 {
            return 0;
        }
        let mut k = self.start[(bits >> 16) as usize] as usize;
        // One step as arithmetic, not a branch: whether a value passes its bucket's
        // threshold is a coin toss the branch predictor lost (a fifth of binning a run's
        // checkpoints). The default bins put at most one threshold in a bucket (a bucket
        // spans 2^(1/128), a bin 10^(1/100)), so the loop after it rarely runs.
        if let Some(&t) = self.thresholds.get(k) {
            k += (x >= t) as usize;
        }
        while k < self.thresholds.len() && x >= self.thresholds[k] {
            k += 1;
        }
        k
    }
}

/// Equal bins over an integer range `[0, hi]` of steps.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepHistogram {
    /// Steps per bin.
    pub width: u64,
    /// Counts.
    pub counts: Vec<u64>,
}

impl StepHistogram {
    /// At most `max_bins` bins covering steps `0 ..= hi`.
    pub fn new(hi: u64, max_bins: u64) -> Self {
        let width = (hi + 1).div_ceil(max_bins.max(1)).max(1);
        StepHistogram { width, counts: vec![0; (hi + 1).div_ceil(width) as usize] }
    }

    /// Adds a step.
    pub fn add(&mut self, step: u64) {
        let k = ((step / self.width) as usize).min(self.counts.len() - 1);
        self.counts[k] += 1;
    }

    /// Total count.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Adds another histogram with the same bins.
    pub fn merge(&mut self, other: &StepHistogram) {
        assert_eq!(
            (self.width, self.counts.len()),
            (other.width, other.counts.len()),
            "histogram bins differ"
        );
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
    }

    /// The `q`-quantile in steps, interpolated linearly inside its bin (exact when a bin
    /// is one step wide).
    pub fn quantile(&self, q: f64) -> f64 {
        let n = self.total();
        if n == 0 {
            return f64::NAN;
        }
        let target = q.clamp(0.0, 1.0) * (n - 1) as f64;
        let mut below = 0f64;
        for (k, &c) in self.counts.iter().enumerate() {
            if c > 0 && target < below + c as f64 {
                if self.width == 1 {
                    return k as f64;
                }
                let frac = (target - below + 0.5) / c as f64;
                return (k as f64 + frac) * self.width as f64;
            }
            below += c as f64;
        }
        ((self.counts.len() - 1) as u64 * self.width) as f64
    }
}

/// A sum of reals in fixed point, in units of 2^-`FRAC`, held in `LIMBS` 64-bit limbs (two's
/// complement): each term rounded to a multiple of the unit (half away from zero), then
/// added exactly, so the sum does not depend on the order. [`FixedSum`] and [`ExactSum`]
/// are the two in use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ScaledSum<const LIMBS: usize, const FRAC: u32> {
    /// Little-endian 64-bit limbs.
    limbs: [u64; LIMBS],
}

/// A sum in 2^-32 units, the checkpoints' Σ Φ (the GPU adds the same units as four
/// 32-bit limbs). Its 1152 bits hold any finite `f64` term, 2^1024 and less, with room for
/// 2^95 of them: a path whose Φ blows up to 1e32 without overflowing counts at its value
/// (an `i128` of 2^-32 units held Φ up to 4e28 and wrapped beyond, so the reported mean
/// came out as any number, negative ones included).
pub type FixedSum = ScaledSum<18, 32>;

/// An exact sum of `f64` terms: units of 2^-1074, `f64`'s smallest step, so that no term
/// is rounded, in 2240 bits (any finite `f64` with room for 2^141 of them). Σ Φ(T), whose
/// mean in 2^-32 units came out as 0 for paths that all ended near Φ = 1e-27.
pub type ExactSum = ScaledSum<35, 1074>;

impl<const LIMBS: usize, const FRAC: u32> Default for ScaledSum<LIMBS, FRAC> {
    fn default() -> Self {
        ScaledSum { limbs: [0; LIMBS] }
    }
}

/// 2^e as an `f64`, exactly (subnormal down to 2^-1074, 0 below, ∞ above 2^1023).
fn pow2(e: i32) -> f64 {
    if e > 1023 {
        f64::INFINITY
    } else if e >= -1022 {
        f64::from_bits(((e + 1023) as u64) << 52)
    } else if e >= -1074 {
        f64::from_bits(1 << (e + 1074))
    } else {
        0.0
    }
}

impl FixedSum {
    const SCALE: f64 = 4_294_967_296.0;

    /// `x` in 2^-32 units, rounded half away from zero, where |x·2³²| < 2⁵² (below about
    /// 1e6); None beyond (and for non-finite `x`). An `i128` holds 2⁷⁵ such terms.
    #[inline(always)]
    pub fn small_units(x: f64) -> Option<i64> {
        let v = x * Self::SCALE;
        // round() (half away from zero) without its libm call, which was an eighth of
        // adding a checkpoint: below 2⁵² through i64 and the exact fraction.
        if v.abs() < 4_503_599_627_370_496.0 {
            let t = v as i64;
            let f = v - t as f64;
            Some(t + (f >= 0.5) as i64 - (f <= -0.5) as i64)
        } else {
            None
        }
    }

    /// A sum of `units` 2^-32 units (a device's limbs).
    pub fn from_units(units: u128) -> Self {
        let mut s = FixedSum::default();
        s.limbs[0] = units as u64;
        s.limbs[1] = (units >> 64) as u64;
        s
    }
}

impl<const LIMBS: usize, const FRAC: u32> ScaledSum<LIMBS, FRAC> {
    /// The most bits a valid sum of at most 2^64 finite `f64` terms (below 2^1024 each) takes.
    pub const MAX_BITS: u32 = 1024 + FRAC + 64;

    /// Adds `units` units exactly (a sum of [`FixedSum::small_units`]).
    pub fn add_units(&mut self, units: i128) {
        self.add_wide(0, units.unsigned_abs(), units < 0);
    }

    /// Adds a finite value (rounded to the unit, half away from zero); a non-finite one
    /// adds nothing.
    pub fn add(&mut self, x: f64) {
        if !x.is_finite() {
            return;
        }
        // |x| = mant·2^(exp − 1075) (exp ≥ 1; a subnormal's is 1 without the hidden bit),
        // so |x| in units is mant·2^(exp − 1075 + FRAC): a shift left, or right with rounding.
        let bits = x.to_bits();
        let field = ((bits >> 52) & 0x7ff) as i64;
        let mant = (bits & ((1 << 52) - 1)) | (((field > 0) as u64) << 52);
        let shift = field.max(1) - 1075 + FRAC as i64;
        let negative = x < 0.0;
        if shift >= 0 {
            let shift = shift as usize;
            self.add_wide(shift / 64, (mant as u128) << (shift % 64), negative);
        } else {
            // mant < 2^53, so from 54 places on even the half is above it: 0.
            let right = (-shift) as u32;
            let q = if right > 53 { 0 } else { (mant >> right) + ((mant >> (right - 1)) & 1) };
            self.add_wide(0, q as u128, negative);
        }
    }

    /// Adds (`negative`: subtracts) `wide` units at limb `limb` and up, carrying
    /// (borrowing) only as far as there is a carry: a term touches two limbs, not all.
    fn add_wide(&mut self, limb: usize, wide: u128, negative: bool) {
        let parts = [wide as u64, (wide >> 64) as u64];
        let mut carry = false;
        for (i, l) in self.limbs[limb..].iter_mut().enumerate() {
            if i >= parts.len() && !carry {
                break;
            }
            let b = parts.get(i).copied().unwrap_or(0);
            (*l, carry) = if negative { sbb(*l, b, carry) } else { adc(*l, b, carry) };
        }
    }

    /// Adds another sum.
    pub fn merge(&mut self, other: &Self) {
        let mut carry = false;
        for (a, &b) in self.limbs.iter_mut().zip(&other.limbs) {
            (*a, carry) = adc(*a, b, carry);
        }
    }

    fn negated(&self) -> Self {
        let mut n = ScaledSum { limbs: self.limbs.map(|l| !l) };
        n.add_wide(0, 1, false);
        n
    }

    /// |sum|.
    fn magnitude(&self) -> Self {
        if self.is_negative() {
            self.negated()
        } else {
            *self
        }
    }

    /// Whether the sum is below zero.
    pub fn is_negative(&self) -> bool {
        self.limbs[LIMBS - 1] >> 63 != 0
    }

    /// Whether |sum| in units takes more than `bits` bits.
    pub fn exceeds_bits(&self, bits: u32) -> bool {
        bit_length(&self.magnitude().limbs) > bits
    }

    /// The sum in units, where it fits an `i128`.
    pub fn units(&self) -> Option<i128> {
        let fill = if self.is_negative() { u64::MAX } else { 0 };
        let v = (self.limbs[1] as i128) << 64 | self.limbs[0] as i128;
        (self.limbs[2..].iter().all(|&l| l == fill) && (v < 0) == self.is_negative()).then_some(v)
    }

    /// The sum as a real (±∞ beyond `f64`).
    pub fn value(&self) -> f64 {
        let m = self.magnitude();
        // From the top limb down; the limbs are exact, so this is the same for any order
        // of the terms.
        // (Zero limbs skipped: the top ones' weights are ∞ in f64.)
        let v = m
            .limbs
            .iter()
            .enumerate()
            .rev()
            .filter(|(_, &l)| l != 0)
            .fold(0.0f64, |acc, (i, &l)| acc + l as f64 * pow2(64 * i as i32 - FRAC as i32));
        if self.is_negative() {
            -v
        } else {
            v
        }
    }

    /// |sum| as decimal digits, in units.
    fn magnitude_digits(&self) -> String {
        let mut m = self.magnitude().limbs;
        const CHUNK: u64 = 10_000_000_000_000_000_000;
        let mut chunks = Vec::new();
        while m.iter().any(|&l| l != 0) {
            let mut rem = 0u128;
            for l in m.iter_mut().rev() {
                let cur = (rem << 64) | *l as u128;
                *l = (cur / CHUNK as u128) as u64;
                rem = cur % CHUNK as u128;
            }
            chunks.push(rem as u64);
        }
        match chunks.split_last() {
            None => "0".into(),
            Some((top, rest)) => {
                let mut out = top.to_string();
                for c in rest.iter().rev() {
                    out.push_str(&format!("{c:019}"));
                }
                out
            }
        }
    }

    /// The sum of `digits` (an optional `-`, then decimal digits) units of 2^-`unit`,
    /// `unit` ≤ `FRAC` (a coarser unit converts exactly); None when that is no such sum or
    /// does not fit.
    fn from_digits(text: &str, unit: u32) -> Option<Self> {
        let (negative, digits) = match text.strip_prefix('-') {
            Some(rest) => (true, rest),
            None => (false, text),
        };
        if unit > FRAC
            || digits.is_empty()
            || !digits.bytes().all(|b| b.is_ascii_digit())
            || digits.len() > 20 * LIMBS
        {
            return None;
        }
        let mut m = [0u64; LIMBS];
        for chunk in digits.as_bytes().chunks(19) {
            let (mul, add) = (
                10u128.pow(chunk.len() as u32),
                std::str::from_utf8(chunk).ok()?.parse::<u64>().ok()? as u128,
            );
            let mut carry = add;
            for l in m.iter_mut() {
                let cur = *l as u128 * mul + carry;
                *l = cur as u64;
                carry = cur >> 64;
            }
            if carry != 0 {
                return None;
            }
        }
        // To this sum's units: a shift left by FRAC − unit bits, below the sign bit.
        let shift = (FRAC - unit) as usize;
        let len = bit_length(&m) as usize;
        if len == 0 {
            return Some(Self::default());
        }
        if len + shift > 64 * LIMBS - 1 {
            return None;
        }
        let (whole, part) = (shift / 64, shift % 64);
        let mut out = [0u64; LIMBS];
        for i in whole..LIMBS {
            let below = if part > 0 && i > whole { m[i - whole - 1] >> (64 - part) } else { 0 };
            out[i] = m[i - whole] << part | below;
        }
        let s = ScaledSum { limbs: out };
        Some(if negative { s.negated() } else { s })
    }
}

/// The bits a little-endian number of 64-bit limbs takes (0 for 0).
fn bit_length(limbs: &[u64]) -> u32 {
    limbs.iter().rposition(|&l| l != 0).map_or(0, |i| 64 * i as u32 + 64 - limbs[i].leading_zeros())
}

/// Whether `x` can be a sum of paths' Φ: not negative, within [`ScaledSum::MAX_BITS`]
/// (terms below 2^1024, at most 2^64 of them); else why not, naming the field `what`.
fn sum_ok<const LIMBS: usize, const FRAC: u32>(
    x: &ScaledSum<LIMBS, FRAC>,
    what: &str,
) -> std::result::Result<(), String> {
    if x.is_negative() || x.exceeds_bits(ScaledSum::<LIMBS, FRAC>::MAX_BITS) {
        Err(format!("{what}: {:e} is not a sum of paths' Φ", x.value()))
    } else {
        Ok(())
    }
}

/// a + b + carry and the carry out (`u64::carrying_add`, which is newer than our MSRV).
fn adc(a: u64, b: u64, carry: bool) -> (u64, bool) {
    let (s, c1) = a.overflowing_add(b);
    let (s, c2) = s.overflowing_add(carry as u64);
    (s, c1 || c2)
}

/// a − b − borrow and the borrow out.
fn sbb(a: u64, b: u64, borrow: bool) -> (u64, bool) {
    let (d, b1) = a.overflowing_sub(b);
    let (d, b2) = d.overflowing_sub(borrow as u64);
    (d, b1 || b2)
}

/// A [`ScaledSum`] in JSON: a sum in 2^-32 units ([`FixedSum`]) as its units' decimal
/// digits (an `i128`'s digits for every sum an `i128` held, so files written before read
/// back the same); one in other units as `{"unit_exp": -FRAC, "units": "digits"}`. Either
/// form reads into a sum of the same or finer units (Σ Φ(T), once in 2^-32 units, reads
/// from the files written then as the same value in 2^-1074 units).
impl<const LIMBS: usize, const FRAC: u32> Serialize for ScaledSum<LIMBS, FRAC> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let sign = if self.is_negative() { "-" } else { "" };
        let digits = format!("{sign}{}", self.magnitude_digits());
        if FRAC == 32 {
            s.serialize_str(&digits)
        } else {
            use serde::ser::SerializeStruct;
            let mut st = s.serialize_struct("ScaledSum", 2)?;
            st.serialize_field("unit_exp", &-(FRAC as i64))?;
            st.serialize_field("units", &digits)?;
            st.end()
        }
    }
}

impl<'de, const LIMBS: usize, const FRAC: u32> Deserialize<'de> for ScaledSum<LIMBS, FRAC> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Form {
            Digits(String),
            Scaled { unit_exp: i64, units: String },
        }
        let (text, unit_exp) = match Form::deserialize(d)? {
            Form::Digits(t) => (t, -32),
            Form::Scaled { unit_exp, units } => (units, unit_exp),
        };
        let unit =
            unit_exp.checked_neg().and_then(|u| u32::try_from(u).ok()).filter(|&u| u <= FRAC);
        unit.and_then(|u| Self::from_digits(&text, u)).ok_or_else(|| {
            serde::de::Error::custom(format!("'{text}' is not a sum in 2^{unit_exp} units (allowed: units of 2^-{FRAC} or coarser)"))
        })
    }
}

/// Extended reals in JSON: finite values as numbers, ±∞ and NaN as strings ("inf",
/// "-inf", "nan"), so that empty minima and maxima survive a round trip.
mod ext_f64 {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else if v.is_nan() {
            s.serialize_str("nan")
        } else if *v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Num(f64),
        Word(String),
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Repr::deserialize(d)? {
            Repr::Num(x) => Ok(x),
            Repr::Word(w) => match w.as_str() {
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                "nan" => Ok(f64::NAN),
                other => Err(serde::de::Error::custom(format!("'{other}' is not a number"))),
            },
        }
    }
}

/// The statistics of one checkpoint time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointStats {
    /// Φ over the paths alive at this checkpoint.
    pub phi: LogHistogram,
    /// Σ Φ over those paths.
    pub sum: FixedSum,
    /// Per ε: paths with Φ < ε here.
    pub below: Vec<u64>,
    /// Smallest and largest Φ here.
    #[serde(with = "ext_f64")]
    pub min: f64,
    /// See `min`.
    #[serde(with = "ext_f64")]
    pub max: f64,
}

impl CheckpointStats {
    /// No paths yet, with the default Φ bins and `n_eps` thresholds.
    pub fn empty(n_eps: usize) -> Self {
        CheckpointStats {
            phi: LogHistogram::default(),
            sum: FixedSum::default(),
            below: vec![0; n_eps],
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        }
    }

    /// Adds the statistics of other paths at the same checkpoint (same bins).
    pub fn merge(&mut self, o: &CheckpointStats) {
        assert_eq!(self.below.len(), o.below.len(), "thresholds differ");
        self.phi.merge(&o.phi);
        self.sum.merge(&o.sum);
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
        for (x, y) in self.below.iter_mut().zip(&o.below) {
            *x += y;
        }
    }
}

/// The `f32` threshold that decides `x < e` for every `f32` `x` exactly as `(x as f64) < e`
/// does: the smallest `f32` at or above `e` (there is no `f32` between `e` and it).
pub fn f32_below_threshold(e: f64) -> f32 {
    let t = e as f32;
    if (t as f64) < e {
        t.next_up()
    } else {
        t
    }
}

/// Everything the summary reports, reduced path by path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Accumulator {
    /// Thresholds ε.
    pub eps: Vec<f64>,
    /// Edge length of a near-collision.
    pub collision_threshold: f64,
    /// Step length, to turn steps into times.
    pub dt: f64,
    /// Paths seen.
    pub paths: u64,
    /// Paths that failed (non-finite values): counted, never averaged.
    pub failed: u64,
    /// Per checkpoint.
    pub checkpoints: Vec<CheckpointStats>,
    /// Φ(T) of the paths that did not fail.
    pub final_phi: LogHistogram,
    /// Σ Φ(T), exactly.
    pub final_sum: ExactSum,
    /// Smallest Φ(T).
    #[serde(with = "ext_f64")]
    pub final_min: f64,
    /// Largest Φ(T).
    #[serde(with = "ext_f64")]
    pub final_max: f64,
    /// Per ε: paths with Φ(T) < ε.
    pub converged: Vec<u64>,
    /// Per ε: first hitting steps of the paths that ever got below ε.
    pub hits: Vec<StepHistogram>,
    /// Each path's minimum edge length.
    pub min_edge: LogHistogram,
    /// Smallest minimum edge length.
    #[serde(with = "ext_f64")]
    pub min_edge_min: f64,
    /// Largest minimum edge length.
    #[serde(with = "ext_f64")]
    pub min_edge_max: f64,
    /// Paths whose minimum edge length fell below the collision threshold.
    pub near_collision_paths: u64,
}

/// Paths binned together at one checkpoint ([`Accumulator::add_checkpoints_of`]).
const ROWS: usize = 128;

/// Adds checkpoint `k`'s Φ of the paths `rows` (at most [`ROWS`]) to `cp` (of a failed
/// path only when it reached `k`). The values are gathered first, then binned, their
/// extremes and below-ε counts taken in `f32` (exact: `f32` to `f64` keeps the order,
/// and `below_f32` decides as the `f64` compare) and their small terms summed in an
/// `i128` (exact), each in a loop of its own.
fn add_checkpoint_rows(
    cp: &mut CheckpointStats,
    k: usize,
    below_f32: &[f32],
    slots: &F32Slots,
    rows: &[PathRow<'_>],
    checkpoint_every: u64,
) {
    assert!(rows.len() <= ROWS, "{} paths in one chunk", rows.len());
    let mut buf = [0f32; ROWS];
    let mut n = 0;
    for row in rows {
        // A failed path's checkpoints from its failing step on were never written.
        if row.failed && (k as u64) * checkpoint_every >= row.final_step {
            continue;
        }
        let x = row.phi[k];
        buf[n] = x;
        n += x.is_finite() as usize;
    }
    let xs = &buf[..n];
    for &x in xs {
        cp.phi.add_to_slot(slots.slot(x), 1);
    }
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for &x in xs {
        lo = if x < lo { x } else { lo };
        hi = if x > hi { x } else { hi };
    }
    cp.min = cp.min.min(lo as f64);
    cp.max = cp.max.max(hi as f64);
    for (b, &t) in cp.below.iter_mut().zip(below_f32) {
        *b += xs.iter().map(|&x| (x < t) as u64).sum::<u64>();
    }
    let mut units = 0i128;
    for &x in xs {
        match FixedSum::small_units(x as f64) {
            Some(t) => units += t as i128,
            None => cp.sum.add(x as f64),
        }
    }
    cp.sum.add_units(units);
}

/// One path's numbers, as any backend reports them.
#[derive(Clone, Debug, PartialEq)]
pub struct PathRow<'a> {
    /// Φ at each checkpoint (only those reached when the path failed).
    pub phi: &'a [f32],
    /// Φ(T).
    pub final_phi: f64,
    /// Per ε: first step with Φ < ε.
    pub hit_step: &'a [Option<u64>],
    /// Minimum edge length.
    pub min_edge: f64,
    /// Non-finite values appeared.
    pub failed: bool,
    /// Last step completed.
    pub final_step: u64,
}

impl Accumulator {
    /// An empty accumulator for `n_checkpoints` checkpoints of every `checkpoint_every`
    /// steps, `steps` in all.
    pub fn new(
        eps: &[f64],
        collision_threshold: f64,
        dt: f64,
        steps: u64,
        n_checkpoints: usize,
    ) -> Self {
        let cp = CheckpointStats::empty(eps.len());
        Accumulator {
            eps: eps.to_vec(),
            collision_threshold,
            dt,
            paths: 0,
            failed: 0,
            checkpoints: vec![cp; n_checkpoints],
            final_phi: LogHistogram::default(),
            final_sum: ExactSum::default(),
            final_min: f64::INFINITY,
            final_max: f64::NEG_INFINITY,
            converged: vec![0; eps.len()],
            hits: vec![StepHistogram::new(steps, 10_000); eps.len()],
            min_edge: LogHistogram::new(-12, 4, 100),
            min_edge_min: f64::INFINITY,
            min_edge_max: f64::NEG_INFINITY,
            near_collision_paths: 0,
        }
    }

    /// Adds one path. A failed path is only counted; checkpoints it reached before failing
    /// still count at those times.
    pub fn add(&mut self, row: &PathRow<'_>, checkpoint_every: u64) {
        self.add_checkpoints(row, checkpoint_every);
        self.add_outcome(row);
    }

    /// Adds one path's Φ at the checkpoints (the checkpoints it reached, when it failed).
    pub fn add_checkpoints(&mut self, row: &PathRow<'_>, checkpoint_every: u64) {
        self.add_checkpoints_of(std::slice::from_ref(row), checkpoint_every);
    }

    /// Adds the checkpoints of many paths, with the same result as
    /// [`Accumulator::add_checkpoints`] for each of `rows` (counts, integer sums, min and
    /// max do not depend on the order). It goes a block of checkpoints at a time over all
    /// the paths, so that those checkpoints' bins stay in cache: path by path, each of a
    /// long run's many checkpoints was a cache miss, and adding 1e5 checkpoints took ten
    /// times as long as stepping the paths.
    pub fn add_checkpoints_of(&mut self, rows: &[PathRow<'_>], checkpoint_every: u64) {
        // Up to 64 checkpoints' bins fit in a core's L2, and each path's 64 values are
        // four cache lines (16 went 1.1x slower at 1e5 checkpoints, 256 no faster). The
        // blocks are independent, so they are shared out among the threads with no copy
        // of the bins; there are a multiple of the threads of them, of equal size (101
        // checkpoints in blocks of 64 and 37 kept one of two threads idle a third of the
        // time). Within a block, ROWS paths at a time, one checkpoint after the other, so
        // that each checkpoint's bins and sums stay in registers and L1 over those paths
        // (path by path through the block: 1.1x slower with 1000 checkpoints; a tile of
        // the values copied checkpoint by checkpoint first: no faster).
        use rayon::prelude::*;
        let n = self.checkpoints.len();
        let Some(first) = self.checkpoints.first() else { return };
        let blocks = n.div_ceil(64).next_multiple_of(rayon::current_num_threads().max(1));
        let block_len = n.div_ceil(blocks);
        let slots = first.phi.f32_slots();
        let below: Vec<f32> = self.eps.iter().map(|&e| f32_below_threshold(e)).collect();
        self.checkpoints.par_chunks_mut(block_len).enumerate().for_each(|(b, block)| {
            for chunk in rows.chunks(ROWS) {
                for (i, cp) in block.iter_mut().enumerate() {
                    add_checkpoint_rows(
                        cp,
                        b * block_len + i,
                        &below,
                        &slots,
                        chunk,
                        checkpoint_every,
                    );
                }
            }
        });
    }

    /// Adds the checkpoints of paths reduced elsewhere (e.g. binned on a device), one
    /// [`CheckpointStats`] per checkpoint with this accumulator's bins; their paths'
    /// outcomes go in with [`Accumulator::add_outcome`].
    pub fn merge_checkpoints(&mut self, checkpoints: &[CheckpointStats]) {
        assert_eq!(self.checkpoints.len(), checkpoints.len(), "checkpoints differ");
        for (a, b) in self.checkpoints.iter_mut().zip(checkpoints) {
            a.merge(b);
        }
    }

    /// Counts one path and adds what it ended with (Φ(T), hitting steps, minimum edge
    /// length), unless it failed.
    pub fn add_outcome(&mut self, row: &PathRow<'_>) {
        self.paths += 1;
        if row.failed || !row.final_phi.is_finite() {
            self.failed += 1;
            return;
        }
        self.final_phi.add(row.final_phi);
        self.final_sum.add(row.final_phi);
        self.final_min = self.final_min.min(row.final_phi);
        self.final_max = self.final_max.max(row.final_phi);
        for (k, &e) in self.eps.iter().enumerate() {
            self.converged[k] += (row.final_phi < e) as u64;
            if let Some(s) = row.hit_step[k] {
                self.hits[k].add(s);
            }
        }
        self.min_edge.add(row.min_edge);
        self.min_edge_min = self.min_edge_min.min(row.min_edge);
        self.min_edge_max = self.min_edge_max.max(row.min_edge);
        self.near_collision_paths += (row.min_edge < self.collision_threshold) as u64;
    }

    /// An empty accumulator with the same bins (for merging into).
    pub fn cleared(&self) -> Accumulator {
        let mut e = self.clone();
        e.paths = 0;
        e.failed = 0;
        for cp in &mut e.checkpoints {
            cp.phi = cp.phi.cleared();
            cp.sum = FixedSum::default();
            cp.below.iter_mut().for_each(|c| *c = 0);
            cp.min = f64::INFINITY;
            cp.max = f64::NEG_INFINITY;
        }
        for h in [&mut e.final_phi, &mut e.min_edge] {
            *h = h.cleared();
        }
        e.final_sum = ExactSum::default();
        e.final_min = f64::INFINITY;
        e.final_max = f64::NEG_INFINITY;
        e.converged.iter_mut().for_each(|c| *c = 0);
        e.hits.iter_mut().for_each(|h| h.counts.iter_mut().for_each(|c| *c = 0));
        e.min_edge_min = f64::INFINITY;
        e.min_edge_max = f64::NEG_INFINITY;
        e.near_collision_paths = 0;
        e
    }

    /// Adds another accumulator of the same scenario.
    pub fn merge(&mut self, o: &Accumulator) {
        assert_eq!(self.eps, o.eps, "thresholds differ");
        assert_eq!(self.checkpoints.len(), o.checkpoints.len(), "checkpoints differ");
        self.paths += o.paths;
        self.failed += o.failed;
        for (a, b) in self.checkpoints.iter_mut().zip(&o.checkpoints) {
            a.merge(b);
        }
        self.final_phi.merge(&o.final_phi);
        self.final_sum.merge(&o.final_sum);
        self.final_min = self.final_min.min(o.final_min);
        self.final_max = self.final_max.max(o.final_max);
        for k in 0..self.eps.len() {
            self.converged[k] += o.converged[k];
            self.hits[k].merge(&o.hits[k]);
        }
        self.min_edge.merge(&o.min_edge);
        self.min_edge_min = self.min_edge_min.min(o.min_edge_min);
        self.min_edge_max = self.min_edge_max.max(o.min_edge_max);
        self.near_collision_paths += o.near_collision_paths;
    }

    /// Checks that the numbers could come from `paths` paths: every count within what
    /// the paths allow, every histogram's total its count, every array of its length.
    /// Returns the field and what is wrong (for a file read back, e.g. a shard).
    pub fn validate(&self, paths: u64) -> std::result::Result<(), String> {
        let total =
            |counts: &[u64], extra: &[u64], what: &str| -> std::result::Result<u64, String> {
                counts
                    .iter()
                    .chain(extra)
                    .try_fold(0u64, |a, &c| a.checked_add(c))
                    .ok_or_else(|| format!("{what}: counts overflow"))
            };
        let log_ok = |h: &LogHistogram, what: &str| -> std::result::Result<u64, String> {
            let expected = (h.hi_exp as i64 - h.lo_exp as i64) * h.per_decade as i64;
            if h.per_decade == 0 || expected <= 0 || expected > 1 << 20 {
                return Err(format!(
                    "{what}: no bins for exponents {}..{} at {} per decade",
                    h.lo_exp, h.hi_exp, h.per_decade
                ));
            }
            let (first, counts) = h.span();
            if first.saturating_add(counts.len()) as i64 > expected {
                return Err(format!(
                    "{what}: counts for bins {first}..{} where exponents {}..{} at {} per decade make {expected}",
                    first.saturating_add(counts.len()),
                    h.lo_exp,
                    h.hi_exp,
                    h.per_decade
                ));
            }
            total(counts, &[h.underflow, h.overflow], what)
        };
        let at_most = |v: u64, max: u64, what: &str| {
            if v > max {
                Err(format!("{what} = {v} exceeds {max}"))
            } else {
                Ok(())
            }
        };
        let n_eps = self.eps.len();
        if self.paths != paths {
            return Err(format!("paths = {} where the file holds {paths}", self.paths));
        }
        if self.converged.len() != n_eps || self.hits.len() != n_eps {
            return Err(format!(
                "converged/hits hold {}/{} entries for {n_eps} thresholds",
                self.converged.len(),
                self.hits.len()
            ));
        }
        at_most(self.failed, paths, "failed")?;
        let ok = paths - self.failed;
        let finals = log_ok(&self.final_phi, "final_phi")?;
        if finals != ok {
            return Err(format!("final_phi counts {finals} paths where {ok} did not fail"));
        }
        let edges = log_ok(&self.min_edge, "min_edge")?;
        if edges != ok {
            return Err(format!("min_edge counts {edges} paths where {ok} did not fail"));
        }
        sum_ok(&self.final_sum, "final_sum")?;
        at_most(self.near_collision_paths, ok, "near_collision_paths")?;
        for k in 0..n_eps {
            at_most(self.converged[k], ok, &format!("converged[{k}]"))?;
            let h = &self.hits[k];
            if h.width == 0 || h.counts.is_empty() {
                return Err(format!("hits[{k}]: {} bins of width {}", h.counts.len(), h.width));
            }
            at_most(
                total(&h.counts, &[], &format!("hits[{k}]"))?,
                ok,
                &format!("hits[{k}] total"),
            )?;
        }
        for (c, cp) in self.checkpoints.iter().enumerate() {
            let n = log_ok(&cp.phi, &format!("checkpoints[{c}].phi"))?;
            at_most(n, paths, &format!("checkpoints[{c}].phi total"))?;
            if cp.below.len() != n_eps {
                return Err(format!(
                    "checkpoints[{c}].below holds {} entries for {n_eps} thresholds",
                    cp.below.len()
                ));
            }
            for (k, &b) in cp.below.iter().enumerate() {
                at_most(b, n, &format!("checkpoints[{c}].below[{k}]"))?;
            }
            sum_ok(&cp.sum, &format!("checkpoints[{c}].sum"))?;
        }
        Ok(())
    }

    /// Checks that `other` has the same thresholds, checkpoints and bins as `self` (so
    /// that [`Accumulator::merge`] can add them).
    pub fn check_same_bins(&self, other: &Accumulator) -> std::result::Result<(), String> {
        let shape = |a: &Accumulator| {
            (
                a.eps.clone(),
                a.checkpoints
                    .iter()
                    .map(|c| (c.phi.lo_exp, c.phi.hi_exp, c.phi.per_decade))
                    .collect::<Vec<_>>(),
                (a.final_phi.lo_exp, a.final_phi.hi_exp, a.final_phi.per_decade),
                (a.min_edge.lo_exp, a.min_edge.hi_exp, a.min_edge.per_decade),
                a.hits.iter().map(|h| (h.width, h.counts.len())).collect::<Vec<_>>(),
            )
        };
        if shape(self) != shape(other) {
            // Φ's bins are this build's, not the scenario's: say so where they differ.
            let bins = |h: &LogHistogram| (h.lo_exp, h.hi_exp, h.per_decade);
            if let Some(h) = other
                .checkpoints
                .iter()
                .map(|c| &c.phi)
                .chain([&other.final_phi])
                .find(|h| bins(h) != bins(&self.final_phi))
            {
                return Err(format!(
                    "its Φ histograms have bins from 1e{} to 1e{} at {} per decade where this version's run from 1e{} to 1e{} at {} \
                     (written by another version of formation-ensemble: run it again with this one)",
                    h.lo_exp, h.hi_exp, h.per_decade, self.final_phi.lo_exp, self.final_phi.hi_exp, self.final_phi.per_decade
                ));
            }
            return Err(
                "its thresholds, checkpoints or histogram bins differ from the scenario's".into()
            );
        }
        if self.dt.to_bits() != other.dt.to_bits()
            || self.collision_threshold.to_bits() != other.collision_threshold.to_bits()
        {
            return Err("its dt or collision threshold differs from the scenario's".into());
        }
        Ok(())
    }

    /// Paths that did not fail.
    pub fn ok(&self) -> u64 {
        self.paths - self.failed
    }

    /// The convergence numbers of threshold `k`: (converged, probability, Wilson 95%).
    pub fn convergence(&self, k: usize) -> (u64, f64, (f64, f64)) {
        let c = self.converged[k];
        (c, c as f64 / self.paths.max(1) as f64, wilson_interval(c, self.paths, Z95))
    }

    /// The 10/50/90% quantiles of the first time Φ < ε_k, or `None` when no path got there.
    pub fn hit_time_quantiles(&self, k: usize) -> Option<[f64; 3]> {
        let h = &self.hits[k];
        (h.total() > 0).then(|| [0.1, 0.5, 0.9].map(|q| h.quantile(q) * self.dt))
    }

    /// min, 5/25/50/75/95%, max of Φ(T).
    pub fn final_quantiles(&self) -> [f64; 7] {
        let (lo, hi) = (self.final_min, self.final_max);
        if self.ok() == 0 {
            return [f64::NAN; 7];
        }
        [
            lo,
            self.final_phi.quantile(0.05, lo, hi),
            self.final_phi.quantile(0.25, lo, hi),
            self.final_phi.quantile(0.5, lo, hi),
            self.final_phi.quantile(0.75, lo, hi),
            self.final_phi.quantile(0.95, lo, hi),
            hi,
        ]
    }

    /// 5/50/95% of the paths' minimum edge lengths.
    pub fn min_edge_quantiles(&self) -> [f64; 3] {
        [0.05, 0.5, 0.95].map(|q| self.min_edge.quantile(q, self.min_edge_min, self.min_edge_max))
    }
}

/// The Wilson score interval for `k` successes in `n` trials at normal quantile `z`
/// (1.959964 for 95%). Returns `(low, high)`; `(0, 1)` when `n = 0`.
pub fn wilson_interval(k: u64, n: u64, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n = n as f64;
    let p = k as f64 / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    // At k = 0 and k = n the bounds are exactly 0 and 1; keep rounding from moving them.
    let lo = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if k as f64 == n { 1.0 } else { (centre + half).min(1.0) };
    (lo, hi)
}

/// The 95% normal quantile.
pub const Z95: f64 = 1.959_963_984_540_054;

/// The `q`-quantile of sorted data (linear interpolation between order statistics).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Largest `n·m` for which [`ks_two_sample`] computes the exact p-value (about 10 ms);
/// beyond it the asymptotic one is close (3% of itself at 3000 paths against 3000).
pub const KS_EXACT_MAX_PRODUCT: usize = 10_000_000;

/// The two-sample Kolmogorov–Smirnov statistic D and its p-value: exact (for samples
/// without ties, [`ks_exact_p`]) where `n·m ≤` [`KS_EXACT_MAX_PRODUCT`], else asymptotic
/// with Stephens' small-sample correction, which is too small for a few paths (1 path
/// against 1 gave 0.29 where any two distinct values give D = 1, p = 1). NaNs are ignored.
pub fn ks_two_sample(a: &[f64], b: &[f64]) -> (f64, f64) {
    let mut x: Vec<f64> = a.iter().copied().filter(|v| !v.is_nan()).collect();
    let mut y: Vec<f64> = b.iter().copied().filter(|v| !v.is_nan()).collect();
    if x.is_empty() || y.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    x.sort_by(f64::total_cmp);
    y.sort_by(f64::total_cmp);
    let (n, m) = (x.len(), y.len());
    let (mut i, mut j, mut d) = (0usize, 0usize, 0f64);
    while i < n && j < m {
        let v = x[i].min(y[j]);
        while i < n && x[i] <= v {
            i += 1;
        }
        while j < m && y[j] <= v {
            j += 1;
        }
        d = d.max((i as f64 / n as f64 - j as f64 / m as f64).abs());
    }
    if n.saturating_mul(m) <= KS_EXACT_MAX_PRODUCT {
        return (d, ks_exact_p(d, n, m));
    }
    let en = ((n * m) as f64 / (n + m) as f64).sqrt();
    let lambda = (en + 0.12 + 0.11 / en) * d;
    (d, kolmogorov_q(lambda))
}

/// P(D ≥ d) for two samples of sizes `n` and `m` from one continuous distribution: one
/// minus the chance that the merged, sorted sample, read as a walk that takes the `n`
/// and `m` values in random order (each ordering of the C(n+m, n) alike), keeps the two
/// empirical distributions closer than `d` at every step (O(n·m); probabilities rather
/// than path counts, so that nothing overflows or underflows where it matters).
pub fn ks_exact_p(d: f64, n: usize, m: usize) -> f64 {
    if n == 0 || m == 0 {
        return f64::NAN;
    }
    // D takes values k/(n·m): anything at or above d, less rounding, counts as reaching d.
    let (nf, mf) = (n as f64, m as f64);
    let q = (0.5 + (d * nf * mf - 1e-7).floor()) / (nf * mf);
    let inside = |i: usize, j: usize| (i as f64 / nf - j as f64 / mf).abs() <= q;
    // u[j]: the chance of reaching (i, j) inside the band, row i over row i − 1.
    let mut u = vec![0.0f64; m + 1];
    for i in 0..=n {
        for j in 0..=m {
            if !inside(i, j) {
                u[j] = 0.0;
                continue;
            }
            // From (i − 1, j) by an x: n − i + 1 x's and m − j y's were left.
            let from_x =
                if i > 0 { u[j] * (n - i + 1) as f64 / (n - i + 1 + m - j) as f64 } else { 0.0 };
            // From (i, j − 1) by a y: n − i x's and m − j + 1 y's were left.
            let from_y = if j > 0 {
                u[j - 1] * (m - j + 1) as f64 / (n - i + m - j + 1) as f64
            } else {
                0.0
            };
            u[j] = if i == 0 && j == 0 { 1.0 } else { from_x + from_y };
        }
    }
    (1.0 - u[m]).clamp(0.0, 1.0)
}

/// Q_KS(λ) = 2 Σ_{k≥1} (−1)^{k−1} exp(−2k²λ²), the Kolmogorov survival function.
pub fn kolmogorov_q(lambda: f64) -> f64 {
    if lambda < 1e-3 {
        return 1.0;
    }
    let mut sum = 0.0;
    for k in 1..=100 {
        let term = (-2.0 * (k * k) as f64 * lambda * lambda).exp();
        sum += if k % 2 == 1 { term } else { -term };
        if term < 1e-16 {
            break;
        }
    }
    (2.0 * sum).clamp(0.0, 1.0)
}

/// The z statistic of the difference of two independent proportions `p2 − p1` (sample
/// sizes `n1`, `n2`): 0 when both are equal and certain, ±∞ when they differ but neither
/// varies.
pub fn two_proportion_z(p1: f64, n1: u64, p2: f64, n2: u64) -> f64 {
    let (n1, n2) = (n1.max(1) as f64, n2.max(1) as f64);
    let se = (p1 * (1.0 - p1) / n1 + p2 * (1.0 - p2) / n2).sqrt();
    if se > 0.0 {
        (p2 - p1) / se
    } else if p1 == p2 {
        0.0
    } else {
        f64::INFINITY.copysign(p2 - p1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_histogram_quantiles_are_within_a_bin() {
        let mut h = LogHistogram::default();
        let xs: Vec<f64> = (1..=10_000).map(|k| 1e-6 * (k as f64).powf(1.7)).collect();
        for &x in &xs {
            h.add(x);
        }
        for q in [0.05, 0.25, 0.5, 0.75, 0.95] {
            let exact = quantile_sorted(&xs, q);
            let approx = h.quantile(q, xs[0], xs[xs.len() - 1]);
            assert!((approx / exact - 1.0).abs() < 0.012, "q {q}: {approx} vs {exact}");
        }
        h.add(0.0);
        h.add(1e12);
        h.add(1e38);
        assert_eq!((h.underflow, h.overflow, h.total()), (1, 1, 10_003));
        assert_eq!(h.count(2800), 1);
    }

    #[test]
    fn f32_thresholds_bin_every_f32_as_the_host_does() {
        let h = LogHistogram::default();
        let t = h.f32_thresholds();
        assert_eq!(t.len(), h.n_slots() - 1);
        assert!(t.windows(2).all(|w| w[0] < w[1]));
        let by_thresholds = |x: f32| t.partition_point(|&u| u <= x);
        // Around every threshold (where a slot changes), 64 ulp either side…
        for &u in &t {
            for d in -64i64..=64 {
                let x = f32::from_bits((u.to_bits() as i64 + d) as u32);
                assert_eq!(by_thresholds(x), h.slot(x as f64), "{x:e} near {u:e}");
            }
        }
        // …and across the whole range, subnormals and ∞ included.
        for b in (0..=f32::INFINITY.to_bits()).step_by(9973) {
            let x = f32::from_bits(b);
            assert_eq!(by_thresholds(x), h.slot(x as f64), "{x:e}");
        }
        assert_eq!(by_thresholds(-1.0), 0);
    }

    #[test]
    fn a_histogram_holds_only_the_bins_from_its_lowest_count_to_its_highest() {
        let mut h = LogHistogram::default();
        assert_eq!(h.span(), (0, &[][..]));
        // Values in one decade, 1 to 10: the bins 1600 .. 1700 at most.
        for k in 0..500 {
            h.add(1.0 + 9.0 * k as f64 / 500.0);
        }
        let (first, counts) = h.span();
        assert_eq!(first, 1600);
        assert!(
            counts.len() <= 100 && counts[0] > 0 && counts[counts.len() - 1] > 0,
            "{}",
            counts.len()
        );
        // A count below the span and one above widen it; counts of 0 do not.
        let mut wide = h.clone();
        wide.add(1e-3);
        wide.add(1e4);
        wide.add_to_slot(5, 0);
        wide.add_to_slot(2300, 0);
        assert_eq!(wide.span().0, 1300);
        assert_eq!(wide.span().0 + wide.span().1.len(), 2001);
        assert_eq!(
            (wide.count(1300), wide.count(2000), wide.count(1450), wide.total()),
            (1, 1, 0, 502)
        );
        // Merging in either order gives the same fields, so the same file.
        let mut low = LogHistogram::default();
        low.add(1e-3);
        let mut high = LogHistogram::default();
        high.add(1e4);
        let (mut a, mut b) = (h.clone(), low.clone());
        a.merge(&low);
        a.merge(&high);
        b.merge(&high);
        b.merge(&h);
        assert_eq!(a, wide);
        assert_eq!(b, wide);
        assert_eq!(serde_json::to_string(&a).unwrap(), serde_json::to_string(&b).unwrap());
        assert_eq!(
            serde_json::from_str::<LogHistogram>(&serde_json::to_string(&a).unwrap()).unwrap(),
            a
        );
    }

    #[test]
    fn a_histogram_written_with_every_bin_reads_back_as_its_span() {
        // Files written before only the span was kept (shards, resumable runs) hold a
        // count for every bin and no `first`.
        let mut h = LogHistogram::default();
        h.add(0.5);
        h.add(0.5);
        h.add(3e-7);
        h.add(0.0);
        let dense: Vec<u64> = (0..h.n_bins()).map(|k| h.count(k)).collect();
        let old = format!(
            r#"{{"lo_exp":-16,"hi_exp":38,"per_decade":100,"counts":{dense:?},"underflow":1,"overflow":0}}"#
        );
        let read: LogHistogram = serde_json::from_str(&old).unwrap();
        assert_eq!(read, h);
        // Zero ends and an empty histogram too.
        let empty: LogHistogram =
            serde_json::from_str(r#"{"lo_exp":-16,"hi_exp":38,"per_decade":100,"first":7,"counts":[0,0],"underflow":0,"overflow":0}"#)
                .unwrap();
        assert_eq!(empty, LogHistogram::default());
    }

    #[test]
    fn statistics_of_other_bins_are_refused_naming_them() {
        let acc = Accumulator::new(&[0.1], 0.05, 0.01, 100, 2);
        // As a version with bins up to 1e8 wrote them.
        let mut text = serde_json::to_value(&acc).unwrap();
        for c in 0..2 {
            text["checkpoints"][c]["phi"]["hi_exp"] = serde_json::json!(8);
        }
        text["final_phi"]["hi_exp"] = serde_json::json!(8);
        let old: Accumulator = serde_json::from_value(text).unwrap();
        let e = acc.check_same_bins(&old).unwrap_err();
        assert!(
            e.starts_with(
                "its Φ histograms have bins from 1e-16 to 1e8 at 100 per decade where this version's run from 1e-16 to 1e38 at 100"
            ),
            "{e}"
        );
        acc.check_same_bins(&acc.cleared()).unwrap();
        // Other thresholds are the scenario's.
        let e = acc.check_same_bins(&Accumulator::new(&[0.2], 0.05, 0.01, 100, 2)).unwrap_err();
        assert!(e.starts_with("its thresholds, checkpoints"), "{e}");
    }

    #[test]
    fn counts_past_the_last_bin_are_refused_by_name() {
        let mut acc = Accumulator::new(&[0.1], 0.05, 0.01, 100, 2);
        acc.add(
            &PathRow {
                phi: &[0.5, 0.05],
                final_phi: 0.05,
                hit_step: &[Some(3)],
                min_edge: 0.5,
                failed: false,
                final_step: 100,
            },
            50,
        );
        acc.validate(1).unwrap();
        let mut text = serde_json::to_value(&acc).unwrap();
        text["checkpoints"][1]["phi"]["first"] = serde_json::json!(5400);
        let bad: Accumulator = serde_json::from_value(text).unwrap();
        let e = bad.validate(1).unwrap_err();
        assert!(e.starts_with("checkpoints[1].phi: counts for bins 5400..5401 where exponents -16..38 at 100 per decade make 5400"), "{e}");
    }

    #[test]
    fn fixed_sums_round_half_away_from_zero() {
        let halves = (0..2000i64).flat_map(|k| {
            let v = (k * 7919 - 4_000_000) as f64 + 0.5;
            [v, v - 1e-6, v + 1e-6, v.next_up(), v.next_down()]
        });
        let edges = [
            0.0,
            -0.0,
            4503599627370495.5,
            4503599627370496.0,
            -4503599627370495.5,
            9.3e18,
            -9.3e18,
            1e30,
            f64::NAN,
        ];
        for v in halves.chain(edges) {
            let x = v / FixedSum::SCALE;
            let mut s = FixedSum::default();
            s.add(x);
            let expected = if v.is_nan() { 0 } else { (x * FixedSum::SCALE).round() as i128 };
            assert_eq!(s.units(), Some(expected), "{v}");
            // The small values' units, summed apart and added at once, are the same.
            if let Some(t) = FixedSum::small_units(x) {
                let mut apart = FixedSum::default();
                apart.add_units(t as i128 + expected);
                s.add(x);
                assert_eq!(apart, s, "{v}");
            } else {
                assert!(v.is_nan() || v.abs() >= 4503599627370496.0, "{v} has small units");
            }
        }
    }

    /// The terms `xs[i]` for `i` in `order`, added one by one.
    fn sum_in_order<const L: usize, const F: u32>(xs: &[f64], order: &[usize]) -> ScaledSum<L, F> {
        let mut s = ScaledSum::default();
        order.iter().for_each(|&i| s.add(xs[i]));
        s
    }

    /// The sum of 8 terms, checked to be the same bits backwards-shuffled and as two merged halves.
    fn order_free_sum<const L: usize, const F: u32>(xs: &[f64; 8]) -> ScaledSum<L, F> {
        let forward = sum_in_order(xs, &[0, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(sum_in_order(xs, &[7, 4, 6, 5, 3, 1, 0, 2]), forward);
        let mut halves: ScaledSum<L, F> = sum_in_order(xs, &[1, 3, 5, 7]);
        halves.merge(&sum_in_order(xs, &[0, 2, 4, 6]));
        assert_eq!(halves, forward);
        forward
    }

    #[test]
    fn fixed_sums_hold_any_finite_value_in_any_order() {
        // Φ of blown-up paths (past 4e28, where an i128 of 2^-32 units wrapped), with
        // ordinary ones, f64's largest and a value with bits below 2^-32.
        let xs = [
            3.0552221e34,
            6.2266206e34,
            18.5,
            1e-12,
            1.7976931348623157e308,
            2.5,
            4.1e28,
            1.0 + 2f64.powi(-40),
        ];
        let sum_of = |order: &[usize]| sum_in_order::<18, 32>(&xs, order);
        let forward: FixedSum = order_free_sum(&xs);
        // Without f64::MAX the value is the real sum, to f64's precision.
        let finite = sum_of(&[0, 1, 2, 3, 5, 6, 7]);
        let exact = 3.0552221e34 + 6.2266206e34 + 4.1e28 + 22.0;
        assert!((finite.value() / exact - 1.0).abs() < 1e-15, "{}", finite.value());
        assert!(
            !finite.is_negative()
                && finite.units().is_none()
                && finite.exceeds_bits(140)
                && !finite.exceeds_bits(160)
        );
        assert!(
            forward.value() == f64::MAX
                && forward.exceeds_bits(1050)
                && !forward.exceeds_bits(1100),
            "{}",
            forward.value()
        );
        // Adding the negatives takes it back to 0 (non-finite values add nothing).
        let mut back = finite;
        [0, 1, 2, 3, 5, 6, 7].iter().for_each(|&i| back.add(-xs[i]));
        back.add(f64::INFINITY);
        back.add(f64::NAN);
        assert_eq!(back, FixedSum::default());
        back.add(-2.5);
        assert!(back.is_negative());
        assert_eq!((back.value(), back.units()), (-2.5, Some(-10_737_418_240)));
    }

    #[test]
    fn fixed_sums_are_written_as_their_digits_and_read_back() {
        let mut big = FixedSum::default();
        big.add(6.2266206e34);
        big.add(0.75);
        let mut negative = FixedSum::default();
        negative.add(-1.5e30);
        for s in [FixedSum::default(), big, negative, FixedSum::from_units(u128::MAX)] {
            let text = serde_json::to_string(&s).unwrap();
            assert_eq!(serde_json::from_str::<FixedSum>(&text).unwrap(), s, "{text}");
        }
        // The digits of the units: 0.75 · 2^32 and 6.2266206e34 · 2^32 (exactly).
        let mut small = FixedSum::default();
        small.add(0.75);
        assert_eq!(serde_json::to_string(&small).unwrap(), r#""3221225472""#);
        assert_eq!(
            serde_json::to_string(&big).unwrap(),
            r#""267431318415998971635235508796889329022533632""#
        );
        assert_eq!(
            serde_json::to_string(&FixedSum::from_units(u128::MAX)).unwrap(),
            format!(r#""{}""#, u128::MAX)
        );
        // Files written when the sum was an i128 hold its digits.
        assert_eq!(
            serde_json::from_str::<FixedSum>(r#""-170141183460469231731687303715884105728""#)
                .unwrap()
                .units(),
            Some(i128::MIN)
        );
        for bad in [
            r#""""#,
            r#""-""#,
            r#""12a""#,
            r#""+5""#,
            r#""1e5""#,
            &format!(r#""{}""#, "9".repeat(400)),
        ] {
            assert!(serde_json::from_str::<FixedSum>(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn exact_sums_keep_every_bit_of_every_term_in_any_order() {
        // Φ(T) of paths that all ended near 1e-27 (a sum in 2^-32 units rounded each to 0),
        // with subnormals, f64's largest and a blown-up path's.
        let xs = [
            1.078e-27,
            1.192e-27,
            5e-324,
            2.2250738585072014e-308,
            1.7976931348623157e308,
            3.0552221e34,
            0.75,
            1e-12,
        ];
        let sum_of = |order: &[usize]| sum_in_order::<35, 1074>(&xs, order);
        let forward: ExactSum = order_free_sum(&xs);
        assert_eq!(forward.value(), f64::MAX);
        assert!(!forward.exceeds_bits(ExactSum::MAX_BITS));
        // The small ones alone: their real sum, and each single term exactly.
        let tiny = sum_of(&[0, 1]);
        assert!((tiny.value() / (1.078e-27 + 1.192e-27) - 1.0).abs() < 1e-15, "{:e}", tiny.value());
        for &x in &xs[..4] {
            assert_eq!(sum_of(&[xs.iter().position(|&y| y == x).unwrap()]).value(), x);
        }
        assert_eq!(sum_of(&[2]).units(), Some(1));
        // Their negatives take it back to 0; non-finite terms add nothing.
        let mut back = forward;
        xs.iter().for_each(|&x| back.add(-x));
        back.add(f64::NAN);
        back.add(f64::NEG_INFINITY);
        assert_eq!(back, ExactSum::default());
        back.add(-5e-324);
        assert!(back.is_negative() && back.value() == -5e-324);
        // A sum in 2^-32 units rounds the same terms away.
        let mut coarse = FixedSum::default();
        coarse.add(1.078e-27);
        assert_eq!(coarse, FixedSum::default());
    }

    #[test]
    fn fixed_sums_of_any_unit_round_half_away_from_zero() {
        // 2^-32 units through the bits as through the fast path.
        for x in [
            1.5 / FixedSum::SCALE,
            2.5 / FixedSum::SCALE,
            -2.5 / FixedSum::SCALE,
            0.49999 / FixedSum::SCALE,
            3e-20,
            1e-300,
            5e-324,
        ] {
            let mut s = FixedSum::default();
            s.add(x);
            assert_eq!(s.units(), FixedSum::small_units(x).map(|t| t as i128), "{x:e}");
        }
        // 2^-1074 units: every finite f64 is whole.
        let mut s = ExactSum::default();
        s.add(3.0 * 5e-324);
        assert_eq!(s.units(), Some(3));
    }

    #[test]
    fn exact_sums_are_written_with_their_unit_and_read_files_written_in_2_pow_minus_32() {
        let mut s = ExactSum::default();
        s.add(1.078e-27);
        s.add(6.2266206e34);
        let text = serde_json::to_string(&s).unwrap();
        assert!(text.starts_with(r#"{"unit_exp":-1074,"units":""#), "{text}");
        assert_eq!(serde_json::from_str::<ExactSum>(&text).unwrap(), s);
        let mut negative = ExactSum::default();
        negative.add(-1.5e300);
        assert_eq!(
            serde_json::from_str::<ExactSum>(&serde_json::to_string(&negative).unwrap()).unwrap(),
            negative
        );
        // Σ Φ(T) as files wrote it before (2^-32 units): the same value, exactly.
        for x in [0.75, 6.2266206e34, 1.7976931348623157e308] {
            let mut old = FixedSum::default();
            old.add(x);
            old.add(x);
            let mut new = ExactSum::default();
            new.add(x);
            new.add(x);
            assert_eq!(
                serde_json::from_str::<ExactSum>(&serde_json::to_string(&old).unwrap()).unwrap(),
                new,
                "{x}"
            );
        }
        assert_eq!(serde_json::from_str::<ExactSum>(r#""-3221225472""#).unwrap().value(), -0.75);
        // A finer unit than the sum's, or digits that do not fit, are refused.
        let e = serde_json::from_str::<FixedSum>(r#"{"unit_exp":-1074,"units":"1"}"#)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("'1' is not a sum in 2^-1074 units (allowed: units of 2^-32 or coarser)"),
            "{e}"
        );
        for bad in [
            r#"{"unit_exp":-1074,"units":"12a"}"#.to_string(),
            r#"{"unit_exp":-9223372036854775808,"units":"1"}"#.to_string(),
            r#"{"unit_exp":5,"units":"1"}"#.to_string(),
            format!(r#"{{"unit_exp":-1074,"units":"{}"}}"#, "9".repeat(680)),
            format!(r#""{}""#, "9".repeat(365)),
        ] {
            assert!(serde_json::from_str::<ExactSum>(&bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_slot_table_bins_every_f32_as_the_host_does() {
        let h = LogHistogram::default();
        let table = h.f32_slots();
        // Around every threshold, 64 ulp either side…
        for &u in &h.f32_thresholds() {
            for d in -64i64..=64 {
                let x = f32::from_bits((u.to_bits() as i64 + d) as u32);
                assert_eq!(table.slot(x), h.slot(x as f64), "{x:e} near {u:e}");
            }
        }
        // …across the whole range, subnormals, ∞ and each table cell's first value
        // included, and what underflows.
        for b in (0..=f32::INFINITY.to_bits())
            .step_by(4099)
            .chain((0..=f32::INFINITY.to_bits()).step_by(1 << 16))
        {
            let x = f32::from_bits(b);
            assert_eq!(table.slot(x), h.slot(x as f64), "{x:e}");
        }
        for x in [-0.0f32, -1.0, f32::NEG_INFINITY, f32::NAN] {
            assert_eq!(table.slot(x), h.slot(x as f64), "{x:e}");
        }
        // Other bins get their own table.
        let other = LogHistogram::new(-3, 2, 7);
        for b in (0..=f32::INFINITY.to_bits()).step_by(65_537) {
            let x = f32::from_bits(b);
            assert_eq!(other.f32_slots().slot(x), other.slot(x as f64), "{x:e}");
        }
    }

    #[test]
    fn checkpoints_added_together_count_as_added_one_path_at_a_time() {
        // 300 paths (chunks of 128, the last one partial) of 150 checkpoints (in blocks
        // that depend on the threads, the last one shorter), some failed part way, with
        // values across the bins (small ones summed in an i128, from 2^20 on one by one),
        // zeros and non-finite ones.
        let (n_ck, every) = (150usize, 5u64);
        let phi: Vec<Vec<f32>> = (0..300u32)
            .map(|p| {
                (0..n_ck as u32)
                    .map(|k| match (p * 31 + k * 7) % 53 {
                        0 => 0.0,
                        1 => f32::NAN,
                        2 => f32::INFINITY,
                        r => 10f32.powf((r as f32 * 0.37 + p as f32 * 0.011) % 24.0 - 16.0),
                    })
                    .collect()
            })
            .collect();
        let rows: Vec<PathRow> = phi
            .iter()
            .enumerate()
            .map(|(p, v)| PathRow {
                phi: v,
                final_phi: 1.0,
                hit_step: &[],
                min_edge: 1.0,
                failed: p % 9 == 4,
                final_step: (p as u64 * 13) % 760,
            })
            .collect();
        let mut one_by_one = Accumulator::new(&[0.1, 1e-3], 0.05, 0.01, 745, n_ck);
        let mut together = one_by_one.clone();
        for row in &rows {
            // The path-by-path reduction the block one replaces, written out.
            for (k, cp) in one_by_one.checkpoints.iter_mut().enumerate() {
                if row.failed && k as u64 * every >= row.final_step {
                    break;
                }
                let x = row.phi[k] as f64;
                if x.is_finite() {
                    cp.phi.add(x);
                    cp.sum.add(x);
                    cp.min = cp.min.min(x);
                    cp.max = cp.max.max(x);
                    for (b, e) in cp.below.iter_mut().zip([0.1, 1e-3]) {
                        *b += (x < e) as u64;
                    }
                }
            }
        }
        let empty = together.clone();
        together.add_checkpoints_of(&rows, every);
        assert_eq!(together, one_by_one);
        // The blocks of checkpoints depend on the threads; the statistics do not.
        for threads in [1, 3, 7] {
            let mut other = empty.clone();
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| other.add_checkpoints_of(&rows, every));
            assert_eq!(other, one_by_one, "{threads} threads");
        }
        assert!(together.checkpoints.iter().all(|c| c.phi.total() > 0));
        assert!(together.checkpoints[149].phi.total() < together.checkpoints[0].phi.total());
    }

    #[test]
    fn below_thresholds_decide_as_the_f64_compare() {
        for e in [0.1, 0.01, 1e-3, 0.5, 1.0, 1e-40, 3.5e38, 1e300] {
            let t = f32_below_threshold(e);
            for d in -3i64..=3 {
                let x = f32::from_bits(
                    (t.to_bits() as i64 + d).clamp(0, f32::INFINITY.to_bits() as i64) as u32,
                );
                assert_eq!(x < t, (x as f64) < e, "{x:e} vs {e:e}");
            }
        }
    }

    #[test]
    fn step_histogram_is_exact_at_unit_width() {
        let mut h = StepHistogram::new(100, 10_000);
        for s in [3, 5, 7, 9, 11] {
            h.add(s);
        }
        assert_eq!(h.width, 1);
        assert_eq!(h.quantile(0.5), 7.0);
        assert_eq!(h.quantile(0.0), 3.0);
        assert_eq!(h.quantile(1.0), 11.0);
    }

    #[test]
    #[allow(clippy::type_complexity)]
    fn merging_equals_one_accumulation_in_any_order() {
        let rows: Vec<(Vec<f32>, f64, Vec<Option<u64>>, f64, bool)> = (0..500)
            .map(|k| {
                let x = ((k * 7919) % 1000) as f64 / 1000.0;
                (
                    vec![1.0 + x as f32, x as f32, (x * x) as f32],
                    x * x * 0.01,
                    vec![Some(k % 50), None],
                    0.01 + x,
                    k % 97 == 0,
                )
            })
            .collect();
        let add = |acc: &mut Accumulator, r: &(Vec<f32>, f64, Vec<Option<u64>>, f64, bool)| {
            acc.add(
                &PathRow {
                    phi: &r.0,
                    final_phi: r.1,
                    hit_step: &r.2,
                    min_edge: r.3,
                    failed: r.4,
                    final_step: 100,
                },
                50,
            )
        };
        let mut whole = Accumulator::new(&[0.01, 0.001], 0.05, 0.1, 100, 3);
        rows.iter().for_each(|r| add(&mut whole, r));
        let mut a = Accumulator::new(&[0.01, 0.001], 0.05, 0.1, 100, 3);
        let mut b = a.clone();
        rows.iter().rev().take(123).for_each(|r| add(&mut b, r));
        rows.iter().take(377).for_each(|r| add(&mut a, r));
        b.merge(&a);
        assert!(b == whole, "merged and whole accumulations differ");
        // An empty accumulator (infinite minima) survives JSON.
        let empty = Accumulator::new(&[0.01], 0.05, 0.1, 100, 3);
        let back: Accumulator =
            serde_json::from_str(&serde_json::to_string(&empty).unwrap()).unwrap();
        assert!(back == empty, "an empty accumulator changed in JSON");
        let back: Accumulator =
            serde_json::from_str(&serde_json::to_string(&whole).unwrap()).unwrap();
        assert!(back == whole, "an accumulator changed in JSON");
        assert_eq!(whole.failed, 6);
    }

    #[test]
    fn wilson_matches_known_values() {
        // Reference values (Wilson 1927; e.g. Newcombe 1998, table I): 81/263 → 0.2553..0.3662.
        let (lo, hi) = wilson_interval(81, 263, Z95);
        assert!((lo - 0.2553).abs() < 5e-4 && (hi - 0.3662).abs() < 5e-4, "{lo} {hi}");
        // 0 of 10 → 0 .. 0.2775; 10 of 10 → 0.7225 .. 1.
        let (lo, hi) = wilson_interval(0, 10, Z95);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 5e-4);
        let (lo, hi) = wilson_interval(10, 10, Z95);
        assert!((lo - 0.7225).abs() < 5e-4 && hi == 1.0);
    }

    #[test]
    fn quantiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile_sorted(&v, 0.0), 1.0);
        assert_eq!(quantile_sorted(&v, 1.0), 4.0);
        assert_eq!(quantile_sorted(&v, 0.5), 2.5);
    }

    #[test]
    fn kolmogorov_survival_known_values() {
        // Q_KS(1.36) ≈ 0.049 and Q_KS(1.63) ≈ 0.0098: the classical 5% and 1% points.
        assert!((kolmogorov_q(1.358) - 0.05).abs() < 1e-3);
        assert!((kolmogorov_q(1.628) - 0.01).abs() < 5e-4);
        assert_eq!(kolmogorov_q(0.0), 1.0);
    }

    /// The exact p-value is the share of the C(n+m, n) labellings of n+m distinct values
    /// whose D reaches the observed one, counted here by brute force, and for n = m the
    /// closed form 2 Σ_j (−1)^(j−1) C(2n, n − jk)/C(2n, n) at D = k/n; 1 path against 1
    /// (D = 1) is p = 1; at the exact limit the asymptotic value is within 5%.
    #[test]
    fn the_exact_ks_p_value_counts_the_orderings() {
        let brute = |n: usize, m: usize, d_obs: f64| {
            let (mut reach, mut all) = (0u64, 0u64);
            for mask in 0u32..(1 << (n + m)) {
                if mask.count_ones() as usize != n {
                    continue;
                }
                let x: Vec<f64> =
                    (0..n + m).filter(|k| mask >> k & 1 == 1).map(|k| k as f64).collect();
                let y: Vec<f64> =
                    (0..n + m).filter(|k| mask >> k & 1 == 0).map(|k| k as f64).collect();
                all += 1;
                reach += (ks_two_sample(&x, &y).0 >= d_obs - 1e-12) as u64;
            }
            reach as f64 / all as f64
        };
        for (n, m) in [(1, 1), (2, 3), (5, 5), (4, 7), (6, 6)] {
            let mut ds: Vec<f64> = (0..=n * m)
                .map(|k| k as f64 / (n * m) as f64)
                .filter(|&d| d * n.min(m) as f64 >= 0.999 / n.max(m) as f64)
                .collect();
            ds.dedup();
            for d in ds {
                let (want, got) = (brute(n, m, d), ks_exact_p(d, n, m));
                assert!((want - got).abs() < 1e-12, "n {n}, m {m}, D {d}: {got}, counted {want}");
            }
        }
        // Through ks_two_sample: two single values, and the textbook 5 against 5 at D = 3/5.
        assert_eq!(ks_two_sample(&[1.0], &[2.0]), (1.0, 1.0));
        let (d, p) = ks_two_sample(&[1.0, 2.0, 3.0, 6.0, 8.0], &[4.0, 5.0, 7.0, 9.0, 10.0]);
        assert!((d - 0.6).abs() < 1e-12 && (p - 0.357_142_857).abs() < 1e-6, "{d} {p}");
        // 3000 against 3000 (n·m = 9e6, near the exact limit) at D = 120/3000: the closed
        // form (0.016451582006744136, by exact integer sums) and the asymptotic value.
        let (n, d) = (3000usize, 0.04);
        let exact = ks_exact_p(d, n, n);
        assert!((exact / 0.016_451_582_006_744_136 - 1.0).abs() < 1e-10, "{exact}");
        let en = (n as f64 / 2.0).sqrt();
        let asymptotic = kolmogorov_q((en + 0.12 + 0.11 / en) * d);
        assert!((asymptotic / exact - 1.0).abs() < 0.05, "exact {exact}, asymptotic {asymptotic}");
    }

    #[test]
    fn ks_detects_a_shift_and_accepts_equal_samples() {
        let a: Vec<f64> = (0..500).map(|k| k as f64 / 500.0).collect();
        let b: Vec<f64> = (0..400).map(|k| (k as f64 + 0.5) / 400.0).collect();
        let (d, p) = ks_two_sample(&a, &b);
        assert!(d < 0.01 && p > 0.9, "{d} {p}");
        let c: Vec<f64> = b.iter().map(|v| v + 0.2).collect();
        let (d, p) = ks_two_sample(&a, &c);
        assert!((d - 0.2).abs() < 0.01 && p < 1e-6, "{d} {p}");
    }
}
