//! `herd_core::pcg64` against NumPy itself: `reference/numpy_rng.json` (made by
//! `reference/make_numpy_rng.py` with numpy 2.4.6) holds, for every seed in it, NumPy's
//! `SeedSequence` state, PCG64's raw outputs, `Generator.random()` and `Generator.uniform`
//! draws. Every case is checked, bit for bit. (Always the repository's file: the shared
//! reference set has no generator vectors.)

#![allow(clippy::unwrap_used, clippy::expect_used)]

use herd_core::pcg64::{NumpyRng, seed_sequence_u64};
use serde_json::Value;

fn u64s(v: &Value) -> Vec<u64> {
    v.as_array().unwrap().iter().map(|x| x.as_str().unwrap().parse().unwrap()).collect()
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn every_case_matches_numpy_bit_for_bit() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../reference/numpy_rng.json");
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("reference/numpy_rng.json")).unwrap();
    let cases = doc["cases"].as_array().unwrap();
    assert!(!cases.is_empty());
    for case in cases {
        let seed: u64 = case["seed"].as_str().unwrap().parse().unwrap();
        assert_eq!(seed_sequence_u64(seed, 4), u64s(&case["seed_sequence_u64"]), "SeedSequence({seed})");
        let mut rng = NumpyRng::seed(seed);
        let raw: Vec<u64> = (0..u64s(&case["random_raw"]).len()).map(|_| rng.next_u64()).collect();
        assert_eq!(raw, u64s(&case["random_raw"]), "PCG64 raw outputs, seed {seed}");
        let want = f64s(&case["random"]);
        let mut rng = NumpyRng::seed(seed);
        let got: Vec<f64> = (0..want.len()).map(|_| rng.next_f64()).collect();
        assert_eq!(
            got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            "random(), seed {seed}"
        );
        let mut rng = NumpyRng::seed(seed);
        for u in case["uniform"].as_array().unwrap() {
            let (lo, hi) = (u["low"].as_f64().unwrap(), u["high"].as_f64().unwrap());
            for want in f64s(&u["draws"]) {
                let got = rng.uniform(lo, hi);
                assert_eq!(
                    got.to_bits(),
                    want.to_bits(),
                    "uniform({lo}, {hi}), seed {seed}: {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn the_state_round_trips_through_serde() {
    let mut rng = NumpyRng::seed(5);
    rng.next_u64();
    let copy: NumpyRng = serde_json::from_str(&serde_json::to_string(&rng).unwrap()).unwrap();
    let (mut a, mut b) = (rng, copy);
    for _ in 0..10 {
        assert_eq!(a.next_u64(), b.next_u64());
    }
}
