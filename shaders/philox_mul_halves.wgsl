// Philox's 32x32->64 multiply for every adapter: mirrors rng::mulhilo32 (src/rng.rs).
// High and low 32 bits of a * b, from 16-bit halves (WGSL has no 32x32->64 multiply;
// Hacker's Delight, mulhu). No partial sum overflows 32 bits, and the low word is put
// together from the same partial products.
fn mulhilo32(a: u32, b: u32) -> vec2<u32> {
    let a_lo = a & 0xffffu;
    let a_hi = a >> 16u;
    let b_lo = b & 0xffffu;
    let b_hi = b >> 16u;
    let ll = a_lo * b_lo;
    let t = a_hi * b_lo + (ll >> 16u);
    let w1 = a_lo * b_hi + (t & 0xffffu);
    let hi = a_hi * b_hi + (t >> 16u) + (w1 >> 16u);
    let lo = (w1 << 16u) | (ll & 0xffffu);
    return vec2<u32>(hi, lo);
}
