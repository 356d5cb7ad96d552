// Philox's 32x32->64 multiply as one 64-bit product, for adapters with SHADER_INT64:
// the same bits as philox_mul_halves.wgsl (and rng::mulhilo32) in far fewer instructions.
fn mulhilo32(a: u32, b: u32) -> vec2<u32> {
    let p = u64(a) * u64(b);
    return vec2<u32>(u32(p >> 32u), u32(p & 0xfffffffflu));
}
