// The one noise stream: Philox4x32-10 and the normals drawn from it.
// Mirrors src/rng.rs function for function; the layout (key = seed halves,
// counter = [path, step, block, stream]) is documented there.

const PHILOX_M0: u32 = 0xD2511F53u;
const PHILOX_M1: u32 = 0xCD9E8D57u;
const PHILOX_W0: u32 = 0x9E3779B9u;
const PHILOX_W1: u32 = 0xBB67AE85u;

const STREAM_NOISE: u32 = 0u;
const STREAM_INIT: u32 = 1u;

// mulhilo32(a, b) -> vec2(hi, lo) comes from philox_mul_halves.wgsl or, where the adapter
// has SHADER_INT64, philox_mul_int64.wgsl (same bits; see src/gpu/shaders.rs).

fn philox_round(ctr: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    let p0 = mulhilo32(PHILOX_M0, ctr.x);
    let p1 = mulhilo32(PHILOX_M1, ctr.z);
    return vec4<u32>(p1.x ^ ctr.y ^ key.x, p1.y, p0.x ^ ctr.w ^ key.y, p0.y);
}

fn philox4x32_10(ctr: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = philox_round(ctr, key);
    c = philox_round(c, key + vec2<u32>(1u, 1u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(2u, 2u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(3u, 3u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(4u, 4u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(5u, 5u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(6u, 6u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(7u, 7u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(8u, 8u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    c = philox_round(c, key + vec2<u32>(9u, 9u) * vec2<u32>(PHILOX_W0, PHILOX_W1));
    return c;
}

// (k + 1/2) * 2^-23 for the top 23 bits k: 1 + k * 2^-23 minus 1 - 2^-24, exact.
fn uniform_open01(word: u32) -> f32 {
    return bitcast<f32>((word >> 9u) | 0x3f800000u) - bitcast<f32>(0x3f7fffffu);
}

// Cephes logf for positive normal x.
fn ln_f32(x: f32) -> f32 {
    let bits = bitcast<u32>(x);
    var e = i32((bits >> 23u) & 0xffu) - 126;
    var m = bitcast<f32>((bits & 0x807fffffu) | 0x3f000000u);
    if (m < 0.70710677) {
        e -= 1;
        m = m + m - 1.0;
    } else {
        m -= 1.0;
    }
    let z = m * m;
    var y = 7.0376836292e-2;
    y = y * m - 1.1514610310e-1;
    y = y * m + 1.1676998740e-1;
    y = y * m - 1.2420140846e-1;
    y = y * m + 1.4249322787e-1;
    y = y * m - 1.6668057665e-1;
    y = y * m + 2.0000714765e-1;
    y = y * m - 2.4999993993e-1;
    y = y * m + 3.3333331174e-1;
    y = y * m * z;
    let fe = f32(e);
    y += -2.12194440e-4 * fe;
    y += -0.5 * z;
    var r = m + y;
    r += 0.693359375 * fe;
    return r;
}

// Sine and cosine of 2*pi*v for v in [0, 1]: returns (sin, cos).
fn sincos_2pi(v: f32) -> vec2<f32> {
    // The nearest quarter turn q in {0, ..., 4}; v - q / 4 is exact (Sterbenz).
    let q = round(v * 4.0);
    let r = v - q * 0.25;
    let x = r * 6.2831855;
    let z = x * x;
    var s = -1.9515295891e-4;
    s = s * z + 8.3321608736e-3;
    s = s * z - 1.6666654611e-1;
    s = s * z * x + x;
    var c = 2.443315711809948e-5;
    c = c * z - 1.388731625493765e-3;
    c = c * z + 4.166664568298827e-2;
    c = c * z * z - 0.5 * z + 1.0;
    // Rotate by q quarter turns without branches: q odd swaps sin and cos. (src/rng.rs
    // reads the same integer off the bits of its rounding sum; here round() and i32(),
    // which no driver may fold away.)
    let qi = bitcast<u32>(i32(q));
    let swap = (qi & 1u) == 1u;
    let bs = select(s, c, swap);
    let bc = select(c, s, swap);
    let sin_v = bitcast<f32>(bitcast<u32>(bs) ^ (((qi >> 1u) & 1u) << 31u));
    let cos_v = bitcast<f32>(bitcast<u32>(bc) ^ ((((qi + 1u) >> 1u) & 1u) << 31u));
    return vec2<f32>(sin_v, cos_v);
}

fn box_muller(w0: u32, w1: u32) -> vec2<f32> {
    let u1 = uniform_open01(w0);
    let u2 = uniform_open01(w1);
    let r = sqrt(-2.0 * ln_f32(u1));
    let sc = sincos_2pi(u2);
    return vec2<f32>(r * sc.y, r * sc.x);
}

fn normal4(key: vec2<u32>, path: u32, step: u32, block: u32, stream: u32) -> vec4<f32> {
    let w = philox4x32_10(vec4<u32>(path, step, block, stream), key);
    let z01 = box_muller(w.x, w.y);
    let z23 = box_muller(w.z, w.w);
    return vec4<f32>(z01, z23);
}
