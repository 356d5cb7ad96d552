// Test kernel: raw Philox4x32-10 words and the normals of given counters and keys, to
// compare bit for bit with src/rng.rs (philox4x32_10 and normal4, its CPU counterparts).

// Twin: kernel::types::PhiloxQuery (src/kernel/types.rs).
struct PhiloxQuery {
    ctr: vec4<u32>,
    key: vec2<u32>,
    pad: vec2<u32>,
}

@group(0) @binding(0) var<storage, read> queries: array<PhiloxQuery>;
@group(0) @binding(1) var<storage, read_write> words: array<vec4<u32>>;
@group(0) @binding(2) var<storage, read_write> normals: array<vec4<f32>>;

@compute @workgroup_size(64)
fn philox_words(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= arrayLength(&queries)) {
        return;
    }
    let q = queries[i];
    words[i] = philox4x32_10(q.ctr, q.key);
    normals[i] = normal4(q.key, q.ctr.x, q.ctr.y, q.ctr.z, q.ctr.w);
}
