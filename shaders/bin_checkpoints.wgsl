// Bins a batch's checkpoint Phi on the device into the run's histograms, so that the host
// reads back one block of words per checkpoint (and sweep cell) instead of every path's
// values (layout: src/kernel/bins.rs). Each workgroup bins up to paths_per_group paths
// of one checkpoint of one cell into workgroup memory and adds that block to the
// batch's words once. Mirrors src/cpu/bin_checkpoints.rs.
// Requires (from the generated header): N_SLOTS, SUM_OFFSET, SUM_LIMBS, BELOW_OFFSET,
// MIN_OFFSET, MAX_OFFSET, OUT_OF_RANGE_OFFSET, STRIDE, WORKGROUP, PATH_STATS_WORDS,
// FAILED_WORD, FINAL_STEP_WORD.

// Twin: kernel::types::BinParams (src/kernel/types.rs).
struct BinParams {
    n_paths: u32,
    n_checkpoints: u32,
    checkpoint_every: u32,
    n_eps: u32,
    paths_per_group: u32,
    groups_per_checkpoint: u32,
    groups_per_row: u32,
    // Sweep cells: paths c n_paths .. are cell c's, binned into its own words.
    n_cells: u32,
    below: array<vec4<f32>, 2>,
}

@group(0) @binding(0) var<uniform> params: BinParams;
// The kernels' PathStats (shaders/em_common.wgsl) as words.
@group(0) @binding(1) var<storage, read> stats_words: array<u32>;
// Phi at the checkpoints, n_paths x n_checkpoints, as bits (no float load can flush them).
@group(0) @binding(2) var<storage, read> phi_bits: array<u32>;
// The N_SLOTS - 1 slot thresholds (stats::LogHistogram::f32_thresholds).
@group(0) @binding(3) var<storage, read> thresholds: array<f32>;
@group(0) @binding(4) var<storage, read_write> bins: array<atomic<u32>>;

var<workgroup> wg_bins: array<atomic<u32>, STRIDE>;

// The slot of x: how many thresholds are at or below it.
fn checkpoint_slot(x: f32) -> u32 {
    var lo = 0u;
    var hi = N_SLOTS - 1u;
    while (lo < hi) {
        let mid = (lo + hi) / 2u;
        if (x >= thresholds[mid]) {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    return lo;
}

// Finite, not negative (-0 allowed) and below 2^64: the values whose sum term is exact.
fn in_fixed_range(bits: u32) -> bool {
    return bits == 0x80000000u || (bits >> 23u) < 191u;
}

// round(x 2^32) of a value in the fixed range as four 32-bit limbs, low first (as
// stats::FixedSum rounds: half away from zero).
fn fixed_point_limbs(bits: u32) -> array<u32, 4> {
    var out = array<u32, 4>(0u, 0u, 0u, 0u);
    let e = (bits >> 23u) & 0xffu;
    var mant = bits & 0x7fffffu;
    // x = mant 2^(shift - 32), shift = e - 118 (normal) or 1 - 118 (subnormal).
    var shift = i32(e) - 118;
    if (e == 0u) {
        shift = -117;
    } else {
        mant = mant | 0x800000u;
    }
    if (shift >= 0) {
        let w = u32(shift) / 32u;
        let r = u32(shift) % 32u;
        out[w] = mant << r;
        if (r != 0u) {
            out[w + 1u] = mant >> (32u - r);
        }
    } else if (shift > -25) {
        let s = u32(-shift);
        out[0] = (mant + (1u << (s - 1u))) >> s;
    }
    return out;
}

// Adds v to limb `limb` of the workgroup's sum, carrying into the limbs above.
fn add_fixed_wg(limb: u32, v: u32) {
    var i = limb;
    var add = v;
    while (add != 0u && i < SUM_LIMBS) {
        let old = atomicAdd(&wg_bins[SUM_OFFSET + i], add);
        if (old > 0xffffffffu - add) {
            add = 1u;
            i += 1u;
        } else {
            add = 0u;
        }
    }
}

// Adds v to limb `limb` of the sum of the checkpoint at word `base`, carrying likewise.
fn add_fixed(base: u32, limb: u32, v: u32) {
    var i = limb;
    var add = v;
    while (add != 0u && i < SUM_LIMBS) {
        let old = atomicAdd(&bins[base + SUM_OFFSET + i], add);
        if (old > 0xffffffffu - add) {
            add = 1u;
            i += 1u;
        } else {
            add = 0u;
        }
    }
}

// A u32 that orders as the f32 with these bits does (kernel::bins::order_key).
fn order_key(bits: u32) -> u32 {
    if ((bits & 0x80000000u) != 0u) {
        return ~bits;
    }
    return bits | 0x80000000u;
}

// Bins path `path`'s Phi at checkpoint `ck` into the workgroup's words.
fn bin_value(path: u32, ck: u32) {
    let s = path * PATH_STATS_WORDS;
    let failed = stats_words[s + FAILED_WORD] != 0u;
    // A failed path's checkpoints from its failing step on were never written.
    if (failed && ck * params.checkpoint_every >= stats_words[s + FINAL_STEP_WORD]) {
        return;
    }
    let bits = phi_bits[path * params.n_checkpoints + ck];
    if ((bits & 0x7f800000u) == 0x7f800000u) {
        return; // not finite: not counted
    }
    if (!in_fixed_range(bits)) {
        atomicAdd(&wg_bins[OUT_OF_RANGE_OFFSET], 1u);
        return;
    }
    let x = bitcast<f32>(bits);
    atomicAdd(&wg_bins[checkpoint_slot(x)], 1u);
    let limbs = fixed_point_limbs(bits);
    for (var i = 0u; i < SUM_LIMBS; i++) {
        add_fixed_wg(i, limbs[i]);
    }
    for (var k = 0u; k < params.n_eps; k++) {
        if (x < params.below[k / 4u][k % 4u]) {
            atomicAdd(&wg_bins[BELOW_OFFSET + k], 1u);
        }
    }
    let key = order_key(bits);
    atomicMin(&wg_bins[MIN_OFFSET], key);
    atomicMax(&wg_bins[MAX_OFFSET], key);
}

// Empties the workgroup's words.
fn clear_workgroup_bins(lid: u32) {
    for (var j = lid; j < STRIDE; j += WORKGROUP) {
        if (j == MIN_OFFSET) {
            atomicStore(&wg_bins[j], 0xffffffffu);
        } else {
            atomicStore(&wg_bins[j], 0u);
        }
    }
}

// Adds the workgroup's words to those of the checkpoint at word `base`: counts added, the
// sum's limbs with their carries, min and max (empty words are skipped: no atomic).
fn flush_workgroup_bins(base: u32, lid: u32) {
    for (var j = lid; j < STRIDE; j += WORKGROUP) {
        let v = atomicLoad(&wg_bins[j]);
        if (j >= SUM_OFFSET && j < SUM_OFFSET + SUM_LIMBS) {
            add_fixed(base, j - SUM_OFFSET, v);
        } else if (j == MIN_OFFSET) {
            if (v != 0xffffffffu) {
                atomicMin(&bins[base + j], v);
            }
        } else if (j == MAX_OFFSET) {
            if (v != 0u) {
                atomicMax(&bins[base + j], v);
            }
        } else if (v != 0u) {
            atomicAdd(&bins[base + j], v);
        }
    }
}

@compute @workgroup_size(WORKGROUP)
fn bin_checkpoints(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let group = wid.y * params.groups_per_row + wid.x;
    let per_cell = params.groups_per_checkpoint * params.n_checkpoints;
    let cell = group / per_cell;
    if (cell >= params.n_cells) {
        return;
    }
    let ck = (group % per_cell) / params.groups_per_checkpoint;
    let first = (group % params.groups_per_checkpoint) * params.paths_per_group;
    let end = first + min(params.paths_per_group, params.n_paths - min(first, params.n_paths));
    clear_workgroup_bins(lid);
    workgroupBarrier();
    for (var p = first + lid; p < end; p += WORKGROUP) {
        bin_value(cell * params.n_paths + p, ck);
    }
    workgroupBarrier();
    flush_workgroup_bins((cell * params.n_checkpoints + ck) * STRIDE, lid);
}
