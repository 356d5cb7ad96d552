//! Philox4x32-10 against the published Random123 known-answer vectors, and the
//! statistics of the normals drawn from it.

use formation_ensemble::rng::{self, philox4x32_10};

#[test]
fn known_answer_vectors() {
    // Random123 kat_vectors, philox4x32_10.
    let cases: [([u32; 4], [u32; 2], [u32; 4]); 3] = [
        ([0; 4], [0; 2], [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]),
        ([u32::MAX; 4], [u32::MAX; 2], [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]),
        (
            [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
            [0xa4093822, 0x299f31d0],
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1],
        ),
    ];
    for (ctr, key, want) in cases {
        assert_eq!(philox4x32_10(ctr, key), want, "counter {ctr:x?} key {key:x?}");
    }
}

#[test]
fn noise_layout_known_answers() {
    // Seed 0, path 0: noise group 0's block 0 is counter 0 under key 0, Random123's first
    // vector; its words give the first four normals of the group, for the star (E = 4) and
    // the circle (E = 5) alike.
    let w = [0x6627e8d5u32, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8];
    let (z0, z1) = rng::box_muller(w[0], w[1]);
    let (z2, z3) = rng::box_muller(w[2], w[3]);
    for n_edges in [4usize, 5] {
        for (e, z) in [z0, z1, z2, z3].into_iter().enumerate() {
            assert_eq!(
                rng::edge_normal(0, 0, 0, e as u32, n_edges).to_bits(),
                z.to_bits(),
                "E = {n_edges}, edge {e}"
            );
        }
    }
    // The circle's fifth edge at step 0 and steps 1..3 read blocks 1..4 of group 0, the
    // steps 4.. group 1 (counter word 1); the star's step s is counter (path, s, 0, 0).
    let normal = |group: u32, block: u32, q: usize| {
        rng::normal4(0, 0, group, block, rng::STREAM_NOISE)[q].to_bits()
    };
    assert_eq!(rng::edge_normal(0, 0, 0, 4, 5).to_bits(), normal(0, 1, 0));
    assert_eq!(rng::edge_normal(0, 0, 1, 0, 5).to_bits(), normal(0, 1, 1));
    assert_eq!(rng::edge_normal(0, 0, 3, 4, 5).to_bits(), normal(0, 4, 3));
    assert_eq!(rng::edge_normal(0, 0, 4, 0, 5).to_bits(), normal(1, 0, 0));
    assert_eq!(rng::edge_normal(0, 0, 7, 3, 4).to_bits(), normal(7, 0, 3));
}

#[test]
fn normals_have_unit_moments() {
    // 10^6 normals of one path's noise stream: 250 000 steps × 4 edges.
    let n = 1_000_000usize;
    let (mut s1, mut s2, mut s4) = (0f64, 0f64, 0f64);
    let mut z = [0f32; 4];
    for step in 0..(n / 4) as u32 {
        rng::edge_normals(2024, 3, step, &mut z);
        for &v in &z {
            let v = v as f64;
            s1 += v;
            s2 += v * v;
            s4 += v * v * v * v;
        }
    }
    let mean = s1 / n as f64;
    let var = s2 / n as f64 - mean * mean;
    let kurt = s4 / n as f64;
    // Standard errors: 1e-3 for the mean, 1.4e-3 for the variance; bounds at ~5 σ.
    assert!(mean.abs() < 5e-3, "mean {mean}");
    assert!((var - 1.0).abs() < 7e-3, "variance {var}");
    assert!((kurt - 3.0).abs() < 0.05, "fourth moment {kurt}");
}

#[test]
fn normals_are_independent_across_edges_steps_and_paths() {
    // Correlation of neighbouring coordinates of the layout must vanish (the circle's
    // E = 5: step 1 shares group 0 with step 0).
    let n = 200_000u32;
    let (mut se, mut ss, mut sp) = (0f64, 0f64, 0f64);
    for k in 0..n {
        let a = rng::edge_normal(7, k, 0, 0, 5) as f64;
        se += a * rng::edge_normal(7, k, 0, 1, 5) as f64;
        ss += a * rng::edge_normal(7, k, 1, 0, 5) as f64;
        sp += a * rng::edge_normal(7, k + n, 0, 0, 5) as f64;
    }
    for (what, s) in [("edge", se), ("step", ss), ("path", sp)] {
        let c = s / n as f64;
        assert!(c.abs() < 0.012, "{what} correlation {c}");
    }
}

#[test]
fn seeds_differ() {
    assert_ne!(rng::edge_normal(1, 0, 0, 0, 4), rng::edge_normal(2, 0, 0, 0, 4));
    assert_ne!(rng::edge_normal(1 << 32, 0, 0, 0, 4), rng::edge_normal(0, 0, 0, 0, 4));
}

/// The host-side streams' first values: a random tree's parents, random targets and the
/// Gaussian and box initial conditions, for one seed (and one path), as bits. These are
/// this layout's values, not published vectors: the draws go through `rand`'s and
/// `rand_distr`'s algorithms, and a dependency update that changed one of them would
/// change these streams under the same noise-stream version, letting `--resume` and
/// `merge` join paths of two layouts. A failure here means [`rng::STREAM_VERSION`] (and
/// the stream description in docs/architecture.md) must change with them.
#[test]
fn host_streams_known_answers() {
    use formation_ensemble::model::{Graph, InitSpec, InitialCondition, TargetSpec, Targets};
    let tree = Graph::random_tree(9, 7).unwrap();
    let parents: Vec<u32> = tree.edges().iter().map(|&(p, _)| p).collect();
    let targets = Targets::build(&TargetSpec::Random { scale: 1.0 }, 3, Some(2), 7).unwrap();
    let gaussian = InitialCondition::build(&InitSpec::Gaussian { sigma: 0.5 }, &targets, false)
        .unwrap()
        .sample(&targets, 7, 11);
    let boxed = InitialCondition::build(&InitSpec::Box { half: 2.0 }, &targets, false)
        .unwrap()
        .sample(&targets, 7, 11);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
    assert_eq!(parents, [0, 0, 1, 3, 4, 2, 3, 2], "the random tree's parents");
    let want_targets = [
        0xbfb150a1b5e91d20,
        0x3fc247621b616b17,
        0x3f7ff0364850e9c0,
        0x3fe309a864b57484,
        0x3faea33ca2c81d10,
        0xbfe79b80eb8dcf4a,
    ];
    assert_eq!(bits(&targets.b), want_targets, "random targets");
    let want_gaussian = [
        0x3fa0c3b34065e235,
        0x3fcddd91fe57b77c,
        0xbfb4166191f15546,
        0x3fb86c5239588a18,
        0x3fa7690fe37cc865,
        0xbfd509dd8d81fe44,
    ];
    assert_eq!(bits(&gaussian), want_gaussian, "gaussian a(0) of path 11");
    let want_box = [
        0x3fd9f2406d308906,
        0x3ff280e48439fb54,
        0xbfd2f5f149e1ed7a,
        0xbff870434f052b6f,
        0xbfbbf13c8d3a6e26,
        0x3fd7bd7b2b2cc068,
    ];
    assert_eq!(bits(&boxed), want_box, "box a(0) of path 11");
}
