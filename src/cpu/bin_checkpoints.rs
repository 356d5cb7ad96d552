//! CPU twin of `shaders/bin_checkpoints.wgsl`: a batch's checkpoint Φ binned into the
//! words of [`crate::kernel::bins::BinLayout`], workgroup by workgroup, with the same
//! functions and steps as the shader. The workgroups run one after another here; the
//! words do not depend on the order (counts, carried limb sums, min and max commute).

// Indexed loops on purpose: they mirror the WGSL line for line.
#![allow(clippy::needless_range_loop)]

use crate::kernel::bins::{
    order_key, BinLayout, BIN_WORKGROUP, FAILED_WORD, FINAL_STEP_WORD, PATH_STATS_WORDS, SUM_LIMBS,
};
use crate::kernel::{BinParams, PathStats};

/// What one dispatch reads: the batch's statistics and Φ as words, the slot thresholds.
pub struct BinInputs<'a> {
    /// The kernel's parameters.
    pub params: &'a BinParams,
    /// The batch's [`PathStats`] as words.
    pub stats_words: &'a [u32],
    /// Φ at the checkpoints (`n_paths × n_checkpoints`) as bits.
    pub phi_bits: &'a [u32],
    /// [`crate::stats::LogHistogram::f32_thresholds`].
    pub thresholds: &'a [f32],
    /// The words' layout.
    pub layout: BinLayout,
}

/// The slot of `x`: how many thresholds are at or below it.
pub fn checkpoint_slot(thresholds: &[f32], x: f32) -> u32 {
    let mut lo = 0u32;
    let mut hi = thresholds.len() as u32;
    while lo < hi {
        let mid = (lo + hi) / 2;
        if x >= thresholds[mid as usize] {
            lo = mid + 1;
        } else {
            hi = mid;
        }
    }
    lo
}

/// Finite, not negative (−0 allowed) and below 2⁶⁴: the values whose sum term is exact.
pub fn in_fixed_range(bits: u32) -> bool {
    bits == 0x8000_0000 || (bits >> 23) < 191
}

/// round(x·2³²) of a value in the fixed range as four 32-bit limbs, low first (as
/// [`crate::stats::FixedSum`] rounds: half away from zero).
pub fn fixed_point_limbs(bits: u32) -> [u32; 4] {
    let mut out = [0u32; 4];
    let e = (bits >> 23) & 0xff;
    let mut mant = bits & 0x7f_ffff;
    // x = mant·2^(shift − 32), shift = e − 118 (normal) or 1 − 118 (subnormal).
    let mut shift = e as i32 - 118;
    if e == 0 {
        shift = -117;
    } else {
        mant |= 0x80_0000;
    }
    if shift >= 0 {
        let w = shift as u32 / 32;
        let r = shift as u32 % 32;
        out[w as usize] = mant << r;
        if r != 0 {
            out[w as usize + 1] = mant >> (32 - r);
        }
    } else if shift > -25 {
        let s = (-shift) as u32;
        out[0] = (mant + (1 << (s - 1))) >> s;
    }
    out
}

/// Adds `v` to limb `limb` of the sum at `words[sum..]`, carrying into the limbs above
/// (the shader's `add_fixed_wg` and `add_fixed`, one per address space: workgroup words
/// and the batch's).
pub fn add_fixed(words: &mut [u32], sum: usize, limb: u32, v: u32) {
    let mut i = limb;
    let mut add = v;
    while add != 0 && i < SUM_LIMBS as u32 {
        let old = words[sum + i as usize];
        words[sum + i as usize] = old.wrapping_add(add);
        if old > u32::MAX - add {
            add = 1;
            i += 1;
        } else {
            add = 0;
        }
    }
}

/// Bins path `path`'s Φ at checkpoint `ck` into the workgroup's words.
pub fn bin_value(inp: &BinInputs<'_>, wg_bins: &mut [u32], path: u32, ck: u32) {
    let (params, l) = (inp.params, &inp.layout);
    let s = path as usize * PATH_STATS_WORDS;
    let failed = inp.stats_words[s + FAILED_WORD] != 0;
    // A failed path's checkpoints from its failing step on were never written.
    if failed && ck * params.checkpoint_every >= inp.stats_words[s + FINAL_STEP_WORD] {
        return;
    }
    let bits = inp.phi_bits[(path * params.n_checkpoints + ck) as usize];
    if bits & 0x7f80_0000 == 0x7f80_0000 {
        return; // not finite: not counted
    }
    if !in_fixed_range(bits) {
        wg_bins[l.out_of_range()] += 1;
        return;
    }
    let x = f32::from_bits(bits);
    wg_bins[checkpoint_slot(inp.thresholds, x) as usize] += 1;
    let limbs = fixed_point_limbs(bits);
    for i in 0..SUM_LIMBS {
        add_fixed(wg_bins, l.sum(), i as u32, limbs[i]);
    }
    for k in 0..params.n_eps as usize {
        if x < params.below[k / 4][k % 4] {
            wg_bins[l.below() + k] += 1;
        }
    }
    let key = order_key(bits);
    wg_bins[l.min()] = wg_bins[l.min()].min(key);
    wg_bins[l.max()] = wg_bins[l.max()].max(key);
}

/// Empties the workgroup's words.
pub fn clear_workgroup_bins(l: &BinLayout, wg_bins: &mut [u32]) {
    for j in 0..l.stride() {
        wg_bins[j] = if j == l.min() { u32::MAX } else { 0 };
    }
}

/// Adds the workgroup's words to checkpoint `base / stride`'s: counts added, the sum's
/// limbs with their carries, min and max.
pub fn flush_workgroup_bins(l: &BinLayout, wg_bins: &[u32], bins: &mut [u32], base: usize) {
    for j in 0..l.stride() {
        let v = wg_bins[j];
        if j >= l.sum() && j < l.sum() + SUM_LIMBS {
            add_fixed(&mut bins[base..], l.sum(), (j - l.sum()) as u32, v);
        } else if j == l.min() {
            bins[base + j] = bins[base + j].min(v);
        } else if j == l.max() {
            bins[base + j] = bins[base + j].max(v);
        } else {
            bins[base + j] = bins[base + j].wrapping_add(v);
        }
    }
}

/// The kernel: every workgroup of the grid bins its paths of one checkpoint into
/// `bins` ([`BinLayout::empty`] before the first batch).
pub fn bin_checkpoints(inp: &BinInputs<'_>, grid: (u32, u32), bins: &mut [u32]) {
    let (params, l) = (inp.params, &inp.layout);
    let mut wg_bins = vec![0u32; l.stride()];
    for wy in 0..grid.1 {
        for wx in 0..grid.0 {
            let group = wy * params.groups_per_row + wx;
            let per_cell = params.groups_per_checkpoint * params.n_checkpoints;
            let cell = group / per_cell;
            if cell >= params.n_cells {
                continue;
            }
            let ck = (group % per_cell) / params.groups_per_checkpoint;
            let first = (group % params.groups_per_checkpoint) * params.paths_per_group;
            let end = first + params.paths_per_group.min(params.n_paths.saturating_sub(first));
            clear_workgroup_bins(l, &mut wg_bins);
            for lid in 0..BIN_WORKGROUP {
                let mut p = first + lid;
                while p < end {
                    bin_value(inp, &mut wg_bins, cell * params.n_paths + p, ck);
                    p += BIN_WORKGROUP;
                }
            }
            flush_workgroup_bins(
                l,
                &wg_bins,
                bins,
                (cell * params.n_checkpoints + ck) as usize * l.stride(),
            );
        }
    }
}

/// [`bin_checkpoints`] of a batch's statistics and Φ (`n_cells` cells of equally many
/// paths, one after another), from empty words: each cell's checkpoints in turn.
pub fn bin_batch(
    res: &crate::scenario::Resolved,
    n_cells: u32,
    stats: &[PathStats],
    phi: &[f32],
    thresholds: &[f32],
    layout: BinLayout,
) -> Vec<u32> {
    // WebGPU's default limit of workgroups per grid dimension (the grid changes no word).
    let (params, grid) =
        crate::kernel::bins::bin_params(res, stats.len() as u32 / n_cells.max(1), n_cells, 65_535);
    let inp = BinInputs {
        params: &params,
        stats_words: bytemuck::cast_slice(stats),
        phi_bits: bytemuck::cast_slice(phi),
        thresholds,
        layout,
    };
    let mut bins = layout.empty(n_cells.max(1) as usize * params.n_checkpoints as usize);
    bin_checkpoints(&inp, grid, &mut bins);
    bins
}

/// `n` values that probe every case of the binning, in a fixed order from `seed`: each
/// slot threshold and each ε threshold with its neighbours one ulp away, ±0,
/// subnormals, NaN, ±∞, values just under and at 2⁶⁴, and log-uniform values across the
/// histogram and beyond it (for the tests and the GPU check against this twin).
pub fn probe_values(thresholds: &[f32], below: &[f32], n: usize, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let special = [
        0.0f32,
        -0.0,
        1e-45,
        1e-39,
        f32::MIN_POSITIVE,
        f32::NAN,
        f32::INFINITY,
        1.8446743e19,
        1.8446744e19,
        3e38,
    ];
    (0..n)
        .map(|_| match rng.random_range(0..10) {
            0..=2 => {
                let t = thresholds[rng.random_range(0..thresholds.len())];
                f32::from_bits((t.to_bits() as i64 + rng.random_range(-1..=1)) as u32)
            }
            3 if !below.is_empty() => {
                let t = below[rng.random_range(0..below.len())];
                f32::from_bits((t.to_bits() as i64 + rng.random_range(-1..=1)) as u32)
            }
            4 => special[rng.random_range(0..special.len())],
            _ => 10f32.powf(rng.random_range(-20.0..12.0)),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::bins::BinLayout;
    use crate::scenario::{Resolved, Scenario};
    use crate::stats::{f32_below_threshold, Accumulator, LogHistogram, PathRow};

    fn scenario(paths: u64) -> Resolved {
        Scenario {
            paths,
            t_end: 1.0,
            dt: 0.05,
            checkpoints: 5,
            eps: vec![0.1, 1e-3, 2.5e-7],
            ..Scenario::default()
        }
        .resolve()
        .unwrap()
    }

    /// Statistics where every seventh path failed at some step.
    fn stats_of(n: usize, steps: u32) -> Vec<PathStats> {
        (0..n)
            .map(|k| {
                let mut st = PathStats::fresh();
                if k % 7 == 3 {
                    st.failed = 1;
                    st.final_step = (k as u32 * 5) % (steps + 1);
                } else {
                    st.final_step = steps;
                }
                st
            })
            .collect()
    }

    /// The host's reduction of the same values.
    fn host(res: &Resolved, stats: &[PathStats], phi: &[f32]) -> Accumulator {
        let n_ck = res.grid.n_checkpoints();
        let mut acc =
            Accumulator::new(&res.record.eps, 0.05, res.grid.dt, res.grid.steps as u64, n_ck);
        let hits = vec![None; res.record.eps.len()];
        for (k, st) in stats.iter().enumerate() {
            let row = PathRow {
                phi: &phi[k * n_ck..(k + 1) * n_ck],
                final_phi: 1.0,
                hit_step: &hits,
                min_edge: 1.0,
                failed: st.failed != 0,
                final_step: st.final_step as u64,
            };
            acc.add_checkpoints(&row, res.grid.checkpoint_every as u64);
        }
        acc
    }

    #[test]
    fn the_twin_bins_exactly_as_the_host_reduces() {
        let h = LogHistogram::default();
        let thresholds = h.f32_thresholds();
        let layout = BinLayout::of(&h);
        // Several workgroups per checkpoint, the last one partial.
        let n = 2 * crate::kernel::bins::BIN_PATHS_PER_GROUP as usize + 77;
        let res = scenario(n as u64);
        let below: Vec<f32> = res.record.eps.iter().map(|&e| f32_below_threshold(e)).collect();
        let n_ck = res.grid.n_checkpoints();
        let mut phi = probe_values(&thresholds, &below, n * n_ck, 7);
        // No value at or above 2^64 here (those make the words unusable, tested below).
        phi.iter_mut().filter(|x| x.is_finite() && x.abs() >= 1.8446744e19).for_each(|x| *x = 2.0);
        phi.iter_mut().filter(|x| x.is_sign_negative() && **x != 0.0).for_each(|x| *x = x.abs());
        let stats = stats_of(n, res.grid.steps);
        let words = bin_batch(&res, 1, &stats, &phi, &thresholds, layout);
        let decoded = layout.decode(&words, &h, res.record.eps.len()).expect("all values in range");
        let expected = host(&res, &stats, &phi);
        assert_eq!(decoded, expected.checkpoints);
        // Not trivially: every kind of slot and threshold count is populated.
        let cp = &decoded[1];
        assert!(cp.phi.underflow > 0 && cp.below.iter().all(|&b| b > 0), "{:?}", cp.below);
        // (No overflow below 2^64; the bins above the device's 1e8 have counts.)
        assert!((2400..h.n_bins()).any(|k| cp.phi.count(k) > 0));
        assert!(cp.sum.exceeds_bits(96), "the sum reaches the top limb: {:?}", cp.sum);
        // The same values as three sweep cells of a third each (the last workgroup of
        // each cell partial): each cell's block of words is that cell binned alone.
        let third = n / 3;
        let (stats, phi) = (&stats[..3 * third], &phi[..3 * third * n_ck]);
        let words = bin_batch(&res, 3, stats, phi, &thresholds, layout);
        let per_cell = n_ck * layout.stride();
        assert_eq!(words.len(), 3 * per_cell);
        for c in 0..3 {
            let alone = bin_batch(
                &res,
                1,
                &stats[c * third..(c + 1) * third],
                &phi[c * third * n_ck..(c + 1) * third * n_ck],
                &thresholds,
                layout,
            );
            assert_eq!(words[c * per_cell..(c + 1) * per_cell], alone[..], "cell {c}");
        }
        assert_ne!(
            words[..per_cell],
            words[per_cell..2 * per_cell],
            "the cells hold different values"
        );
    }

    #[test]
    fn the_devices_first_slots_bin_as_the_host_below_1e8_and_give_way_above() {
        let h = LogHistogram::default();
        let layout = BinLayout::device(&h);
        let thresholds = layout.thresholds(&h);
        assert!(layout.n_slots < h.n_slots() && thresholds.len() == layout.n_slots - 1);
        let n = crate::kernel::bins::BIN_PATHS_PER_GROUP as usize + 50;
        let res = scenario(n as u64);
        let n_ck = res.grid.n_checkpoints();
        let below: Vec<f32> = res.record.eps.iter().map(|&e| f32_below_threshold(e)).collect();
        // Probes of every slot the device holds, the last threshold's ±1 ulp among them,
        // and none from the last threshold (1e8) up.
        let top = thresholds[thresholds.len() - 1];
        let mut phi = probe_values(&thresholds, &below, n * n_ck, 5);
        phi.iter_mut()
            .filter(|x| x.is_nan() || x.abs() >= top || x.is_sign_negative())
            .for_each(|x| *x = top.next_down());
        let stats = stats_of(n, res.grid.steps);
        let words = bin_batch(&res, 1, &stats, &phi, &thresholds, layout);
        let decoded = layout
            .decode(&words, &h, res.record.eps.len())
            .expect("all values below the device's last slot");
        assert_eq!(decoded, host(&res, &stats, &phi).checkpoints);
        // One value of 1e8 or more (the last threshold itself is 1e8): the host reduces.
        assert_eq!(top as f64, 1e8);
        for big in [top, 3.1e9] {
            let mut phi = phi.clone();
            phi[n_ck + 1] = big;
            let words = bin_batch(&res, 1, &stats, &phi, &thresholds, layout);
            assert_eq!(layout.decode(&words, &h, res.record.eps.len()), None, "{big}");
            // Binned with all the host's slots, it is the host's reduction.
            let full = BinLayout::of(&h);
            let words = bin_batch(&res, 1, &stats, &phi, &h.f32_thresholds(), full);
            assert_eq!(
                full.decode(&words, &h, res.record.eps.len()).unwrap(),
                host(&res, &stats, &phi).checkpoints,
                "{big}"
            );
        }
    }

    #[test]
    fn a_value_outside_the_exact_range_makes_the_words_unusable() {
        let h = LogHistogram::default();
        let (thresholds, layout) = (h.f32_thresholds(), BinLayout::of(&h));
        let res = scenario(10);
        let n_ck = res.grid.n_checkpoints();
        let stats = stats_of(10, res.grid.steps);
        for bad in [1.8446744e19f32, -1.0, -1e-40] {
            let mut phi = vec![0.5f32; 10 * n_ck];
            phi[n_ck + 2] = bad;
            let words = bin_batch(&res, 1, &stats, &phi, &thresholds, layout);
            assert_eq!(layout.decode(&words, &h, 3), None, "{bad}");
        }
        // Just under 2^64 is exact.
        let mut phi = vec![0.5f32; 10 * n_ck];
        phi[n_ck + 2] = 1.8446743e19;
        let words = bin_batch(&res, 1, &stats, &phi, &thresholds, layout);
        assert_eq!(layout.decode(&words, &h, 3).unwrap(), host(&res, &stats, &phi).checkpoints);
    }

    #[test]
    fn limbs_carry_and_round_as_fixed_sum_does() {
        for x in [
            0.0f32,
            1e-45,
            1.1641532e-10,
            2.3283064e-10,
            3.4924597e-10,
            0.5,
            1.0,
            3.7,
            1e10,
            1.8446743e19,
        ] {
            let limbs = fixed_point_limbs(x.to_bits());
            let v = limbs.iter().rev().fold(0u128, |a, &l| (a << 32) | l as u128);
            let mut f = crate::stats::FixedSum::default();
            f.add(x as f64);
            assert_eq!(Some(v as i128), f.units(), "{x}");
        }
        let mut w = [u32::MAX, u32::MAX, 0, 0];
        add_fixed(&mut w, 0, 0, 1);
        assert_eq!(w, [0, 0, 1, 0]);
    }
}
