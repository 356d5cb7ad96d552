//! The WGSL Philox (`shaders/philox.wgsl`) against the Rust one (`src/rng.rs`): raw words
//! bit for bit, including the published known-answer vectors, and the normals.

#![cfg(feature = "gpu")]

mod common;
use common::test_context;

use formation_ensemble::gpu::engine::{philox_words, philox_words_with};
use formation_ensemble::kernel::PhiloxQuery;
use formation_ensemble::rng;

#[test]
fn gpu_philox_matches_rust_bit_for_bit() {
    let Some(ctx) = test_context() else { return };
    let mut queries = vec![
        PhiloxQuery { ctr: [0; 4], key: [0; 2], pad: [0; 2] },
        PhiloxQuery { ctr: [u32::MAX; 4], key: [u32::MAX; 2], pad: [0; 2] },
        PhiloxQuery {
            ctr: [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
            key: [0xa4093822, 0x299f31d0],
            pad: [0; 2],
        },
    ];
    // The noise layout itself: several seeds, paths, steps and edge blocks.
    for k in 0..20_000u32 {
        let seed = [1u64, 2016, u64::MAX - 7][(k % 3) as usize];
        queries.push(PhiloxQuery {
            ctr: [k * 7919, k / 3, k % 5, rng::STREAM_NOISE],
            key: rng::seed_key(seed),
            pad: [0; 2],
        });
    }
    let out = philox_words(&ctx, &queries).unwrap();
    let (words, normals) = (&out.words, &out.normals);
    let kat = [
        [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8],
        [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd],
        [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1],
    ];
    for (i, want) in kat.iter().enumerate() {
        assert_eq!(&words[i], want, "known-answer vector {i} on {}", ctx.describe());
    }
    let mut exact = 0usize;
    let mut worst = 0f32;
    for (i, q) in queries.iter().enumerate() {
        assert_eq!(words[i], rng::philox4x32_10(q.ctr, q.key), "query {i}");
        let cpu = rng::normal4(
            ((q.key[1] as u64) << 32) | q.key[0] as u64,
            q.ctr[0],
            q.ctr[1],
            q.ctr[2],
            q.ctr[3],
        );
        for k in 0..4 {
            let (g, c) = (normals[i][k], cpu[k]);
            if g.to_bits() == c.to_bits() {
                exact += 1;
            }
            // A few ulp of |z| ≤ 6 at most: WGSL's sqrt need not be correctly rounded.
            let err = (g - c).abs() / c.abs().max(1.0);
            worst = worst.max(err);
        }
    }
    let total = queries.len() * 4;
    println!(
        "{}: {exact}/{total} normals bit-identical, worst relative difference {worst:e}",
        ctx.describe()
    );
    assert!(worst < 4.0 * f32::EPSILON, "normals differ by {worst:e} relative");
    // Most are identical; the rest differ in the last bits where the driver fused a
    // multiply-add or rounded sqrt differently (measured on lavapipe: 81% identical).
    assert!(exact * 2 >= total, "only {exact}/{total} normals bit-identical");
}

/// Both ways of building Philox's multiply (16-bit halves, and one 64-bit product where
/// the adapter has SHADER_INT64) give the same raw words and the same normals.
#[test]
fn both_philox_multiplies_give_the_same_bits() {
    let Some(ctx) = test_context() else { return };
    let queries: Vec<PhiloxQuery> = (0..50_000u32)
        .map(|k| PhiloxQuery {
            ctr: [k.wrapping_mul(2_654_435_761), k, k ^ 0xdead_beef, k % 4],
            key: [k, !k],
            pad: [0; 2],
        })
        .collect();
    let muls = ctx.philox_muls();
    println!("{}: multiplies {:?}", ctx.describe(), muls);
    let reference = philox_words_with(&ctx, &queries, muls[0]).unwrap();
    for (q, w) in queries.iter().zip(&reference.words) {
        assert_eq!(*w, rng::philox4x32_10(q.ctr, q.key));
    }
    for &m in &muls[1..] {
        let other = philox_words_with(&ctx, &queries, m).unwrap();
        assert!(other == reference, "{} and {} differ", m.name(), muls[0].name());
    }
}
