//! The WGSL sources and their composition: a generated header of constants (sizes, and
//! for small formations the graph and targets themselves) followed by the shared files
//! and the kernel. Composition is plain concatenation so that every composed module can
//! be validated by naga without an adapter.

use crate::error::{Error, Result};
use crate::kernel::bins::{self, BinLayout};
use crate::kernel::{LargeShape, SmallShape, HUB_SEGMENT, LARGE_WORKGROUP, SMALL_WORKGROUP};
use crate::model::Scheme;
use crate::rng;
use std::fmt::Write;

/// `shaders/philox.wgsl`: the noise stream (mirrors `src/rng.rs`).
pub const PHILOX_WGSL: &str = include_str!("../../shaders/philox.wgsl");
/// `shaders/philox_mul_halves.wgsl`: Philox's multiply from 16-bit halves (any adapter).
pub const PHILOX_MUL_HALVES_WGSL: &str = include_str!("../../shaders/philox_mul_halves.wgsl");
/// `shaders/philox_mul_int64.wgsl`: Philox's multiply as a 64-bit product (`SHADER_INT64`).
pub const PHILOX_MUL_INT64_WGSL: &str = include_str!("../../shaders/philox_mul_int64.wgsl");

/// How the shaders build Philox's 32×32→64 multiply; both give the same bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PhiloxMul {
    /// From 16-bit halves: plain WGSL, every adapter.
    Halves,
    /// One `u64` product: adapters with `SHADER_INT64` (about five times fewer
    /// instructions per Philox call; not always faster, so chosen by measurement).
    Int64,
}

impl PhiloxMul {
    fn source(self) -> &'static str {
        match self {
            PhiloxMul::Halves => PHILOX_MUL_HALVES_WGSL,
            PhiloxMul::Int64 => PHILOX_MUL_INT64_WGSL,
        }
    }

    /// The naga capabilities a module with this multiply needs.
    pub fn capabilities(self) -> naga::valid::Capabilities {
        match self {
            PhiloxMul::Halves => naga::valid::Capabilities::default(),
            PhiloxMul::Int64 => {
                naga::valid::Capabilities::default() | naga::valid::Capabilities::SHADER_INT64
            }
        }
    }

    /// Its name, for reports.
    pub fn name(self) -> &'static str {
        match self {
            PhiloxMul::Halves => "16-bit halves",
            PhiloxMul::Int64 => "int64",
        }
    }
}
/// `shaders/em_common.wgsl`: parameters, per-path statistics, scalar equations.
pub const EM_COMMON_WGSL: &str = include_str!("../../shaders/em_common.wgsl");
/// `shaders/em_small.wgsl`: one invocation per path.
pub const EM_SMALL_WGSL: &str = include_str!("../../shaders/em_small.wgsl");
/// `shaders/em_large.wgsl`: one workgroup per path.
pub const EM_LARGE_WGSL: &str = include_str!("../../shaders/em_large.wgsl");
/// `shaders/bin_checkpoints.wgsl`: a batch's checkpoint Φ binned on the device.
pub const BIN_CHECKPOINTS_WGSL: &str = include_str!("../../shaders/bin_checkpoints.wgsl");
/// `shaders/philox_words.wgsl`: raw Philox words for the bit-for-bit test.
pub const PHILOX_WORDS_WGSL: &str = include_str!("../../shaders/philox_words.wgsl");

/// An exact WGSL literal for an `f32`: hexadecimal, so no decimal rounding is involved.
pub fn wgsl_f32(x: f32) -> String {
    if x == 0.0 {
        return if x.is_sign_negative() { "-0.0f".into() } else { "0.0f".into() };
    }
    assert!(x.is_finite(), "non-finite constant {x} in a shader");
    let bits = x.to_bits();
    let sign = if bits >> 31 == 1 { "-" } else { "" };
    let exp = ((bits >> 23) & 0xff) as i32;
    let frac = bits & 0x7f_ffff;
    if exp == 0 {
        // Subnormal: 0x0.fffffep-126.
        format!("{sign}0x0.{:06x}p-126f", frac << 1)
    } else {
        format!("{sign}0x1.{:06x}p{}f", frac << 1, exp - 127)
    }
}

fn array_u32(name: &str, values: impl Iterator<Item = u32>, len: usize) -> String {
    let body: Vec<String> = values.map(|v| format!("{v}u")).collect();
    format!("const {name} = array<u32, {len}>({});\n", body.join(", "))
}

fn array_f32(name: &str, values: impl Iterator<Item = f32>, len: usize) -> String {
    let body: Vec<String> = values.map(wgsl_f32).collect();
    format!("const {name} = array<f32, {len}>({});\n", body.join(", "))
}

fn size_header(
    n_agents: usize,
    dim: usize,
    n_edges: usize,
    n_eps: usize,
    workgroup: u32,
    scheme: Scheme,
) -> String {
    // N_BLOCKS: Philox blocks of four edges.
    let mut h = String::new();
    writeln!(h, "// Generated for N = {n_agents}, n = {dim}, |E| = {n_edges}.").unwrap();
    writeln!(h, "const N_AGENTS: u32 = {n_agents}u;").unwrap();
    writeln!(h, "const DIM: u32 = {dim}u;").unwrap();
    writeln!(h, "const N_COORDS: u32 = {}u;", n_agents * dim).unwrap();
    writeln!(h, "const N_EDGES: u32 = {n_edges}u;").unwrap();
    writeln!(h, "const N_BLOCKS: u32 = {}u;", n_edges.div_ceil(4)).unwrap();
    // The noise layout (src/rng.rs): steps per group and the normals of one group.
    writeln!(h, "const STEPS_PER_GROUP: u32 = {}u;", rng::noise_group_steps(n_edges)).unwrap();
    let group_normals = (4 * rng::noise_group_blocks(n_edges)).max(4);
    writeln!(h, "const GROUP_NORMALS: u32 = {group_normals}u;").unwrap();
    writeln!(h, "const GROUP_WINDOW: u32 = {}u;", 2 * group_normals).unwrap();
    writeln!(h, "const N_EPS: u32 = {n_eps}u;").unwrap();
    writeln!(h, "const WORKGROUP: u32 = {workgroup}u;").unwrap();
    // The scheme is compiled in, so that a switched-off part costs nothing.
    writeln!(h, "const SCHEME: u32 = {}u; // {scheme}", scheme.code()).unwrap();
    h
}

/// The composed small kernel for a formation and scheme: sizes, edges, targets and the
/// scheme baked in.
pub fn em_small_source(sh: &SmallShape, mul: PhiloxMul, scheme: Scheme) -> String {
    let e = sh.edges.len();
    let mut h = size_header(sh.n_coords / sh.dim, sh.dim, e, sh.n_eps, SMALL_WORKGROUP, scheme);
    h += &array_u32("EDGE_I", sh.edges.iter().map(|p| p.0), e);
    h += &array_u32("EDGE_J", sh.edges.iter().map(|p| p.1), e);
    h += &array_f32("TARGET", sh.target.iter().copied(), sh.n_coords);
    h += &em_edges_source(sh);
    [h.as_str(), mul.source(), PHILOX_WGSL, EM_COMMON_WGSL, EM_SMALL_WGSL].join("\n")
}

/// The small kernel's `em_edges()` and `drift_edges()`: the loops over edges of
/// `src/cpu/em_small.rs`, unrolled with the graph's indices and target edge vectors as
/// constants.
fn em_edges_source(sh: &SmallShape) -> String {
    let arr = "ptr<function, array<f32, N_COORDS>>";
    let mut f = format!(
        "fn em_edges(a: {arr}, inc: {arr}, drift: {arr}, zw: ptr<function, array<f32, GROUP_WINDOW>>, gs: u32, sigma_sqrt_dt: f32) -> f32 {{\n    var shortest = 3.4e38;\n    let k = gs * N_EDGES;\n"
    );
    let mut g = format!("fn drift_edges(a: {arr}, out: {arr}) {{\n");
    for (e, (&(i, j), t)) in sh.edges.iter().zip(&sh.target_edge).enumerate() {
        let tv = format!("vec3<f32>({}, {}, {})", wgsl_f32(t[0]), wgsl_f32(t[1]), wgsl_f32(t[2]));
        // This step's normal and the next step's (in the next group after the last step).
        writeln!(
            f,
            "    shortest = min(shortest, edge_update(a, inc, drift, {i}u, {j}u, {tv}, scheme_normal((*zw)[k + {e}u], (*zw)[k + N_EDGES + {e}u]), sigma_sqrt_dt));"
        )
        .unwrap();
        writeln!(g, "    edge_drift(a, out, {i}u, {j}u, {tv});").unwrap();
    }
    f += "    return shortest;\n}\n";
    g += "}\n";
    f + &g + &noise_window_source(sh.edges.len())
}

/// The small kernel's noise-window functions for a graph of `n_edges` edges, unrolled
/// (the loops of `src/cpu/em_small.rs`): `group_normals()`, `shift_window()` and
/// `group_steps()`.
fn noise_window_source(n_edges: usize) -> String {
    let zw = "zw: ptr<function, array<f32, GROUP_WINDOW>>";
    let blocks = rng::noise_group_blocks(n_edges) as usize;
    let per_group = 4 * blocks;
    let mut f = format!("fn group_normals({zw}, half: u32, key: vec2<u32>, path: u32, group: u32) {{\n    let o = half * GROUP_NORMALS;\n");
    for b in 0..blocks {
        writeln!(f, "    let w{b} = normal4(key, path, group, {b}u, STREAM_NOISE);").unwrap();
        for q in 0..4 {
            writeln!(f, "    (*zw)[o + {}u] = w{b}[{q}];", 4 * b + q).unwrap();
        }
    }
    f += "}\n";
    writeln!(f, "fn shift_window({zw}) {{").unwrap();
    for k in 0..per_group {
        writeln!(f, "    (*zw)[{k}] = (*zw)[{}];", per_group + k).unwrap();
    }
    f += "}\n";
    let ptr = |t: &str| format!("ptr<function, {t}>");
    writeln!(
        f,
        "fn group_steps(a: {}, {zw}, st: {}, ck: {}, until_ck: {}, local: u32, cell: Cell, s: u32) {{",
        ptr("array<f32, N_COORDS>"),
        ptr("PathStats"),
        ptr("u32"),
        ptr("u32")
    )
    .unwrap();
    for gs in 0..rng::noise_group_steps(n_edges) {
        writeln!(f, "    group_step(a, zw, st, ck, until_ck, local, cell, s, {gs}u);").unwrap();
    }
    f += "}\n";
    f
}

/// The composed large kernel for a formation's sizes and a scheme (the graph and
/// targets live in buffers laid out as [`LargeShape`] says).
pub fn em_large_source(sh: &LargeShape, mul: PhiloxMul, scheme: Scheme) -> String {
    let mut h = size_header(sh.n_agents, sh.dim, sh.n_edges, sh.n_eps, LARGE_WORKGROUP, scheme);
    let [ei, ej, co, ce] = sh.offsets();
    writeln!(h, "const EDGE_I_OFFSET: u32 = {ei}u;").unwrap();
    writeln!(h, "const EDGE_J_OFFSET: u32 = {ej}u;").unwrap();
    writeln!(h, "const CSR_OFFSETS_OFFSET: u32 = {co}u;").unwrap();
    writeln!(h, "const CSR_EDGES_OFFSET: u32 = {ce}u;").unwrap();
    let [ha, hs, sa, sb] = sh.hub_offsets();
    writeln!(h, "const N_HUBS: u32 = {}u;", sh.n_hubs).unwrap();
    writeln!(h, "const N_SEGMENTS: u32 = {}u;", sh.n_segments).unwrap();
    writeln!(h, "const HUB_SEGMENT: u32 = {HUB_SEGMENT}u;").unwrap();
    writeln!(h, "const HUB_AGENT_OFFSET: u32 = {ha}u;").unwrap();
    writeln!(h, "const HUB_SEGMENTS_OFFSET: u32 = {hs}u;").unwrap();
    writeln!(h, "const SEGMENT_AGENT_OFFSET: u32 = {sa}u;").unwrap();
    writeln!(h, "const SEGMENT_BEGIN_OFFSET: u32 = {sb}u;").unwrap();
    writeln!(h, "const TARGET_OFFSET: u32 = 0u;").unwrap();
    writeln!(h, "const TARGET_EDGE_OFFSET: u32 = {}u;", sh.n_coords()).unwrap();
    [h.as_str(), mul.source(), PHILOX_WGSL, EM_COMMON_WGSL, EM_LARGE_WGSL].join("\n")
}

/// The composed checkpoint-binning kernel for checkpoints laid out as `layout` says.
pub fn bin_checkpoints_source(layout: &BinLayout) -> String {
    let mut h = String::new();
    writeln!(h, "// Generated for {} histogram slots.", layout.n_slots).unwrap();
    for (name, v) in [
        ("N_SLOTS", layout.n_slots),
        ("SUM_OFFSET", layout.sum()),
        ("SUM_LIMBS", bins::SUM_LIMBS),
        ("BELOW_OFFSET", layout.below()),
        ("MIN_OFFSET", layout.min()),
        ("MAX_OFFSET", layout.max()),
        ("OUT_OF_RANGE_OFFSET", layout.out_of_range()),
        ("STRIDE", layout.stride()),
        ("WORKGROUP", bins::BIN_WORKGROUP as usize),
        ("PATH_STATS_WORDS", bins::PATH_STATS_WORDS),
        ("FAILED_WORD", bins::FAILED_WORD),
        ("FINAL_STEP_WORD", bins::FINAL_STEP_WORD),
    ] {
        writeln!(h, "const {name}: u32 = {v}u;").unwrap();
    }
    [h.as_str(), BIN_CHECKPOINTS_WGSL].join("\n")
}

/// The composed Philox test kernel.
pub fn philox_words_source(mul: PhiloxMul) -> String {
    [mul.source(), PHILOX_WGSL, PHILOX_WORDS_WGSL].join("\n")
}

/// Parses and validates a WGSL module with naga, as wgpu would, and returns it with its
/// validation info.
pub fn validate(source: &str) -> Result<(naga::Module, naga::valid::ModuleInfo)> {
    validate_with(source, naga::valid::Capabilities::default())
}

/// [`validate`] with extra capabilities (e.g. `SHADER_INT64` for [`PhiloxMul::Int64`]).
pub fn validate_with(
    source: &str,
    capabilities: naga::valid::Capabilities,
) -> Result<(naga::Module, naga::valid::ModuleInfo)> {
    let module = naga::front::wgsl::parse_str(source)
        .map_err(|e| Error::Gpu(format!("WGSL parse error: {}", e.emit_to_string(source))))?;
    let info = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), capabilities)
        .validate(&module)
        .map_err(|e| Error::Gpu(format!("WGSL validation error: {}", e.emit_to_string(source))))?;
    Ok((module, info))
}

/// The byte size naga computes for a named struct of a module.
pub fn struct_size(module: &naga::Module, name: &str) -> Option<u32> {
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).ok()?;
    module
        .types
        .iter()
        .find(|(_, ty)| ty.name.as_deref() == Some(name))
        .map(|(handle, _)| layouter[handle].size)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::{is_small, BinParams, EmParams, PathStats, PhiloxQuery};
    use crate::model::System;
    use crate::scenario::Scenario;

    fn systems() -> Vec<System> {
        let mut v = Vec::new();
        for (graph, agents, dim, targets) in [
            ("star", 5, None, "paper"),
            ("circle", 5, None, "paper"),
            ("tree", 9, Some(3), "random"),
            ("path", 4, Some(1), "random"),
            ("circle", 1000, None, "polygon:100"),
        ] {
            let s = Scenario {
                graph: graph.parse().unwrap(),
                agents: Some(agents),
                dim,
                targets: targets.parse().unwrap(),
                init: "gaussian:0.1".parse().unwrap(),
                ..Scenario::default()
            };
            v.push(s.resolve().unwrap().system);
        }
        v
    }

    #[test]
    fn every_shader_parses_and_validates() {
        for mul in [PhiloxMul::Halves, PhiloxMul::Int64] {
            let caps = mul.capabilities();
            validate_with(&philox_words_source(mul), caps).unwrap();
            for sys in systems() {
                for scheme in Scheme::ALL {
                    if is_small(&sys) {
                        validate_with(
                            &em_small_source(&SmallShape::new(&sys, 3), mul, scheme),
                            caps,
                        )
                        .unwrap();
                    }
                    validate_with(&em_large_source(&LargeShape::new(&sys, 3), mul, scheme), caps)
                        .unwrap();
                }
            }
        }
        validate(&bin_checkpoints_source(&BinLayout::device(
            &crate::stats::LogHistogram::default(),
        )))
        .unwrap();
        // The 64-bit product needs the capability: without it naga refuses the module.
        assert!(validate(&philox_words_source(PhiloxMul::Int64)).is_err());
    }

    #[test]
    fn pod_structs_match_their_wgsl_twins() {
        let sys = &systems()[0];
        let (m, _) =
            validate(&em_small_source(&SmallShape::new(sys, 3), PhiloxMul::Halves, Scheme::Em))
                .unwrap();
        assert_eq!(struct_size(&m, "Params"), Some(std::mem::size_of::<EmParams>() as u32));
        assert_eq!(struct_size(&m, "PathStats"), Some(std::mem::size_of::<PathStats>() as u32));
        assert_eq!(
            struct_size(&m, "Cell"),
            Some(std::mem::size_of::<crate::kernel::CellParams>() as u32)
        );
        let (m, _) =
            validate(&em_large_source(&LargeShape::new(sys, 3), PhiloxMul::Halves, Scheme::LmHeun))
                .unwrap();
        assert_eq!(struct_size(&m, "Params"), Some(std::mem::size_of::<EmParams>() as u32));
        let (m, _) = validate(&philox_words_source(PhiloxMul::Halves)).unwrap();
        assert_eq!(struct_size(&m, "PhiloxQuery"), Some(std::mem::size_of::<PhiloxQuery>() as u32));
        let (m, _) = validate(&bin_checkpoints_source(&BinLayout::device(
            &crate::stats::LogHistogram::default(),
        )))
        .unwrap();
        assert_eq!(struct_size(&m, "BinParams"), Some(std::mem::size_of::<BinParams>() as u32));
    }

    #[test]
    fn path_stats_markers_match_their_wgsl_twins() {
        let sys = &systems()[0];
        let (m, _) =
            validate(&em_small_source(&SmallShape::new(sys, 3), PhiloxMul::Halves, Scheme::Em))
                .unwrap();
        let constant = |name: &str| {
            let (_, c) = m
                .constants
                .iter()
                .find(|(_, c)| c.name.as_deref() == Some(name))
                .unwrap_or_else(|| panic!("no {name}"));
            match m.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::U32(v)) => v,
                ref other => panic!("{name}: {other:?}"),
            }
        };
        assert_eq!(constant("NEVER"), crate::kernel::NEVER);
        assert_eq!(constant("CUT_SHORT"), crate::kernel::CUT_SHORT);
    }

    #[test]
    fn hex_literals_are_exact() {
        for x in [1.0f32, -0.1, 3.4e38, 1e-40, 0.70710677, std::f32::consts::TAU] {
            let s = wgsl_f32(x);
            let src = format!("const X: f32 = {s};");
            let (m, _) = validate(&src).unwrap_or_else(|e| panic!("{s}: {e}"));
            // The value naga read from the literal is exactly x.
            let (_, c) = m.constants.iter().next().unwrap();
            match m.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::F32(v)) => {
                    assert_eq!(v.to_bits(), x.to_bits(), "{s}")
                }
                ref other => panic!("{s}: {other:?}"),
            }
        }
    }

    #[test]
    fn decimal_literals_in_shaders_round_once() {
        // WGSL reads a decimal literal as an abstract float (f64) and then rounds it to
        // f32; Rust rounds straight to f32. Check that no constant lands on a double
        // rounding where the two differ.
        for src in [
            PHILOX_WGSL,
            PHILOX_MUL_HALVES_WGSL,
            PHILOX_MUL_INT64_WGSL,
            EM_COMMON_WGSL,
            EM_SMALL_WGSL,
            EM_LARGE_WGSL,
            BIN_CHECKPOINTS_WGSL,
        ] {
            for tok in src.split(|c: char| !(c.is_ascii_alphanumeric() || c == '.' || c == '-')) {
                let t = tok.trim_start_matches('-');
                if t.contains('.') && t.chars().next().is_some_and(|c| c.is_ascii_digit()) {
                    if let (Ok(a), Ok(b)) = (t.parse::<f32>(), t.parse::<f64>()) {
                        assert_eq!(a, b as f32, "literal {t}");
                    }
                }
            }
        }
    }
}
